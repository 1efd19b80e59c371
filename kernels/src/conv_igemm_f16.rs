//! f16 dense KxK convolution (any stride, padding, dilation, groups) as an implicit
//! GEMM over taps, on the [`gemm_f16`](crate::gemm_f16) microkernels.
//!
//! Layout: NHWC f16 views. Weights are packed at plan time ([`ConvWeightsF16`]) per
//! group as a GEMM B with `K = kh * kw * (in_ch / groups)` in tap-major order
//! (`k = tap * icg + ic`), in f16 panels for the plan's [`HalfPath`].
//!
//! For each tile of `MR` output pixels the kernel gathers the tile's A rows (`MR x K`,
//! one `icg` run per tap, a zero run where the tap falls in the padding) into the
//! caller's scratch (the kernel allocates nothing), then sweeps every panel of output channels over it, so the gather
//! (and widening) is paid once per pixel tile, not once per panel. The f32-compute
//! paths widen while gathering and run the f32 convolution's tile driver and
//! microkernels with f16 panels (`gemm_f32::run_tiles`, L2 panel blocking, 14x32 /
//! 6x16 / 4x8 tiles); the native path keeps the tile in f16 and broadcasts from it,
//! its half accumulation chunked exactly as in GEMM ([`KC_F16`] steps of the full K,
//! across tap boundaries). The AMX path hands the gathered runs straight to
//! [`crate::gemm_f16_amx`], which splits them into its bf16 tile buffer (no f16
//! gather buffer).

// Kernel signatures mirror the f32 kernels: raw slices, views, strides, a range.
#![allow(clippy::too_many_arguments)]
// The AVX-512 (Rust 1.89) and AVX512-FP16 (1.94) intrinsics are newer than the
// workspace's declared `rust-version` (1.80); this crate needs the toolchain it is
// built with (1.95), and the MSRV bump belongs to the workspace manifest.
#![allow(clippy::incompatible_msrv)]

use crate::epilogue_f16::EpilogueF16;
use crate::gemm_f16::{family_for, tile_out_f16, PackedBF16, KC_F16};
use crate::gemm_f32::run_tiles;
use crate::isa_f16::HalfPath;
use crate::ukernel_f32::MAX_MR;
use crate::{ConvGeom, Nhwc};
use half::f16;
use std::ops::Range;

/// Convolution weights packed for [`conv2d_igemm_f16`].
#[derive(Clone, Debug)]
pub struct ConvWeightsF16 {
    /// Window geometry.
    pub geom: ConvGeom,
    /// Group count.
    pub groups: usize,
    /// Input channels per group.
    pub icg: usize,
    /// Output channels per group.
    pub ocg: usize,
    /// One packed B per group (`K = kh * kw * icg`).
    pub packed: Vec<PackedBF16>,
    /// The path the panels are laid out for.
    pub path: HalfPath,
}

impl ConvWeightsF16 {
    /// Packs PyTorch OIHW f32 weights (`[oc][ic / groups][kh][kw]`), rounding to half.
    pub fn from_oihw(
        w: &[f32],
        oc: usize,
        ic: usize,
        groups: usize,
        geom: ConvGeom,
        path: HalfPath,
    ) -> ConvWeightsF16 {
        assert!(groups > 0 && ic.is_multiple_of(groups) && oc.is_multiple_of(groups));
        let (icg, ocg) = (ic / groups, oc / groups);
        let taps = geom.kh * geom.kw;
        assert_eq!(w.len(), oc * icg * taps);
        let packed = (0..groups)
            .map(|g| {
                PackedBF16::pack_with(taps * icg, ocg, path, |k, j| {
                    let (t, i) = (k / icg, k % icg);
                    w[((g * ocg + j) * icg + i) * taps + t]
                })
            })
            .collect();
        ConvWeightsF16 {
            geom,
            groups,
            icg,
            ocg,
            packed,
            path,
        }
    }

    /// Output channels.
    pub fn oc(&self) -> usize {
        self.ocg * self.groups
    }
}

