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
//!
//! The kernel allocates nothing: the caller passes the row-pointer slots and the
//! merged-row copies (see below) as scratch, sized by [`conv2d_igemm_f32_scratch_len`].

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
    /// `kw * icg` zeros: the A row of a tap (or a merged kernel row) in the padding.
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
        assert!(groups > 0 && ic.is_multiple_of(groups) && oc.is_multiple_of(groups));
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
            zeros: vec![0.0; icg * geom.kw],
        }
    }

    /// Output channels.
    pub fn oc(&self) -> usize {
        self.ocg * self.groups
    }
}

/// The scratch [`conv2d_igemm_f32`] needs for weights `w` on `isa` over inputs laid out
/// as `in_view`: `(row-pointer slots, f32 values)` (the values are for merged kernel
/// rows that cross the padding; 0 when rows are not merged).
pub fn conv2d_igemm_f32_scratch_len(isa: Isa, w: &ConvWeights, in_view: Nhwc) -> (usize, usize) {
    let nr = w.packed.first().map_or(PackedB::nr_for(isa), |p| p.nr);
    let mr = Family::for_panels(isa, nr).mr();
    let g = w.geom;
    if merges_rows(w, in_view) {
        (g.kh * mr, mr * g.kh * g.kw * w.icg)
    } else {
        (g.kh * g.kw * mr, 0)
    }
}

/// Whether the `kw` taps of a kernel row run as one (see `conv2d_igemm_f32_panels`).
fn merges_rows(w: &ConvWeights, in_view: Nhwc) -> bool {
    let g = w.geom;
    g.dw == 1 && g.kw > 1 && in_view.stride == w.icg && w.groups == 1 && w.icg < 32
}

/// Computes output pixels `pixels` (flattened over `n * oh * ow`) of
/// `out = epilogue(conv(input, w))`.
///
/// `out` starts at the first pixel of the range (element `pixels.start * out_view.stride`
/// of the full output); the epilogue's residual is indexed the same way. `ptrs` and
/// `rows` are scratch of at least [`conv2d_igemm_f32_scratch_len`] elements (contents
/// ignored and overwritten).
pub fn conv2d_igemm_f32(
    isa: Isa,
    input: &[f32],
    in_view: Nhwc,
    w: &ConvWeights,
    ep: &Epilogue,
    out: &mut [f32],
    out_view: Nhwc,
    pixels: Range<usize>,
    ptrs: &mut [*const f32],
    rows: &mut [f32],
) {
    let panels = w.packed.first().map_or(0, |p| p.panels());
    // SAFETY: `out` is a unique borrow; its length is checked inside.
    unsafe {
        conv2d_igemm_f32_panels(
            isa,
            input,
            in_view,
            w,
            ep,
            out.as_mut_ptr(),
            out.len(),
            out_view,
            pixels,
            0..panels,
            ptrs,
            rows,
        )
    }
}

