//! f16 direct convolution for few input channels (the networks' first layer: a BEV
//! image of 1-4 channels into 16-64 channels): the f32 stem kernel
//! ([`crate::conv_stem_f32`]) on f16 tensors.
//!
//! Layout: NHWC f16 input, residual and output; the weights are the f32 stem packing
//! ([`StemWeights`], block-major `[ocp / 16][kh][kw][ic][16]`, kept in f32: a few KB).
//! For each output row
//! of the range, the `kh` input rows its window reads are widened once (the path's
//! vector conversion) into the caller's f32 scratch, `kh * w * ic` values; the f32
//! kernel body (8-pixel register tiles, branch-free interior) then runs on them with
//! f32 accumulation, and the epilogue (f32 bias, f16 residual, activation) narrows at
//! the single store. Widening costs about one conversion per output pixel against
//! `kh * kw * ic` FMAs. The f16 implicit GEMM this replaces ran K = 27, N = 16 tiles
//! (BENCHMARKS.md: the MobileNetV3 stem 2.3x the f32 stem kernel's time).

// Kernel signatures mirror the f32 kernels: raw slices, views, strides, a range.
#![allow(clippy::too_many_arguments)]

use crate::conv_stem_f32::{stem_entry, Ctx, Rows, StemWeights};
use crate::convert_f16::f16_to_f32;
use crate::epilogue_f16::EpilogueF16;
use crate::isa_f16::HalfPath;
use crate::Nhwc;
use half::f16;
use std::ops::Range;

/// The f32 scratch [`conv_stem_f16`] needs for an input of view `in_view`: the `kh`
/// widened rows of one output row's window.
pub fn conv_stem_f16_scratch_len(w: &StemWeights, in_view: Nhwc) -> usize {
    w.geom.kh * in_view.w * w.ic
}

