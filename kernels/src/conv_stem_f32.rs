//! Direct convolution for few input channels: the networks' first layer (a BEV image
//! of 1 or 3 channels into 16-64 channels, 3x3 stride 2 or 7x7 stride 2).
//!
//! Layout: NHWC input/output views; weights packed at plan time block-major,
//! `[ocp / 16][kh][kw][ic][16]` with `ocp = oc` rounded up to [`STEM_CHANNEL_PAD`] = 16
//! (zeros beyond `oc`), so every weight load is a whole register at a constant
//! displacement from its block.
//!
//! Why not the implicit GEMM: with K = 9 or 27 and N = 16 or 24, a GEMM tile is mostly
//! overhead (row pointers per tap, a 32-wide panel half empty, the epilogue of a tile
//! amortised over a handful of FMAs). Here a register tile is 4-8 consecutive output
//! pixels of one row times one to three channel registers (per path and channel count,
//! see `stem_entry`): each packed weight register is loaded once per tap and input
//! channel and feeds every pixel of the tile, each input value is one broadcast feeding
//! every channel register.
//!
//! Padding: a tile whose horizontal taps all fall inside the image runs with no bounds
//! checks; kernel rows in the vertical padding are skipped per tile (a branch per row,
//! not per tap); tiles touching the left or right padding, and a row's last pixels
//! when fewer than `P` remain, run one pixel at a time with each column checked.
//!
//! Channel tails (`oc` not a multiple of the register) use masked residual loads and
//! output stores. Per output the order is: taps in (ky, kx, ic) order with FMA from
//! zero, then bias, residual, activation, on every path.

use crate::layout::{pack_block_major, wblock};
use crate::simd::{act, lde, ste, Vf};
use crate::ukernel_f32::TileElem;
use crate::{Activation, ConvGeom, Epilogue, Isa, Nhwc};
use std::ops::Range;

/// Packed output channel counts are rounded up to a multiple of this (the widest
/// register).
pub const STEM_CHANNEL_PAD: usize = 16;
const _: () = assert!(STEM_CHANNEL_PAD == wblock::<f32>());

/// Largest input channel count the kernel takes (beyond it the implicit GEMM wins).
pub const STEM_MAX_IC: usize = 4;

/// Weights packed for [`conv_stem_f32`].
#[derive(Clone, Debug)]
pub struct StemWeights {
    /// Window geometry (no dilation).
    pub geom: ConvGeom,
    /// Input channels.
    pub ic: usize,
    /// Output channels.
    pub oc: usize,
    /// `oc` rounded up to [`STEM_CHANNEL_PAD`].
    pub ocp: usize,
    /// Block-major, `[ocp / 16][kh][kw][ic][16]` ([`STEM_CHANNEL_PAD`] = 16; the
    /// depthwise kernels' packing, `pack_block_major` in [`crate::layout`]).
    pub w: Vec<f32>,
}

impl StemWeights {
    /// Whether the kernel handles this convolution: dense (one group), undilated, at
    /// most [`STEM_MAX_IC`] input channels.
    pub fn applicable(geom: &ConvGeom, ic: usize, groups: usize) -> bool {
        groups == 1 && geom.dh == 1 && geom.dw == 1 && (1..=STEM_MAX_IC).contains(&ic)
    }

    /// Whether the kernel is the faster choice over the implicit GEMM on `isa` (for f16
    /// plans, their path's ISA): applicable, and a reduction (`kh * kw * ic`) of at
    /// most 64, or 27 on AVX2. Measured (`benches/stem.rs`, 256 x 256 input): on
    /// AVX-512 (Sapphire Rapids), 3x3 s2 stems 1.3-1.8x faster than the implicit GEMM
    /// at 1 or 3 input channels, the 7x7 s2 stem 1.25x faster over 1 channel (K = 49)
    /// but 0.73x over 3 (K = 147, where the GEMM's row-merged taps win). On AVX2 (Zen 3,
    /// best of 100-400 calls) the 3x3 stems are 1.4-2.8x faster (1 -> 24: 246 against
    /// 488 us; 1 -> 16: 146 against 412; 3 -> 24: 455 against 634), but the 7x7 over
    /// 1 channel is slower: 2.39 ms against 1.78 (its 16 accumulators leave no register
    /// for the weights).
    pub fn preferred(geom: &ConvGeom, ic: usize, groups: usize, isa: Isa) -> bool {
        let max_k = if isa == Isa::Avx2 { 27 } else { 64 };
        StemWeights::applicable(geom, ic, groups) && geom.kh * geom.kw * ic <= max_k
    }

