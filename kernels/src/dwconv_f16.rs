//! f16 depthwise convolution (groups == channels), any kernel size, stride, padding
//! and dilation, any channel count (masked tails), vectorised over channels.
//!
//! Layout: NHWC f16 views; weights packed at plan time as f16 `[kh * kw][c]` (tap-major,
//! channels contiguous). Per output pixel the kernel first lists the taps that fall
//! inside the image (at most `kh * kw`), then runs the channel loop over that list
//! without a branch.
//!
//! **Accumulation.** `Avx512Fp16` sums the (at most 25) taps natively in half, 32
//! channels per zmm; the other paths widen and sum in f32. Measured in
//! `f16_dwconv_matches_reference` (He-uniform weights, fan-in 9 or 25): native half
//! accumulation stays within 2e-3 of the f32 reference; see that test's output.

// Kernel signatures mirror the f32 kernels: raw slices, views, strides, a range.
#![allow(clippy::too_many_arguments)]
// The AVX-512 (Rust 1.89) and AVX512-FP16 (1.94) intrinsics are newer than the
// workspace's declared `rust-version` (1.80); this crate needs the toolchain it is
// built with (1.95), and the MSRV bump belongs to the workspace manifest.
#![allow(clippy::incompatible_msrv)]

use crate::epilogue_f16::EpilogueF16;
use crate::isa_f16::HalfPath;
use crate::{Activation, ConvGeom, Nhwc};
use half::f16;
use std::ops::Range;

/// Largest window the kernel supports (`kh * kw`), for the on-stack tap list.
pub const MAX_TAPS: usize = 49;

/// Depthwise weights packed as f16 `[tap][channel]`.
#[derive(Clone, Debug)]
pub struct DwWeightsF16 {
    /// Window geometry.
    pub geom: ConvGeom,
    /// Channels.
    pub c: usize,
    /// `kh * kw * c` halves.
    pub data: Vec<f16>,
}

impl DwWeightsF16 {
    /// Packs PyTorch f32 weights `[c][1][kh][kw]`, rounding to half.
    pub fn from_oihw(w: &[f32], c: usize, geom: ConvGeom) -> DwWeightsF16 {
        let taps = geom.kh * geom.kw;
        assert!(
            taps <= MAX_TAPS,
            "depthwise window larger than {MAX_TAPS} taps"
        );
        assert_eq!(w.len(), c * taps);
        let mut data = vec![f16::ZERO; taps * c];
        for ch in 0..c {
            for t in 0..taps {
                data[t * c + ch] = f16::from_f32(w[ch * taps + t]);
            }
        }
        DwWeightsF16 { geom, c, data }
    }
}

/// One pixel's work: the valid taps as (input element offset, weight element offset).
struct Pixel<'a> {
    taps: &'a [(usize, usize)],
    bias: Option<*const f32>,
    res: Option<*const f16>,
    act: Activation,
}

