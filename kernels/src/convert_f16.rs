//! f32 <-> f16 conversion: whole slices, the network input (NCHW f32 to NHWC f16) and
//! feature-map outputs (NHWC f16 to NCHW f32), plus the masked register loads and
//! stores every other f16 kernel builds on.
//!
//! All paths round to nearest-even (`vcvtps2ph` with `_MM_FROUND_TO_NEAREST_INT`, and
//! `half::f16::from_f32` on the portable path), so conversions are bit-identical
//! across paths for every non-NaN value.

// Kernel signatures mirror the f32 kernels: raw slices, views, strides, a range.
#![allow(clippy::too_many_arguments)]
// The AVX-512 (Rust 1.89) and AVX512-FP16 (1.94) intrinsics are newer than the
// workspace's declared `rust-version` (1.80); this crate needs the toolchain it is
// built with (1.95), and the MSRV bump belongs to the workspace manifest.
#![allow(clippy::incompatible_msrv)]

use crate::isa_f16::HalfPath;
use crate::Nhwc;
use half::f16;

#[cfg(target_arch = "x86_64")]
pub(crate) mod x86 {
    //! Register-level helpers. AVX-512 ones handle `n <= 16` lanes with masks; AVX2
    //! ones `n <= 8` lanes, the tail through an 8-lane stack buffer.
    use half::f16;
    use std::arch::x86_64::*;

    /// `vcvtps2ph` rounding immediate: nearest-even, exceptions suppressed.
    pub const ROUND: i32 = _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC;
    /// The F16C (3-bit) form of the same immediate.
    pub const ROUND_F16C: i32 = _MM_FROUND_TO_NEAREST_INT;

    /// Mask of the low `n` lanes (`n <= 16`).
    #[inline(always)]
    pub fn mask16(n: usize) -> u16 {
        debug_assert!(n <= 16);
        ((1u32 << n) - 1) as u16
    }

    /// Loads `n <= 16` halves from `p` widened to f32 (lanes `>= n` are 0).
    ///
    /// # Safety
    /// `p..p + n` readable; AVX-512F/BW/VL available.
    #[target_feature(enable = "avx512f,avx512bw,avx512vl")]
    #[inline]
    pub unsafe fn ld_h16(p: *const f16, n: usize) -> __m512 {
        // SAFETY: the masked load touches only the `n` lanes the caller vouches for.
        unsafe { _mm512_cvtph_ps(_mm256_maskz_loadu_epi16(mask16(n), p as *const i16)) }
    }

    /// Loads `n <= 16` f32 from `p` (lanes `>= n` are 0).
    ///
    /// # Safety
    /// `p..p + n` readable; AVX-512F available.
    #[target_feature(enable = "avx512f,avx512bw,avx512vl")]
    #[inline]
    pub unsafe fn ld_f16(p: *const f32, n: usize) -> __m512 {
        // SAFETY: masked load of the caller's `n` readable lanes.
        unsafe { _mm512_maskz_loadu_ps(mask16(n), p) }
    }

    /// Narrows `v` to half and stores its low `n <= 16` lanes at `p`.
    ///
    /// # Safety
    /// `p..p + n` writable; AVX-512F/BW/VL available.
    #[target_feature(enable = "avx512f,avx512bw,avx512vl")]
    #[inline]
    pub unsafe fn st_h16(p: *mut f16, v: __m512, n: usize) {
        // SAFETY: the masked store writes only the `n` lanes the caller vouches for.
        unsafe { _mm256_mask_storeu_epi16(p as *mut i16, mask16(n), _mm512_cvtps_ph::<ROUND>(v)) }
    }