    /// Packs PyTorch OIHW weights (`[oc][ic][kh][kw]`).
    pub fn from_oihw(w: &[f32], oc: usize, ic: usize, geom: ConvGeom) -> StemWeights {
        assert!(
            StemWeights::applicable(&geom, ic, 1),
            "stem conv: unsupported shape"
        );
        let (kh, kw) = (geom.kh, geom.kw);
        assert_eq!(w.len(), oc * ic * kh * kw, "stem conv: weight length");
        // Tap `(y * kw + x) * ic + i` of output channel `o`.
        let (ocp, packed) = pack_block_major(oc, kh * kw * ic, 0.0, |o, t| {
            let (yx, i) = (t / ic, t % ic);
            w[((o * ic + i) * kh + yx / kw) * kw + yx % kw]
        });
        StemWeights {
            geom,
            ic,
            oc,
            ocp,
            w: packed,
        }
    }
}

/// Computes output pixels `pixels` (flattened over `n * oh * ow`) of
/// `out = epilogue(conv(input, w))`; `out` (and the residual) start at the range's
/// first pixel, as for [`crate::conv_igemm_f32::conv2d_igemm_f32`].
pub fn conv_stem_f32(
    isa: Isa,
    input: &[f32],
    in_view: Nhwc,
    w: &StemWeights,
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
        (in_view.n, oh, ow, w.oc),
        "stem conv: output view"
    );
    assert_eq!(in_view.c, w.ic, "stem conv: input channels");
    assert!(pixels.end <= out_view.pixels() && out_view.stride >= out_view.c);
    in_view.check(input.len(), "stem conv input");
    let npix = pixels.len();
    if npix == 0 || w.oc == 0 {
        return;
    }
    assert!(
        out.len() >= (npix - 1) * out_view.stride + out_view.c,
        "stem conv output too short"
    );
    if let Some(b) = ep.bias {
        assert!(b.len() >= w.oc, "stem conv: bias length");
    }
    if let Some((r, rs)) = ep.residual {
        assert!(
            rs >= w.oc && r.len() >= (npix - 1) * rs + w.oc,
            "stem conv: residual"
        );
    }
    let ctx = Ctx {
        x: input.as_ptr(),
        rows: Rows::Image,
        iv: in_view,
        w: w.w.as_ptr(),
        ic: w.ic,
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
    // SAFETY: every pointer in `ctx` was checked above against the views, the pixel
    // range and the packed weight length; `isa` is supported (plan time).
    unsafe { stem_entry(isa, &ctx, pixels) }
}

/// Where a kernel body reads input row `iy` of image `b` (pixels at `Ctx::iv.stride`).
#[derive(Clone, Copy)]
pub(crate) enum Rows {
    /// In the image itself: row `(b * h + iy) * w` of `Ctx::x`.
    Image,
    /// In a buffer holding the `kh` rows from `iy0` of one output row's window:
    /// `iy` at `Ctx::x + (iy - iy0) * w * stride`, for one image and output row only
    /// (the f16 kernel's widened rows, [`crate::conv_stem_f16`]).
    Window { iy0: isize },
}

/// Everything a kernel body needs, checked by [`conv_stem_f32`] (or
/// [`crate::conv_stem_f16`]): the input is f32 (the f16 kernel widens it into
/// `x` first, [`Rows::Window`]), residual and output are `E`.
pub(crate) struct Ctx<E> {
    pub x: *const f32,
    pub rows: Rows,
    pub iv: Nhwc,
    pub w: *const f32,
    pub ic: usize,
    pub oc: usize,
    pub g: ConvGeom,
    pub oh: usize,
    pub ow: usize,
    pub bias: *const f32,
    pub res: *const E,
    pub res_stride: usize,
    pub act: crate::Activation,
    pub out: *mut E,
    pub os: usize,
    pub p0: usize,
}