/// # Safety
/// Every `x + tap.0 .. + c`, `w + tap.1 .. + c`, bias/res and `dst` valid for `c`.
unsafe fn pixel_scalar(c: usize, px: &Pixel, x: *const f16, w: *const f16, dst: *mut f16) {
    for ch in 0..c {
        let mut s = 0f32;
        for &(xo, wo) in px.taps {
            // SAFETY: `ch < c` (caller contract).
            unsafe { s += (*x.add(xo + ch)).to_f32() * (*w.add(wo + ch)).to_f32() };
        }
        // SAFETY: `ch < c` (caller contract).
        unsafe {
            if let Some(b) = px.bias {
                s += *b.add(ch);
            }
            if let Some(r) = px.res {
                s += (*r.add(ch)).to_f32();
            }
            *dst.add(ch) = f16::from_f32(px.act.apply(s));
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use super::Pixel;
    use crate::convert_f16::x86::*;
    use crate::epilogue_f16::x86::{act16, act8};
    use half::f16;
    use std::arch::x86_64::*;

    /// # Safety
    /// As [`super::pixel_scalar`]; AVX2/FMA/F16C available.
    #[target_feature(enable = "avx2,fma,f16c")]
    pub unsafe fn pixel_f16c(c: usize, px: &Pixel, x: *const f16, w: *const f16, dst: *mut f16) {
        let mut c0 = 0;
        while c0 < c {
            let l = (c - c0).min(8);
            // SAFETY: lanes `c0..c0 + l` are inside every range (caller contract).
            unsafe {
                let mut acc = _mm256_setzero_ps();
                for &(xo, wo) in px.taps {
                    acc = _mm256_fmadd_ps(ld_h8(x.add(xo + c0), l), ld_h8(w.add(wo + c0), l), acc);
                }
                if let Some(b) = px.bias {
                    acc = _mm256_add_ps(acc, ld_f8(b.add(c0), l));
                }
                if let Some(r) = px.res {
                    acc = _mm256_add_ps(acc, ld_h8(r.add(c0), l));
                }
                st_h8(dst.add(c0), act8(acc, px.act), l);
            }
            c0 += l;
        }
    }

    /// # Safety
    /// As [`super::pixel_scalar`]; AVX-512F/BW/VL available.
    #[target_feature(enable = "avx512f,avx512bw,avx512vl")]
    pub unsafe fn pixel_avx512(c: usize, px: &Pixel, x: *const f16, w: *const f16, dst: *mut f16) {
        let mut c0 = 0;
        while c0 < c {
            let l = (c - c0).min(16);
            // SAFETY: lanes `c0..c0 + l` are inside every range (caller contract).
            unsafe {
                let mut acc = _mm512_setzero_ps();
                for &(xo, wo) in px.taps {
                    acc =
                        _mm512_fmadd_ps(ld_h16(x.add(xo + c0), l), ld_h16(w.add(wo + c0), l), acc);
                }
                if let Some(b) = px.bias {
                    acc = _mm512_add_ps(acc, ld_f16(b.add(c0), l));
                }
                if let Some(r) = px.res {
                    acc = _mm512_add_ps(acc, ld_h16(r.add(c0), l));
                }
                st_h16(dst.add(c0), act16(acc, px.act), l);
            }
            c0 += l;
        }
    }

    /// Native: 32 channels per zmm, taps summed in half, epilogue in f32.
    ///
    /// # Safety
    /// As [`super::pixel_scalar`]; AVX512-FP16 available.
    #[target_feature(enable = "avx512fp16,avx512f,avx512bw,avx512vl")]
    pub unsafe fn pixel_fp16(c: usize, px: &Pixel, x: *const f16, w: *const f16, dst: *mut f16) {
        let mut c0 = 0;
        while c0 < c {
            let l = (c - c0).min(32);
            let m = if l == 32 { u32::MAX } else { (1u32 << l) - 1 };
            // SAFETY: the masked loads touch lanes `c0..c0 + l` only, which are inside
            // every range (caller contract).
            unsafe {
                let mut acc = _mm512_setzero_ph();
                for &(xo, wo) in px.taps {
                    let xv = _mm512_maskz_loadu_epi16(m, x.add(xo + c0) as *const i16);
                    let wv = _mm512_maskz_loadu_epi16(m, w.add(wo + c0) as *const i16);
                    acc = _mm512_fmadd_ph(_mm512_castsi512_ph(xv), _mm512_castsi512_ph(wv), acc);
                }
                let bits = _mm512_castph_si512(acc);
                let halves = [
                    _mm512_cvtph_ps(_mm512_castsi512_si256(bits)),
                    _mm512_cvtph_ps(_mm512_extracti64x4_epi64::<1>(bits)),
                ];
                for (hi, mut v) in halves.into_iter().enumerate() {
                    let o = c0 + 16 * hi;
                    let ll = l.saturating_sub(16 * hi).min(16);
                    if ll == 0 {
                        break;
                    }
                    if let Some(b) = px.bias {
                        v = _mm512_add_ps(v, ld_f16(b.add(o), ll));
                    }
                    if let Some(r) = px.res {
                        v = _mm512_add_ps(v, ld_h16(r.add(o), ll));
                    }
                    st_h16(dst.add(o), act16(v, px.act), ll);
                }
            }
            c0 += l;
        }
    }
}

/// Computes output pixels `pixels` of `out = f16(epilogue(depthwise_conv(input, w)))`;
/// `out` (and the residual) start at the first pixel of the range.
pub fn dwconv_f16(
    path: HalfPath,
    input: &[f16],
    in_view: Nhwc,
    w: &DwWeightsF16,
    ep: &EpilogueF16,
    out: &mut [f16],
    out_view: Nhwc,
    pixels: Range<usize>,
) {
    let g = w.geom;
    let (oh, ow) = g.output_size(in_view.h, in_view.w).expect("window fits");
    assert_eq!(
        (out_view.n, out_view.h, out_view.w, out_view.c),
        (in_view.n, oh, ow, w.c)
    );
    assert_eq!(in_view.c, w.c);
    assert!(out_view.stride >= out_view.c);
    in_view.check(input.len(), "dwconv_f16 input");
    assert!(pixels.end <= out_view.pixels());
    path.assert_supported();
    if pixels.is_empty() {
        return;
    }
    let c = w.c;
    assert!(out.len() >= (pixels.len() - 1) * out_view.stride + c);
    ep.check(pixels.len(), c);
    let mut taps = [(0usize, 0usize); MAX_TAPS];
    for (i, q) in pixels.enumerate() {
        let (b, rem) = (q / (oh * ow), q % (oh * ow));
        let (oy, ox) = (rem / ow, rem % ow);
        let mut nt = 0;
        for ky in 0..g.kh {
            let iy = (oy * g.sh + ky * g.dh) as isize - g.ph as isize;
            if iy < 0 || iy as usize >= in_view.h {
                continue;
            }
            for kx in 0..g.kw {
                let ix = (ox * g.sw + kx * g.dw) as isize - g.pw as isize;
                if ix < 0 || ix as usize >= in_view.w {
                    continue;
                }
                let at = ((b * in_view.h + iy as usize) * in_view.w + ix as usize) * in_view.stride;
                taps[nt] = (at, (ky * g.kw + kx) * c);
                nt += 1;
            }
        }
        let px = Pixel {
            taps: &taps[..nt],
            bias: ep.bias.map(|bv| bv.as_ptr()),
            // SAFETY: the residual was checked to cover pixel `i` of `c` channels.
            res: ep.residual.map(|(r, rs)| unsafe { r.as_ptr().add(i * rs) }),
            act: ep.act,
        };
        let (x, wp) = (input.as_ptr(), w.data.as_ptr());
        let dst = out[i * out_view.stride..i * out_view.stride + c].as_mut_ptr();
        // SAFETY: every tap offset is a pixel inside the checked input view with `c`
        // channels, every weight offset a row of `c` inside `w.data`; bias (checked
        // >= c), residual and `dst` cover `c` channels; the path is supported.
        unsafe {
            match path {
                HalfPath::Scalar => pixel_scalar(c, &px, x, wp, dst),
                #[cfg(target_arch = "x86_64")]
                HalfPath::F16c => x86::pixel_f16c(c, &px, x, wp, dst),
                #[cfg(target_arch = "x86_64")]
                HalfPath::Avx512 => x86::pixel_avx512(c, &px, x, wp, dst),
                #[cfg(target_arch = "x86_64")]
                HalfPath::Avx512Fp16 => x86::pixel_fp16(c, &px, x, wp, dst),
                #[cfg(not(target_arch = "x86_64"))]
                _ => unreachable!(),
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::conv_igemm_f16::conv2d_f16_ref;
    use crate::conv_ref::test_values;
    use crate::epilogue_f16::testing::{rel_err_f16, to_f16};

    const ACTS: [Activation; 4] = [
        Activation::None,
        Activation::Relu,
        Activation::Hardswish,
        Activation::Hardsigmoid,
    ];

    #[test]
    fn f16_dwconv_matches_reference() {
        let mut case = 0usize;
        let mut worst: Vec<(HalfPath, usize, f32)> = Vec::new();
        for &(h, w) in &[(1usize, 1usize), (5, 7), (16, 16), (9, 4)] {
            for &c in &[1usize, 3, 8, 17, 24, 58, 72, 130] {
                for &(k, s) in &[(3usize, 1usize), (3, 2), (5, 1), (5, 2)] {
                    case += 1;
                    let geom = ConvGeom::square(k, s, k / 2);
                    let Some((oh, ow)) = geom.output_size(h, w) else {
                        continue;
                    };
                    let iv = Nhwc {
                        n: 2,
                        h,
                        w,
                        c,
                        stride: c + case % 3,
                    };
                    let ov = Nhwc {
                        n: 2,
                        h: oh,
                        w: ow,
                        c,
                        stride: c + case % 2,
                    };
                    let x = to_f16(&test_values(iv.min_len(), case as u32, 1.0));
                    let wt = test_values(c * k * k, case as u32 + 5, (6.0 / (k * k) as f32).sqrt());
                    let bias = test_values(c, case as u32 + 6, 0.5);
                    let res = to_f16(&test_values(ov.min_len(), case as u32 + 8, 1.0));
                    let ep = EpilogueF16 {
                        bias: if !case.is_multiple_of(3) {
                            Some(&bias)
                        } else {
                            None
                        },
                        act: ACTS[case % 4],
                        residual: if case.is_multiple_of(2) {
                            Some((&res, ov.stride))
                        } else {
                            None
                        },
                    };
                    let fill = f16::from_f32(3.0);
                    let mut want = vec![fill; ov.min_len()];
                    conv2d_f16_ref(&x, iv, &wt, c, c, geom, &ep, &mut want, ov);
                    let dw = DwWeightsF16::from_oihw(&wt, c, geom);
                    for path in HalfPath::supported() {
                        let mut got = vec![fill; ov.min_len()];
                        let total = ov.pixels();
                        let mid = total / 2;
                        let (lo, hi) = got.split_at_mut(mid * ov.stride);
                        dwconv_f16(path, &x, iv, &dw, &ep, lo, ov, 0..mid);
                        let ep_hi = EpilogueF16 {
                            residual: ep.residual.map(|(r, rs)| (&r[mid * rs..], rs)),
                            ..ep
                        };
                        dwconv_f16(path, &x, iv, &dw, &ep_hi, hi, ov, mid..total);
                        let e = rel_err_f16(&got, &want);
                        assert!(e <= 2e-3, "h{h} w{w} c{c} k{k} s{s} {path}: {e}");
                        match worst.iter_mut().find(|w| w.0 == path && w.1 == k) {
                            Some(w) => w.2 = w.2.max(e),
                            None => worst.push((path, k, e)),
                        }
                    }
                }
            }
        }
        for (p, k, e) in worst {
            println!("f16 dwconv worst error: path {p:<10} {k}x{k} {e:.2e}");
        }
    }
}
