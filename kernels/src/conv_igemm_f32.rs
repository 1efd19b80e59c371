//! Dense KxK convolution (any stride, padding, dilation, groups) as an implicit GEMM.
//!
//! Layout: NHWC input/output views. Weights are packed at plan time ([`ConvWeights`])
//! per group as a GEMM B with `K = kh * kw * (in_ch / groups)` in tap-major order
//! (`k = tap * icg + ic`), split into panels of `nr` output channels.
//!
//! No im2col buffer: for each tile of `MR` output pixels and each tap, the microkernel
//! gets one A row per pixel pointing straight at the `icg` input channels under that
//! tap, or at a shared zero row where the tap falls in the padding (XNNPACK's
//! indirection idea, computed per tile instead of stored, once for all the output
//! channels of the tile). The microkernels are the GEMM's ([`crate::ukernel_f32`]), with
//! one tap per kernel position; the epilogue is fused.

use crate::gemm_f32::{run_tiles, tile_out, PackedB};
use crate::ukernel_f32::Family;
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
    let g = w.geom;
    let (oh, ow) = g
        .output_size(in_view.h, in_view.w)
        .expect("conv window fits");
    assert_eq!(
        (out_view.n, out_view.h, out_view.w, out_view.c),
        (in_view.n, oh, ow, w.oc())
    );
    assert_eq!(in_view.c, w.icg * w.groups);
    assert_eq!(w.packed.len(), w.groups);
    assert!(pixels.end <= out_view.pixels());
    assert!(
        out_view.stride >= out_view.c,
        "conv output stride < channels"
    );
    in_view.check(input.len(), "conv input");
    let npix = pixels.len();
    if npix == 0 || w.oc() == 0 {
        return;
    }
    assert!(
        out.len() >= (npix - 1) * out_view.stride + out_view.c,
        "conv output too short"
    );
    let icg = w.icg;
    let taps = g.kh * g.kw;
    let nr = w.packed[0].nr;
    let family = Family::for_panels(isa, nr);
    let mr = family.mr();
    let zero = w.zeros.as_ptr();
    assert!(w.zeros.len() >= icg);
    let out_all = tile_out(ep, npix, w.oc(), out.as_mut_ptr(), out_view.stride);
    // One pointer per (tap, tile row): computed once per row tile, reused by every
    // panel. Allocated once per call, not per tile.
    let mut ptrs = vec![zero; taps * mr];
    let hw = oh * ow;
    for (gi, packed) in w.packed.iter().enumerate() {
        assert!(packed.nr == nr && packed.k == taps * icg && packed.n == w.ocg);
        assert_eq!(packed.data.len(), packed.panels() * packed.k * nr);
        let ic0 = gi * icg;
        let ch = gi * w.ocg;
        let nullable = |q: *const f32| if q.is_null() { q } else { q.wrapping_add(ch) };
        let og = crate::gemm_f32::TileOut {
            bias: nullable(out_all.bias),
            res: nullable(out_all.res),
            res_stride: out_all.res_stride,
            act: out_all.act,
            c: out_all.c.wrapping_add(ch),
            ldc: out_all.ldc,
        };
        let fill = |i0: usize, rows: usize, ptrs: &mut [*const f32]| {
            for r in 0..rows {
                let q = pixels.start + i0 + r;
                let (b, rem) = (q / hw, q % hw);
                let (oy, ox) = (rem / ow, rem % ow);
                let y0 = (oy * g.sh) as isize - g.ph as isize;
                let x0 = (ox * g.sw) as isize - g.pw as isize;
                for ky in 0..g.kh {
                    let iy = y0 + (ky * g.dh) as isize;
                    let row_ok = iy >= 0 && (iy as usize) < in_view.h;
                    for kx in 0..g.kw {
                        let ix = x0 + (kx * g.dw) as isize;
                        let t = ky * g.kw + kx;
                        ptrs[t * mr + r] = if row_ok && ix >= 0 && (ix as usize) < in_view.w {
                            let pix = (b * in_view.h + iy as usize) * in_view.w + ix as usize;
                            input[pix * in_view.stride + ic0..][..icg].as_ptr()
                        } else {
                            zero
                        };
                    }
                }
            }
        };
        // SAFETY: `family` was checked against the CPU and the panels; every row
        // pointer is a bounds-checked slice of `icg` input values or the zero row of
        // `icg`; `tile_out` checked bias and residual for `npix` rows of `oc`, and
        // group `gi` offsets them (and `out`) by `gi * ocg` channels, so its `ocg`
        // columns stay inside; `out` is a unique borrow of `npix` rows of `oc` at
        // stride `out_view.stride`.
        unsafe { run_tiles(family, npix, packed, taps, icg, &og, &mut ptrs, fill) };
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
