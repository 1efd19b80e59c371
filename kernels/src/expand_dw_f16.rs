//! Fused expand (1x1) + depthwise convolution, f16: [`crate::expand_dw_f32`]'s band
//! scheme on half tensors.
//!
//! `out = f16(dw_epilogue(depthwise(f16(pw_epilogue(x * B)))))`, x and out NHWC f16
//! views (any pixel stride), B packed for an f16 GEMM path ([`PackedBF16`]), the
//! depthwise weights packed as for [`dwconv_f16`] and run on their own path.
//!
//! The output rows are taken in bands (`run_bands` in `expand_dw_f32`); each band's expanded input rows
//! are computed by [`gemm_f16`] on B's path into a per-thread f16 band (half the bytes
//! of an f32 one, so twice the rows within [`BAND_BYTES`](crate::expand_dw_f32::BAND_BYTES)),
//! rows above and below the image are zero rows, and [`dwconv_f16`] reads the band with
//! no vertical padding. Both inner kernels are the unfused ones and the expanded values
//! are rounded to half at the same store, so the result equals the unfused f16 pair's
//! bit for bit (up to the sign of a zero).
//!
//! Scratch (f32 values, as the executor's workspaces hold): the GEMM's own scratch
//! ([`gemm_f16_scratch_len`]), then the band's halves two to a value.

use crate::dwconv_f16::{dwconv_f16, DwWeightsF16};
use crate::epilogue_f16::EpilogueF16;
use crate::expand_dw_f32::{run_bands, Bands};
use crate::gemm_f16::{gemm_f16, gemm_f16_scratch_len, PackedBF16};
use crate::isa_f16::HalfPath;
use crate::{ConvGeom, Nhwc};
use half::f16;
use std::ops::Range;

/// Packed weights of a fused f16 expand + depthwise pair.
#[derive(Clone, Debug)]
pub struct ExpandDwWeightsF16 {
    /// The expansion, `cin -> ce`, packed for the GEMM path it runs on.
    pub pw: PackedBF16,
    /// The depthwise conv over `ce` channels with its own geometry.
    pub dw: DwWeightsF16,
    /// The path the depthwise conv runs on.
    pub dw_path: HalfPath,
    /// The same depthwise weights with no vertical padding: what runs on a band.
    band_dw: DwWeightsF16,
    /// The band cut (f16 rows).
    bands: Bands,
}

impl ExpandDwWeightsF16 {
    /// Pairs an expansion with the depthwise conv that reads it (`pw.n == dw.c`), run
    /// on `dw_path`, for inputs `iw` pixels wide.
    pub fn new(pw: PackedBF16, dw: DwWeightsF16, dw_path: HalfPath, iw: usize) -> Self {
        assert_eq!(
            pw.n, dw.c,
            "expand_dw_f16: expansion width != depthwise channels"
        );
        let band_dw = DwWeightsF16 {
            geom: ConvGeom { ph: 0, ..dw.geom },
            ..dw.clone()
        };
        let bands = Bands::new(dw.geom, dw.c, iw, 2);
        ExpandDwWeightsF16 {
            pw,
            dw,
            dw_path,
            band_dw,
            bands,
        }
    }

    /// Output rows per band.
    pub fn band_rows(&self) -> usize {
        self.bands.rows()
    }

    /// Scratch (f32 values) [`expand_dwconv_f16`] needs.
    pub fn scratch_len(&self) -> usize {
        self.scratch_len_for(self.bands.rows())
    }

    /// Scratch (f32 values) for bands of at most `band` output rows.
    fn scratch_len_for(&self, band: usize) -> usize {
        gemm_f16_scratch_len(self.pw.path, self.pw.k) + self.bands.band_len(band).div_ceil(2)
    }
}

/// Output rows `rows` (counted over the batch, `n * oh`) of the fused pair: `out` (and
/// the depthwise epilogue's residual) start at the first pixel of row `rows.start`;
/// `scratch` holds at least [`ExpandDwWeightsF16::scratch_len`] values.
#[allow(clippy::too_many_arguments)]
pub fn expand_dwconv_f16(
    x: &[f16],
    x_view: Nhwc,
    w: &ExpandDwWeightsF16,
    pw_ep: &EpilogueF16,
    dw_ep: &EpilogueF16,
    out: &mut [f16],
    out_view: Nhwc,
    rows: Range<usize>,
    scratch: &mut [f32],
) {
    run(
        x,
        x_view,
        w,
        pw_ep,
        dw_ep,
        out,
        out_view,
        rows,
        scratch,
        w.bands.rows(),
    );
}

