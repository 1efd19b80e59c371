//! Fused expand (1x1) + depthwise convolution, f32: the first two convolutions of an
//! inverted-residual block (MobileNetV3) without the expanded tensor in memory.
//!
//! `out = dw_epilogue(depthwise(pw_epilogue(x * B)))`, x and out NHWC views (any pixel
//! stride), B a packed pointwise weight ([`PackedB`]), the depthwise weights packed as
//! for [`dwconv_f32`].
//!
//! Unfused, the expansion writes a tensor `ce / cin` times the block's input (4 MB for
//! MobileNetV3's 128 x 128 x 64) that the depthwise conv reads back: past L2 both passes
//! run at memory speed. Here the output rows are taken in bands; for each band the
//! expanded input rows its windows need are computed by [`gemm_f32`] into a per-thread
//! scratch band (sized to stay in L2, [`BAND_BYTES`]) and the depthwise kernel reads
//! them from there. Rows above and below the image are zero rows of the band (the
//! depthwise conv's vertical padding), so the depthwise kernel runs on the band with no
//! vertical padding; horizontal padding is the kernel's own. The rows that consecutive
//! bands share (`kh - sh` for dilation 1) are moved to the band's top instead of being
//! recomputed. Both inner kernels are the unfused ones, so results are theirs: the
//! same accumulation order per output, bit for bit (up to the sign of a zero).
//!
//! The band driver (`run_bands`) is generic over the element type and the two inner
//! calls; [`crate::expand_dw_f16`] runs it with the f16 GEMM and depthwise kernels.

use crate::dwconv_f32::{dwconv_f32, DwWeights};
use crate::gemm_f32::{gemm_f32, PackedB};
use crate::{ConvGeom, Epilogue, Isa, Nhwc};
use std::ops::Range;

/// Bytes of expanded rows one band may take: the band is written by the GEMM and read
/// by the depthwise kernel, so it should stay in L2 next to the weights.
pub const BAND_BYTES: usize = 192 * 1024;

/// How a fused pair's output rows are cut into bands: the depthwise geometry (with its
/// vertical padding), the input width, the expanded channels and the output rows per
/// band. Shared by the f32 and f16 kernels.
#[derive(Clone, Copy, Debug)]
pub struct Bands {
    /// The depthwise conv's geometry.
    geom: ConvGeom,
    /// Input width the bands are sized for.
    iw: usize,
    /// Expanded channels.
    c: usize,
    /// Output rows per band.
    band: usize,
}

impl Bands {
    /// Bands for a depthwise conv `geom` over `c` channels of an input `iw` pixels wide
    /// with `elem_bytes`-byte values: as many output rows as keep a band's expanded
    /// rows within [`BAND_BYTES`], at least one.
    pub fn new(geom: ConvGeom, c: usize, iw: usize, elem_bytes: usize) -> Bands {
        let row_bytes = (iw * c * elem_bytes).max(1);
        let fit = BAND_BYTES / row_bytes;
        let span = (geom.kh - 1) * geom.dh + 1;
        let band = (fit.saturating_sub(span) / geom.sh + 1).max(1);
        Bands { geom, iw, c, band }
    }

    /// Input rows a band of `rows` output rows reads.
    pub fn input_rows(&self, rows: usize) -> usize {
        let g = self.geom;
        (rows.max(1) - 1) * g.sh + (g.kh - 1) * g.dh + 1
    }

    /// Output rows per band.
    pub fn rows(&self) -> usize {
        self.band
    }

    /// Input width the bands are sized for.
    pub fn width(&self) -> usize {
        self.iw
    }

    /// Values (of the band's element type) one band of at most `band` output rows
    /// takes.
    pub fn band_len(&self, band: usize) -> usize {
        self.input_rows(band) * self.iw * self.c
    }
}

/// Packed weights of a fused expand + depthwise pair.
#[derive(Clone, Debug)]
pub struct ExpandDwWeights {
    /// The expansion, `cin -> ce`.
    pub pw: PackedB,
    /// The depthwise conv over `ce` channels with its own geometry.
    pub dw: DwWeights,
    /// The same depthwise weights with no vertical padding: what runs on a band, whose
    /// zero rows are the padding.
    band_dw: DwWeights,
    /// The band cut (f32 rows).
    bands: Bands,
}

