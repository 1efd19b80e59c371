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
    //! ones `n <= 8` lanes: halves by masked dword moves plus one 16-bit move for an
    //! odd tail, f32 through an 8-lane stack buffer.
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

    /// Mask of the low `n / 2` dword lanes of an xmm register (`n <= 8` halves).
    #[target_feature(enable = "avx2,fma,f16c")]
    #[inline]
    fn dword_mask(n: usize) -> __m128i {
        _mm_cmpgt_epi32(_mm_set1_epi32((n / 2) as i32), _mm_setr_epi32(0, 1, 2, 3))
    }

    /// Loads `n <= 8` raw halves into an xmm register (lanes `>= n` are 0): a plain
    /// load for 8, else a masked dword load of the pairs and one 16-bit load for an odd
    /// last half (no stack round trip, no `memcpy` call).
    ///
    /// # Safety
    /// `p..p + n` readable; AVX2 available.
    #[target_feature(enable = "avx2,fma,f16c")]
    #[inline]
    pub unsafe fn ld_h8i(p: *const f16, n: usize) -> __m128i {
        // SAFETY: a full load of 8 readable halves, or a masked load of the `n / 2`
        // readable dwords (masked-off lanes are not accessed) and a read of half
        // `n - 1` when `n` is odd.
        unsafe {
            if n == 8 {
                return _mm_loadu_si128(p as *const __m128i);
            }
            let v = _mm_maskload_epi32(p as *const i32, dword_mask(n));
            if n % 2 == 1 {
                let last = (p as *const u16).add(n - 1).read_unaligned();
                match n {
                    1 => _mm_insert_epi16::<0>(v, last as i32),
                    3 => _mm_insert_epi16::<2>(v, last as i32),
                    5 => _mm_insert_epi16::<4>(v, last as i32),
                    _ => _mm_insert_epi16::<6>(v, last as i32),
                }
            } else {
                v
            }
        }
    }

    /// Stores the low `n <= 8` halves of `h` at `p` (as [`ld_h8i`]: plain, or masked
    /// dwords and one 16-bit store for an odd last half).
    ///
    /// # Safety
    /// `p..p + n` writable; AVX2 available.
    #[target_feature(enable = "avx2,fma,f16c")]
    #[inline]
    pub unsafe fn st_h8i(p: *mut f16, h: __m128i, n: usize) {
        // SAFETY: a full store to 8 writable halves, or a masked store of the `n / 2`
        // writable dwords (masked-off lanes are not written) and a write of half
        // `n - 1` when `n` is odd.
        unsafe {
            if n == 8 {
                _mm_storeu_si128(p as *mut __m128i, h);
                return;
            }
            _mm_maskstore_epi32(p as *mut i32, dword_mask(n), h);
            if n % 2 == 1 {
                let last = match n {
                    1 => _mm_extract_epi16::<0>(h),
                    3 => _mm_extract_epi16::<2>(h),
                    5 => _mm_extract_epi16::<4>(h),
                    _ => _mm_extract_epi16::<6>(h),
                };
                (p as *mut u16).add(n - 1).write_unaligned(last as u16);
            }
        }
    }

    /// Loads `n <= 8` halves widened to f32 (lanes `>= n` are 0).
    ///
    /// # Safety
    /// `p..p + n` readable; AVX2/F16C available.
    #[target_feature(enable = "avx2,fma,f16c")]
    #[inline]
    pub unsafe fn ld_h8(p: *const f16, n: usize) -> __m256 {
        // SAFETY: forwarded contract.
        unsafe { _mm256_cvtph_ps(ld_h8i(p, n)) }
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
        // SAFETY: forwarded contract.
        unsafe { st_h8i(p, _mm256_cvtps_ph::<ROUND_F16C>(v), n) }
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
    if (2..=4).contains(&c) {
        // Interleave a block of pixels in f32 (vectorised shuffles), then narrow it in
        // one contiguous conversion: 256 x 256 x 3 in 58 us (F16C), against 131 us
        // narrowing each plane and scattering its halves.
        let mut buf = [0f32; BLK * 4];
        for b in 0..n {
            let img = &src[b * c * hw..(b + 1) * c * hw];
            let mut p0 = 0;
            while p0 < hw {
                let len = (hw - p0).min(BLK);
                let tmp = &mut buf[..len * c];
                let part = |ch: usize| &img[ch * hw + p0..ch * hw + p0 + len];
                crate::eltwise_f32::interleave_planes(c, part, tmp);
                f32_to_f16(
                    path,
                    tmp,
                    &mut out[(b * hw + p0) * c..(b * hw + p0 + len) * c],
                );
                p0 += len;
            }
        }
        return;
    }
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

    /// The partial 8-half loads and stores at every length (and offset, so the
    /// masked dwords are unaligned): exactly the `n` halves read or written, the
    /// other lanes zero on load, the neighbours untouched on store.
    #[cfg(target_arch = "x86_64")]
    #[test]
    fn partial_half_moves_touch_exactly_n() {
        use std::arch::x86_64::*;
        if !crate::Isa::Avx2.is_supported() {
            return;
        }
        let src: Vec<f16> = (0..24).map(|i| f16::from_f32(i as f32 + 1.0)).collect();
        for off in 0..3 {
            for n in 0..=8 {
                let mut lanes = [0u16; 8];
                // SAFETY: AVX2 is supported (checked); `src[off..off + n]` readable.
                unsafe {
                    let v = x86::ld_h8i(src.as_ptr().add(off), n);
                    _mm_storeu_si128(lanes.as_mut_ptr() as *mut __m128i, v);
                }
                for (i, &l) in lanes.iter().enumerate() {
                    let want = if i < n { src[off + i].to_bits() } else { 0 };
                    assert_eq!(l, want, "load off {off} n {n} lane {i}");
                }
                let mut dst = vec![f16::from_f32(-7.0); 16];
                // SAFETY: as above; `dst[off..off + n]` writable.
                unsafe {
                    let h = _mm_loadu_si128(src.as_ptr() as *const __m128i);
                    x86::st_h8i(dst.as_mut_ptr().add(off), h, n);
                }
                for (i, d) in dst.iter().enumerate() {
                    let want = if (off..off + n).contains(&i) {
                        src[i - off]
                    } else {
                        f16::from_f32(-7.0)
                    };
                    assert_eq!(d.to_bits(), want.to_bits(), "store off {off} n {n} at {i}");
                }
            }
        }
    }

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

    /// NCHW f32 -> NHWC f16 equals the f32 layout reference narrowed, bit for bit, on
    /// the interleave path (2-4 channels, blocks of 64 pixels and a partial one) and the
    /// per-plane path.
    #[test]
    fn f16_input_layout_matches_reference() {
        for c in [1usize, 2, 3, 4, 5, 8] {
            for (h, w) in [(1usize, 1usize), (8, 8), (9, 11), (13, 17)] {
                let n = 2;
                let x = test_values(n * c * h * w, (c * h + w) as u32, 4.0);
                let mut nhwc = vec![0f32; x.len()];
                crate::eltwise_f32::nchw_to_nhwc_f32_ref(&x, n, c, h, w, &mut nhwc);
                let want: Vec<u16> = nhwc.iter().map(|&v| f16::from_f32(v).to_bits()).collect();
                for path in HalfPath::supported() {
                    let mut got = vec![f16::ZERO; x.len()];
                    nchw_f32_to_nhwc_f16(path, &x, n, c, h, w, &mut got);
                    let got: Vec<u16> = got.iter().map(|v| v.to_bits()).collect();
                    assert_eq!(got, want, "{path} c{c} {h}x{w}");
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
