//! Dense KxK convolution (any stride, padding, dilation, groups) as an implicit GEMM.
//!
//! Layout: NHWC input/output views. Weights are packed at plan time ([`ConvWeights`])
//! per group as a GEMM B with `K = kh * kw * (in_ch / groups)` in tap-major order
//! (`k = tap * icg + ic`), split into panels of `nr` output channels.
//!
//! No im2col buffer: for each tile of `MR` output pixels and each tap, the microkernel
//! gets one A row per pixel pointing straight at the `icg` input channels under that
//! tap, or at a shared zero row where the tap falls in the padding (XNNPACK's
//! indirection idea, computed per tile instead of stored). The epilogue is fused.

use crate::gemm_f32::{store_tile, ukernel_scalar_4x8, PackedB, MR};
use crate::{ConvGeom, Epilogue, Isa, Nhwc};
use std::ops::Range;

/// Convolution weights packed for [`conv2d_igemm_f32`].
#[derive(Clone, Debug)]
pub struct ConvWeights {
    /// Window geometry.
    pub geom: ConvGeom,
    /// Group count.
    pub groups: usize,
    /// Input channels per group.
    pub icg: usize,
    /// Output channels per group.
    pub ocg: usize,
    /// One packed B per group.
    pub packed: Vec<PackedB>,
    zeros: Vec<f32>,
}

impl ConvWeights {
    /// Packs PyTorch OIHW weights (`[oc][ic / groups][kh][kw]`).
    pub fn from_oihw(
        w: &[f32],
        oc: usize,
        ic: usize,
        groups: usize,
        geom: ConvGeom,
        isa: Isa,
    ) -> ConvWeights {
        assert!(groups > 0 && ic % groups == 0 && oc % groups == 0);
        let (icg, ocg) = (ic / groups, oc / groups);
        let taps = geom.kh * geom.kw;
        assert_eq!(w.len(), oc * icg * taps);
        let nr = PackedB::nr_for(isa);
        let packed = (0..groups)
            .map(|g| {
                PackedB::pack_with(taps * icg, ocg, nr, |k, j| {
                    let (t, i) = (k / icg, k % icg);
                    w[((g * ocg + j) * icg + i) * taps + t]
                })
            })
            .collect();
        ConvWeights {
            geom,
            groups,
            icg,
            ocg,
            packed,
            zeros: vec![0.0; icg],
        }
    }

    /// Output channels.
    pub fn oc(&self) -> usize {
        self.ocg * self.groups
    }
}