/// [`expand_dwconv_f16`] with bands of at most `band` output rows.
#[allow(clippy::too_many_arguments)]
fn run(
    x: &[f16],
    x_view: Nhwc,
    w: &ExpandDwWeightsF16,
    pw_ep: &EpilogueF16,
    dw_ep: &EpilogueF16,
    out: &mut [f16],
    out_view: Nhwc,
    rows: Range<usize>,
    scratch: &mut [f32],
    band: usize,
) {
    assert_eq!(x_view.c, w.pw.k, "expand_dw_f16: input channels");
    assert!(
        pw_ep.residual.is_none(),
        "expand_dw_f16: residual on the expansion"
    );
    x_view.check(x.len(), "expand_dw_f16 input");
    assert!(
        scratch.len() >= w.scratch_len_for(band.max(1)),
        "expand_dw_f16: scratch too short"
    );
    let (iw, ce, ow, os) = (x_view.w, w.dw.c, out_view.w, out_view.stride);
    let (gemm_scratch, band_vals) = scratch.split_at_mut(gemm_f16_scratch_len(w.pw.path, w.pw.k));
    let band_buf: &mut [f16] = bytemuck::cast_slice_mut(band_vals);
    let expand = |p0: usize, m: usize, dst: &mut [f16]| {
        gemm_f16(
            w.pw.path,
            m,
            &x[p0 * x_view.stride..],
            x_view.stride,
            &w.pw,
            pw_ep,
            dst,
            ce,
            gemm_scratch,
        )
    };
    let depthwise = |src: &[f16], nin: usize, o0: usize, b: usize| {
        let ep = EpilogueF16 {
            residual: dw_ep.residual.map(|(res, rs)| (&res[o0 * rs..], rs)),
            ..*dw_ep
        };
        let bv = Nhwc {
            n: 1,
            h: b,
            w: ow,
            c: ce,
            stride: os,
        };
        let sv = Nhwc::dense(1, nin, iw, ce);
        let o = &mut out[o0 * os..];
        dwconv_f16(w.dw_path, src, sv, &w.band_dw, &ep, o, bv, 0..b * ow);
    };
    run_bands(
        &w.bands,
        x_view,
        out_view,
        rows,
        band_buf,
        band,
        f16::ZERO,
        expand,
        depthwise,
    );
}

