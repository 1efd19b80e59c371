//! f16 depthwise convolution (groups == channels), any kernel size, stride, padding
//! and dilation, any channel count (masked tails), vectorised over channels.
//!
//! Layout: NHWC f16 views; weights packed at plan time block-major as f16,
//! `[cpad / 32][kh * kw][32]` (the f32 packing's 64-byte blocks, of halves), channels
//! zero-padded to [`DW_CHANNEL_PAD_F16`].
//!
//! Every path runs the f32 depthwise kernel ([`crate::dwconv_f32`]: all channel blocks
//! at each position of 4-pixel register tiles over a branch-free interior)
//! instantiated for half input, weights, residual and output: every load widens
//! (`vcvtph2ps`), the single store narrows, the math is f32 as in the f32 kernel.
//!
//! `Avx512Fp16` runs the same kernel body on 32 half lanes with native half
//! arithmetic (`simd::V512h`: `vfmadd231ph` per tap, the epilogue in half;
//! weights packed to a multiple of 32 channels, [`DW_CHANNEL_PAD_F16`]): the same
//! channel blocks and 4-pixel tiles, no conversions, twice the lanes. On the Xeon,
//! with the kernel's earlier channel-block-outer loop order, MobileNetV3's layers of
//! 64-960 channels took 0.34-0.51x the f32 kernel's time (BENCHMARKS.md; not
//! re-measured since, for lack of an AVX512-FP16 machine; an earlier native kernel
//! that walked one pixel at a time was 2x slower than the f32-accumulating one). Each
//! tap's FMA rounds to half, so its error grows with the taps (~10x the
//! f32-accumulating paths' on random data; on the MobileNetV3 fixture 7.6e-3 against
//! 7.2e-3 of the 1e-2 bound): plans pick it per layer (channels >= 32).

// Kernel signatures mirror the f32 kernels: raw slices, views, strides, a range.
#![allow(clippy::too_many_arguments)]

use crate::dwconv_f32::{dw_entry, Ctx, DW_CHANNEL_PAD};
use crate::epilogue_f16::EpilogueF16;
use crate::isa_f16::HalfPath;
use crate::layout::{pack_block_major, wblock};
use crate::{ConvGeom, Nhwc};
use half::f16;
use std::ops::Range;

/// Channel padding of the f16 weight packing: the native path's 32 half lanes (a
/// multiple of the f32 kernel's [`DW_CHANNEL_PAD`]).
pub const DW_CHANNEL_PAD_F16: usize = 2 * DW_CHANNEL_PAD;
const _: () = assert!(DW_CHANNEL_PAD_F16 == wblock::<f16>());

/// Depthwise weights packed as f16 `[cpad / DW_CHANNEL_PAD_F16][tap][DW_CHANNEL_PAD_F16]`
/// (block-major, as [`crate::dwconv_f32`] reads them), `cpad = c` rounded up to
/// [`DW_CHANNEL_PAD_F16`].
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
        assert_eq!(w.len(), c * taps);
        let (cpad, data) =
            pack_block_major(c, taps, f16::ZERO, |ch, t| f16::from_f32(w[ch * taps + t]));
        DwWeightsF16 {
            geom,
            c,
            cpad,
            data,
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
    assert!(w.cpad.is_multiple_of(DW_CHANNEL_PAD_F16));
    let ctx = Ctx {
        inp: input.as_ptr(),
        ih: in_view.h,
        iw: in_view.w,
        is: in_view.stride,
        wts: w.data.as_ptr(),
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
    #[cfg(target_arch = "x86_64")]
    if path == HalfPath::Avx512Fp16 {
        // SAFETY: as below; 32-lane weight loads stay inside the packing (`cpad` is a
        // multiple of 32); AVX512-FP16 was asserted supported.
        unsafe { native(&ctx, pixels) };
        return;
    }
    // SAFETY: the asserts above (input view, output extent, weights, and
    // `ep.check` for bias and residual) bound every access the kernel makes; the
    // path (so its ISA) was asserted supported.
    unsafe { dw_entry(path.isa(), &ctx, pixels) };
}

/// The depthwise kernel body on 32 half lanes with native half arithmetic.
///
/// # Safety
/// As [`dw_entry`], and the CPU has AVX512-FP16.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512fp16,avx512f,avx512bw,avx512dq,avx512vl,avx2,fma,f16c")]
unsafe fn native(ctx: &Ctx<f16, f16>, pixels: Range<usize>) {
    // SAFETY: forwarded contract.
    unsafe { crate::dwconv_f32::run::<crate::simd::V512h, f16, f16, 4, 4>(ctx, pixels) }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::conv_igemm_f16::conv2d_f16_ref;
    use crate::conv_ref::test_values;
    use crate::epilogue_f16::testing::{rel_err_f16, to_f16};
    use crate::Activation;

    const ACTS: [Activation; 4] = Activation::ALL;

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
                        // The native path rounds every tap's FMA (and the epilogue's
                        // steps) to half: measured up to 1.8e-3 (3x3) and 2.7e-3 (5x5,
                        // 7x7) here, against 1.6e-4 for the f32-accumulating paths.
                        let bound = if path == HalfPath::Avx512Fp16 {
                            4e-3
                        } else {
                            5e-4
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