/// Computes output pixels `pixels` (flattened over `n * oh * ow`) of
/// `out = f16(epilogue(conv(input, w)))`.
///
/// `out` starts at the first pixel of the range (element `pixels.start * out_view.stride`
/// of the full output); the epilogue's residual is indexed the same way. `scratch` holds
/// the `MR x K` gather buffer (and its widened copy on the f32-compute paths): at least
/// [`conv2d_igemm_f16_scratch_len`] values, contents ignored.
pub fn conv2d_igemm_f16(
    path: HalfPath,
    input: &[f16],
    in_view: Nhwc,
    w: &ConvWeightsF16,
    ep: &EpilogueF16,
    out: &mut [f16],
    out_view: Nhwc,
    pixels: Range<usize>,
    scratch: &mut [f32],
) {
    // SAFETY: `out` is a unique borrow of `out.len()` halves; all its columns are
    // computed.
    unsafe {
        conv2d_igemm_f16_cols(
            path,
            input,
            in_view,
            w,
            ep,
            out.as_mut_ptr(),
            out.len(),
            out_view,
            pixels,
            0..w.ocg,
            scratch,
        )
    }
}

/// The column blocks [`conv2d_igemm_f16_cols`] can split a layer's output channels
/// into: its channel ranges start at multiples of this (per group). 16 on the AMX
/// path, the panel width on the f32-compute paths; the whole group on the native-FP16
/// GEMM path, which computes every column of a row block at once.
pub fn conv2d_igemm_f16_col_align(w: &ConvWeightsF16) -> usize {
    match w.path {
        HalfPath::AmxBf16x3 => 16,
        p if family_for(p).is_some() => w.packed.first().map_or(w.ocg, |b| b.nr),
        _ => w.ocg.max(1),
    }
}