/// Runs the kernel body for `isa` (instantiated inside a `target_feature` function).
///
/// Register tiles (channel registers x pixels), measured on the ShuffleNetV2 stem
/// (24 channels, 256 x 256 input; best of 400 calls, builds alternated, Zen 4):
/// - AVX-512 tiles in 16-lane registers, two by 8 pixels, except where a 16-lane tail
///   would be at least half padding and three 8-lane registers cover every channel
///   (1-8 or 17-24 output channels): there three 8-lane registers by 6 pixels (4 over
///   one input channel), so no FMA works on padding. 3 -> 24: 564 -> 366 us;
///   1 -> 24: 312 -> 176 us. (Three by 8 pixels spills.)
/// - AVX2 (16 registers), measured on Zen 3 (EPYC Milan) the same way: the 24
///   channels of a one-channel stem as three 8-lane registers by 3 pixels (1 -> 24:
///   186-204 us, against 244-258 by 4, 260 by 5 and 295 for two by 8, with an
///   epilogue that chose the activation per register and pixel; with [`finish`]
///   choosing it once a tile, 155-165 us by 3 and still about 200 by 4). Otherwise
///   two registers by 4 pixels for at most 16 channels over more than one input
///   (3 -> 16: 258 us, 326 by 6, 412 by 8), by 6 for the other 3x3 stems (1 -> 16:
///   137-146 us, against 157 by 5, 169 by 4 and 188 by 8; 3 -> 24: 455 us, 465 for
///   three by 4, 570 for two by 8) and by 8 for larger kernels (1 -> 64 7x7: 2.37 ms,
///   2.78 by 6; the implicit GEMM, 1.78 ms, is preferred for it on AVX2, see
///   [`StemWeights::preferred`]).
///
/// # Safety
/// `isa` is supported by this CPU; every access `ctx` and `pixels` imply is in bounds
/// (as `conv_stem_f32` / `conv_stem_f16` check); with [`Rows::Window`], `pixels`
/// lie in the one output row the window holds.
pub(crate) unsafe fn stem_entry<E: TileElem>(isa: Isa, ctx: &Ctx<E>, pixels: Range<usize>) {
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f,avx512bw,avx512dq,avx512vl,avx2,fma,f16c")]
    unsafe fn avx512<E: TileElem>(ctx: &Ctx<E>, pixels: Range<usize>) {
        // SAFETY: forwarded contract.
        unsafe {
            if ctx.oc <= 3 * 8 && (1..=8).contains(&(ctx.oc % 16)) {
                if ctx.ic == 1 {
                    run::<crate::simd::V256, E, 3, 4>(ctx, pixels)
                } else {
                    run::<crate::simd::V256, E, 3, 6>(ctx, pixels)
                }
            } else {
                run::<crate::simd::V512, E, 2, P>(ctx, pixels)
            }
        }
    }
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma,f16c")]
    unsafe fn avx2<E: TileElem>(ctx: &Ctx<E>, pixels: Range<usize>) {
        // SAFETY: forwarded contract.
        unsafe {
            // Two registers by 8 pixels puts all 16 ymm registers in accumulators:
            // kept only where it measured fastest (7x7), see above.
            if ctx.ic == 1 && (17..=24).contains(&ctx.oc) {
                run::<crate::simd::V256, E, 3, 3>(ctx, pixels)
            } else if ctx.g.kw > 3 {
                run::<crate::simd::V256, E, 2, P>(ctx, pixels)
            } else if ctx.ic > 1 && ctx.oc <= 16 {
                run::<crate::simd::V256, E, 2, 4>(ctx, pixels)
            } else {
                run::<crate::simd::V256, E, 2, 6>(ctx, pixels)
            }
        }
    }
    // SAFETY: forwarded contract; `isa` selects the features the callee enables.
    unsafe {
        match isa {
            #[cfg(target_arch = "x86_64")]
            Isa::Avx512 => avx512(ctx, pixels),
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2 => avx2(ctx, pixels),
            _ => run::<crate::simd::Portable, E, 2, P>(ctx, pixels),
        }
    }
}