/// Computes output pixels `pixels` (flattened over `n * oh * ow`) of
/// `out = epilogue(conv(input, w))`.
///
/// `out` starts at the first pixel of the range (element `pixels.start * out_view.stride`
/// of the full output); the epilogue's residual is indexed the same way.
pub fn conv2d_igemm_f32(
    isa: Isa,
    input: &[f32],
    in_view: Nhwc,
    w: &ConvWeights,
    ep: &Epilogue,
    out: &mut [f32],
    out_view: Nhwc,
    pixels: Range<usize>,
) {
    let _ = isa; // Portable microkernel on every path until the SIMD ones land.
    let g = w.geom;
    let (oh, ow) = g
        .output_size(in_view.h, in_view.w)
        .expect("conv window fits");
    assert_eq!(
        (out_view.n, out_view.h, out_view.w, out_view.c),
        (in_view.n, oh, ow, w.oc())
    );
    assert_eq!(in_view.c, w.icg * w.groups);
    assert!(pixels.end <= out_view.pixels());
    in_view.check(input.len(), "conv input");
    let npix = pixels.len();
    if npix == 0 {
        return;
    }
    assert!(
        out.len() >= (npix - 1) * out_view.stride + out_view.c,
        "conv output too short"
    );
    let icg = w.icg;
    let zero: &[f32] = &w.zeros;
    for (gi, packed) in w.packed.iter().enumerate() {
        let ic0 = gi * icg;
        for p in 0..packed.panels() {
            let panel = packed.panel(p);
            let ch0 = p * packed.nr;
            let cols = (w.ocg - ch0).min(packed.nr);
            let mut i = 0;
            while i < npix {
                let rows = (npix - i).min(MR);
                let mut coords = [(0usize, 0isize, 0isize); MR];
                for (m, c) in coords.iter_mut().enumerate().take(rows) {
                    let q = pixels.start + i + m;
                    let (b, rem) = (q / (oh * ow), q % (oh * ow));
                    let (oy, ox) = (rem / ow, rem % ow);
                    *c = (
                        b,
                        (oy * g.sh) as isize - g.ph as isize,
                        (ox * g.sw) as isize - g.pw as isize,
                    );
                }
                let mut acc = [[0.0f32; 8]; MR];
                for ky in 0..g.kh {
                    for kx in 0..g.kw {
                        let t = ky * g.kw + kx;
                        let mut rows_a = [zero; MR];
                        for (m, slot) in rows_a.iter_mut().enumerate().take(rows) {
                            let (b, y0, x0) = coords[m];
                            let iy = y0 + (ky * g.dh) as isize;
                            let ix = x0 + (kx * g.dw) as isize;
                            if iy >= 0
                                && ix >= 0
                                && (iy as usize) < in_view.h
                                && (ix as usize) < in_view.w
                            {
                                let at = ((b * in_view.h + iy as usize) * in_view.w + ix as usize)
                                    * in_view.stride
                                    + ic0;
                                *slot = &input[at..at + icg];
                            }
                        }
                        ukernel_scalar_4x8(rows, icg, rows_a, &panel[t * icg * 8..], &mut acc);
                    }
                }
                store_tile(
                    &mut acc,
                    rows,
                    cols,
                    i,
                    gi * w.ocg + ch0,
                    ep,
                    out,
                    out_view.stride,
                );
                i += rows;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::conv_ref::{conv2d_ref, max_rel_err, test_values};
    use crate::Activation;

    #[test]
    fn igemm_matches_reference() {
        let mut case = 0u32;
        // (h, w, ic, oc, k, stride, pad, groups, dil)
        let shapes = [
            (5, 7, 3, 8, 3, 2, 1, 1, 1),
            (9, 9, 3, 24, 3, 2, 1, 1, 1),
            (8, 6, 4, 9, 7, 2, 3, 1, 1),
            (6, 6, 16, 16, 3, 1, 1, 1, 1),
            (7, 5, 13, 17, 3, 1, 1, 1, 2),
            (4, 4, 6, 10, 1, 2, 0, 2, 1),
            (10, 3, 8, 8, 5, 1, 2, 4, 1),
            (1, 1, 5, 3, 3, 1, 1, 1, 1),
            (3, 3, 2, 5, 3, 1, 0, 1, 1),
        ];
        for &(h, w, ic, oc, k, s, p, groups, dil) in &shapes {
            for &n in &[1usize, 2] {
                case += 1;
                let mut geom = ConvGeom::square(k, s, p);
                geom.dh = dil;
                geom.dw = dil;
                let (oh, ow) = geom.output_size(h, w).unwrap();
                let in_stride = ic + (case as usize % 3);
                let out_stride = oc + (case as usize % 2) * 3;
                let iv = Nhwc {
                    n,
                    h,
                    w,
                    c: ic,
                    stride: in_stride,
                };
                let ov = Nhwc {
                    n,
                    h: oh,
                    w: ow,
                    c: oc,
                    stride: out_stride,
                };
                let x = test_values(iv.min_len(), case, 1.0);
                let wt = test_values(oc * (ic / groups) * k * k, case + 7, 0.5);
                let bias = test_values(oc, case + 9, 0.5);
                let res = test_values(ov.min_len(), case + 11, 1.0);
                let ep = Epilogue {
                    bias: Some(&bias),
                    act: Activation::Relu,
                    residual: Some((&res, out_stride)),
                };
                let mut want = vec![0.0; ov.min_len()];
                conv2d_ref(&x, iv, &wt, oc, groups, geom, &ep, &mut want, ov);
                for isa in Isa::supported() {
                    let cw = ConvWeights::from_oihw(&wt, oc, ic, groups, geom, isa);
                    let mut got = vec![0.0; ov.min_len()];
                    // Two halves, as two threads would run them.
                    let total = ov.pixels();
                    let mid = total / 2;
                    let (lo, hi) = got.split_at_mut(mid * out_stride);
                    let ep_lo = ep;
                    let ep_hi = Epilogue {
                        residual: Some((&res[mid * out_stride..], out_stride)),
                        ..ep
                    };
                    conv2d_igemm_f32(isa, &x, iv, &cw, &ep_lo, lo, ov, 0..mid);
                    conv2d_igemm_f32(isa, &x, iv, &cw, &ep_hi, hi, ov, mid..total);
                    let e = max_rel_err(&got, &want);
                    assert!(
                        e < 1e-5,
                        "case {case} {:?} isa {isa}: err {e}",
                        (h, w, ic, oc, k, s, p, groups)
                    );
                }
            }
        }
    }
}