/// [`conv2d_igemm_f16`] for output channels `cols` of every group only (start a
/// multiple of [`conv2d_igemm_f16_col_align`]; clipped to the group's channels),
/// through a raw output pointer, so that threads can compute disjoint channel blocks
/// of the same pixels, each with its own scratch.
///
/// # Safety
/// `out` is valid for reads and writes of `out_len` halves; while this runs, no other
/// code accesses channels `cols` (of each group) of the range's pixels in it.
#[allow(clippy::too_many_arguments)]
pub unsafe fn conv2d_igemm_f16_cols(
    path: HalfPath,
    input: &[f16],
    in_view: Nhwc,
    w: &ConvWeightsF16,
    ep: &EpilogueF16,
    out: *mut f16,
    out_len: usize,
    out_view: Nhwc,
    pixels: Range<usize>,
    cols: Range<usize>,
    scratch: &mut [f32],
) {
    let g = w.geom;
    let align = conv2d_igemm_f16_col_align(w);
    let cols = cols.start..cols.end.min(w.ocg);
    assert!(
        cols.start.is_multiple_of(align),
        "conv_f16: column block start {} not a multiple of {align}",
        cols.start
    );
    if cols.is_empty() {
        return;
    }
    let whole = cols == (0..w.ocg);
    let (oh, ow) = g
        .output_size(in_view.h, in_view.w)
        .expect("conv window fits");
    assert_eq!(
        (out_view.n, out_view.h, out_view.w, out_view.c),
        (in_view.n, oh, ow, w.oc())
    );
    assert_eq!(in_view.c, w.icg * w.groups);
    assert_eq!(w.path, path, "conv weights packed for another path");
    assert!(pixels.end <= out_view.pixels());
    assert!(out_view.stride >= out_view.c);
    in_view.check(input.len(), "conv_f16 input");
    path.assert_supported();
    let npix = pixels.len();
    if npix == 0 {
        return;
    }
    assert!(
        out_len >= (npix - 1) * out_view.stride + out_view.c,
        "conv_f16 output too short"
    );
    let out_all = tile_out_f16(ep, npix, w.oc(), out, out_view.stride);
    let icg = w.icg;
    let taps = g.kh * g.kw;
    let kk = taps * icg;
    assert!(
        scratch.len() >= conv2d_igemm_f16_scratch_len(w),
        "conv_f16 scratch too short"
    );
    // Hands output pixel `q`'s A row (`K` values, tap-major) to `put` in runs:
    // `put(offset in the row, Some(input values))`, or `(offset, None)` for one tap in
    // the padding. With a dense input (pixel stride == channels, so one group) and no
    // x dilation, the in-image taps of a kernel row are consecutive in memory and in
    // K, so they go as one run (the 3-channel stems convert 7 or 3 values per call
    // instead of one tap of 3 values per call).
    let merge = in_view.stride == icg && g.dw == 1;
    let gather = |q: usize, ic0: usize, put: &mut dyn FnMut(usize, Option<&[f16]>)| {
        let (b, rem) = (q / (oh * ow), q % (oh * ow));
        let (oy, ox) = (rem / ow, rem % ow);
        let pix =
            |iy: usize, ix: usize| ((b * in_view.h + iy) * in_view.w + ix) * in_view.stride + ic0;
        for ky in 0..g.kh {
            let iy = (oy * g.sh + ky * g.dh) as isize - g.ph as isize;
            let row_in = iy >= 0 && (iy as usize) < in_view.h;
            let x0 = (ox * g.sw) as isize - g.pw as isize;
            let tap0 = ky * g.kw;
            if merge && row_in {
                // In-image taps `kx0..kx1` of this kernel row.
                let kx0 = (-x0).clamp(0, g.kw as isize) as usize;
                let kx1 = (in_view.w as isize - x0).clamp(kx0 as isize, g.kw as isize) as usize;
                for kx in (0..kx0).chain(kx1..g.kw) {
                    put((tap0 + kx) * icg, None);
                }
                if kx1 > kx0 {
                    let at = pix(iy as usize, (x0 + kx0 as isize) as usize);
                    put((tap0 + kx0) * icg, Some(&input[at..at + (kx1 - kx0) * icg]));
                }
                continue;
            }
            for kx in 0..g.kw {
                let ix = x0 + (kx * g.dw) as isize;
                if row_in && ix >= 0 && (ix as usize) < in_view.w {
                    let at = pix(iy as usize, ix as usize);
                    put((tap0 + kx) * icg, Some(&input[at..at + icg]));
                } else {
                    put((tap0 + kx) * icg, None);
                }
            }
        }
    };
    #[cfg(target_arch = "x86_64")]
    if path == HalfPath::AmxBf16x3 {
        for (gi, packed) in w.packed.iter().enumerate() {
            let bx = packed.amx.as_ref().expect("AmxBf16x3 packing");
            let rows = |q: usize, put: &mut dyn FnMut(usize, Option<&[f16]>)| {
                gather(pixels.start + q, gi * icg, put)
            };
            // SAFETY: the path is supported; `gather` hands each row's `K` values
            // once, in runs of input values or `icg` zeros; output and epilogue were
            // checked for `npix` pixels of `oc` channels and this group's channels end
            // at `(gi + 1) * ocg <= oc`; only its `cols` channels are written, which
            // nothing else touches (caller).
            unsafe {
                crate::gemm_f16_amx::gemm_amx(
                    npix,
                    bx,
                    &rows,
                    icg,
                    gi * w.ocg,
                    cols.clone(),
                    ep,
                    out_all.c,
                    out_view.stride,
                    scratch,
                )
            };
        }
        return;
    }
    let tile = PackedBF16::mr_for(path) * kk;
    let (halves, widened) = scratch.split_at_mut(tile.div_ceil(2));
    let a16 = &mut bytemuck::cast_slice_mut::<f32, f16>(halves)[..tile];
    let Some(family) = family_for(path) else {
        assert!(whole, "conv_f16: the native path computes whole rows");
        #[cfg(target_arch = "x86_64")]
        {
            let mr = PackedBF16::mr_for(path);
            let mut i = 0;
            while i < npix {
                let rows = (npix - i).min(mr);
                for (gi, packed) in w.packed.iter().enumerate() {
                    for r in 0..rows {
                        let row = &mut a16[r * kk..(r + 1) * kk];
                        gather(pixels.start + i + r, gi * icg, &mut |d, src| match src {
                            Some(s) => row[d..d + s.len()].copy_from_slice(s),
                            None => row[d..d + icg].fill(f16::ZERO),
                        });
                    }
                    // SAFETY: the buffer holds `rows` gathered rows of `K` halves;
                    // output and epilogue were checked for `npix` pixels of `oc`
                    // channels and this group's channels end at `(gi + 1) * ocg <= oc`;
                    // the path is supported and matches the packing.
                    unsafe {
                        crate::gemm_f16::row_block_fp16(
                            rows,
                            a16.as_ptr(),
                            kk,
                            packed,
                            KC_F16,
                            i,
                            gi * w.ocg,
                            ep,
                            out_all.c,
                            out_view.stride,
                        )
                    };
                }
                i += rows;
            }
        }
        return;
    };
    debug_assert_eq!(family.mr() * kk, tile);
    // Gathered in f16 (plain copies), then the whole tile widened in one call: per-run
    // conversion calls cost more than the conversion itself for the 3-channel stems.
    let a32 = &mut widened[..tile];
    let mut ptrs = [std::ptr::null::<f32>(); MAX_MR];
    for (gi, packed) in w.packed.iter().enumerate() {
        let og = out_all.shifted(gi * w.ocg);
        let fill = |i0: usize, rows: usize, ptrs: &mut [*const f32]| {
            for r in 0..rows {
                let row = &mut a16[r * kk..(r + 1) * kk];
                gather(pixels.start + i0 + r, gi * icg, &mut |d, src| match src {
                    Some(s) => row[d..d + s.len()].copy_from_slice(s),
                    None => row[d..d + icg].fill(f16::ZERO),
                });
            }
            let n = rows * kk;
            crate::convert_f16::f16_to_f32(path, &a16[..n], &mut a32[..n]);
            let base = a32.as_ptr();
            for (r, p) in ptrs.iter_mut().enumerate().take(rows) {
                *p = base.wrapping_add(r * kk);
            }
        };
        // SAFETY: `family` runs on this CPU (path asserted) and matches the packing;
        // each row pointer addresses `K` widened values of `a32`, rewritten only by
        // the next `fill`, after the tiles that read them; `tile_out_f16` checked bias
        // and residual for `npix` rows of `oc` channels, and group `gi` shifts them
        // (and `out`) by `gi * ocg` channels, so its `ocg` columns stay inside; `out`
        // holds `npix` rows at stride `out_view.stride` whose `cols` channels nothing
        // else touches (caller).
        unsafe {
            run_tiles(
                family,
                npix,
                &packed.view(),
                1,
                kk,
                &og,
                &mut ptrs,
                cols.start / packed.nr..cols.end.div_ceil(packed.nr),
                family.mr(),
                None,
                fill,
            )
        };
    }
}