    /// Loads `n <= 8` halves widened to f32 (lanes `>= n` are 0).
    ///
    /// # Safety
    /// `p..p + n` readable; AVX2/F16C available.
    #[target_feature(enable = "avx2,fma,f16c")]
    #[inline]
    pub unsafe fn ld_h8(p: *const f16, n: usize) -> __m256 {
        if n == 8 {
            // SAFETY: 8 readable halves.
            unsafe { _mm256_cvtph_ps(_mm_loadu_si128(p as *const __m128i)) }
        } else {
            let mut t = [0u16; 8];
            // SAFETY: `n < 8` readable halves copied into an 8-lane buffer.
            unsafe {
                std::ptr::copy_nonoverlapping(p as *const u16, t.as_mut_ptr(), n);
                _mm256_cvtph_ps(_mm_loadu_si128(t.as_ptr() as *const __m128i))
            }
        }
    }

    /// Loads `n <= 8` f32 (lanes `>= n` are 0).
    ///
    /// # Safety
    /// `p..p + n` readable; AVX2 available.
    #[target_feature(enable = "avx2,fma,f16c")]
    #[inline]
    pub unsafe fn ld_f8(p: *const f32, n: usize) -> __m256 {
        if n == 8 {
            // SAFETY: 8 readable values.
            unsafe { _mm256_loadu_ps(p) }
        } else {
            let mut t = [0f32; 8];
            // SAFETY: `n < 8` readable values copied into an 8-lane buffer.
            unsafe {
                std::ptr::copy_nonoverlapping(p, t.as_mut_ptr(), n);
                _mm256_loadu_ps(t.as_ptr())
            }
        }
    }

    /// Narrows `v` to half and stores its low `n <= 8` lanes at `p`.
    ///
    /// # Safety
    /// `p..p + n` writable; AVX2/F16C available.
    #[target_feature(enable = "avx2,fma,f16c")]
    #[inline]
    pub unsafe fn st_h8(p: *mut f16, v: __m256, n: usize) {
        let h = _mm256_cvtps_ph::<ROUND_F16C>(v);
        if n == 8 {
            // SAFETY: 8 writable halves.
            unsafe { _mm_storeu_si128(p as *mut __m128i, h) }
        } else {
            let mut t = [0u16; 8];
            // SAFETY: the full register goes to the stack buffer, then only `n < 8`
            // halves are copied to the caller's writable range.
            unsafe {
                _mm_storeu_si128(t.as_mut_ptr() as *mut __m128i, h);
                std::ptr::copy_nonoverlapping(t.as_ptr(), p as *mut u16, n);
            }
        }
    }

    /// `dst[i] = src[i] as f32` for `n` values.
    ///
    /// # Safety
    /// Both ranges valid for `n`; AVX-512F/BW/VL available.
    #[target_feature(enable = "avx512f,avx512bw,avx512vl")]
    pub unsafe fn h2f_avx512(src: *const f16, dst: *mut f32, n: usize) {
        let mut i = 0;
        // Whole registers with plain stores: a masked store does not forward to
        // the loads that read the buffer right after it (the f16 GEMM's A tile).
        while i + 16 <= n {
            // SAFETY: lanes `i..i + 16` are inside both ranges.
            unsafe {
                let v = _mm512_cvtph_ps(_mm256_loadu_si256(src.add(i) as *const __m256i));
                _mm512_storeu_ps(dst.add(i), v);
            }
            i += 16;
        }
        while i < n {
            let l = (n - i).min(16);
            // SAFETY: lanes `i..i + l` are inside both ranges.
            unsafe {
                let v = ld_h16(src.add(i), l);
                _mm512_mask_storeu_ps(dst.add(i), mask16(l), v);
            }
            i += l;
        }
    }

    /// `dst[i] = f16(src[i])` for `n` values.
    ///
    /// # Safety
    /// Both ranges valid for `n`; AVX-512F/BW/VL available.
    #[target_feature(enable = "avx512f,avx512bw,avx512vl")]
    pub unsafe fn f2h_avx512(src: *const f32, dst: *mut f16, n: usize) {
        let mut i = 0;
        while i < n {
            let l = (n - i).min(16);
            // SAFETY: lanes `i..i + l` are inside both ranges.
            unsafe { st_h16(dst.add(i), ld_f16(src.add(i), l), l) };
            i += l;
        }
    }