/// Output pixels per register tile.
const P: usize = 8;

/// Walks the range row segment by row segment, in tiles of [`P`] pixels times up to
/// `RMAX` channel registers.
#[inline(always)]
unsafe fn run<V: Vf, E: TileElem, const RMAX: usize, const PT: usize>(
    ctx: &Ctx<E>,
    pixels: Range<usize>,
) {
    let g = ctx.g;
    let mut q = pixels.start;
    while q < pixels.end {
        let (b, rem) = (q / (ctx.oh * ctx.ow), q % (ctx.oh * ctx.ow));
        let (oy, ox0) = (rem / ctx.ow, rem % ctx.ow);
        let end = (q - ox0 + ctx.ow).min(pixels.end);
        let mut ox = ox0;
        while ox < ox0 + (end - q) {
            let left = (ox * g.sw) as isize - g.pw as isize;
            let right = ((ox + PT - 1) * g.sw + g.kw) as isize - g.pw as isize;
            let tile = ox + PT <= ox0 + (end - q) && left >= 0 && right <= ctx.iv.w as isize;
            let n = if tile { PT } else { 1 };
            let at = q + (ox - ox0);
            let mut c0 = 0;
            while c0 < ctx.oc {
                // Registers this tile needs: a multiple of W from `c0` stays inside the
                // packing (`ocp` is a multiple of 16, `c0` of W).
                let r = (ctx.oc - c0).div_ceil(V::W).min(RMAX);
                // SAFETY: pixels `ox..ox + n` of row `oy` are inside the range and the
                // output (caller); `tile` pixels read only in-image columns, the
                // single-pixel path checks each column; `r` registers from `c0` lie in
                // the packing (above).
                unsafe {
                    match (tile, r) {
                        (true, 1) => tile_block::<V, E, 1, PT>(ctx, b, oy, ox, at, c0),
                        (true, 2) => tile_block::<V, E, 2, PT>(ctx, b, oy, ox, at, c0),
                        (true, _) => tile_block::<V, E, RMAX, PT>(ctx, b, oy, ox, at, c0),
                        (false, 1) => block::<V, E, 1, false, 1, 0, 0>(ctx, b, oy, ox, at, c0),
                        (false, 2) => block::<V, E, 1, false, 2, 0, 0>(ctx, b, oy, ox, at, c0),
                        (false, _) => block::<V, E, 1, false, RMAX, 0, 0>(ctx, b, oy, ox, at, c0),
                    }
                }
                c0 += r * V::W;
            }
            ox += n;
        }
        q = end;
    }
}

/// One interior tile of `PT` pixels and `R` channel registers: the stems of the
/// target networks get their window and input channels as constants, so the tap loops
/// unroll fully.
///
/// # Safety
/// As [`block`] with `INTERIOR`.
#[inline(always)]
unsafe fn tile_block<V: Vf, E: TileElem, const R: usize, const PT: usize>(
    ctx: &Ctx<E>,
    b: usize,
    oy: usize,
    ox: usize,
    q: usize,
    c0: usize,
) {
    // SAFETY: forwarded contract; each arm's constants equal the context's shape.
    unsafe {
        match (ctx.g.kh, ctx.g.kw, ctx.ic) {
            (3, 3, 3) => block::<V, E, PT, true, R, 3, 3>(ctx, b, oy, ox, q, c0),
            (3, 3, 1) => block::<V, E, PT, true, R, 3, 1>(ctx, b, oy, ox, q, c0),
            (7, 7, 1) => block::<V, E, PT, true, R, 7, 1>(ctx, b, oy, ox, q, c0),
            _ => block::<V, E, PT, true, R, 0, 0>(ctx, b, oy, ox, q, c0),
        }
    }
}

