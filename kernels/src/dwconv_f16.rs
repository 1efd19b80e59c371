//! f16 depthwise convolution (groups == channels), any kernel size, stride, padding
//! and dilation, any channel count (masked tails), vectorised over channels.
//!
//! Layout: NHWC f16 views; weights packed at plan time as f16 `[kh * kw][cpad]`
//! (tap-major, channels contiguous, zero-padded to [`DW_CHANNEL_PAD`] like the f32
//! packing).
//!
//! The f32-accumulating paths (`Scalar`, `F16c`, `Avx512`) run the f32 depthwise
//! kernel ([`crate::dwconv_f32`]: channel blocks sweeping row bands, 4-pixel register
//! tiles over a branch-free interior) instantiated for half input, weights, residual
//! and output: every load widens (`vcvtph2ps`), the single store narrows, the math is
//! f32 as in the f32 kernel.
//!
//! `Avx512Fp16` sums the (at most 25) taps natively in half, 32 channels per zmm, one
//! pixel at a time over a per-pixel list of the taps inside the image. Measured in
//! `f16_dwconv_matches_reference` (He-uniform weights, fan-in 9 or 25): native half
//! accumulation stays within 2e-3 of the f32 reference; see that test's output.

// Kernel signatures mirror the f32 kernels: raw slices, views, strides, a range.
#![allow(clippy::too_many_arguments)]
// The AVX-512 (Rust 1.89) and AVX512-FP16 (1.94) intrinsics are newer than the
// workspace's declared `rust-version` (1.80); this crate needs the toolchain it is
// built with (1.95), and the MSRV bump belongs to the workspace manifest.
#![allow(clippy::incompatible_msrv)]

use crate::dwconv_f32::{dw_entry, Ctx, DW_CHANNEL_PAD};
use crate::epilogue_f16::EpilogueF16;
use crate::isa_f16::HalfPath;
use crate::{Activation, ConvGeom, Nhwc};
use half::f16;
use std::ops::Range;

/// Largest window the kernel supports (`kh * kw`), for the on-stack tap list.
pub const MAX_TAPS: usize = 49;

/// Depthwise weights packed as f16 `[tap][cpad]`, `cpad = c` rounded up to
/// [`DW_CHANNEL_PAD`].
#[derive(Clone, Debug)]
pub struct DwWeightsF16 {
    /// Window geometry.
    pub geom: ConvGeom,
    /// Channels.
    pub c: usize,
    /// Channels per tap in `data`.
    pub cpad: usize,
    /// `kh * kw * cpad` halves; padding channels are zero.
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
        let cpad = c.div_ceil(DW_CHANNEL_PAD) * DW_CHANNEL_PAD;
        let mut data = vec![f16::ZERO; taps * cpad];
        for ch in 0..c {
            for t in 0..taps {
                data[t * cpad + ch] = f16::from_f32(w[ch * taps + t]);
            }
        }
        DwWeightsF16 {
            geom,
            c,
            cpad,
            data,
        }
    }
}

/// One pixel's work: the valid taps as (input element offset, weight element offset).
struct Pixel<'a> {
    taps: &'a [(usize, usize)],
    bias: Option<*const f32>,
    res: Option<*const f16>,
    act: Activation,
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use super::Pixel;
    use crate::convert_f16::x86::*;
    use crate::epilogue_f16::x86::act16;
    use half::f16;
    use std::arch::x86_64::*;

    /// Native: 32 channels per zmm, taps summed in half, epilogue in f32.
    ///
    /// # Safety
    /// Every `x + tap.0 .. + c`, `w + tap.1 .. + c`, bias/res and `dst` valid for `c`;
    /// AVX512-FP16 available.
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
    assert!(w.cpad >= c && w.data.len() == g.kh * g.kw * w.cpad);
    ep.check(pixels.len(), c);
    let isa = match path {
        HalfPath::Scalar => Some(crate::Isa::Scalar),
        HalfPath::F16c => Some(crate::Isa::Avx2),
        HalfPath::Avx512 | HalfPath::AmxBf16x3 => Some(crate::Isa::Avx512),
        HalfPath::Avx512Fp16 => None,
    };
    if let Some(isa) = isa {
        let ctx = Ctx {
            inp: input.as_ptr(),
            ih: in_view.h,
            iw: in_view.w,
            is: in_view.stride,
            wts: w.data.as_ptr(),
            cpad: w.cpad,
            c,
            g,
            oh,
            ow,
            bias: ep.bias.map_or(std::ptr::null(), |b| b.as_ptr()),
            has_bias: ep.bias.is_some(),
            res: ep.residual.map_or(std::ptr::null(), |(r, _)| r.as_ptr()),
            rs: ep.residual.map_or(0, |(_, rs)| rs),
            has_res: ep.residual.is_some(),
            act: ep.act,
            out: out.as_mut_ptr(),
            os: out_view.stride,
        };
        // SAFETY: the asserts above (input view, output extent, weights, and
        // `ep.check` for bias and residual) bound every access the kernel makes; the
        // path (so `isa`) was asserted supported.
        unsafe { dw_entry(isa, &ctx, pixels) };
        return;
    }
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
                taps[nt] = (at, (ky * g.kw + kx) * w.cpad);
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
        #[cfg(target_arch = "x86_64")]
        unsafe {
            x86::pixel_fp16(c, &px, x, wp, dst)
        }
        #[cfg(not(target_arch = "x86_64"))]
        {
            let _ = (&px, x, wp, dst);
            unreachable!("AVX512-FP16 exists only on x86-64 (the path was asserted)");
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
        for &(h, w) in &[(1usize, 1usize), (5, 7), (16, 16), (9, 4), (13, 22)] {
            for &c in &[1usize, 3, 8, 17, 24, 58, 72, 130] {
                for &(k, s) in &[(3usize, 1usize), (3, 2), (5, 1), (5, 2), (7, 1)] {
                    case += 1;
                    let mut geom = ConvGeom::square(k, s, k / 2);
                    if k == 3 && s == 1 && case.is_multiple_of(3) {
                        // Dilated: the per-pixel (any geometry) path.
                        (geom.dh, geom.dw, geom.ph, geom.pw) = (2, 2, 2, 2);
                    }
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
                        // Native half sums of 49 taps measured 2.6e-3; 9 and 25 taps
                        // stay within the 2e-3 of the f32-accumulating paths.
                        let bound = if path == HalfPath::Avx512Fp16 && k * k > 25 {
                            4e-3
                        } else {
                            2e-3
                        };
                        assert!(e <= bound, "h{h} w{w} c{c} k{k} s{s} {path}: {e}");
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
