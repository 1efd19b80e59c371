//! Depthwise convolution (groups == channels), any kernel size, stride, padding and
//! dilation, with the epilogue (bias, residual, activation) fused in registers.
//!
//! Layout: NHWC views; weights packed at plan time block-major, `[cpad / B][kh * kw][B]`
//! with `B` = [`DW_CHANNEL_PAD`] (64 bytes of weights), channels zero-padded to a
//! multiple of `B`, so every weight load is a full, unmasked vector whatever the ISA,
//! and one channel block's taps sit `B` values apart: compile-time displacements from
//! one pointer, where a tap-major `[tap][cpad]` packing needs a runtime offset (a
//! register, spilled on AVX2's 16) per tap.
//!
//! Loop order: the pixel range is cut into output-row segments. Each row is split into
//! - a left and right border (taps that fall into the horizontal padding): a generic
//!   per-pixel path that checks each tap, or on stride-1 maps up to 32 wide (where
//!   borders are a large share of each row) register tiles that skip the padding
//!   columns;
//! - the interior: for 3x3 and 5x5, stride 1 and 2, no dilation, a register tile of
//!   `P` consecutive output pixels (4; 6 for stride 1 on AVX2 on maps at least 32
//!   wide; see `dw_entry`) with no bounds checks at all. Each weight vector is loaded
//!   once per tile and reused by its `P` accumulators, and with stride 1 each input
//!   vector feeds up to `k` of them.
//!   Rows cut by the vertical padding simply run fewer kernel rows.
//!
//! Whole rows of "same"-padded 3x3 and 5x5 convs whose output width is a multiple of 8
//! (most of MobileNetV3's and ShuffleNetV2's; `streams` says which) skip that split:
//! they run as 8-pixel streaming tiles, the kernel row's weights in registers and each
//! input column loaded once into one register (`stream_tile`). Only the first and last
//! tile of a row touch the padding, at places fixed at compile time.
//!
//! At each border pixel and tile position every channel block of one register width
//! (16 lanes AVX-512, 8 AVX2, 4 portable) runs in turn, so the input is read in
//! address order and each cache line is used whole (see `run`).
//!
//! A channel tail (channels not a multiple of the width) runs the same code with masked
//! input loads and output stores: no read past the view, no write to channels beyond
//! `c` of a channel-slice view. Accumulation order per output is the reference's
//! (kernel rows, then columns), with FMA.

use crate::layout::{block_major_at, pack_block_major, wblock};
use crate::simd::{act, act_n, ld, lde, ste, Vf};
use crate::ukernel_f32::TileElem;
use crate::{Activation, ConvGeom, Epilogue, Isa, Nhwc};
use std::ops::Range;

/// Output width from which stride-1 rows use the wide tile (`run`'s `PW`).
const WIDE_MAP: usize = 32;

/// Packed weight channel counts are rounded up to a multiple of this (the widest
/// register), with zero weights in the padding.
pub const DW_CHANNEL_PAD: usize = 16;
const _: () = assert!(DW_CHANNEL_PAD == wblock::<f32>());

/// Depthwise weights packed as `[cpad / DW_CHANNEL_PAD][tap][DW_CHANNEL_PAD]`, `cpad = c`
/// rounded up to [`DW_CHANNEL_PAD`]; the same packing serves every ISA.
#[derive(Clone, Debug)]
pub struct DwWeights {
    /// Window geometry.
    pub geom: ConvGeom,
    /// Channels.
    pub c: usize,
    /// Channels per tap in `data` (`c` rounded up to [`DW_CHANNEL_PAD`]).
    pub cpad: usize,
    /// `kh * kw * cpad` values; padding channels are zero.
    pub data: Vec<f32>,
}

impl DwWeights {
    /// Packs PyTorch weights `[c][1][kh][kw]`.
    pub fn from_oihw(w: &[f32], c: usize, geom: ConvGeom) -> DwWeights {
        let taps = geom.kh * geom.kw;
        assert_eq!(w.len(), c * taps);
        let (cpad, data) = pack_block_major(c, taps, 0.0, |ch, t| w[ch * taps + t]);
        DwWeights {
            geom,
            c,
            cpad,
            data,
        }
    }
}

/// Everything the inner loops need, as raw pointers (bounds are checked once, at entry).
/// Input, residual and output hold `E` values, the packed weights `W` values (f32, or
/// half for the f16 kernel, [`crate::dwconv_f16`]); bias and all arithmetic are f32.
#[derive(Clone, Copy)]
pub(crate) struct Ctx<E, W> {
    pub inp: *const E,
    pub ih: usize,
    pub iw: usize,
    pub is: usize,
    pub wts: *const W,
    pub c: usize,
    pub g: ConvGeom,
    pub oh: usize,
    pub ow: usize,
    pub bias: *const f32,
    pub has_bias: bool,
    pub res: *const E,
    pub rs: usize,
    pub has_res: bool,
    pub act: Activation,
    pub out: *mut E,
    pub os: usize,
}