/// [`conv2d_igemm_f32`] for the output channels of panels `panels` of every group only
/// (channels `g * ocg + panels.start * nr ..`), through a raw output pointer, so that
/// threads can compute disjoint channel blocks of the same pixels (each with its own
/// scratch).
///
/// # Safety
/// `out` is valid for reads and writes of `out_len` values; while this runs, no other
/// code accesses the channels of `panels` of the output pixels `pixels` in `out`.
pub unsafe fn conv2d_igemm_f32_panels(
    isa: Isa,
    input: &[f32],
    in_view: Nhwc,
    w: &ConvWeights,
    ep: &Epilogue,
    out: *mut f32,
    out_len: usize,
    out_view: Nhwc,
    pixels: Range<usize>,
    panels: Range<usize>,
    ptrs: &mut [*const f32],
    scratch: &mut [f32],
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
        out_len >= (npix - 1) * out_view.stride + out_view.c,
        "conv output too short"
    );
    let icg = w.icg;
    let nr = w.packed[0].nr;
    let family = Family::for_panels(isa, nr);
    let mr = family.mr();
    assert!(w.zeros.len() >= icg * g.kw);
    let zero = w.zeros.as_ptr();
    let out_all = tile_out(ep, npix, w.oc(), out, out_view.stride);
    let hw = oh * ow;
    // Row merging: when the input is dense (pixel stride == channels, so one group) and
    // the kernel undilated in x, the `kw` taps of kernel row `ky` read `kw * icg`
    // consecutive input values, which are also consecutive in K (`k = tap * icg + ic`).
    // They become one tap of `kc = kw * icg`: a 7x7 stem over 3 channels runs 7 taps of
    // 21 instead of 49 taps of 3. Pixels whose row window crosses the left or right
    // padding get a copy of the window with zeros, in `scratch`. Only for few input
    // channels, where the per-tap pointer reloads dominate (measured: the 7x7x3 stem
    // 43 -> 127 GFLOP/s on AVX-512; no gain at 64+ channels, which pay the copies).
    let merge = merges_rows(w, in_view);
    let (taps, kc) = if merge {
        (g.kh, g.kw * icg)
    } else {
        (g.kh * g.kw, icg)
    };
    // One pointer per (tap, tile row): computed once per row tile, reused by every
    // panel; the caller's scratch (`conv2d_igemm_f32_scratch_len`).
    let (want_ptrs, want_rows) = conv2d_igemm_f32_scratch_len(isa, w, in_view);
    debug_assert_eq!(want_ptrs, taps * mr);
    assert!(
        ptrs.len() >= want_ptrs && scratch.len() >= want_rows,
        "conv scratch too short"
    );
    let ptrs = &mut ptrs[..want_ptrs];
    ptrs.fill(zero);
    let scratch = &mut scratch[..want_rows];
    for (gi, packed) in w.packed.iter().enumerate() {
        assert!(packed.nr == nr && packed.k == taps * kc && packed.n == w.ocg);
        assert_eq!(
            packed.data.len(),
            packed.offset + packed.panels() * packed.k * nr
        );
        let ic0 = gi * icg;
        let ch = gi * w.ocg;
        let og = out_all.shifted(ch);
        // Output pixel `q` -> (image, top-left input row, top-left input column).
        let origin = |q: usize| {
            let (b, rem) = (q / hw, q % hw);
            let (oy, ox) = (rem / ow, rem % ow);
            (
                b,
                (oy * g.sh) as isize - g.ph as isize,
                (ox * g.sw) as isize - g.pw as isize,
            )
        };
        let inside = |iy: isize, ix: isize| {
            iy >= 0 && ix >= 0 && (iy as usize) < in_view.h && (ix as usize) < in_view.w
        };
        let pix = |b: usize, iy: isize, ix: isize| {
            ((b * in_view.h + iy as usize) * in_view.w + ix as usize) * in_view.stride + ic0
        };
        // SAFETY (both calls): `family` was checked against the CPU and the panels;
        // every row pointer is a bounds-checked slice of `kc` input values, of the
        // `kc` zeros, or of `scratch` (`kc` values, rewritten only by the next `fill`
        // of the same slot, after the tile that reads it); `tile_out` checked bias and
        // residual for `npix` rows of `oc`, and group `gi` offsets them (and `out`) by
        // `gi * ocg` channels, so its `ocg` columns stay inside; `out` is a unique
        // pointer to `npix` rows of `oc` at stride `out_view.stride` whose `panels`
        // columns are this call's alone (caller).
        if merge {
            let fill = |i0: usize, rows: usize, ptrs: &mut [*const f32]| {
                for r in 0..rows {
                    let (b, y0, x0) = origin(pixels.start + i0 + r);
                    let x_in = x0 >= 0 && x0 as usize + g.kw <= in_view.w;
                    for ky in 0..g.kh {
                        let iy = y0 + (ky * g.dh) as isize;
                        ptrs[ky * mr + r] = if !inside(iy, 0) {
                            zero
                        } else if x_in {
                            input[pix(b, iy, x0)..][..kc].as_ptr()
                        } else {
                            let s = &mut scratch[(r * g.kh + ky) * kc..][..kc];
                            for (kx, sv) in s.chunks_exact_mut(icg).enumerate() {
                                let ix = x0 + kx as isize;
                                if inside(iy, ix) {
                                    sv.copy_from_slice(&input[pix(b, iy, ix)..][..icg]);
                                } else {
                                    sv.fill(0.0);
                                }
                            }
                            s.as_ptr()
                        };
                    }
                }
            };
            unsafe {
                run_tiles(
                    family,
                    npix,
                    &packed.view(),
                    taps,
                    kc,
                    &og,
                    ptrs,
                    panels.clone(),
                    family.mr(),
                    None,
                    fill,
                )
            };
        } else {
            let fill = |i0: usize, rows: usize, ptrs: &mut [*const f32]| {
                for r in 0..rows {
                    let (b, y0, x0) = origin(pixels.start + i0 + r);
                    for ky in 0..g.kh {
                        let iy = y0 + (ky * g.dh) as isize;
                        for kx in 0..g.kw {
                            let ix = x0 + (kx * g.dw) as isize;
                            ptrs[(ky * g.kw + kx) * mr + r] = if inside(iy, ix) {
                                input[pix(b, iy, ix)..][..icg].as_ptr()
                            } else {
                                zero
                            };
                        }
                    }
                }
            };
            unsafe {
                run_tiles(
                    family,
                    npix,
                    &packed.view(),
                    taps,
                    kc,
                    &og,
                    ptrs,
                    panels.clone(),
                    family.mr(),
                    None,
                    fill,
                )
            };
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::conv_ref::{conv2d_ref, max_rel_err, test_values};
    use crate::Activation;

    const ACTS: [Activation; 4] = Activation::ALL;

    /// As the GEMM tests: 1e-5 of `max(1, |ref|)`, widened for long reductions.
    fn tol(k: usize) -> f32 {
        1e-5 * (k as f32 / 256.0).sqrt().max(1.0)
    }

    /// `(h, w, ic, oc, k, stride, pad, groups, dil)`.
    type Shape = (
        usize,
        usize,
        usize,
        usize,
        usize,
        usize,
        usize,
        usize,
        usize,
    );

    /// One conv case against the reference on every supported path, with the output
    /// pixels computed in several range splits (as threads would), strided input,
    /// output and residual views, and the given epilogue.
    fn check(shape: Shape, n: usize, case: u32, act: Activation, bias: bool, res: bool) {
        let (h, w, ic, oc, k, s, p, groups, dil) = shape;
        let mut geom = ConvGeom::square(k, s, p);
        geom.dh = dil;
        geom.dw = dil;
        let (oh, ow) = geom.output_size(h, w).unwrap();
        let in_stride = ic + (case as usize % 3);
        let out_stride = oc + (case as usize % 2) * 3;
        let res_stride = oc + (case as usize % 4);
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
        let total = ov.pixels();
        let x = test_values(iv.min_len(), case, 1.0);
        let wt = test_values(oc * (ic / groups) * k * k, case + 7, 0.5);
        let bias_v = test_values(oc, case + 9, 0.5);
        let res_v = test_values((total - 1) * res_stride + oc, case + 11, 1.0);
        let ep = Epilogue {
            bias: bias.then_some(&bias_v[..]),
            act,
            residual: res.then_some((&res_v[..], res_stride)),
        };
        let mut want = vec![0.25; ov.min_len()];
        conv2d_ref(&x, iv, &wt, oc, groups, geom, &ep, &mut want, ov);
        let kdim = k * k * ic / groups;
        // Whole range; halves; pieces of 1, 5 and 13 pixels (none MR-aligned).
        let mut splits: Vec<Vec<usize>> = vec![vec![0, total], vec![0, total / 2, total]];
        for piece in [1usize, 5, 13] {
            let mut cuts: Vec<usize> = (0..total).step_by(piece).collect();
            cuts.push(total);
            splits.push(cuts);
        }
        for isa in Isa::supported() {
            let cw = ConvWeights::from_oihw(&wt, oc, ic, groups, geom, isa);
            assert_eq!(cw.oc(), oc);
            let mut scratch = scratch_for(isa, &cw, iv);
            for cuts in &splits {
                let mut got = vec![0.25; ov.min_len()];
                for win in cuts.windows(2) {
                    let (lo, hi) = (win[0], win[1]);
                    let ep_part = Epilogue {
                        residual: ep.residual.map(|(r, rs)| (&r[lo * rs..], rs)),
                        ..ep
                    };
                    let out = &mut got[lo * out_stride..];
                    let (p, r) = &mut scratch;
                    conv2d_igemm_f32(isa, &x, iv, &cw, &ep_part, out, ov, lo..hi, p, r);
                }
                let e = max_rel_err(&got, &want);
                assert!(
                    e <= tol(kdim),
                    "case {case} {shape:?} n={n} {act:?} bias={bias} res={res} isa {isa} \
                     {} pieces: err {e}",
                    cuts.len() - 1
                );
            }
            // Channel blocks: one panel at a time over two pixel halves, written
            // through the raw entry point, must equal the whole call bit for bit.
            let mut whole = vec![0.25; ov.min_len()];
            let (p, r) = &mut scratch;
            conv2d_igemm_f32(isa, &x, iv, &cw, &ep, &mut whole, ov, 0..total, p, r);
            let mut got = vec![0.25; ov.min_len()];
            let panels = cw.packed[0].panels();
            for (lo, hi) in [(0, total / 2), (total / 2, total)] {
                let ep_part = Epilogue {
                    residual: ep.residual.map(|(r, rs)| (&r[lo * rs..], rs)),
                    ..ep
                };
                for p in 0..panels {
                    let out = &mut got[lo * out_stride..];
                    // SAFETY: `out` is a unique borrow of the rest of the buffer.
                    unsafe {
                        conv2d_igemm_f32_panels(
                            isa,
                            &x,
                            iv,
                            &cw,
                            &ep_part,
                            out.as_mut_ptr(),
                            out.len(),
                            ov,
                            lo..hi,
                            p..p + 1,
                            &mut scratch.0,
                            &mut scratch.1,
                        )
                    };
                }
            }
            assert_eq!(got, whole, "case {case} {shape:?} isa {isa}: panel split");
        }
    }

    #[test]
    fn igemm_matches_reference() {
        let shapes: [Shape; 17] = [
            (5, 7, 3, 8, 3, 2, 1, 1, 1),
            (9, 9, 3, 24, 3, 2, 1, 1, 1),
            (8, 6, 4, 9, 7, 2, 3, 1, 1),
            (6, 6, 16, 16, 3, 1, 1, 1, 1),
            (7, 5, 13, 17, 3, 1, 1, 1, 2),
            (4, 4, 6, 10, 1, 2, 0, 2, 1),
            (10, 3, 8, 8, 5, 1, 2, 4, 1),
            (1, 1, 5, 3, 3, 1, 1, 1, 1),
            (3, 3, 2, 5, 3, 1, 0, 1, 1),
            // Output channels around every panel width and its half.
            (6, 5, 7, 31, 3, 1, 1, 1, 1),
            (6, 5, 7, 32, 3, 1, 1, 1, 1),
            (5, 6, 9, 33, 3, 2, 1, 1, 1),
            (4, 7, 12, 65, 3, 1, 1, 1, 1),
            // Grouped with panel-edge groups; 1x1 strided; large channel counts.
            (5, 5, 34, 66, 3, 1, 1, 2, 1),
            (7, 7, 20, 40, 1, 2, 0, 1, 1),
            (4, 4, 130, 70, 3, 1, 1, 1, 1),
            // The ResNet stem shape, small: 7x7 stride 2, 3 input channels.
            (19, 17, 3, 64, 7, 2, 3, 1, 1),
        ];
        let mut case = 0u32;
        for &shape in &shapes {
            for &n in &[1usize, 2] {
                case += 1;
                let act = ACTS[case as usize % 4];
                check(shape, n, case, act, case % 3 != 1, case.is_multiple_of(2));
            }
        }
    }

    /// Dense inputs (pixel stride == channels: `case % 3 == 0`), where kernel rows are
    /// merged into one tap: windows crossing the left, right or both paddings, strides,
    /// and (not merged) a dilated kernel.
    #[test]
    fn igemm_row_merge_dense_input() {
        let shapes: [Shape; 5] = [
            (19, 17, 3, 64, 7, 2, 3, 1, 1),
            (6, 6, 5, 20, 3, 1, 1, 1, 1),
            (4, 3, 2, 9, 5, 1, 2, 1, 1),
            (9, 8, 16, 33, 3, 2, 1, 1, 1),
            (5, 9, 4, 17, 3, 1, 2, 1, 2),
        ];
        let mut case = 300u32;
        for &shape in &shapes {
            for act in [Activation::Relu, Activation::Hardswish] {
                case += 3;
                check(shape, 2, case, act, true, true);
            }
        }
    }

    /// Every activation, with and without bias and residual, on one 3x3 shape.
    #[test]
    fn igemm_every_epilogue() {
        let mut case = 100u32;
        for act in ACTS {
            for (bias, res) in [(false, false), (true, false), (false, true), (true, true)] {
                case += 1;
                check((6, 7, 10, 37, 3, 1, 1, 1, 1), 1, case, act, bias, res);
            }
        }
    }

    #[test]
    fn empty_range_writes_nothing() {
        let geom = ConvGeom::square(3, 1, 1);
        let iv = Nhwc::dense(1, 4, 4, 2);
        let ov = Nhwc::dense(1, 4, 4, 3);
        let cw = ConvWeights::from_oihw(&[1.0; 54], 3, 2, 1, geom, Isa::Scalar);
        let x = vec![1.0; iv.min_len()];
        for isa in Isa::supported() {
            let mut out: Vec<f32> = vec![];
            let (p, r) = &mut scratch_for(isa, &cw, iv);
            conv2d_igemm_f32(
                isa,
                &x,
                iv,
                &cw,
                &Epilogue::none(),
                &mut out,
                ov,
                5..5,
                p,
                r,
            );
        }
    }

    /// Scratch too short for the weights is refused, not overrun.
    #[test]
    #[should_panic(expected = "conv scratch too short")]
    fn short_scratch_is_refused() {
        let geom = ConvGeom::square(3, 1, 1);
        let iv = Nhwc::dense(1, 4, 4, 2);
        let ov = Nhwc::dense(1, 4, 4, 3);
        let cw = ConvWeights::from_oihw(&[1.0; 54], 3, 2, 1, geom, Isa::Scalar);
        let x = vec![1.0; iv.min_len()];
        let (mut p, mut r) = scratch_for(Isa::Scalar, &cw, iv);
        p.pop();
        let mut out = vec![0.0; ov.min_len()];
        let ep = Epilogue::none();
        conv2d_igemm_f32(
            Isa::Scalar,
            &x,
            iv,
            &cw,
            &ep,
            &mut out,
            ov,
            0..16,
            &mut p,
            &mut r,
        );
    }

    /// Scratch of the size the kernel asks for, filled with junk it must not depend on.
    fn scratch_for(isa: Isa, cw: &ConvWeights, iv: Nhwc) -> (Vec<*const f32>, Vec<f32>) {
        let (p, r) = conv2d_igemm_f32_scratch_len(isa, cw, iv);
        (vec![std::ptr::null(); p], vec![f32::NAN; r])
    }
}