/// Output channels `c0 .. c0 + R * W` (clipped to `oc`) of pixels `ox .. ox + N` of
/// row `oy` of image `b`; `q` is the flattened index of pixel `ox`. A non-zero `K` is
/// the (square) window and `IC` the input channels, as constants; 0 reads both from
/// `ctx`.
///
/// # Safety
/// As [`run`]: with `INTERIOR`, every tap column of the `N` pixels is inside the image;
/// without, `N == 1`. Channels `c0 .. c0 + R * W` lie in the packing (`ocp`), and
/// `c0 < oc`. A non-zero `K` and `IC` equal `ctx.g.kh == ctx.g.kw` and `ctx.ic`.
#[inline(always)]
// The FMA loop indexes the accumulators as [register][pixel] from two loop counters.
#[allow(clippy::needless_range_loop)]
unsafe fn block<
    V: Vf,
    E: TileElem,
    const N: usize,
    const INTERIOR: bool,
    const R: usize,
    const K: usize,
    const IC: usize,
>(
    ctx: &Ctx<E>,
    b: usize,
    oy: usize,
    ox: usize,
    q: usize,
    c0: usize,
) {
    let mut g = ctx.g;
    let iv = ctx.iv;
    let ic = if IC > 0 { IC } else { ctx.ic };
    if K > 0 {
        debug_assert!(g.kh == K && g.kw == K && ctx.ic == IC);
        (g.kh, g.kw) = (K, K);
    }
    let mut acc = [[unsafe { V::zero() }; N]; R];
    // Tap 0 of each register's channels in the block-major packing.
    let taps = g.kh * g.kw * ic;
    let b16 = STEM_CHANNEL_PAD;
    let wr: [*const f32; R] = std::array::from_fn(|r| {
        let c = c0 + r * V::W;
        // SAFETY: `c < ocp` (caller), so the block `c / 16` is inside the packing.
        unsafe { ctx.w.add((c / b16 * taps) * b16 + c % b16) }
    });
    // Input step between the tile's consecutive pixels.
    let step = g.sw * iv.stride;
    for ky in 0..g.kh {
        let iy = (oy * g.sh + ky) as isize - g.ph as isize;
        if iy < 0 || iy >= iv.h as isize {
            continue;
        }
        let row = match ctx.rows {
            Rows::Image => (b * iv.h + iy as usize) * iv.w,
            Rows::Window { iy0 } => (iy - iy0) as usize * iv.w,
        };
        for kx in 0..g.kw {
            // Column of the first pixel's tap (in the image when INTERIOR).
            let ix0 = (ox * g.sw + kx) as isize - g.pw as isize;
            if !INTERIOR && (ix0 < 0 || ix0 >= iv.w as isize) {
                // N == 1 off the interior: this tap is in the padding.
                continue;
            }
            // SAFETY: `(b, iy, ix0)` is inside the image; with INTERIOR so are the
            // columns `ix0 + p * sw` of the other pixels (checked by `run`).
            let xb = unsafe { ctx.x.add((row + ix0 as usize) * iv.stride) };
            let wk = (ky * g.kw + kx) * ic;
            for ci in 0..ic {
                // SAFETY: tap `wk + ci < taps` of a block inside the packing (above).
                let w: [V; R] =
                    std::array::from_fn(|r| unsafe { V::load(wr[r].add((wk + ci) * b16)) });
                for p in 0..N {
                    // SAFETY: in-image input value (above); register arithmetic.
                    unsafe {
                        let xv = V::splat(*xb.add(p * step + ci));
                        for r in 0..R {
                            acc[r][p] = xv.fma(w[r], acc[r][p]);
                        }
                    }
                }
            }
        }
    }
    // The activation is chosen once per tile, as a constant of the epilogue: chosen
    // per register and pixel, it was a jump-table branch each and kept the
    // accumulators on the stack (ShuffleNetV2's 1 -> 24 stem on AVX2, Zen 3, in the
    // model: 186-191 -> 155-165 us; MobileNetV3's 1 -> 16: 148 -> 131-133 us).
    // SAFETY: forwarded contract.
    unsafe {
        match ctx.act {
            Activation::None => finish::<V, E, N, R, 0>(ctx, &mut acc, q, c0),
            Activation::Relu => finish::<V, E, N, R, 1>(ctx, &mut acc, q, c0),
            Activation::Hardswish => finish::<V, E, N, R, 2>(ctx, &mut acc, q, c0),
            Activation::Hardsigmoid => finish::<V, E, N, R, 3>(ctx, &mut acc, q, c0),
        }
    }
}