/// The f32 scratch [`conv2d_igemm_f16`] needs for weights `w`: one `MR x K` tile of
/// gathered halves, plus its widened f32 copy on the f32-compute paths; on the AMX
/// path the tile kernel's split-A and accumulator buffers.
pub fn conv2d_igemm_f16_scratch_len(w: &ConvWeightsF16) -> usize {
    #[cfg(target_arch = "x86_64")]
    if w.path == HalfPath::AmxBf16x3 {
        // The AMX kernel's buffers; it gathers rows into them itself.
        return crate::gemm_f16_amx::AMX_SCRATCH_F32;
    }
    let tile = PackedBF16::mr_for(w.path) * w.geom.kh * w.geom.kw * w.icg;
    tile.div_ceil(2)
        + if family_for(w.path).is_some() {
            tile
        } else {
            0
        }
}

/// Scalar reference: widens the input and residual, rounds the weights to half (as
/// the packing does), runs [`conv2d_ref`](crate::conv_ref::conv2d_ref) in f32 and
/// rounds each written output once. Elements of `out` outside the view's channels are
/// left as they were.
pub fn conv2d_f16_ref(
    input: &[f16],
    in_view: Nhwc,
    weights_oihw: &[f32],
    oc: usize,
    groups: usize,
    geom: ConvGeom,
    ep: &EpilogueF16,
    out: &mut [f16],
    out_view: Nhwc,
) {
    let x: Vec<f32> = input.iter().map(|v| v.to_f32()).collect();
    let wt: Vec<f32> = weights_oihw
        .iter()
        .map(|&v| f16::from_f32(v).to_f32())
        .collect();
    let res: Option<(Vec<f32>, usize)> = ep
        .residual
        .map(|(r, rs)| (r.iter().map(|v| v.to_f32()).collect(), rs));
    let ep32 = crate::Epilogue {
        bias: ep.bias,
        act: ep.act,
        residual: res.as_ref().map(|(r, rs)| (&r[..], *rs)),
    };
    let mut o: Vec<f32> = out.iter().map(|v| v.to_f32()).collect();
    crate::conv_ref::conv2d_ref(&x, in_view, &wt, oc, groups, geom, &ep32, &mut o, out_view);
    for (d, s) in out.iter_mut().zip(&o) {
        *d = f16::from_f32(*s);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::conv_ref::test_values;
    use crate::epilogue_f16::testing::{rel_err_f16, to_f16};
    use crate::Activation;

    const ACTS: [Activation; 4] = Activation::ALL;

    /// Channel blocks computed separately (as threads splitting a layer's output
    /// channels do) give the whole call's result bit for bit, on every path.
    #[test]
    fn f16_igemm_column_blocks_match_the_whole() {
        // (h, w, ic, oc, k, stride)
        for (case, &(h, wd, ic, oc, k, s)) in [
            (4, 4, 512, 72, 3, 1),
            (6, 5, 40, 100, 3, 2),
            (5, 5, 16, 33, 1, 1),
            (3, 3, 64, 512, 3, 1),
        ]
        .iter()
        .enumerate()
        {
            let case = case as u32;
            let geom = ConvGeom::square(k, s, k / 2);
            let (oh, ow) = geom.output_size(h, wd).unwrap();
            let iv = Nhwc::dense(2, h, wd, ic);
            let ov = Nhwc {
                stride: oc + 3,
                ..Nhwc::dense(2, oh, ow, oc)
            };
            let x = to_f16(&test_values(iv.min_len(), case, 1.0));
            let wt = test_values(
                oc * ic * k * k,
                case + 3,
                (6.0 / (ic * k * k) as f32).sqrt(),
            );
            let bias = test_values(oc, case + 5, 0.5);
            let res = to_f16(&test_values(ov.min_len(), case + 7, 1.0));
            let ep = EpilogueF16 {
                bias: Some(&bias),
                act: ACTS[case as usize % 4],
                residual: Some((&res, ov.stride)),
            };
            for path in HalfPath::supported() {
                let cw = ConvWeightsF16::from_oihw(&wt, oc, ic, 1, geom, path);
                let mut scratch = vec![f32::NAN; conv2d_igemm_f16_scratch_len(&cw)];
                let px = 0..ov.pixels();
                let mut want = vec![f16::from_f32(-3.0); ov.min_len()];
                conv2d_igemm_f16(
                    path,
                    &x,
                    iv,
                    &cw,
                    &ep,
                    &mut want,
                    ov,
                    px.clone(),
                    &mut scratch,
                );
                let align = conv2d_igemm_f16_col_align(&cw);
                for step in [align, 2 * align] {
                    let mut got = vec![f16::from_f32(-3.0); ov.min_len()];
                    let (o, len) = (got.as_mut_ptr(), got.len());
                    for c0 in (0..oc).step_by(step) {
                        let scr = &mut scratch;
                        // SAFETY: `got` holds `len` halves; one block at a time.
                        unsafe {
                            conv2d_igemm_f16_cols(
                                path,
                                &x,
                                iv,
                                &cw,
                                &ep,
                                o,
                                len,
                                ov,
                                px.clone(),
                                c0..c0 + step,
                                scr,
                            )
                        };
                    }
                    assert_eq!(
                        got.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
                        want.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
                        "case {case} path {path} blocks of {step}"
                    );
                }
            }
        }
    }

    #[test]
    fn f16_igemm_matches_reference() {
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
            (8, 8, 64, 70, 3, 1, 1, 1, 1),
            (5, 5, 33, 65, 3, 2, 1, 1, 1),
            (4, 4, 512, 33, 3, 1, 1, 1, 1), // K = 4608, the ResNet layer4 conv
            (3, 5, 256, 130, 3, 1, 1, 1, 1),
            (12, 12, 3, 64, 7, 2, 3, 1, 1), // ResNet stem
        ];
        let mut worst: Vec<(HalfPath, f32)> = Vec::new();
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
                let fan_in = ic / groups * k * k;
                let x = to_f16(&test_values(iv.min_len(), case, 1.0));
                let wt = test_values(oc * fan_in, case + 7, (6.0 / fan_in as f32).sqrt());
                let bias = test_values(oc, case + 9, 0.5);
                let res = to_f16(&test_values(ov.min_len(), case + 11, 1.0));
                let ep = EpilogueF16 {
                    bias: if !case.is_multiple_of(3) {
                        Some(&bias)
                    } else {
                        None
                    },
                    act: ACTS[case as usize % 4],
                    residual: if case % 2 == 1 {
                        Some((&res, out_stride))
                    } else {
                        None
                    },
                };
                let fill = f16::from_f32(-7.0);
                let mut want = vec![fill; ov.min_len()];
                conv2d_f16_ref(&x, iv, &wt, oc, groups, geom, &ep, &mut want, ov);
                for path in HalfPath::supported() {
                    let cw = ConvWeightsF16::from_oihw(&wt, oc, ic, groups, geom, path);
                    let mut got = vec![fill; ov.min_len()];
                    // Junk scratch of the size asked for: the kernel must overwrite it.
                    let mut scratch = vec![f32::NAN; conv2d_igemm_f16_scratch_len(&cw)];
                    // Three ranges, as three threads would run them.
                    let total = ov.pixels();
                    let cuts = [0, total / 3, total * 2 / 3 + 1, total];
                    let mut rest = &mut got[..];
                    let mut done = 0;
                    for wnd in cuts.windows(2) {
                        let (lo, hi) = (wnd[0].min(total), wnd[1].min(total));
                        if lo >= hi {
                            continue;
                        }
                        let at = (hi - done) * out_stride;
                        let (part, tail) = rest.split_at_mut(at.min(rest.len()));
                        let part_ep = EpilogueF16 {
                            residual: ep.residual.map(|(r, rs)| (&r[lo * rs..], rs)),
                            ..ep
                        };
                        let scr = &mut scratch;
                        conv2d_igemm_f16(path, &x, iv, &cw, &part_ep, part, ov, lo..hi, scr);
                        rest = tail;
                        done = hi;
                    }
                    let e = rel_err_f16(&got, &want);
                    let bound = if path == HalfPath::Avx512Fp16 && fan_in < 64 {
                        3e-3
                    } else {
                        2e-3
                    };
                    assert!(
                        e <= bound,
                        "case {case} {:?} path {path}: err {e}",
                        (h, w, ic, oc, k, s, p, groups)
                    );
                    match worst.iter_mut().find(|w| w.0 == path) {
                        Some(w) => w.1 = w.1.max(e),
                        None => worst.push((path, e)),
                    }
                }
            }
        }
        for (p, e) in worst {
            println!("f16 igemm worst error: path {p:<10} {e:.2e}");
        }
    }
}