/// Scalar reference: the whole expanded tensor by
/// [`gemm_f16_ref`](crate::gemm_f16::gemm_f16_ref) (B row-major `cin x ce`, rounded to
/// half), then [`conv2d_f16_ref`](crate::conv_igemm_f16::conv2d_f16_ref) over it
/// (`dw_oihw` in PyTorch's `[ce][1][kh][kw]`).
#[allow(clippy::too_many_arguments)]
pub fn expand_dwconv_f16_ref(
    x: &[f16],
    x_view: Nhwc,
    b: &[f32],
    ce: usize,
    pw_ep: &EpilogueF16,
    dw_oihw: &[f32],
    geom: ConvGeom,
    dw_ep: &EpilogueF16,
    out: &mut [f16],
    out_view: Nhwc,
) {
    let e_view = Nhwc::dense(x_view.n, x_view.h, x_view.w, ce);
    let mut e = vec![f16::ZERO; e_view.min_len()];
    crate::gemm_f16::gemm_f16_ref(
        x_view.pixels(),
        x_view.c,
        ce,
        x,
        x_view.stride,
        b,
        pw_ep,
        &mut e,
        ce,
    );
    crate::conv_igemm_f16::conv2d_f16_ref(&e, e_view, dw_oihw, ce, ce, geom, dw_ep, out, out_view);
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::conv_ref::test_values;
    use crate::epilogue_f16::testing::{rel_err_f16, to_f16};
    use crate::expand_dw_f32::tests::{generic_geometry_cases, shape_cases, Case};
    use crate::Activation;

    /// Sentinel in the gaps of strided outputs and past their end: must survive.
    fn guard() -> f16 {
        f16::from_f32(7.5)
    }

    /// One case on every pair of supported paths (GEMM path, depthwise path): equal bit
    /// for bit to the unfused kernels on the same paths, and near the reference.
    fn check(k: &Case, seed: u32) {
        let g = k.geom;
        let Some((oh, ow)) = g.output_size(k.h, k.w) else {
            return;
        };
        let (cin, ce) = (k.cin, k.ce);
        let xv = Nhwc {
            n: k.n,
            h: k.h,
            w: k.w,
            c: cin,
            stride: cin + k.in_extra,
        };
        let ov = Nhwc {
            n: k.n,
            h: oh,
            w: ow,
            c: ce,
            stride: ce + k.out_extra,
        };
        let rs = ce + (k.out_extra + 1) % 3;
        let x = to_f16(&test_values(xv.min_len(), seed, 1.0));
        let bw = test_values(cin * ce, seed + 1, (3.0 / cin as f32).sqrt());
        let pw_bias = test_values(ce, seed + 2, 0.5);
        let dww = test_values(
            ce * g.kh * g.kw,
            seed + 3,
            (6.0 / (g.kh * g.kw) as f32).sqrt(),
        );
        let dw_bias = test_values(ce, seed + 4, 0.5);
        let res = to_f16(&test_values(ov.pixels() * rs, seed + 5, 1.0));
        let pw_ep = EpilogueF16::new(k.bias.then_some(&pw_bias[..]), k.acts.0);
        let dw_ep = EpilogueF16 {
            bias: k.bias.then_some(&dw_bias[..]),
            act: k.acts.1,
            residual: k.residual.then_some((&res[..], rs)),
        };
        let mut want = vec![guard(); ov.min_len() + 8];
        expand_dwconv_f16_ref(&x, xv, &bw, ce, &pw_ep, &dww, g, &dw_ep, &mut want, ov);
        let dw = DwWeightsF16::from_oihw(&dww, ce, g);
        let rows = k.n * oh;
        for gp in HalfPath::supported() {
            let pw = PackedBF16::pack_with(cin, ce, gp, |kk, j| bw[kk * ce + j]);
            // Unfused: the GEMM over the whole expanded tensor, then the depthwise conv.
            let ev = Nhwc::dense(k.n, k.h, k.w, ce);
            let mut e = vec![f16::ZERO; ev.min_len()];
            let mut gs = vec![f32::NAN; gemm_f16_scratch_len(gp, cin)];
            gemm_f16(
                gp,
                xv.pixels(),
                &x,
                xv.stride,
                &pw,
                &pw_ep,
                &mut e,
                ce,
                &mut gs,
            );
            for dp in HalfPath::supported() {
                let mut unfused = vec![guard(); ov.min_len() + 8];
                dwconv_f16(dp, &e, ev, &dw, &dw_ep, &mut unfused, ov, 0..ov.pixels());
                let w = ExpandDwWeightsF16::new(pw.clone(), dw.clone(), dp, k.w);
                let band = if k.band == 0 { w.band_rows() } else { k.band };
                let mut scratch = vec![f32::NAN; w.scratch_len_for(band)];
                let mut got = vec![guard(); ov.min_len() + 8];
                let mut cuts: Vec<usize> = (0..=k.splits).map(|s| s * rows / k.splits).collect();
                if k.splits > 1 {
                    cuts[1] = (cuts[1] + 1).min(rows);
                }
                for c in cuts.windows(2) {
                    let (r0, r1) = (c[0], c[1].max(c[0]));
                    let ep = EpilogueF16 {
                        residual: dw_ep.residual.map(|(r, rs)| (&r[r0 * ow * rs..], rs)),
                        ..dw_ep
                    };
                    let at = (r0 * ow * ov.stride).min(got.len());
                    run(
                        &x,
                        xv,
                        &w,
                        &pw_ep,
                        &ep,
                        &mut got[at..],
                        ov,
                        r0..r1,
                        &mut scratch,
                        band,
                    );
                }
                let what = format!(
                    "gemm {gp} dw {dp}: n{} {}x{} {cin}->{ce} {g:?} strides +{}/+{} {:?} \
                     bias {} res {} splits {} band {band}",
                    k.n, k.h, k.w, k.in_extra, k.out_extra, k.acts, k.bias, k.residual, k.splits
                );
                let same = got
                    .iter()
                    .zip(&unfused)
                    .all(|(a, b)| a == b || (a.is_nan() && b.is_nan()));
                assert!(same, "{what}: differs from the unfused kernels");
                // The reference sums the expansion in f64 and rounds it to half, so an
                // expanded value may land one half ulp away; the native depthwise path
                // also rounds every tap to half.
                let e = rel_err_f16(&got, &want);
                let bound = if dp == HalfPath::Avx512Fp16 {
                    8e-3
                } else {
                    3e-3
                };
                assert!(e <= bound, "{what}: err {e}");
            }
        }
    }

    #[test]
    fn matches_unfused_and_reference_over_shapes_and_bands() {
        shape_cases((40, 33), check);
    }

    /// Geometries the specialised depthwise paths do not take.
    #[test]
    fn generic_geometries_match_unfused() {
        generic_geometry_cases(40, check);
    }

    /// MobileNetV3's largest pair at its real size (128 x 128, 16 -> 64, 3x3 s2), in
    /// the kernel's own bands and in two uneven row ranges.
    #[test]
    fn mobilenet_v3_block2_shape() {
        check(
            &Case {
                n: 1,
                h: 128,
                w: 128,
                cin: 16,
                ce: 64,
                geom: ConvGeom::square(3, 2, 1),
                in_extra: 0,
                out_extra: 0,
                acts: (Activation::Relu, Activation::Relu),
                bias: true,
                residual: false,
                splits: 2,
                band: 0,
            },
            77,
        );
    }

    /// Half rows: twice the f32 kernel's rows within the same budget.
    #[test]
    fn band_rows_fit_the_budget() {
        use crate::expand_dw_f32::BAND_BYTES;
        for &(k, s, c, iw) in &[
            (3usize, 2usize, 64usize, 128usize),
            (5, 1, 72, 64),
            (3, 1, 960, 8),
        ] {
            let pw = PackedBF16::pack_with(4, c, HalfPath::Scalar, |_, _| 0.0);
            let g = ConvGeom::square(k, s, k / 2);
            let dw = DwWeightsF16::from_oihw(&vec![0.0; c * k * k], c, g);
            let w = ExpandDwWeightsF16::new(pw, dw, HalfPath::Scalar, iw);
            let b = w.band_rows();
            assert!(b >= 1);
            if b > 1 {
                assert!(w.bands.band_len(b) * 2 <= BAND_BYTES, "{k} {s} {c} {iw}");
                assert!(w.bands.band_len(b + 1) * 2 > BAND_BYTES, "{k} {s} {c} {iw}");
            }
        }
    }
}