/// Epilogue and store of a tile's accumulators (`acc[r][p]`: channels `c0 + r * W`,
/// range pixel `q + p`): bias (loaded once a register), residual, then activation
/// `Activation::ALL[A]`, masked stores for a channel tail.
///
/// # Safety
/// As [`block`].
#[inline(always)]
unsafe fn finish<V: Vf, E: TileElem, const N: usize, const R: usize, const A: usize>(
    ctx: &Ctx<E>,
    acc: &mut [[V; N]; R],
    q: usize,
    c0: usize,
) {
    const { assert!(R <= 3, "stem tiles have at most three channel registers") };
    let at = q - ctx.p0;
    // Register by register with constant indices (a loop over `r` is not unrolled and
    // leaves the accumulators on the stack); registers past `oc` are skipped.
    macro_rules! reg {
        ($r:literal) => {
            let c = c0 + $r * V::W;
            if $r < R && c < ctx.oc {
                let n = (ctx.oc - c).min(V::W);
                // SAFETY: pixels `at..at + N` of the range and channels below `oc` are
                // inside `out`, the residual and the bias (checked by the caller);
                // mask construction only.
                unsafe {
                    let m = V::mask(n);
                    if n == V::W {
                        finish_reg::<V, E, false, N, A>(ctx, &mut acc[$r], at, c, m);
                    } else {
                        finish_reg::<V, E, true, N, A>(ctx, &mut acc[$r], at, c, m);
                    }
                }
            }
        };
    }
    reg!(0);
    reg!(1);
    reg!(2);
}