    /// `dst[i] = src[i] as f32` for `n` values.
    ///
    /// # Safety
    /// Both ranges valid for `n`; AVX2/F16C available.
    #[target_feature(enable = "avx2,fma,f16c")]
    pub unsafe fn h2f_f16c(src: *const f16, dst: *mut f32, n: usize) {
        let mut i = 0;
        while i + 8 <= n {
            // SAFETY: 8 values at `i` are inside both ranges.
            unsafe { _mm256_storeu_ps(dst.add(i), ld_h8(src.add(i), 8)) };
            i += 8;
        }
        while i < n {
            // SAFETY: `i < n`.
            unsafe { *dst.add(i) = (*src.add(i)).to_f32() };
            i += 1;
        }
    }

    /// `dst[i] = f16(src[i])` for `n` values.
    ///
    /// # Safety
    /// Both ranges valid for `n`; AVX2/F16C available.
    #[target_feature(enable = "avx2,fma,f16c")]
    pub unsafe fn f2h_f16c(src: *const f32, dst: *mut f16, n: usize) {
        let mut i = 0;
        while i < n {
            let l = (n - i).min(8);
            // SAFETY: lanes `i..i + l` are inside both ranges.
            unsafe { st_h8(dst.add(i), ld_f8(src.add(i), l), l) };
            i += l;
        }
    }
}

/// `dst[i] = src[i]` widened to f32 (`dst.len() == src.len()`).
pub fn f16_to_f32(path: HalfPath, src: &[f16], dst: &mut [f32]) {
    assert_eq!(src.len(), dst.len(), "f16_to_f32: length mismatch");
    path.assert_supported();
    let n = src.len();
    match path {
        HalfPath::Scalar => dst.iter_mut().zip(src).for_each(|(d, s)| *d = s.to_f32()),
        #[cfg(target_arch = "x86_64")]
        HalfPath::F16c => {
            // SAFETY: lengths checked equal; the path's features were asserted above.
            unsafe { x86::h2f_f16c(src.as_ptr(), dst.as_mut_ptr(), n) }
        }
        #[cfg(target_arch = "x86_64")]
        HalfPath::Avx512 | HalfPath::Avx512Fp16 | HalfPath::AmxBf16x3 => {
            // SAFETY: lengths checked equal; AVX-512 asserted above.
            unsafe { x86::h2f_avx512(src.as_ptr(), dst.as_mut_ptr(), n) }
        }
        #[cfg(not(target_arch = "x86_64"))]
        _ => unreachable!("SIMD f16 paths exist only on x86-64"),
    }
}

/// `dst[i] = f16(src[i])`, round to nearest-even (`dst.len() == src.len()`).
pub fn f32_to_f16(path: HalfPath, src: &[f32], dst: &mut [f16]) {
    assert_eq!(src.len(), dst.len(), "f32_to_f16: length mismatch");
    path.assert_supported();
    let n = src.len();
    match path {
        HalfPath::Scalar => dst
            .iter_mut()
            .zip(src)
            .for_each(|(d, &s)| *d = f16::from_f32(s)),
        #[cfg(target_arch = "x86_64")]
        HalfPath::F16c => {
            // SAFETY: lengths checked equal; the path's features were asserted above.
            unsafe { x86::f2h_f16c(src.as_ptr(), dst.as_mut_ptr(), n) }
        }
        #[cfg(target_arch = "x86_64")]
        HalfPath::Avx512 | HalfPath::Avx512Fp16 | HalfPath::AmxBf16x3 => {
            // SAFETY: lengths checked equal; AVX-512 asserted above.
            unsafe { x86::f2h_avx512(src.as_ptr(), dst.as_mut_ptr(), n) }
        }
        #[cfg(not(target_arch = "x86_64"))]
        _ => unreachable!("SIMD f16 paths exist only on x86-64"),
    }
}