/// Computes output pixels `pixels` of `out = epilogue(depthwise_conv(input, w))`; `out`
/// (and the residual) start at the first pixel of the range.
#[allow(clippy::too_many_arguments)]
pub fn dwconv_f32(
    isa: Isa,
    input: &[f32],
    in_view: Nhwc,
    w: &DwWeights,
    ep: &Epilogue,
    out: &mut [f32],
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
    assert_eq!(w.data.len(), g.kh * g.kw * w.cpad);
    assert!(w.cpad >= w.c && w.cpad.is_multiple_of(DW_CHANNEL_PAD));
    in_view.check(input.len(), "dwconv input");
    assert!(out_view.stride >= w.c, "dwconv output stride < channels");
    assert!(pixels.end <= out_view.pixels());
    if pixels.is_empty() || w.c == 0 {
        return;
    }
    let np = pixels.len();
    assert!(
        out.len() >= (np - 1) * out_view.stride + w.c,
        "dwconv output too short"
    );
    if let Some(b) = ep.bias {
        assert!(b.len() >= w.c, "dwconv bias too short");
    }
    if let Some((r, rs)) = ep.residual {
        assert!(
            rs >= w.c && r.len() >= (np - 1) * rs + w.c,
            "dwconv residual too short"
        );
    }
    let ctx = Ctx {
        inp: input.as_ptr(),
        ih: in_view.h,
        iw: in_view.w,
        is: in_view.stride,
        wts: w.data.as_ptr(),
        c: w.c,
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
    // SAFETY: the asserts above bound every access the kernels make (see `Ctx`).
    unsafe { dw_entry(isa, &ctx, pixels) }
}

/// Runs the kernel for `isa` (instantiated per ISA inside a `target_feature` function,
/// so the generic body compiles for it).
///
/// # Safety
/// `isa` is supported by this CPU; every access `ctx` and `pixels` imply is in bounds
/// (as `dwconv_f32` / `dwconv_f16` check).
pub(crate) unsafe fn dw_entry<E: TileElem, W: TileElem>(
    isa: Isa,
    ctx: &Ctx<E, W>,
    pixels: Range<usize>,
) {
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f,avx512bw,avx512dq,avx512vl,avx2,fma,f16c")]
    unsafe fn avx512<E: TileElem, W: TileElem>(ctx: &Ctx<E, W>, pixels: Range<usize>) {
        // SAFETY: forwarded contract.
        unsafe { run::<crate::simd::V512, E, W, 4, 4>(ctx, pixels) }
    }
    // AVX2, stride 1 on maps at least `WIDE_MAP` wide: 6-pixel tiles. A 4-pixel tile
    // keeps 4 accumulators, each a chain of dependent FMAs, fewer than Zen 3's FMA
    // latency x throughput (8); 6 pixels keep 6 and still fit the 16 registers with
    // their 8 (3x3) or 10 (5x5) input columns and one weight (8 pixels spill and
    // measured no better). Best of 300 calls, builds alternated 5 times (Zen 3):
    // 128 x 128 x 16 3x3 113-117 -> 100-110 us, 64 x 64 x 72 3x3 104-106 -> 100-102
    // us, 32 x 32 x 120 5x5 106-108 -> 99-100 us; the 14 network shapes 959-969 ->
    // 925-950 us. On 16- and 8-wide maps 6 pixels leave a remainder in every row and
    // measured 2-8% slower, so those keep 4.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma,f16c")]
    unsafe fn avx2<E: TileElem, W: TileElem>(ctx: &Ctx<E, W>, pixels: Range<usize>) {
        // SAFETY: forwarded contract.
        unsafe { run::<crate::simd::V256, E, W, 4, 6>(ctx, pixels) }
    }
    // SAFETY: forwarded contract; `isa` selects the features the callee enables.
    unsafe {
        match isa {
            #[cfg(target_arch = "x86_64")]
            Isa::Avx512 => avx512(ctx, pixels),
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2 => avx2(ctx, pixels),
            _ => run::<crate::simd::Portable, E, W, 4, 4>(ctx, pixels),
        }
    }
}

/// Runs `$body` for every channel block of segment `$s`: the full blocks with
/// `$t = false` and an unmasked `$m`, then the tail (if any) with `$t = true` and a mask
/// of its lanes. `$bv` is the block's bias vector. (A macro: the body is instantiated
/// for both values of the const `T`.)
macro_rules! each_block {
    ($V:ty, $ctx:expr, $s:expr, |$sb:ident, $m:ident, $bv:ident, $t:ident| $body:expr) => {{
        let full = $ctx.c / <$V>::W * <$V>::W;
        let mut c0 = 0;
        while c0 < full {
            const $t: bool = false;
            let $m = <$V>::mask(0);
            let $sb = Seg { c0, ..$s };
            let $bv = bias::<$V, E, W, $t>($ctx, c0, $m);
            $body;
            c0 += <$V>::W;
        }
        if full < $ctx.c {
            const $t: bool = true;
            let $m = <$V>::mask($ctx.c - full);
            let $sb = Seg { c0: full, ..$s };
            let $bv = bias::<$V, E, W, $t>($ctx, full, $m);
            $body;
        }
    }};
}

/// Walks the pixel range row segment by row segment; each segment runs all its channel
/// blocks at each register-tile position ([`row`]).
///
/// Channels are the inner loop: consecutive channel blocks read consecutive 32- or
/// 64-byte pieces of the same input pixels, so every input cache line fetched is used
/// whole while it is in L1, and the input streams through the caches once, in order.
/// (A channel-block-outer order sweeps the image once per block, touching a fraction of
/// each line each time: on a 512 KiB-L2 Zen 3 it ran up to 1.6x slower, 1.25x over
/// the networks' 14 depthwise shapes.) The weights of
/// all blocks (`taps * c` values: 24 KiB for 3x3 over 672 channels) are re-read per
/// tile from L1 or L2, as a block-outer order re-reads them per tile from L1.
///
/// Interior tiles are `P` pixels wide, or `PW` for stride 1 on maps at least
/// [`WIDE_MAP`] wide.
#[inline(always)]
pub(crate) unsafe fn run<V: Vf, E: TileElem, W: TileElem, const P: usize, const PW: usize>(
    ctx: &Ctx<E, W>,
    pixels: Range<usize>,
) {
    let g = ctx.g;
    let square = g.kh == g.kw && g.sh == g.sw && g.dh == 1 && g.dw == 1;
    let wide = ctx.ow >= WIDE_MAP;
    let kind = if square { (g.kh, g.sh) } else { (0, 0) };
    let mut q = pixels.start;
    // Divide once: a 64-bit division per row segment costs as much as a small row.
    let rem = q % (ctx.oh * ctx.ow);
    let (mut img, mut oy, mut ox0) = (q / (ctx.oh * ctx.ow), rem / ctx.ow, rem % ctx.ow);
    while q < pixels.end {
        let ox1 = ctx.ow.min(ox0 + (pixels.end - q));
        let s = Seg {
            img,
            oy,
            ox0,
            ox1,
            i0: q - pixels.start,
            c0: 0,
        };
        match kind {
            (3, 1) if wide => row::<V, E, W, 3, 1, PW>(ctx, s),
            (3, 1) => row::<V, E, W, 3, 1, P>(ctx, s),
            (3, 2) => row::<V, E, W, 3, 2, P>(ctx, s),
            (5, 1) if wide => row::<V, E, W, 5, 1, PW>(ctx, s),
            (5, 1) => row::<V, E, W, 5, 1, P>(ctx, s),
            (5, 2) => row::<V, E, W, 5, 2, P>(ctx, s),
            _ => {
                for ox in ox0..ox1 {
                    each_block!(V, ctx, s, |s, m, bv, T| pixel::<V, E, W, T>(
                        ctx, s, ox, m, bv
                    ));
                }
            }
        }
        q += ox1 - ox0;
        (ox0, oy) = (0, oy + 1);
        if oy == ctx.oh {
            (oy, img) = (0, img + 1);
        }
    }
}

/// Output pixels `ox0..ox1` of row `oy` of image `img`, channels `c0..c0 + W`; `i0` is
/// the output index (from the start of the caller's range) of pixel `ox0`.
#[derive(Clone, Copy)]
struct Seg {
    img: usize,
    oy: usize,
    ox0: usize,
    ox1: usize,
    i0: usize,
    c0: usize,
}

/// One segment of a `K x K`, stride `S`, dilation 1 convolution: borders through
/// [`edge`], the interior through `P`-pixel tiles, all channel blocks at each position.
#[inline(always)]
unsafe fn row<V: Vf, E: TileElem, W: TileElem, const K: usize, const S: usize, const P: usize>(
    ctx: &Ctx<E, W>,
    s: Seg,
) {
    // Kernel rows inside the image.
    let iy0 = (s.oy * S) as isize - ctx.g.ph as isize;
    let ky0 = (-iy0).clamp(0, K as isize) as usize;
    let ky1 = (ctx.ih as isize - iy0).clamp(ky0 as isize, K as isize) as usize;
    let r = Rows { iy0, ky0, ky1 };
    // Output columns whose window lies inside the image horizontally.
    let xi0 = ctx.g.pw.div_ceil(S);
    let xi1 = if ctx.iw + ctx.g.pw >= K {
        (ctx.iw + ctx.g.pw - K) / S + 1
    } else {
        0
    };
    let a = xi0.clamp(s.ox0, s.ox1);
    let b = xi1.clamp(a, s.ox1);
    debug_assert!((2..=8).contains(&P));
    if streams(ctx, s, K, S) {
        stream_row::<V, E, W, K, S>(ctx, s, r);
        return;
    }
    macro_rules! tiles {
        ($p:expr, $clip:literal, $ox:expr) => {
            each_block!(
                V,
                ctx,
                s,
                |s, m, bv, T| tile::<V, E, W, K, S, $p, T, $clip>(ctx, s, r, $ox, m, bv)
            )
        };
    }
    // On small stride-1 maps the borders are a large share of the row (4 of 8 pixels
    // for 5x5 at 8 x 8) and the per-pixel border path does one FMA per two loads:
    // there the borders run as tiles that skip the padding columns. Measured, best of
    // 5 x 300 calls on AVX2: 8 x 8 x 960 5x5 80 -> 64 us, 16 x 16 x 672 3x3 88 -> 81
    // us; on larger maps and with stride 2 the tiles' column checks cost more than the
    // border pixels (64 x 64 x 72 5x5 s2: 79 -> 85 us), so those keep the pixel path.
    let clip = S == 1 && ctx.ow <= 32;
    let mut ox = s.ox0;
    while clip && ox < a && ox + P <= s.ox1 {
        tiles!(P, true, ox);
        ox += P;
    }
    while ox < a {
        each_block!(V, ctx, s, |s, m, bv, T| edge::<V, E, W, K, S, T>(
            ctx, s, r, ox, m, bv
        ));
        ox += 1;
    }
    // Interior: no checks at all.
    while ox + P <= b {
        tiles!(P, false, ox);
        ox += P;
    }
    if clip {
        // The interior's remainder and the right border in halving clipped tiles.
        while ox + P <= s.ox1 {
            tiles!(P, true, ox);
            ox += P;
        }
        if P > 4 && ox + 4 <= s.ox1 {
            tiles!(4, true, ox);
            ox += 4;
        }
        if ox + 2 <= s.ox1 {
            tiles!(2, true, ox);
            ox += 2;
        }
        if ox < s.ox1 {
            tiles!(1, true, ox);
        }
        return;
    }
    // The rest of the interior in halving tiles (a 16-wide row has 14 interior
    // pixels: 8 + 4 + 2), then the right border pixel by pixel.
    if P > 4 && ox + 4 <= b {
        tiles!(4, false, ox);
        ox += 4;
    }
    if ox + 2 <= b {
        tiles!(2, false, ox);
        ox += 2;
    }
    if ox < b {
        tiles!(1, false, ox);
        ox += 1;
    }
    for ox in ox..s.ox1 {
        each_block!(V, ctx, s, |s, m, bv, T| edge::<V, E, W, K, S, T>(
            ctx, s, r, ox, m, bv
        ));
    }
}

/// Pixels of a streaming tile ([`stream_tile`]); it reads `S * (SP - 1) + K <= 19`
/// input columns a kernel row.
const SP: usize = 8;

/// Whether segment `s` of a `K x K`, stride-`stride` conv runs as [`stream_row`]: a
/// whole output row, "same" padding (`K / 2` each side, so the input is `stride`
/// times as wide as the output), a width that is a multiple of [`SP`], and a shape
/// where streaming measured faster than the 4- and 6-pixel tiles. Best of 1000 calls,
/// three runs alternated (AVX2, Zen 3):
/// - 3x3 stride 1, every width: 16 x 16 x 672 82-84 -> 63 us, 16 x 16 x 480 60-61 ->
///   42-44, 64 x 64 x 72 126-127 -> 114-116, 128 x 128 x 16 108-109 -> 92-94, 8 x 8 x
///   232 7.4 -> 4.8-6.4;
/// - 5x5 stride 1 below [`WIDE_MAP`]: 8 x 8 x 960 68 -> 34, 16 x 16 x 120 30 -> 22,
///   24 x 24 x 64 35-36 -> 31; but 32 x 32 x 120 105-109 -> 104-120 and 64 x 64 x 24
///   80-81 -> 96-97, where the 6-pixel tile loads fewer columns a pixel;
/// - stride 2 up to [`WIDE_MAP`] outputs wide (input sizes): 16 x 16 x 672 5x5 60-65
///   -> 43-45, 32 x 32 x 240 3x3 42-47 -> 34, 64 x 64 x 72 5x5 98-104 -> 85-89, 16 x
///   16 x 232 3x3 9.5-10.2 -> 6.3-6.8, 64 x 64 x 58 3x3 even; 128 x 128 x 64 3x3
///   (64 wide) 180-188 -> 185-194.
#[inline(always)]
fn streams<E, W>(ctx: &Ctx<E, W>, s: Seg, k: usize, stride: usize) -> bool {
    let shape = match (k, stride) {
        (3, 1) => true,
        (_, 1) => ctx.ow < WIDE_MAP,
        _ => ctx.ow <= WIDE_MAP,
    };
    shape
        && s.ox0 == 0
        && s.ox1 == ctx.ow
        && ctx.g.pw == k / 2
        && ctx.iw == stride * ctx.ow
        && ctx.ow.is_multiple_of(SP)
}

/// A whole output row in [`SP`]-pixel tiles, all channel blocks at each tile; only
/// the first and last tiles touch the horizontal padding, and where they do is a
/// constant of the tile.
#[inline(always)]
unsafe fn stream_row<V: Vf, E: TileElem, W: TileElem, const K: usize, const S: usize>(
    ctx: &Ctx<E, W>,
    s: Seg,
    r: Rows,
) {
    macro_rules! tiles {
        ($l:literal, $r:literal, $ox:expr) => {
            each_block!(V, ctx, s, |s, m, bv, T| stream_tile::<
                V,
                E,
                W,
                K,
                S,
                $l,
                $r,
                T,
            >(ctx, s, r, $ox, m, bv))
        };
    }
    let ow = ctx.ow;
    if ow == SP {
        tiles!(true, true, 0);
        return;
    }
    tiles!(true, false, 0);
    let mut ox = SP;
    while ox + SP < ow {
        tiles!(false, false, ox);
        ox += SP;
    }
    tiles!(false, true, ox);
}

/// [`SP`] output pixels `ox..ox + SP` of a "same"-padded row, one channel block.
/// The kernel row's `K` weights stay in registers while its `S * (SP - 1) + K` input
/// columns stream through one register each, every column feeding the accumulators
/// it touches (up to `K` with stride 1, `ceil(K / 2)` with stride 2): `SP`
/// independent accumulators, where the 4-pixel tile keeps 4 (fewer than FMA latency
/// x throughput). `L` / `R`: the tile starts / ends at the row's edge, so its first
/// `K / 2` columns / those from `S * SP + K / 2` on are padding (skipped, as in the
/// reference). Each output's taps are accumulated in the reference's order (kernel
/// rows, then columns).
#[inline(always)]
unsafe fn stream_tile<
    V: Vf,
    E: TileElem,
    W: TileElem,
    const K: usize,
    const S: usize,
    const L: bool,
    const R: bool,
    const T: bool,
>(
    ctx: &Ctx<E, W>,
    s: Seg,
    r: Rows,
    ox: usize,
    m: V::M,
    bv: V,
) {
    let pad = K / 2;
    let is = ctx.is;
    let row_elems = (ctx.iw * is) as isize;
    let base = tile_base(ctx, s, r, (ox * S) as isize - pad as isize);
    let mut acc = [V::zero(); SP];
    for ky in 0..K {
        if ky < r.ky0 || ky >= r.ky1 {
            continue;
        }
        let wp = wblk(ctx, s.c0).add(ky * K * wblock::<W>());
        let mut w = [V::zero(); K];
        for (kx, wv) in w.iter_mut().enumerate() {
            *wv = lde::<V, W, false>(wp.add(kx * wblock::<W>()), m);
        }
        let rowp = base.wrapping_offset(ky as isize * row_elems);
        // Unrolled by hand: LLVM left some instances of this loop rolled, with the
        // accumulators on the stack (half the speed).
        macro_rules! column {
            ($($n:literal)*) => {$(
                let n: usize = $n;
                if n < S * (SP - 1) + K && !((L && n < pad) || (R && n >= S * SP + pad)) {
                    let x = lde::<V, E, T>(rowp.wrapping_add(n * is), m);
                    for (kx, wv) in w.iter().enumerate() {
                        if n >= kx && (n - kx) % S == 0 && (n - kx) / S < SP {
                            let j = (n - kx) / S;
                            acc[j] = x.fma(*wv, acc[j]);
                        }
                    }
                }
            )*};
        }
        column!(0 1 2 3 4 5 6 7 8 9 10 11 12 13 14 15 16 17 18);
    }
    finish_tile::<V, E, W, T, _>(ctx, acc, s, ox, m, bv);
}

/// The kernel rows `ky0..ky1` of an output row that fall inside the image; input row
/// `iy0 + ky` for kernel row `ky`.
#[derive(Clone, Copy)]
struct Rows {
    iy0: isize,
    ky0: usize,
    ky1: usize,
}

/// Tap 0 of channel `c0`'s weights (tap `t` is `t * wblock::<W>()` values further).
#[inline(always)]
unsafe fn wblk<E, W>(ctx: &Ctx<E, W>, c0: usize) -> *const W {
    ctx.wts.add(block_major_at::<W>(c0, ctx.g.kh * ctx.g.kw))
}

#[inline(always)]
unsafe fn bias<V: Vf, E: TileElem, W: TileElem, const T: bool>(
    ctx: &Ctx<E, W>,
    c0: usize,
    m: V::M,
) -> V {
    if ctx.has_bias {
        ld::<V, T>(ctx.bias.add(c0), m)
    } else {
        V::zero()
    }
}

/// Bias, residual, activation and the store of one output vector.
#[inline(always)]
unsafe fn finish<V: Vf, E: TileElem, W: TileElem, const T: bool>(
    ctx: &Ctx<E, W>,
    acc: V,
    bv: V,
    i: usize,
    c0: usize,
    m: V::M,
) {
    let mut v = acc;
    if ctx.has_bias {
        v = v.add(bv);
    }
    if ctx.has_res {
        v = v.add(lde::<V, E, T>(ctx.res.add(i * ctx.rs + c0), m));
    }
    ste::<V, E, T>(act(v, ctx.act), ctx.out.add(i * ctx.os + c0), m);
}

/// Bias, residual, activation and the stores of a tile's `N` consecutive output
/// pixels from `ox`, one channel block.
#[inline(always)]
unsafe fn finish_tile<V: Vf, E: TileElem, W: TileElem, const T: bool, const N: usize>(
    ctx: &Ctx<E, W>,
    mut acc: [V; N],
    s: Seg,
    ox: usize,
    m: V::M,
    bv: V,
) {
    let i = s.i0 + ox - s.ox0;
    if ctx.has_bias {
        for a in acc.iter_mut() {
            *a = a.add(bv);
        }
    }
    if ctx.has_res {
        for (j, a) in acc.iter_mut().enumerate() {
            *a = a.add(lde::<V, E, T>(ctx.res.add((i + j) * ctx.rs + s.c0), m));
        }
    }
    act_n(&mut acc, ctx.act);
    for (j, a) in acc.iter().enumerate() {
        ste::<V, E, T>(*a, ctx.out.add((i + j) * ctx.os + s.c0), m);
    }
}

/// A border pixel of a `K x K`, stride `S` row: the taps inside the image, kernel
/// loops unrolled.
#[inline(always)]
unsafe fn edge<V: Vf, E: TileElem, W: TileElem, const K: usize, const S: usize, const T: bool>(
    ctx: &Ctx<E, W>,
    s: Seg,
    r: Rows,
    ox: usize,
    m: V::M,
    bv: V,
) {
    let is = ctx.is;
    let ix0 = (ox * S) as isize - ctx.g.pw as isize;
    let kx0 = (-ix0).clamp(0, K as isize) as usize;
    let kx1 = (ctx.iw as isize - ix0).clamp(kx0 as isize, K as isize) as usize;
    let mut acc = V::zero();
    for ky in r.ky0..r.ky1 {
        let iy = (r.iy0 + ky as isize) as usize;
        let wp = wblk(ctx, s.c0).add(ky * K * wblock::<W>());
        let rowp = ctx.inp.add((s.img * ctx.ih + iy) * ctx.iw * is + s.c0);
        for kx in 0..K {
            if kx >= kx0 && kx < kx1 {
                let x = lde::<V, E, T>(rowp.add((ix0 + kx as isize) as usize * is), m);
                acc = x.fma(lde::<V, W, false>(wp.add(kx * wblock::<W>()), m), acc);
            }
        }
    }
    finish::<V, E, W, T>(ctx, acc, bv, s.i0 + ox - s.ox0, s.c0, m);
}

/// Input pixel (`r.iy0`, `ix`) of a tile at channel block `s.c0`, which may lie above
/// the image or left of it (the caller reads only the taps inside). Opaque to the
/// optimiser, so the column addresses stay `base + row offset + column offset` instead
/// of being hoisted out of the channel-block loop as one precomputed address per
/// column and row (18 for 3x3), spilled on AVX2 and reloaded before each load.
#[inline(always)]
fn tile_base<E: TileElem, W: TileElem>(ctx: &Ctx<E, W>, s: Seg, r: Rows, ix: isize) -> *const E {
    let row_elems = (ctx.iw * ctx.is) as isize;
    let base = ctx
        .inp
        .wrapping_offset(((s.img * ctx.ih) as isize + r.iy0) * row_elems + ix * ctx.is as isize)
        .wrapping_add(s.c0);
    std::hint::black_box(base)
}

/// Input columns a tile reads in one kernel row, at most: `(P - 1) * S + K` for
/// `P <= 8`, `S <= 2`, `K <= 5`.
const MAX_COLS: usize = 19;

/// `P` interior output pixels `ox..ox + P` of one channel block: no bounds checks.
#[inline(always)]
unsafe fn tile<
    V: Vf,
    E: TileElem,
    W: TileElem,
    const K: usize,
    const S: usize,
    const P: usize,
    const T: bool,
    const CLIP: bool,
>(
    ctx: &Ctx<E, W>,
    s: Seg,
    r: Rows,
    ox: usize,
    m: V::M,
    bv: V,
) {
    let is = ctx.is;
    let ix = (ox * S) as isize - ctx.g.pw as isize;
    // With CLIP, only columns lo..hi lie inside the image: the others are the
    // horizontal padding, skipped (their taps are not computed, as in the reference).
    let (lo, hi) = if CLIP {
        let lo = (-ix).max(0) as usize;
        (lo, (ctx.iw as isize - ix).max(lo as isize) as usize)
    } else {
        (0, usize::MAX)
    };
    let mut acc = [V::zero(); P];
    let row_elems = (ctx.iw * is) as isize;
    // Only rows ky0..ky1 and columns lo..hi are read.
    let base = tile_base(ctx, s, r, ix);
    for ky in 0..K {
        if ky < r.ky0 || ky >= r.ky1 {
            continue;
        }
        // The row's input columns, each loaded once (with stride 1 a column feeds up
        // to K accumulators).
        let mut xs = [V::zero(); MAX_COLS];
        let rowp = base.wrapping_offset(ky as isize * row_elems);
        for (n, x) in xs.iter_mut().take((P - 1) * S + K).enumerate() {
            if !CLIP || (n >= lo && n < hi) {
                *x = lde::<V, E, T>(rowp.wrapping_add(n * is), m);
            }
        }
        let wp = wblk(ctx, s.c0).add(ky * K * wblock::<W>());
        for kx in 0..K {
            let wv = lde::<V, W, false>(wp.add(kx * wblock::<W>()), m);
            for (j, a) in acc.iter_mut().enumerate() {
                let n = j * S + kx;
                if !CLIP || (n >= lo && n < hi) {
                    *a = xs[n].fma(wv, *a);
                }
            }
        }
    }
    finish_tile::<V, E, W, T, _>(ctx, acc, s, ox, m, bv);
}

/// One output pixel of one channel block, any geometry, each tap checked.
#[inline(always)]
unsafe fn pixel<V: Vf, E: TileElem, W: TileElem, const T: bool>(
    ctx: &Ctx<E, W>,
    s: Seg,
    ox: usize,
    m: V::M,
    bv: V,
) {
    let (img, oy, c0) = (s.img, s.oy, s.c0);
    let g = ctx.g;
    let mut acc = V::zero();
    for ky in 0..g.kh {
        let iy = (oy * g.sh + ky * g.dh) as isize - g.ph as isize;
        if iy < 0 || iy as usize >= ctx.ih {
            continue;
        }
        for kx in 0..g.kw {
            let ix = (ox * g.sw + kx * g.dw) as isize - g.pw as isize;
            if ix < 0 || ix as usize >= ctx.iw {
                continue;
            }
            let at = ((img * ctx.ih + iy as usize) * ctx.iw + ix as usize) * ctx.is + c0;
            let x = lde::<V, E, T>(ctx.inp.add(at), m);
            let wv = lde::<V, W, false>(wblk(ctx, c0).add((ky * g.kw + kx) * wblock::<W>()), m);
            acc = x.fma(wv, acc);
        }
    }
    finish::<V, E, W, T>(ctx, acc, bv, s.i0 + ox - s.ox0, c0, m);
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::conv_ref::{conv2d_ref, max_rel_err, test_values};

    const ACTS: [Activation; 4] = Activation::ALL;
    /// Sentinel in the gaps of strided outputs and past their end: must survive.
    const GUARD: f32 = 7.5;
    const TAIL: usize = 40;

    struct Case {
        n: usize,
        h: usize,
        w: usize,
        c: usize,
        geom: ConvGeom,
        in_extra: usize,
        out_extra: usize,
        act: Activation,
        bias: bool,
        residual: bool,
        splits: usize,
    }

    /// Runs one case on every supported path and compares with `conv2d_ref`.
    fn check(k: &Case, seed: u32) {
        let Some((oh, ow)) = k.geom.output_size(k.h, k.w) else {
            return;
        };
        let c = k.c;
        let iv = Nhwc {
            n: k.n,
            h: k.h,
            w: k.w,
            c,
            stride: c + k.in_extra,
        };
        let ov = Nhwc {
            n: k.n,
            h: oh,
            w: ow,
            c,
            stride: c + k.out_extra,
        };
        let rs = c + (k.out_extra + 1) % 3;
        let x = test_values(iv.min_len(), seed, 1.0);
        let wt = test_values(c * k.geom.kh * k.geom.kw, seed + 5, 1.0);
        let bias = test_values(c, seed + 6, 1.0);
        let res = test_values(ov.pixels() * rs, seed + 7, 2.0);
        let ep = Epilogue {
            bias: k.bias.then_some(&bias[..]),
            act: k.act,
            residual: k.residual.then_some((&res[..], rs)),
        };
        let mut want = vec![GUARD; ov.min_len() + TAIL];
        conv2d_ref(&x, iv, &wt, c, c, k.geom, &ep, &mut want, ov);
        let dw = DwWeights::from_oihw(&wt, c, k.geom);
        let np = ov.pixels();
        for isa in Isa::supported() {
            let mut got = vec![GUARD; ov.min_len() + TAIL];
            // Uneven splits: the engine cuts ranges anywhere, mid-row included.
            let mut cuts: Vec<usize> = (0..=k.splits).map(|s| s * np / k.splits.max(1)).collect();
            if k.splits > 1 {
                cuts[1] = (cuts[1] + 1).min(np);
            }
            for r in cuts.windows(2) {
                let (p0, p1) = (r[0], r[1].max(r[0]));
                let ep_r = Epilogue {
                    residual: ep.residual.map(|(r, rs)| (&r[p0 * rs..], rs)),
                    ..ep
                };
                let tail_len = got.len();
                dwconv_f32(
                    isa,
                    &x,
                    iv,
                    &dw,
                    &ep_r,
                    &mut got[(p0 * ov.stride).min(tail_len)..],
                    ov,
                    p0..p1,
                );
            }
            let e = max_rel_err(&got, &want);
            assert!(
                e < 1e-5,
                "{isa}: n{} h{} w{} c{c} {:?} strides +{}/+{} {:?} bias{} res{} splits{}: err {e}",
                k.n,
                k.h,
                k.w,
                k.geom,
                k.in_extra,
                k.out_extra,
                k.act,
                k.bias,
                k.residual,
                k.splits
            );
        }
    }

    /// A case whose strides, epilogue and range splits are chosen by `case`.
    fn seeded(n: usize, h: usize, w: usize, c: usize, geom: ConvGeom, case: u32) -> Case {
        let i = case as usize;
        Case {
            n,
            h,
            w,
            c,
            geom,
            in_extra: i % 3 * 5,
            out_extra: i % 2 * 3,
            act: ACTS[i % 4],
            bias: !i.is_multiple_of(5),
            residual: i % 3 == 1,
            splits: 1 + i % 4,
        }
    }

    #[test]
    fn specialised_shapes_match_reference() {
        let sizes = [1usize, 2, 3, 5, 7, 16, 33];
        let chans = [1usize, 3, 7, 8, 15, 16, 17, 24, 58, 72, 120, 130];
        let mut case = 0u32;
        for &h in &sizes {
            for &w in &sizes {
                for &c in &chans {
                    for &(kk, s) in &[(3usize, 1usize), (3, 2), (5, 1), (5, 2)] {
                        case += 1;
                        // The big images with many channels are slow in the reference:
                        // sample them.
                        if h * w * c > 33 * 16 * 24 && !case.is_multiple_of(5) {
                            continue;
                        }
                        let geom = ConvGeom::square(kk, s, kk / 2);
                        check(&seeded(2, h, w, c, geom, case), case);
                    }
                }
            }
        }
    }

    /// Stride-1 rows of wide maps (the AVX2 path's 6-pixel tiles): widths around
    /// `WIDE_MAP` and ones that leave every remainder of 6, channel tails included.
    #[test]
    fn wide_stride_one_maps_match_reference() {
        let mut case = 3000u32;
        for w in [31usize, 32, 34, 37, 40, 64, 65] {
            for c in [5usize, 8, 16, 20] {
                for kk in [3usize, 5] {
                    case += 1;
                    let h = 3 + case as usize % 3;
                    let geom = ConvGeom::square(kk, 1, kk / 2);
                    check(&seeded(1, h, w, c, geom, case), case);
                }
            }
        }
    }

    /// Whole rows as streaming tiles, stride 1 and 2: output widths that are
    /// multiples of `SP` (one tile with both edges padded at 8, then interior tiles),
    /// next to widths that are not (and odd stride-2 inputs); heights that cut kernel
    /// rows; channel tails; split pixel ranges (partial rows take the other tiles).
    #[test]
    fn streaming_rows_match_reference() {
        let mut case = 5000u32;
        for (s, widths) in [
            (1usize, [8usize, 9, 16, 24, 32, 64]),
            (2, [16, 17, 18, 32, 48, 64]),
        ] {
            for w in widths {
                for c in [3usize, 8, 20, 58] {
                    for kk in [3usize, 5] {
                        case += 1;
                        let h = 1 + case as usize % 6 * s;
                        let geom = ConvGeom::square(kk, s, kk / 2);
                        check(&seeded(1 + case as usize % 2, h, w, c, geom, case), case);
                    }
                }
            }
        }
    }

    #[test]
    fn every_epilogue_combination() {
        let mut seed = 1000;
        for &(h, w, c) in &[(7usize, 9usize, 17usize), (16, 16, 24), (5, 33, 58)] {
            for &(kk, s) in &[(3usize, 1usize), (3, 2), (5, 1), (5, 2)] {
                for act in ACTS {
                    for (bias, residual) in
                        [(false, false), (true, false), (false, true), (true, true)]
                    {
                        seed += 1;
                        check(
                            &Case {
                                n: 2,
                                h,
                                w,
                                c,
                                geom: ConvGeom::square(kk, s, kk / 2),
                                in_extra: 0,
                                out_extra: 0,
                                act,
                                bias,
                                residual,
                                splits: 3,
                            },
                            seed,
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn generic_geometries_match_reference() {
        let dil = |k: usize, s: usize, p: usize, d: usize| ConvGeom {
            dh: d,
            dw: d,
            ..ConvGeom::square(k, s, p)
        };
        let geoms = [
            ConvGeom::square(3, 1, 0),
            ConvGeom::square(5, 2, 0),
            ConvGeom::square(3, 2, 2),
            ConvGeom::square(7, 2, 3),
            ConvGeom::square(1, 1, 0),
            dil(3, 1, 2, 2),
            ConvGeom {
                kh: 3,
                kw: 5,
                sh: 1,
                sw: 2,
                ph: 1,
                pw: 2,
                dh: 1,
                dw: 1,
            },
        ];
        let mut seed = 5000;
        for g in geoms {
            for &(h, w) in &[(1usize, 1usize), (3, 5), (8, 8), (13, 6)] {
                for &c in &[1usize, 8, 17, 40] {
                    seed += 1;
                    let i = seed as usize;
                    check(
                        &Case {
                            n: 2,
                            h,
                            w,
                            c,
                            geom: g,
                            in_extra: i % 2 * 4,
                            out_extra: i % 3,
                            act: ACTS[i % 4],
                            bias: true,
                            residual: i.is_multiple_of(2),
                            splits: 1 + i % 3,
                        },
                        seed,
                    );
                }
            }
        }
    }
}