/// Computes output pixels `pixels` (flattened over `n * oh * ow`) of
/// `out = f16(epilogue(conv(input, w)))`; `out` (and the residual) start at the
/// range's first pixel, as for [`crate::conv_stem_f32::conv_stem_f32`]. `scratch`
/// holds at least [`conv_stem_f16_scratch_len`] values (contents ignored).
pub fn conv_stem_f16(
    path: HalfPath,
    input: &[f16],
    in_view: Nhwc,
    w: &StemWeights,
    ep: &EpilogueF16,
    out: &mut [f16],
    out_view: Nhwc,
    pixels: Range<usize>,
    scratch: &mut [f32],
) {
    let g = w.geom;
    let (oh, ow) = g
        .output_size(in_view.h, in_view.w)
        .expect("conv window fits");
    assert_eq!(
        (out_view.n, out_view.h, out_view.w, out_view.c),
        (in_view.n, oh, ow, w.oc),
        "stem conv f16: output view"
    );
    assert_eq!(in_view.c, w.ic, "stem conv f16: input channels");
    assert!(pixels.end <= out_view.pixels() && out_view.stride >= out_view.c);
    assert_eq!(
        w.w.len(),
        g.kh * g.kw * w.ic * w.ocp,
        "stem conv f16: weights"
    );
    in_view.check(input.len(), "stem conv f16 input");
    path.assert_supported();
    let npix = pixels.len();
    if npix == 0 || w.oc == 0 {
        return;
    }
    assert!(
        out.len() >= (npix - 1) * out_view.stride + out_view.c,
        "stem conv f16 output too short"
    );
    ep.check(npix, w.oc);
    let (ih, iw, ic) = (in_view.h, in_view.w, w.ic);
    let row_len = iw * ic;
    let buf = &mut scratch[..conv_stem_f16_scratch_len(w, in_view)];
    let isa = path.isa();
    let mut q = pixels.start;
    while q < pixels.end {
        let (b, rem) = (q / (oh * ow), q % (oh * ow));
        let oy = rem / ow;
        let end = (q - rem % ow + ow).min(pixels.end);
        let iy0 = (oy * g.sh) as isize - g.ph as isize;
        for ky in 0..g.kh {
            let iy = iy0 + ky as isize;
            if iy < 0 || iy >= ih as isize {
                continue;
            }
            let row = (b * ih + iy as usize) * iw;
            let dst = &mut buf[ky * row_len..(ky + 1) * row_len];
            if in_view.stride == ic {
                f16_to_f32(path, &input[row * ic..(row + iw) * ic], dst);
            } else {
                for (x, d) in dst.chunks_exact_mut(ic).enumerate() {
                    f16_to_f32(path, &input[(row + x) * in_view.stride..][..ic], d);
                }
            }
        }
        let ctx = Ctx {
            x: buf.as_ptr(),
            rows: Rows::Window { iy0 },
            iv: Nhwc {
                stride: ic,
                ..in_view
            },
            w: w.w.as_ptr(),
            ic,
            oc: w.oc,
            g,
            oh,
            ow,
            bias: ep.bias.map_or(std::ptr::null(), |b| b.as_ptr()),
            res: ep.residual.map_or(std::ptr::null(), |(r, _)| r.as_ptr()),
            res_stride: ep.residual.map_or(0, |(_, rs)| rs),
            act: ep.act,
            out: out.as_mut_ptr(),
            os: out_view.stride,
            p0: pixels.start,
        };
        // SAFETY: `q..end` lies in output row `oy` of image `b`, whose window rows
        // inside the image were widened into `buf` at `(iy - iy0) * w * ic` (rows
        // in the padding are skipped by the kernel, never read); the output,
        // residual and bias extents for the range and the weight length were
        // checked above; `isa` is the supported path's ISA.
        unsafe { stem_entry(isa, &ctx, q..end) };
        q = end;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::conv_ref::{conv2d_ref, test_values};
    use crate::epilogue_f16::testing::{rel_err_f16, to_f16};
    use crate::{Activation, ConvGeom, Epilogue};

    /// (h, w, ic, oc, k, stride, pad)
    type Shape = (usize, usize, usize, usize, usize, usize, usize);

    /// Reference: the f32 direct convolution on the widened input and residual, with
    /// the f32 weights the kernel keeps, each output rounded to half once.
    fn reference(
        x: &[f16],
        iv: Nhwc,
        wt: &[f32],
        oc: usize,
        geom: ConvGeom,
        ep: &EpilogueF16,
        ov: Nhwc,
    ) -> Vec<f16> {
        let xf: Vec<f32> = x.iter().map(|v| v.to_f32()).collect();
        let res: Option<(Vec<f32>, usize)> = ep
            .residual
            .map(|(r, rs)| (r.iter().map(|v| v.to_f32()).collect(), rs));
        let epf = Epilogue {
            bias: ep.bias,
            act: ep.act,
            residual: res.as_ref().map(|(r, rs)| (&r[..], *rs)),
        };
        let mut want = vec![0.25f32; ov.min_len()];
        conv2d_ref(&xf, iv, wt, oc, 1, geom, &epf, &mut want, ov);
        to_f16(&want)
    }

    #[test]
    fn f16_stem_matches_reference_on_every_path() {
        let shapes: [Shape; 10] = [
            (32, 32, 3, 16, 3, 2, 1),
            (33, 31, 3, 24, 3, 2, 1),
            (29, 35, 1, 24, 3, 2, 1),
            (40, 40, 3, 64, 7, 2, 3),
            (21, 19, 1, 64, 7, 2, 3),
            (9, 9, 2, 5, 3, 1, 1),
            (12, 7, 4, 33, 5, 1, 2),
            (5, 5, 3, 17, 3, 2, 0),
            (3, 3, 1, 1, 3, 1, 1),
            (20, 14, 3, 48, 3, 3, 2),
        ];
        let acts = Activation::ALL;
        let mut case = 0u32;
        for (h, w, ic, oc, k, s, p) in shapes {
            for (i, act) in acts.into_iter().enumerate() {
                case += 1;
                let n = 1 + (case as usize % 2);
                let geom = ConvGeom::square(k, s, p);
                let (oh, ow) = geom.output_size(h, w).unwrap();
                let iv = Nhwc {
                    n,
                    h,
                    w,
                    c: ic,
                    stride: ic + (case as usize % 2),
                };
                let ov = Nhwc {
                    n,
                    h: oh,
                    w: ow,
                    c: oc,
                    stride: oc + (case as usize % 3),
                };
                let rs = oc + (case as usize % 4);
                let total = ov.pixels();
                let x = to_f16(&test_values(iv.min_len(), case, 1.0));
                let wt = test_values(oc * ic * k * k, case + 3, 0.5);
                let bias = test_values(oc, case + 5, 0.5);
                let res = to_f16(&test_values((total - 1) * rs + oc, case + 7, 1.0));
                let ep = EpilogueF16 {
                    bias: (i % 2 == 0).then_some(&bias[..]),
                    act,
                    residual: (i % 3 == 1).then_some((&res[..], rs)),
                };
                let want = reference(&x, iv, &wt, oc, geom, &ep, ov);
                let sw = StemWeights::from_oihw(&wt, oc, ic, geom);
                let mut cuts = vec![0, total / 3, total / 3 + 1, total];
                cuts.dedup();
                for path in HalfPath::supported() {
                    // Junk scratch: the kernel must overwrite what it reads.
                    let mut scratch = vec![f32::NAN; conv_stem_f16_scratch_len(&sw, iv)];
                    let mut got = vec![f16::from_f32(0.25); ov.min_len()];
                    for c in cuts.windows(2) {
                        let (lo, hi) = (c[0], c[1]);
                        let ep_part = EpilogueF16 {
                            residual: ep.residual.map(|(r, rs)| (&r[lo * rs..], rs)),
                            ..ep
                        };
                        conv_stem_f16(
                            path,
                            &x,
                            iv,
                            &sw,
                            &ep_part,
                            &mut got[lo * ov.stride..],
                            ov,
                            lo..hi,
                            &mut scratch,
                        );
                    }
                    let e = rel_err_f16(&got, &want);
                    assert!(
                        e <= 1e-3,
                        "{h}x{w} ic{ic} oc{oc} k{k} s{s} n{n} {act:?} {path}: err {e}"
                    );
                    // Channels beyond `oc` of the strided output are untouched.
                    for px in 0..total {
                        for ch in oc..ov.stride.min(got.len() - px * ov.stride) {
                            assert_eq!(got[px * ov.stride + ch].to_f32(), 0.25, "{path}");
                        }
                    }
                }
            }
        }
    }
}