/// [`finish`] for one channel register (masked to `m` when `T`).
///
/// # Safety
/// As [`finish`], for channels `c..c + W`.
#[inline(always)]
unsafe fn finish_reg<V: Vf, E: TileElem, const T: bool, const N: usize, const A: usize>(
    ctx: &Ctx<E>,
    acc: &mut [V; N],
    at: usize,
    c: usize,
    m: V::M,
) {
    // SAFETY: forwarded.
    unsafe {
        if !ctx.bias.is_null() {
            let b = lde::<V, f32, T>(ctx.bias.add(c), m);
            for v in acc.iter_mut() {
                *v = v.add(b);
            }
        }
        if !ctx.res.is_null() {
            for (p, v) in acc.iter_mut().enumerate() {
                *v = v.add(lde::<V, E, T>(
                    ctx.res.add((at + p) * ctx.res_stride + c),
                    m,
                ));
            }
        }
        for (p, v) in acc.iter().enumerate() {
            ste::<V, E, T>(
                act(*v, Activation::ALL[A]),
                ctx.out.add((at + p) * ctx.os + c),
                m,
            );
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::conv_ref::{conv2d_ref, max_rel_err, test_values};
    use crate::Activation;

    /// (h, w, ic, oc, k, stride, pad)
    type Shape = (usize, usize, usize, usize, usize, usize, usize);

    fn check(shape: Shape, n: usize, case: u32, act: Activation, bias: bool, res: bool) {
        let (h, w, ic, oc, k, s, p) = shape;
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
        let x = test_values(iv.min_len(), case, 1.0);
        let wt = test_values(oc * ic * k * k, case + 3, 0.5);
        let bias_v = test_values(oc, case + 5, 0.5);
        let res_v = test_values((total - 1) * rs + oc, case + 7, 1.0);
        let ep = Epilogue {
            bias: bias.then_some(&bias_v[..]),
            act,
            residual: res.then_some((&res_v[..], rs)),
        };
        let mut want = vec![0.25; ov.min_len()];
        conv2d_ref(&x, iv, &wt, oc, 1, geom, &ep, &mut want, ov);
        let sw = StemWeights::from_oihw(&wt, oc, ic, geom);
        let mut cuts = vec![0, total / 3, total / 3 + 1, total];
        cuts.dedup();
        for isa in Isa::supported() {
            let mut whole = vec![0.25; ov.min_len()];
            conv_stem_f32(isa, &x, iv, &sw, &ep, &mut whole, ov, 0..total);
            let e = max_rel_err(&whole, &want);
            assert!(
                e <= 1e-5,
                "{shape:?} n={n} {act:?} bias={bias} res={res} {isa}: err {e}"
            );
            // Pieces that start and end mid-row give the same bits.
            let mut got = vec![0.25; ov.min_len()];
            for c in cuts.windows(2) {
                let (lo, hi) = (c[0], c[1]);
                let ep_part = Epilogue {
                    residual: ep.residual.map(|(r, rs)| (&r[lo * rs..], rs)),
                    ..ep
                };
                conv_stem_f32(
                    isa,
                    &x,
                    iv,
                    &sw,
                    &ep_part,
                    &mut got[lo * ov.stride..],
                    ov,
                    lo..hi,
                );
            }
            assert_eq!(got, whole, "{shape:?} {isa}: pieces");
        }
    }

    #[test]
    fn stem_matches_reference() {
        // Covers every register tiling `stem_entry` picks: 8-lane registers three by 6
        // or by 4 pixels (1-8 and 17-24 channels, over 1 or more input channels), with
        // a masked tail; 16-lane registers two by 8; on AVX2, three 8-lane registers
        // by 3 (1 -> 24, 1 -> 19), two by 4 (3 -> 16, 2 -> 5), 6 (1 -> 16, 3 -> 24,
        // 3 -> 40) or 8 pixels (the 5x5 and 7x7 shapes); rows wider and narrower than
        // a tile.
        let shapes: [Shape; 15] = [
            (32, 32, 3, 16, 3, 2, 1),
            (33, 31, 3, 24, 3, 2, 1),
            (32, 32, 1, 16, 3, 2, 1),
            (29, 35, 1, 24, 3, 2, 1),
            (40, 40, 3, 64, 7, 2, 3),
            (21, 19, 1, 64, 7, 2, 3),
            (9, 9, 2, 5, 3, 1, 1),
            (12, 7, 4, 33, 5, 1, 2),
            (5, 5, 3, 17, 3, 2, 0),
            (3, 3, 1, 1, 3, 1, 1),
            (16, 16, 3, 40, 1, 2, 0),
            (20, 14, 3, 48, 3, 3, 2),
            (30, 41, 2, 20, 3, 2, 1),
            (26, 26, 1, 8, 3, 1, 1),
            (18, 50, 1, 19, 3, 2, 1),
        ];
        let acts = Activation::ALL;
        let mut case = 0u32;
        for shape in shapes {
            for (i, act) in acts.into_iter().enumerate() {
                case += 1;
                let n = 1 + (case as usize % 2);
                check(shape, n, case, act, i % 2 == 0, i % 3 == 1);
            }
        }
    }

    #[test]
    fn applicability() {
        let g = ConvGeom::square(3, 2, 1);
        assert!(StemWeights::applicable(&g, 3, 1));
        assert!(StemWeights::applicable(&g, 1, 1));
        assert!(!StemWeights::applicable(&g, 5, 1));
        assert!(!StemWeights::applicable(&g, 3, 3));
        let mut d = g;
        d.dh = 2;
        d.dw = 2;
        assert!(!StemWeights::applicable(&d, 3, 1));
        // The 7x7 over one channel (K = 49) is left to the implicit GEMM on AVX2 only.
        let g7 = ConvGeom::square(7, 2, 3);
        assert!(StemWeights::preferred(&g, 3, 1, Isa::Avx2));
        assert!(!StemWeights::preferred(&g7, 1, 1, Isa::Avx2));
        assert!(StemWeights::preferred(&g7, 1, 1, Isa::Avx512));
        assert!(!StemWeights::preferred(&g7, 3, 1, Isa::Avx512));
    }
}