/// Converts the network input, NCHW f32, to a dense NHWC f16 tensor `[n, h, w, c]`.
///
/// Works plane by plane: a block of up to 64 pixels of one channel is narrowed with
/// the path's vector conversion, then scattered with stride `c`.
pub fn nchw_f32_to_nhwc_f16(
    path: HalfPath,
    src: &[f32],
    n: usize,
    c: usize,
    h: usize,
    w: usize,
    out: &mut [f16],
) {
    let hw = h * w;
    assert!(src.len() >= n * c * hw && out.len() >= n * c * hw);
    const BLK: usize = 64;
    let mut buf = [f16::ZERO; BLK];
    for b in 0..n {
        for ch in 0..c {
            let plane = &src[(b * c + ch) * hw..(b * c + ch + 1) * hw];
            for (blk, vals) in plane.chunks(BLK).enumerate() {
                let hb = &mut buf[..vals.len()];
                f32_to_f16(path, vals, hb);
                let p0 = b * hw + blk * BLK;
                for (i, &v) in hb.iter().enumerate() {
                    out[(p0 + i) * c + ch] = v;
                }
            }
        }
    }
}

/// Converts an NHWC f16 view to a dense NCHW f32 tensor (feature-map outputs).
pub fn nhwc_f16_to_nchw_f32(path: HalfPath, src: &[f16], v: Nhwc, out: &mut [f32]) {
    v.check(src.len(), "nhwc_f16_to_nchw_f32 src");
    let hw = v.h * v.w;
    assert!(out.len() >= v.n * v.c * hw);
    const BLK: usize = 64;
    let mut buf = [0f32; BLK];
    for b in 0..v.n {
        for p in 0..hw {
            let at = (b * hw + p) * v.stride;
            let mut c0 = 0;
            while c0 < v.c {
                let l = (v.c - c0).min(BLK);
                f16_to_f32(path, &src[at + c0..at + c0 + l], &mut buf[..l]);
                for (i, &x) in buf[..l].iter().enumerate() {
                    out[(b * v.c + c0 + i) * hw + p] = x;
                }
                c0 += l;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::conv_ref::test_values;

    #[test]
    fn f16_conversions_bit_identical_across_paths() {
        let mut x = test_values(1000, 3, 70000.0);
        x.extend([
            0.0,
            -0.0,
            1e-8,
            -6e-8,
            65504.0,
            65520.0,
            f32::INFINITY,
            2.5e-5,
        ]);
        for len in [0usize, 1, 7, 8, 9, 15, 16, 17, 33, x.len()] {
            let src = &x[..len];
            let want: Vec<f16> = src.iter().map(|&v| f16::from_f32(v)).collect();
            for path in HalfPath::supported() {
                let mut h = vec![f16::ZERO; len];
                f32_to_f16(path, src, &mut h);
                assert_eq!(
                    h.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
                    want.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
                    "{path} len {len}"
                );
                let mut back = vec![0f32; len];
                f16_to_f32(path, &h, &mut back);
                for (b, w) in back.iter().zip(&want) {
                    assert_eq!(b.to_bits(), w.to_f32().to_bits(), "{path}");
                }
            }
        }
    }

    #[test]
    fn f16_layout_round_trip() {
        let (n, c, h, w) = (2, 3, 9, 11);
        let x: Vec<f32> = test_values(n * c * h * w, 1, 4.0)
            .iter()
            .map(|&v| f16::from_f32(v).to_f32())
            .collect();
        for path in HalfPath::supported() {
            let mut nhwc = vec![f16::ZERO; x.len()];
            nchw_f32_to_nhwc_f16(path, &x, n, c, h, w, &mut nhwc);
            assert_eq!(nhwc[c].to_f32(), x[1]); // pixel 1, channel 0
            assert_eq!(nhwc[1].to_f32(), x[h * w]); // pixel 0, channel 1
            let mut back = vec![0.0; x.len()];
            nhwc_f16_to_nchw_f32(path, &nhwc, Nhwc::dense(n, h, w, c), &mut back);
            assert_eq!(back, x, "{path}");
        }
    }
}