impl ExpandDwWeights {
    /// Pairs an expansion with the depthwise conv that reads it (`pw.n == dw.c`), for
    /// inputs `iw` pixels wide.
    pub fn new(pw: PackedB, dw: DwWeights, iw: usize) -> ExpandDwWeights {
        assert_eq!(
            pw.n, dw.c,
            "expand_dw: expansion width != depthwise channels"
        );
        let band_dw = DwWeights {
            geom: ConvGeom { ph: 0, ..dw.geom },
            ..dw.clone()
        };
        let bands = Bands::new(dw.geom, dw.c, iw, 4);
        ExpandDwWeights {
            pw,
            dw,
            band_dw,
            bands,
        }
    }

    /// Input rows a band of `rows` output rows reads.
    #[cfg(test)]
    fn band_input_rows(&self, rows: usize) -> usize {
        self.bands.input_rows(rows)
    }

    /// Output rows per band.
    pub fn band_rows(&self) -> usize {
        self.bands.rows()
    }

    /// Scratch values [`expand_dwconv_f32`] needs.
    pub fn scratch_len(&self) -> usize {
        self.bands.band_len(self.bands.rows())
    }
}

/// Output rows `rows` (counted over the batch, `n * oh`) of the fused pair: `out` (and
/// the depthwise epilogue's residual) start at the first pixel of row `rows.start`;
/// `scratch` holds at least [`ExpandDwWeights::scratch_len`] values.
#[allow(clippy::too_many_arguments)]
pub fn expand_dwconv_f32(
    isa: Isa,
    x: &[f32],
    x_view: Nhwc,
    w: &ExpandDwWeights,
    pw_ep: &Epilogue,
    dw_ep: &Epilogue,
    out: &mut [f32],
    out_view: Nhwc,
    rows: Range<usize>,
    scratch: &mut [f32],
) {
    run(
        isa,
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

/// [`expand_dwconv_f32`] with bands of at most `band` output rows.
#[allow(clippy::too_many_arguments)]
fn run(
    isa: Isa,
    x: &[f32],
    x_view: Nhwc,
    w: &ExpandDwWeights,
    pw_ep: &Epilogue,
    dw_ep: &Epilogue,
    out: &mut [f32],
    out_view: Nhwc,
    rows: Range<usize>,
    scratch: &mut [f32],
    band: usize,
) {
    assert_eq!(x_view.c, w.pw.k, "expand_dw: input channels");
    assert!(
        pw_ep.residual.is_none(),
        "expand_dw: residual on the expansion"
    );
    x_view.check(x.len(), "expand_dw input");
    let (iw, ce, ow, os) = (x_view.w, w.dw.c, out_view.w, out_view.stride);
    let expand = |p0: usize, m: usize, dst: &mut [f32]| {
        gemm_f32(
            isa,
            m,
            &x[p0 * x_view.stride..],
            x_view.stride,
            &w.pw,
            pw_ep,
            dst,
            ce,
        )
    };
    let depthwise = |src: &[f32], nin: usize, o0: usize, b: usize| {
        let ep = Epilogue {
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
        dwconv_f32(
            isa,
            src,
            sv,
            &w.band_dw,
            &ep,
            &mut out[o0 * os..],
            bv,
            0..b * ow,
        );
    };
    run_bands(
        &w.bands, x_view, out_view, rows, scratch, band, 0.0, expand, depthwise,
    );
}

/// The band driver of both precisions: output rows `rows` (over the batch) of a fused
/// pair cut as `bands` describes, in bands of at most `band` rows held in `scratch`
/// (at least [`Bands::band_len`]`(band)` values).
///
/// For each band, `expand(p, m, dst)` must write the expanded values of the `m` input
/// pixels from pixel `p` (counted over the batch, row-major) into `dst` (`m` dense
/// rows of the expanded channels); rows outside the image are filled with `zero`; then
/// `depthwise(src, nin, o0, b)` must compute the band's `b` output rows, whose first
/// pixel is `o0` pixels past the first of `rows`, from `src`: `nin` dense input rows
/// with no vertical padding (the zero rows are it).
#[allow(clippy::too_many_arguments)]
pub(crate) fn run_bands<T: Copy>(
    bands: &Bands,
    x_view: Nhwc,
    out_view: Nhwc,
    rows: Range<usize>,
    scratch: &mut [T],
    band: usize,
    zero: T,
    mut expand: impl FnMut(usize, usize, &mut [T]),
    mut depthwise: impl FnMut(&[T], usize, usize, usize),
) {
    let g = bands.geom;
    let (ih, iw, ce) = (x_view.h, x_view.w, bands.c);
    assert_eq!(iw, bands.iw, "expand_dw: input width != planned width");
    let (oh, ow) = g.output_size(ih, iw).expect("window fits");
    assert_eq!(
        (out_view.n, out_view.h, out_view.w, out_view.c),
        (x_view.n, oh, ow, ce),
        "expand_dw: output view"
    );
    assert!(
        rows.end <= out_view.n * oh,
        "expand_dw: rows past the output"
    );
    if rows.is_empty() || ce == 0 {
        return;
    }
    let band = band.max(1);
    assert!(
        scratch.len() >= bands.band_len(band),
        "expand_dw: scratch too short"
    );
    let row_len = iw * ce;
    let ph = g.ph as isize;
    // The band in scratch: image and first input row (may be negative: padding) and
    // rows held, for reuse by the next band.
    let mut held: Option<(usize, isize, usize)> = None;
    let mut r = rows.start;
    while r < rows.end {
        let (img, oy0) = (r / oh, r % oh);
        let b = band.min(oh - oy0).min(rows.end - r);
        let lo = (oy0 * g.sh) as isize - ph;
        let nin = bands.input_rows(b);
        // Rows of the previous band this one shares: move them to the top.
        let mut done = 0;
        if let Some((pimg, plo, pn)) = held {
            let end = plo + pn as isize;
            if pimg == img && plo <= lo && lo < end {
                let (from, keep) = ((lo - plo) as usize, ((end - lo) as usize).min(nin));
                scratch.copy_within(from * row_len..(from + keep) * row_len, 0);
                done = keep;
            }
        }
        // The rest: zero rows outside the image, one GEMM for the rows inside.
        let (first, last) = (lo + done as isize, lo + nin as isize);
        let (in0, in1) = (first.clamp(0, ih as isize), last.clamp(0, ih as isize));
        for iy in (first..in0).chain(in1.max(first)..last) {
            let at = (iy - lo) as usize * row_len;
            scratch[at..at + row_len].fill(zero);
        }
        if in1 > in0 {
            let (in0, in1) = (in0 as usize, in1 as usize);
            let at = (in0 as isize - lo) as usize * row_len;
            let m = (in1 - in0) * iw;
            expand((img * ih + in0) * iw, m, &mut scratch[at..at + m * ce]);
        }
        held = Some((img, lo, nin));
        depthwise(&scratch[..nin * row_len], nin, (r - rows.start) * ow, b);
        r += b;
    }
}
/// Scalar reference: the whole expanded tensor by [`gemm_f32_ref`](crate::gemm_f32::gemm_f32_ref)
/// (B row-major `cin x ce`), then [`conv2d_ref`](crate::conv_ref::conv2d_ref) over it
/// (`dw_oihw` in PyTorch's `[ce][1][kh][kw]`).
#[allow(clippy::too_many_arguments)]
pub fn expand_dwconv_f32_ref(
    x: &[f32],
    x_view: Nhwc,
    b: &[f32],
    ce: usize,
    pw_ep: &Epilogue,
    dw_oihw: &[f32],
    geom: ConvGeom,
    dw_ep: &Epilogue,
    out: &mut [f32],
    out_view: Nhwc,
) {
    let e_view = Nhwc::dense(x_view.n, x_view.h, x_view.w, ce);
    let mut e = vec![0.0f32; e_view.min_len()];
    crate::gemm_f32::gemm_f32_ref(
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
    crate::conv_ref::conv2d_ref(&e, e_view, dw_oihw, ce, ce, geom, dw_ep, out, out_view);
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::conv_ref::{max_rel_err, test_values};
    use crate::Activation;

    const ACTS: [Activation; 4] = Activation::ALL;
    /// Sentinel in the gaps of strided outputs and past their end: must survive.
    const GUARD: f32 = 7.5;

    /// One fused-pair test case (both precisions' tests).
    pub(crate) struct Case {
        pub(crate) n: usize,
        pub(crate) h: usize,
        pub(crate) w: usize,
        pub(crate) cin: usize,
        pub(crate) ce: usize,
        pub(crate) geom: ConvGeom,
        pub(crate) in_extra: usize,
        pub(crate) out_extra: usize,
        pub(crate) acts: (Activation, Activation),
        pub(crate) bias: bool,
        pub(crate) residual: bool,
        /// Row ranges the output is computed in (uneven, across image boundaries).
        pub(crate) splits: usize,
        /// Output rows per band (0: the kernel's own choice).
        pub(crate) band: usize,
    }

    /// One case against the reference on every supported path, also against the
    /// unfused kernels (which it must equal: same kernels, same order).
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
        let x = test_values(xv.min_len(), seed, 1.0);
        let bw = test_values(cin * ce, seed + 1, 0.5);
        let pw_bias = test_values(ce, seed + 2, 0.5);
        let dww = test_values(ce * g.kh * g.kw, seed + 3, 1.0);
        let dw_bias = test_values(ce, seed + 4, 1.0);
        let res = test_values(ov.pixels() * rs, seed + 5, 2.0);
        let pw_ep = Epilogue::new(k.bias.then_some(&pw_bias[..]), k.acts.0);
        let dw_ep = Epilogue {
            bias: k.bias.then_some(&dw_bias[..]),
            act: k.acts.1,
            residual: k.residual.then_some((&res[..], rs)),
        };
        let mut want = vec![GUARD; ov.min_len() + 8];
        expand_dwconv_f32_ref(&x, xv, &bw, ce, &pw_ep, &dww, g, &dw_ep, &mut want, ov);
        let dw = DwWeights::from_oihw(&dww, ce, g);
        let rows = k.n * oh;
        for isa in Isa::supported() {
            let pw = PackedB::pack_with(cin, ce, PackedB::nr_for(isa), |kk, j| bw[kk * ce + j]);
            let w = ExpandDwWeights::new(pw, dw.clone(), k.w);
            // Unfused: the same two kernels over a whole expanded tensor.
            let ev = Nhwc::dense(k.n, k.h, k.w, ce);
            let mut e = vec![0.0; ev.min_len()];
            gemm_f32(isa, xv.pixels(), &x, xv.stride, &w.pw, &pw_ep, &mut e, ce);
            let mut unfused = vec![GUARD; ov.min_len() + 8];
            dwconv_f32(isa, &e, ev, &dw, &dw_ep, &mut unfused, ov, 0..ov.pixels());
            let band = if k.band == 0 { w.band_rows() } else { k.band };
            let mut scratch = vec![f32::NAN; w.band_input_rows(band) * k.w * ce];
            let mut got = vec![GUARD; ov.min_len() + 8];
            let mut cuts: Vec<usize> = (0..=k.splits).map(|s| s * rows / k.splits).collect();
            if k.splits > 1 {
                cuts[1] = (cuts[1] + 1).min(rows);
            }
            for c in cuts.windows(2) {
                let (r0, r1) = (c[0], c[1].max(c[0]));
                let ep = Epilogue {
                    residual: dw_ep.residual.map(|(r, rs)| (&r[r0 * ow * rs..], rs)),
                    ..dw_ep
                };
                let at = (r0 * ow * ov.stride).min(got.len());
                run(
                    isa,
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
            let e = max_rel_err(&got, &want);
            let what = format!(
                "{isa}: n{} {}x{} {cin}->{ce} {g:?} strides +{}/+{} {:?} bias {} res {} \
                 splits {} band {band}",
                k.n, k.h, k.w, k.in_extra, k.out_extra, k.acts, k.bias, k.residual, k.splits
            );
            assert!(e < 2e-5, "{what}: err {e}");
            let same = got
                .iter()
                .zip(&unfused)
                .all(|(a, b)| a == b || (a.is_nan() && b.is_nan()));
            assert!(same, "{what}: differs from the unfused kernels");
        }
    }

    /// The shape sweep both precisions' kernel tests run (`check(case, seed)`): 3x3 and
    /// 5x5 at strides 1 and 2, images from 1x1 to 17x13, channel pairs with
    /// `last_pair` as the last, bands of the kernel's choice and of 1-3 rows.
    pub(crate) fn shape_cases(last_pair: (usize, usize), mut check: impl FnMut(&Case, u32)) {
        let geoms = [
            ConvGeom::square(3, 1, 1),
            ConvGeom::square(3, 2, 1),
            ConvGeom::square(5, 1, 2),
            ConvGeom::square(5, 2, 2),
        ];
        let mut seed = 1u32;
        for g in geoms {
            for &(h, w) in &[(1usize, 1usize), (2, 3), (5, 7), (9, 4), (16, 16), (17, 13)] {
                for &(cin, ce) in &[(1usize, 3usize), (16, 64), (7, 17), (24, 72), last_pair] {
                    for band in [0usize, 1, 2, 3] {
                        seed += 1;
                        let i = seed as usize;
                        check(
                            &Case {
                                n: 1 + i % 2,
                                h,
                                w,
                                cin,
                                ce,
                                geom: g,
                                in_extra: i % 3 * 3,
                                out_extra: i % 2 * 5,
                                acts: (ACTS[i % 4], ACTS[(i / 4) % 4]),
                                bias: !i.is_multiple_of(5),
                                residual: i % 3 == 1,
                                splits: 1 + i % 4,
                                band,
                            },
                            seed,
                        );
                    }
                }
            }
        }
    }

    /// Geometries the specialised depthwise paths do not take (dilation, even and
    /// non-square kernels, padding larger than the kernel's half, none), over `ce`
    /// expanded channels: the sweep both precisions' kernel tests run.
    pub(crate) fn generic_geometry_cases(ce: usize, mut check: impl FnMut(&Case, u32)) {
        let geoms = [
            ConvGeom {
                dh: 2,
                dw: 2,
                ..ConvGeom::square(3, 1, 2)
            },
            ConvGeom::square(3, 1, 0),
            ConvGeom::square(2, 2, 0),
            ConvGeom::square(3, 2, 2),
            ConvGeom {
                kh: 5,
                kw: 3,
                sh: 2,
                sw: 1,
                ph: 2,
                pw: 1,
                dh: 1,
                dw: 1,
            },
        ];
        let mut seed = 9000u32;
        for g in geoms {
            for &(h, w) in &[(4usize, 4usize), (11, 6), (3, 9)] {
                for band in [0usize, 1, 4] {
                    seed += 1;
                    let i = seed as usize;
                    check(
                        &Case {
                            n: 2,
                            h,
                            w,
                            cin: 9,
                            ce,
                            geom: g,
                            in_extra: i % 2 * 2,
                            out_extra: i % 3,
                            acts: (ACTS[i % 4], ACTS[(i + 1) % 4]),
                            bias: true,
                            residual: i.is_multiple_of(2),
                            splits: 1 + i % 3,
                            band,
                        },
                        seed,
                    );
                }
            }
        }
    }

    #[test]
    fn matches_reference_over_shapes_and_bands() {
        shape_cases((5, 40), check);
    }

    /// Geometries the specialised depthwise paths do not take.
    #[test]
    fn generic_geometries_match_reference() {
        generic_geometry_cases(20, check);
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

    #[test]
    fn band_rows_fit_the_budget() {
        for &(k, s, c, iw) in &[
            (3usize, 2usize, 64usize, 128usize),
            (5, 1, 72, 64),
            (3, 1, 960, 8),
        ] {
            let pw = PackedB::pack_with(4, c, 8, |_, _| 0.0);
            let dw = DwWeights::from_oihw(&vec![0.0; c * k * k], c, ConvGeom::square(k, s, k / 2));
            let w = ExpandDwWeights::new(pw, dw, iw);
            let b = w.band_rows();
            assert!(b >= 1);
            if b > 1 {
                assert!(w.scratch_len() * 4 <= BAND_BYTES, "{k} {s} {c} {iw}");
            }
        }
    }
}
