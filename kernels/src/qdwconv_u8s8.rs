//! Int8 depthwise convolution (groups == channels): any kernel size, stride, padding and
//! dilation, any channel count, per-channel requantisation. 3x3 and 5x5 with stride 1
//! or 2 (the target networks) run a register-tiled sweep specialised at compile time.
//!
//! Arithmetic: `vpdpbusd`-style dot products of four u8 inputs with four s8 weights per
//! i32 lane. The input zero point is folded into the bias at pack time
//! (`bias - a_zp * sum(w)`, wrapping i32 like the reference), so a tap that falls into
//! the padding must read the zero point: its load is masked (AVX-512, merge with a
//! zero-point vector) or replaced by that vector (AVX2). u8 x s8 products summed in i32
//! cannot overflow per lane; the accumulation wraps, as in the reference, so every path
//! is bit-exact.
//!
//! Layout: u8 NHWC views. Channels are cut into blocks of `W` (64 for zmm, 32 for ymm).
//! The four taps of a lane are four kernel *rows* of one kernel column (row groups of 4,
//! padded with zero weights: 3x3 uses 9 of 12 slots, 5x5 25 of 40), so the
//! interleaved vectors of one input column serve every output pixel that column
//! reaches. Interleaving four row vectors takes two rounds of `punpck{l,h}bw/wd` within
//! 128-bit lanes, which puts channel `16L + 4q + j` of lane `L` into dword `4L + j` of
//! sub-vector `q`; the weights and the folded bias are packed in that order
//! ([`QDwWeights::from_oihw`]), and after requantisation `packssdw` + `packuswb` undo
//! the permutation exactly, giving the channels back in natural order.
//!
//! Tiling: the pixel range is cut into output-row segments; each channel block sweeps a
//! segment in tiles of `P` output pixels (4 zmm, 2 ymm) whose `(P - 1) * stride + k`
//! input columns are loaded and interleaved once. Borders need no separate code: a tap
//! outside the image reads the zero point through its load mask. Channel tails are
//! masked loads/stores (AVX-512) or full-width reads that stay inside the input slice
//! (extra lanes meet zero weights) with a bounce buffer at its very end (AVX2).
//!
//! Flat sweep: when `c` divides the vector width (16 or 32 channels on zmm, 16 on ymm),
//! the views are dense and the stride is 1 without dilation, a vector holds `W / c`
//! consecutive pixels of a row, and one unaligned load per tap feeds all of them (the
//! weights are packed replicated `W / c` times); pixels outside the row read the zero
//! point through the lane range. This keeps a 16-channel layer from running 16 of 64
//! lanes.
//!
//! Paths: `Avx512Vnni` runs zmm blocks and, for a tail of at most 32 channels, the ymm
//! code with EVEX `vpdpbusd`; `AvxVnni` the ymm code with VEX `vpdpbusd`; `Avx2` the
//! ymm code with `vpdpbusd` emulated by two `vpmaddwd` on the even and odd bytes (u8 in
//! i16 x s8 weights pre-widened to i16, exact); `Scalar` the reference loop, also used
//! for windows taller than [`MAX_KH`] rows. The epilogue is the shared requantisation
//! (`requant`).

// AVX-512 intrinsics and the `avx512*` / `avxvnni` target features are stable since
// Rust 1.89, above the workspace's declared rust-version (1.80): this module needs
// 1.89. Kernel entry points take shapes, strides and parameters explicitly, hence the
// long argument lists.
#![allow(clippy::incompatible_msrv, clippy::too_many_arguments)]

use crate::qpath::QPath;
use crate::requant::{ActK, QRequant};
use crate::{ConvGeom, Nhwc};
use std::ops::Range;

/// Weights of one block width: interleaved s8 quads `[block][kw][row group][q][W]`, the
/// same as i16 even/odd halves for the AVX2 path, and the folded bias `[block][W]`, all
/// in the permuted channel order of the module header.
#[derive(Clone, Debug, Default)]
struct Packed {
    q8: Vec<i8>,
    q16: Vec<i16>,
    bias: Vec<i32>,
}

impl Packed {
    fn new(w: &[i8], c: usize, g: ConvGeom, bias: &[i32], a_zp: u8, width: usize) -> Packed {
        let (kh, kw) = (g.kh, g.kw);
        let taps = kh * kw;
        let groups = kh.div_ceil(4);
        let per = kw * groups * 4 * width;
        let nb = c.div_ceil(width);
        let mut p = Packed {
            q8: vec![0; nb * per],
            q16: vec![0; nb * per],
            bias: vec![0; nb * width],
        };
        let quarter = width / 4;
        for ch in 0..c {
            let (blk, cl) = (ch / width, ch % width);
            let (q, d) = ((cl % 16) / 4, (cl / 16) * 4 + cl % 4);
            let wc = &w[ch * taps..(ch + 1) * taps];
            let sum: i32 = wc.iter().map(|&v| v as i32).sum();
            p.bias[blk * width + q * quarter + d] =
                bias[ch].wrapping_sub((a_zp as i32).wrapping_mul(sum));
            for ky in 0..kh {
                let (gr, r) = (ky / 4, ky % 4);
                for kx in 0..kw {
                    let base = blk * per + ((kx * groups + gr) * 4 + q) * width;
                    let v = wc[ky * kw + kx];
                    p.q8[base + d * 4 + r] = v;
                    p.q16[base + (r % 2) * (width / 2) + 2 * d + r / 2] = v as i16;
                }
            }
        }
        p
    }
}

/// Depthwise weights, packed for every path at plan time.
#[derive(Clone, Debug)]
pub struct QDwWeights {
    /// Window geometry.
    pub geom: ConvGeom,
    /// Channels.
    pub c: usize,
    /// Input zero point.
    pub a_zp: u8,
    /// The packings, boxed so the plan's kernel enum stays small.
    p: Box<Packs>,
}

/// Every packing of one layer's weights.
#[derive(Clone, Debug)]
struct Packs {
    /// `[c][kh * kw]` as given (the scalar path).
    w: Vec<i8>,
    bias: Vec<i32>,
    /// 64-channel blocks (zmm).
    z: Packed,
    /// 32-channel blocks (ymm).
    y: Packed,
    /// The weights replicated to 64 (zmm) and 32 (ymm) lanes for the flat sweep, when
    /// `c` divides that width.
    fz: Option<Packed>,
    fy: Option<Packed>,
}

/// The packing of `w` replicated `width / c` times, when `c < width` divides `width`.
fn replicated(
    w: &[i8],
    c: usize,
    geom: ConvGeom,
    bias: &[i32],
    a_zp: u8,
    width: usize,
) -> Option<Packed> {
    if c == 0 || c >= width || !width.is_multiple_of(c) {
        return None;
    }
    let taps = geom.kh * geom.kw;
    let wr: Vec<i8> = (0..width)
        .flat_map(|v| w[(v % c) * taps..(v % c + 1) * taps].iter().copied())
        .collect();
    let br: Vec<i32> = (0..width).map(|v| bias[v % c]).collect();
    Some(Packed::new(&wr, width, geom, &br, a_zp, width))
}

impl QDwWeights {
    /// Packs PyTorch s8 weights `[c][1][kh][kw]` with i32 bias (`c` values).
    pub fn from_oihw(w: &[i8], c: usize, geom: ConvGeom, bias: &[i32], a_zp: u8) -> QDwWeights {
        let taps = geom.kh * geom.kw;
        assert_eq!(w.len(), c * taps, "qdw: weight length");
        assert_eq!(bias.len(), c, "qdw: bias length");
        QDwWeights {
            geom,
            c,
            a_zp,
            p: Box::new(Packs {
                w: w.to_vec(),
                bias: bias.to_vec(),
                z: Packed::new(w, c, geom, bias, a_zp, 64),
                y: Packed::new(w, c, geom, bias, a_zp, 32),
                fz: replicated(w, c, geom, bias, a_zp, 64),
                fy: replicated(w, c, geom, bias, a_zp, 32),
            }),
        }
    }
}

/// Shapes and pointers of one call, checked at entry.
struct Ctx {
    inp: *const u8,
    in_len: usize,
    ih: usize,
    iw: usize,
    is: usize,
    os: usize,
    c: usize,
    g: ConvGeom,
    zp: u8,
    mult: *const f32,
    lo: f32,
    hi: f32,
    ozp: i32,
    act: ActK,
}

/// Kernel rows the SIMD sweeps handle (taller windows run the scalar loop).
pub const MAX_KH: usize = 8;

/// One channel block sweeping one output-row segment.
struct Seg<'a> {
    cx: &'a Ctx,
    /// Block weights (s8 quads, i16 halves) and folded bias.
    w8: *const i8,
    w16: *const i16,
    bias: *const i32,
    /// Requantisation multipliers in permuted order.
    mult: *const f32,
    /// First channel and channel count of the block.
    c0: usize,
    n: usize,
    /// Per kernel row: element offset of the input row (clamped into the image) and
    /// whether it is inside the image.
    rows: [(usize, bool); MAX_KH],
    /// First output column of the segment.
    ox0: usize,
    /// Output of pixel `ox0`, channel 0.
    out: *mut u8,
}

/// The flat sweep of one vector width (small channel counts), instantiated like
/// `dw_body`; also expects `load_px`.
macro_rules! dw_flat {
    ($feat:literal) => {
        /// The flat sweep, for `c` dividing `W` with dense views, stride 1 and no
        /// dilation: a vector holds `W / c` consecutive pixels of a row, so one unaligned
        /// load per tap feeds all of them (`pk` replicates the weights `W / c` times).
        /// Pixels outside the image read the zero point through the lane range.
        ///
        /// # Safety
        /// As `block_row`; `pk` is the replicated packing; `cx.is == cx.os == cx.c`.
        #[target_feature(enable = $feat)]
        pub(super) unsafe fn flat_row(
            cx: &Ctx,
            pk: &Packed,
            b: usize,
            oy: usize,
            ox0: usize,
            ox1: usize,
            out: *mut u8,
        ) {
            let (g, c) = (cx.g, cx.c);
            let mut mrep = [0f32; W];
            // SAFETY: `c` multipliers exist.
            let m = unsafe { std::slice::from_raw_parts(cx.mult, c) };
            for chunk in mrep.chunks_exact_mut(c) {
                chunk.copy_from_slice(m);
            }
            // SAFETY: `mrep` holds `W` values.
            let pm = unsafe { permuted_mult(mrep.as_ptr()) };
            let mut rows = [(0, false); MAX_KH];
            let iy0 = (oy * g.sh) as isize - g.ph as isize;
            for (ky, r) in rows.iter_mut().enumerate().take(g.kh) {
                let iy = iy0 + (ky * g.dh) as isize;
                let iyc = (iy.max(0) as usize).min(cx.ih - 1);
                *r = (
                    (b * cx.ih + iyc) * cx.iw * c,
                    iy >= 0 && (iy as usize) < cx.ih,
                );
            }
            let s = Seg {
                cx,
                w8: pk.q8.as_ptr(),
                w16: pk.q16.as_ptr(),
                bias: pk.bias.as_ptr(),
                mult: pm.as_ptr(),
                c0: 0,
                n: W,
                rows,
                ox0,
                out,
            };
            // SAFETY: forwarded.
            unsafe {
                match g.kh {
                    3 if g.kw == 3 => flat_sweep::<3>(&s, ox1),
                    5 if g.kw == 5 => flat_sweep::<5>(&s, ox1),
                    _ => flat_sweep::<0>(&s, ox1),
                }
            }
        }

        #[inline]
        #[target_feature(enable = $feat)]
        unsafe fn flat_sweep<const K: usize>(s: &Seg, ox1: usize) {
            let cx = s.cx;
            let (c, g) = (cx.c, cx.g);
            let (kh, kw) = if K > 0 { (K, K) } else { (g.kh, g.kw) };
            let groups = kh.div_ceil(4);
            let px = W / c;
            let full = lane_range(0, W);
            let zpv = splat(cx.zp);
            let mut ox = s.ox0;
            while ox < ox1 {
                // SAFETY: the bias holds `W` values.
                let mut acc = unsafe { bias4(s.bias) };
                for kx in 0..kw {
                    let ix = ox as isize + kx as isize - g.pw as isize;
                    // Pixels `ix + lo..ix + hi` of the vector are inside the row.
                    let cm = if ix >= 0 && ix as usize + px <= cx.iw {
                        full
                    } else {
                        let lo = (-ix).clamp(0, px as isize) as usize;
                        let hi = (cx.iw as isize - ix).clamp(0, px as isize) as usize;
                        lane_range(lo * c, hi * c)
                    };
                    let col = cx.inp.wrapping_offset(ix * c as isize);
                    for gr in 0..groups {
                        let mut r = [zero(); 4];
                        for (k, rv) in r.iter_mut().enumerate() {
                            let ky = 4 * gr + k;
                            if ky < kh {
                                let (ro, row_ok) = s.rows[ky];
                                // SAFETY: the lanes of the mask are pixels of the row.
                                *rv = unsafe {
                                    load_px(col.wrapping_add(ro), lanes_if(cm, row_ok), zpv)
                                };
                            }
                        }
                        let x = ilv(r);
                        let wo = (kx * groups + gr) * 4 * W;
                        for (q, aq) in acc.iter_mut().enumerate() {
                            // SAFETY: (kx, gr, q) is inside the packing.
                            *aq = unsafe {
                                dot(*aq, x[q], s.w8.add(wo + q * W), s.w16.add(wo + q * W))
                            };
                        }
                    }
                }
                let n = px.min(ox1 - ox);
                // SAFETY: pixels `ox..ox + n` are in the segment (dense output).
                unsafe { store(&acc, s, s.out.add((ox - s.ox0) * c), n * c) };
                ox += px;
            }
        }
    };
}

/// The block sweep of one vector width, instantiated per path with its target features.
/// Expects in scope: `W`, `PT`, type `V` and the functions `zero`, `splat`, `load`,
/// `ilv`, `dot`, `bias4`, `permuted_mult`, `store` (see the `z512` module).
macro_rules! dw_body {
    ($feat:literal) => {
        /// Sweeps one output-row segment `ox0..ox1` of one block (`c0`, `n` channels).
        ///
        /// # Safety
        /// The CPU has the module's features; `cx` describes checked views, `kh <=
        /// MAX_KH`, and `out` holds the segment's pixels at stride `cx.os`; `pk` is this
        /// width's packing.
        #[target_feature(enable = $feat)]
        pub(super) unsafe fn block_row(
            cx: &Ctx,
            pk: &Packed,
            c0: usize,
            b: usize,
            oy: usize,
            ox0: usize,
            ox1: usize,
            out: *mut u8,
        ) {
            let g = cx.g;
            let per = g.kw * g.kh.div_ceil(4) * 4 * W;
            let blk = c0 / W;
            // SAFETY: the multipliers are padded to a multiple of 64 channels, and
            // `c0 + W` does not pass the padded count (blocks start below `c`).
            let pm = unsafe { permuted_mult(cx.mult.add(c0)) };
            let mut rows = [(0, false); MAX_KH];
            let iy0 = (oy * g.sh) as isize - g.ph as isize;
            for (ky, r) in rows.iter_mut().enumerate().take(g.kh) {
                let iy = iy0 + (ky * g.dh) as isize;
                let iyc = (iy.max(0) as usize).min(cx.ih - 1);
                *r = (
                    (b * cx.ih + iyc) * cx.iw * cx.is,
                    iy >= 0 && (iy as usize) < cx.ih,
                );
            }
            // SAFETY: block `blk` exists in the packing (c0 < c).
            let s = unsafe {
                Seg {
                    cx,
                    w8: pk.q8.as_ptr().add(blk * per),
                    w16: pk.q16.as_ptr().add(blk * per),
                    bias: pk.bias.as_ptr().add(blk * W),
                    mult: pm.as_ptr(),
                    c0,
                    n: (cx.c - c0).min(W),
                    rows,
                    ox0,
                    out,
                }
            };
            // SAFETY: forwarded.
            unsafe {
                match (g.kh, g.kw, g.sw, g.dw) {
                    (3, 3, 1, 1) => sweep::<3, 1>(&s, ox1),
                    (3, 3, 2, 1) => sweep::<3, 2>(&s, ox1),
                    (5, 5, 1, 1) => sweep::<5, 1>(&s, ox1),
                    (5, 5, 2, 1) => sweep::<5, 2>(&s, ox1),
                    _ => sweep::<0, 0>(&s, ox1),
                }
            }
        }

        /// `K`, `S`: square kernel and stride known at compile time (no dilation), or
        /// 0 for the generic geometry (one pixel per tile).
        #[inline]
        #[target_feature(enable = $feat)]
        unsafe fn sweep<const K: usize, const S: usize>(s: &Seg, ox1: usize) {
            let mut ox = s.ox0;
            if K > 0 {
                while ox + PT <= ox1 {
                    // SAFETY: forwarded.
                    unsafe { tile::<PT, K, S>(s, ox) };
                    ox += PT;
                }
            }
            while ox < ox1 {
                // SAFETY: forwarded.
                unsafe { tile::<1, K, S>(s, ox) };
                ox += 1;
            }
        }

        /// Output pixels `ox..ox + P` of the segment's row and block.
        #[inline]
        #[target_feature(enable = $feat)]
        unsafe fn tile<const P: usize, const K: usize, const S: usize>(s: &Seg, ox: usize) {
            let cx = s.cx;
            let sw = if K > 0 { S } else { cx.g.sw };
            let ix0 = (ox * sw) as isize - cx.g.pw as isize;
            let mut acc = [[zero(); 4]; P];
            for a in acc.iter_mut() {
                // SAFETY: the block's bias holds `W` values.
                *a = unsafe { bias4(s.bias) };
            }
            let zpv = splat(cx.zp);
            if K > 0 {
                // Unrolled at compile time, so which pixel a column feeds is constant.
                // SAFETY (all): forwarded; columns past `(P - 1) * S + K` do nothing.
                unsafe {
                    col::<P, K, S, 0>(s, ix0, zpv, &mut acc);
                    col::<P, K, S, 1>(s, ix0, zpv, &mut acc);
                    col::<P, K, S, 2>(s, ix0, zpv, &mut acc);
                    col::<P, K, S, 3>(s, ix0, zpv, &mut acc);
                    col::<P, K, S, 4>(s, ix0, zpv, &mut acc);
                    col::<P, K, S, 5>(s, ix0, zpv, &mut acc);
                    col::<P, K, S, 6>(s, ix0, zpv, &mut acc);
                    col::<P, K, S, 7>(s, ix0, zpv, &mut acc);
                    col::<P, K, S, 8>(s, ix0, zpv, &mut acc);
                    col::<P, K, S, 9>(s, ix0, zpv, &mut acc);
                    col::<P, K, S, 10>(s, ix0, zpv, &mut acc);
                    col::<P, K, S, 11>(s, ix0, zpv, &mut acc);
                }
            } else {
                for kx in 0..cx.g.kw {
                    // SAFETY: forwarded (one pixel: column `kx` feeds tap `kx`).
                    unsafe {
                        col_at::<P>(
                            s,
                            ix0 + (kx * cx.g.dw) as isize,
                            kx,
                            cx.g.kh,
                            cx.g.kw,
                            sw,
                            zpv,
                            &mut acc,
                        )
                    };
                }
            }
            for (p, a) in acc.iter().enumerate() {
                // SAFETY: pixel `ox + p` is in the segment, whose outputs `out` holds.
                unsafe { store(a, s, s.out.add((ox + p - s.ox0) * cx.os + s.c0), s.n) };
            }
        }

        /// Column `J` of a compile-time tile (nothing when `J` is past its columns).
        #[inline]
        #[target_feature(enable = $feat)]
        unsafe fn col<const P: usize, const K: usize, const S: usize, const J: usize>(
            s: &Seg,
            ix0: isize,
            zpv: V,
            acc: &mut [[V; 4]; P],
        ) {
            if J < (P - 1) * S + K {
                // SAFETY: forwarded.
                unsafe { col_at::<P>(s, ix0 + J as isize, J, K, K, S, zpv, acc) };
            }
        }

        /// Loads input column `ix` (tile column `j`), interleaves it by row groups and
        /// adds it to every pixel `p` of the tile with `0 <= j - p * sw < kw`.
        #[inline]
        #[target_feature(enable = $feat)]
        unsafe fn col_at<const P: usize>(
            s: &Seg,
            ix: isize,
            j: usize,
            kh: usize,
            kw: usize,
            sw: usize,
            zpv: V,
            acc: &mut [[V; 4]; P],
        ) {
            let cx = s.cx;
            let col_ok = ix >= 0 && (ix as usize) < cx.iw;
            let col = (ix.max(0) as usize).min(cx.iw - 1) * cx.is + s.c0;
            let groups = kh.div_ceil(4);
            for gr in 0..groups {
                let mut r = [zero(); 4];
                for (k, rv) in r.iter_mut().enumerate() {
                    let ky = 4 * gr + k;
                    if ky < kh {
                        let (ro, row_ok) = s.rows[ky];
                        // SAFETY: `ro + col` is channel `c0` of a pixel of the input
                        // view (clamped), so its block's `n` bytes are inside it.
                        *rv = unsafe { load(cx, ro + col, row_ok && col_ok, s.n, zpv) };
                    }
                }
                let x = ilv(r);
                for (p, a) in acc.iter_mut().enumerate() {
                    let Some(kx) = j.checked_sub(p * sw) else {
                        continue;
                    };
                    if kx >= kw {
                        continue;
                    }
                    let wo = (kx * groups + gr) * 4 * W;
                    for (q, aq) in a.iter_mut().enumerate() {
                        // SAFETY: (kx, gr, q) is inside the block's packing.
                        *aq =
                            unsafe { dot(*aq, x[q], s.w8.add(wo + q * W), s.w16.add(wo + q * W)) };
                    }
                }
            }
        }
    };
}

/// `n` low lanes of a byte mask.
#[inline]
fn lanes64(n: usize) -> u64 {
    if n >= 64 {
        !0
    } else {
        (1u64 << n) - 1
    }
}

/// zmm: 64-channel blocks, `vpdpbusd` (AVX-512 VNNI).
#[cfg(target_arch = "x86_64")]
mod z512 {
    use super::*;
    use crate::requant::Rq512;
    use std::arch::x86_64::*;

    const W: usize = 64;
    const PT: usize = 4;
    type V = __m512i;

    #[inline]
    #[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512vnni")]
    fn zero() -> V {
        _mm512_setzero_si512()
    }

    #[inline]
    #[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512vnni")]
    fn splat(zp: u8) -> V {
        _mm512_set1_epi8(zp as i8)
    }

    /// The block's `n` channels at `off`, or the zero point where `!ok` or past `n`.
    ///
    /// # Safety
    /// `off + n` bytes are inside the input.
    #[inline]
    #[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512vnni")]
    unsafe fn load(cx: &Ctx, off: usize, ok: bool, n: usize, zpv: V) -> V {
        let m = if ok { lanes64(n) } else { 0 };
        // SAFETY: the masked load touches the `n` valid bytes at most.
        unsafe { _mm512_mask_loadu_epi8(zpv, m, cx.inp.add(off).cast()) }
    }

    /// Which lanes a flat load reads: a byte mask.
    type Lm = u64;

    /// Lanes `lo..hi`.
    #[inline]
    fn lane_range(lo: usize, hi: usize) -> Lm {
        lanes64(hi) & !lanes64(lo)
    }

    /// `m`, or no lane unless `ok`.
    #[inline]
    fn lanes_if(m: Lm, ok: bool) -> Lm {
        if ok {
            m
        } else {
            0
        }
    }

    /// The lanes `m` from `p`, the zero point elsewhere.
    ///
    /// # Safety
    /// The lanes of `m` are inside the input (`p` itself may lie outside it).
    #[inline]
    #[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512vnni")]
    unsafe fn load_px(p: *const u8, m: Lm, zp: V) -> V {
        // SAFETY: the masked load touches the lanes of `m` only.
        unsafe { _mm512_mask_loadu_epi8(zp, m, p.cast()) }
    }

    #[inline]
    #[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512vnni")]
    fn ilv(r: [V; 4]) -> [V; 4] {
        let a = _mm512_unpacklo_epi8(r[0], r[1]);
        let b = _mm512_unpackhi_epi8(r[0], r[1]);
        let c = _mm512_unpacklo_epi8(r[2], r[3]);
        let d = _mm512_unpackhi_epi8(r[2], r[3]);
        [
            _mm512_unpacklo_epi16(a, c),
            _mm512_unpackhi_epi16(a, c),
            _mm512_unpacklo_epi16(b, d),
            _mm512_unpackhi_epi16(b, d),
        ]
    }

    /// The block's multipliers in permuted order: a 4 x 4 transpose of 128-bit blocks.
    ///
    /// # Safety
    /// `m` holds `W` values.
    #[inline]
    #[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512vnni")]
    unsafe fn permuted_mult(m: *const f32) -> [f32; W] {
        // SAFETY: caller.
        let v = unsafe {
            [
                _mm512_loadu_ps(m),
                _mm512_loadu_ps(m.add(16)),
                _mm512_loadu_ps(m.add(32)),
                _mm512_loadu_ps(m.add(48)),
            ]
        };
        // Quarter q = [v0.q, v1.q, v2.q, v3.q] (128-bit blocks).
        let q0 = (
            _mm512_shuffle_f32x4::<0b01_00_01_00>(v[0], v[1]),
            _mm512_shuffle_f32x4::<0b01_00_01_00>(v[2], v[3]),
        );
        let q1 = (
            _mm512_shuffle_f32x4::<0b11_10_11_10>(v[0], v[1]),
            _mm512_shuffle_f32x4::<0b11_10_11_10>(v[2], v[3]),
        );
        let out = [
            _mm512_shuffle_f32x4::<0b10_00_10_00>(q0.0, q0.1),
            _mm512_shuffle_f32x4::<0b11_01_11_01>(q0.0, q0.1),
            _mm512_shuffle_f32x4::<0b10_00_10_00>(q1.0, q1.1),
            _mm512_shuffle_f32x4::<0b11_01_11_01>(q1.0, q1.1),
        ];
        let mut pm = [0f32; W];
        for (q, v) in out.iter().enumerate() {
            // SAFETY: `pm` holds 4 x 16 values.
            unsafe { _mm512_storeu_ps(pm.as_mut_ptr().add(16 * q), *v) };
        }
        pm
    }

    /// The folded bias of a block as four accumulators.
    ///
    /// # Safety
    /// `bias` holds `W` values.
    #[inline]
    #[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512vnni")]
    unsafe fn bias4(bias: *const i32) -> [V; 4] {
        // SAFETY: caller.
        unsafe {
            [
                _mm512_loadu_si512(bias.cast()),
                _mm512_loadu_si512(bias.add(16).cast()),
                _mm512_loadu_si512(bias.add(32).cast()),
                _mm512_loadu_si512(bias.add(48).cast()),
            ]
        }
    }

    /// # Safety
    /// `w8` holds `W` bytes.
    #[inline]
    #[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512vnni")]
    unsafe fn dot(acc: V, x: V, w8: *const i8, _w16: *const i16) -> V {
        // SAFETY: caller.
        _mm512_dpbusd_epi32(acc, x, unsafe { _mm512_loadu_si512(w8.cast()) })
    }

    /// Requantises one pixel's accumulators and stores their first `n` lanes at `out`.
    ///
    /// # Safety
    /// `out` holds `n <= W` bytes; the block's multipliers hold `W` values.
    #[inline]
    #[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512vnni")]
    unsafe fn store(a: &[V; 4], s: &Seg, out: *mut u8, n: usize) {
        let cx = s.cx;
        let rq = Rq512::with_act(cx.lo, cx.hi, cx.ozp, cx.act);
        let mut y = [zero(); 4];
        for (q, yq) in y.iter_mut().enumerate() {
            // SAFETY: caller (16 values per quarter).
            let mult = unsafe { _mm512_loadu_ps(s.mult.add(16 * q)) };
            let f = rq.act(_mm512_mul_ps(_mm512_cvtepi32_ps(a[q]), mult));
            *yq = rq.quantize_i32(f);
        }
        // Values are in qmin..=qmax, so the saturating packs are exact; they also undo
        // the interleaving permutation.
        let v = _mm512_packus_epi16(
            _mm512_packs_epi32(y[0], y[1]),
            _mm512_packs_epi32(y[2], y[3]),
        );
        // SAFETY: caller; the mask writes the `n` valid lanes only.
        unsafe { _mm512_mask_storeu_epi8(out.cast(), lanes64(n), v) }
    }

    dw_body!("avx512f,avx512bw,avx512vl,avx512vnni");
    dw_flat!("avx512f,avx512bw,avx512vl,avx512vnni");
}

/// What the ymm modules share: 32-channel blocks, interleave and requantisation.
macro_rules! ymm_common {
    ($feat:literal) => {
        const W: usize = 32;
        const PT: usize = 2;
        type V = __m256i;

        #[inline]
        #[target_feature(enable = $feat)]
        fn zero() -> V {
            _mm256_setzero_si256()
        }

        #[inline]
        #[target_feature(enable = $feat)]
        fn splat(zp: u8) -> V {
            _mm256_set1_epi8(zp as i8)
        }

        #[inline]
        #[target_feature(enable = $feat)]
        fn ilv(r: [V; 4]) -> [V; 4] {
            let a = _mm256_unpacklo_epi8(r[0], r[1]);
            let b = _mm256_unpackhi_epi8(r[0], r[1]);
            let c = _mm256_unpacklo_epi8(r[2], r[3]);
            let d = _mm256_unpackhi_epi8(r[2], r[3]);
            [
                _mm256_unpacklo_epi16(a, c),
                _mm256_unpackhi_epi16(a, c),
                _mm256_unpacklo_epi16(b, d),
                _mm256_unpackhi_epi16(b, d),
            ]
        }

        /// The block's multipliers in permuted order: quarter `q` is 128-bit half
        /// `q % 2` of vectors `q / 2` and `q / 2 + 2` (channels `4q..` and `16 + 4q..`).
        ///
        /// # Safety
        /// `m` holds `W` values.
        #[inline]
        #[target_feature(enable = $feat)]
        unsafe fn permuted_mult(m: *const f32) -> [f32; W] {
            // SAFETY: caller.
            let v = unsafe {
                [
                    _mm256_loadu_ps(m),
                    _mm256_loadu_ps(m.add(8)),
                    _mm256_loadu_ps(m.add(16)),
                    _mm256_loadu_ps(m.add(24)),
                ]
            };
            let out = [
                _mm256_permute2f128_ps::<0x20>(v[0], v[2]),
                _mm256_permute2f128_ps::<0x31>(v[0], v[2]),
                _mm256_permute2f128_ps::<0x20>(v[1], v[3]),
                _mm256_permute2f128_ps::<0x31>(v[1], v[3]),
            ];
            let mut pm = [0f32; W];
            for (q, v) in out.iter().enumerate() {
                // SAFETY: `pm` holds 4 x 8 values.
                unsafe { _mm256_storeu_ps(pm.as_mut_ptr().add(8 * q), *v) };
            }
            pm
        }

        /// The folded bias of a block as four accumulators.
        ///
        /// # Safety
        /// `bias` holds `W` values.
        #[inline]
        #[target_feature(enable = $feat)]
        unsafe fn bias4(bias: *const i32) -> [V; 4] {
            // SAFETY: caller.
            unsafe {
                [
                    _mm256_loadu_si256(bias.cast()),
                    _mm256_loadu_si256(bias.add(8).cast()),
                    _mm256_loadu_si256(bias.add(16).cast()),
                    _mm256_loadu_si256(bias.add(24).cast()),
                ]
            }
        }

        /// One pixel's requantised channels in natural order.
        ///
        /// # Safety
        /// The block's bias and multipliers hold `W` values.
        #[inline]
        #[target_feature(enable = $feat)]
        unsafe fn requant(a: &[V; 4], s: &Seg) -> V {
            let cx = s.cx;
            let rq = Rq256::with_act(cx.lo, cx.hi, cx.ozp, cx.act);
            let mut y = [zero(); 4];
            for (q, yq) in y.iter_mut().enumerate() {
                // SAFETY: caller (8 values per quarter).
                let mult = unsafe { _mm256_loadu_ps(s.mult.add(8 * q)) };
                let f = rq.act(_mm256_mul_ps(_mm256_cvtepi32_ps(a[q]), mult));
                *yq = rq.quantize_i32(f);
            }
            // In qmin..=qmax: the saturating packs are exact and undo the permutation.
            _mm256_packus_epi16(
                _mm256_packs_epi32(y[0], y[1]),
                _mm256_packs_epi32(y[2], y[3]),
            )
        }
    };
}

/// What the AVX2-only ymm modules share: loads and stores without byte masks.
macro_rules! ymm_unmasked {
    ($feat:literal) => {
        /// The block's lanes at `off`, or the zero point where `!ok`. Lanes past `n`
        /// may hold any byte (their weights are zero).
        ///
        /// # Safety
        /// `off + n` bytes are inside the input.
        #[inline]
        #[target_feature(enable = $feat)]
        unsafe fn load(cx: &Ctx, off: usize, ok: bool, n: usize, zpv: V) -> V {
            if !ok {
                zpv
            } else if off + W <= cx.in_len {
                // SAFETY: checked just above.
                unsafe { _mm256_loadu_si256(cx.inp.add(off).cast()) }
            } else {
                let mut t = [cx.zp; W];
                // SAFETY: caller: `n` bytes at `off` are inside the input.
                unsafe {
                    std::ptr::copy_nonoverlapping(cx.inp.add(off), t.as_mut_ptr(), n);
                    _mm256_loadu_si256(t.as_ptr().cast())
                }
            }
        }

        /// Which lanes a flat load reads: the range `lo..hi`.
        type Lm = (usize, usize);

        /// Lanes `lo..hi`.
        #[inline]
        fn lane_range(lo: usize, hi: usize) -> Lm {
            (lo, hi)
        }

        /// `m`, or no lane unless `ok`.
        #[inline]
        fn lanes_if(m: Lm, ok: bool) -> Lm {
            if ok {
                m
            } else {
                (0, 0)
            }
        }

        /// The lanes `m` from `p`, the zero point elsewhere.
        ///
        /// # Safety
        /// The lanes of `m` are inside the input (`p` itself may lie outside it).
        #[inline]
        #[target_feature(enable = $feat)]
        unsafe fn load_px(p: *const u8, (lo, hi): Lm, zp: V) -> V {
            if lo == 0 && hi == W {
                // SAFETY: caller: all `W` lanes are inside the input.
                unsafe { _mm256_loadu_si256(p.cast()) }
            } else if lo >= hi {
                zp
            } else {
                let mut t = [0u8; W];
                // SAFETY: `t` holds `W` bytes; caller: `p + lo..p + hi` is readable.
                unsafe {
                    _mm256_storeu_si256(t.as_mut_ptr().cast(), zp);
                    std::ptr::copy_nonoverlapping(
                        p.wrapping_add(lo),
                        t.as_mut_ptr().add(lo),
                        hi - lo,
                    );
                    _mm256_loadu_si256(t.as_ptr().cast())
                }
            }
        }

        /// # Safety
        /// `out` holds `n <= W` bytes; see `requant`.
        #[inline]
        #[target_feature(enable = $feat)]
        unsafe fn store(a: &[V; 4], s: &Seg, out: *mut u8, n: usize) {
            // SAFETY: caller.
            let v = unsafe { requant(a, s) };
            if n == W {
                // SAFETY: caller: `W` bytes.
                unsafe { _mm256_storeu_si256(out.cast(), v) }
            } else {
                let mut t = [0u8; W];
                // SAFETY: `t` holds `W` bytes; `out` holds `n`.
                unsafe {
                    _mm256_storeu_si256(t.as_mut_ptr().cast(), v);
                    std::ptr::copy_nonoverlapping(t.as_ptr(), out, n);
                }
            }
        }
    };
}

/// ymm with EVEX `vpdpbusd` and byte masks (the AVX-512 path's narrow blocks).
#[cfg(target_arch = "x86_64")]
mod y512 {
    use super::*;
    use crate::requant::Rq256;
    use std::arch::x86_64::*;

    ymm_common!("avx512f,avx512bw,avx512vl,avx512vnni,avx2");

    /// The block's `n` channels at `off`, or the zero point where `!ok` or past `n`.
    ///
    /// # Safety
    /// `off + n` bytes are inside the input.
    #[inline]
    #[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512vnni,avx2")]
    unsafe fn load(cx: &Ctx, off: usize, ok: bool, n: usize, zpv: V) -> V {
        let m = if ok { lanes64(n) as u32 } else { 0 };
        // SAFETY: the masked load touches the `n` valid bytes at most.
        unsafe { _mm256_mask_loadu_epi8(zpv, m, cx.inp.add(off).cast()) }
    }

    /// # Safety
    /// `w8` holds `W` bytes.
    #[inline]
    #[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512vnni,avx2")]
    unsafe fn dot(acc: V, x: V, w8: *const i8, _w16: *const i16) -> V {
        // SAFETY: caller.
        _mm256_dpbusd_epi32(acc, x, unsafe { _mm256_loadu_si256(w8.cast()) })
    }

    /// # Safety
    /// `out` holds `n <= W` bytes; see `requant`.
    #[inline]
    #[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512vnni,avx2")]
    unsafe fn store(a: &[V; 4], s: &Seg, out: *mut u8, n: usize) {
        // SAFETY: caller; the mask writes the `n` valid lanes only.
        unsafe { _mm256_mask_storeu_epi8(out.cast(), lanes64(n) as u32, requant(a, s)) }
    }

    dw_body!("avx512f,avx512bw,avx512vl,avx512vnni,avx2");
}

/// ymm with VEX `vpdpbusd` (AVX-VNNI).
#[cfg(target_arch = "x86_64")]
mod yvnni {
    use super::*;
    use crate::requant::Rq256;
    use std::arch::x86_64::*;

    ymm_common!("avx2,avxvnni");
    ymm_unmasked!("avx2,avxvnni");

    /// # Safety
    /// `w8` holds `W` bytes.
    #[inline]
    #[target_feature(enable = "avx2,avxvnni")]
    unsafe fn dot(acc: V, x: V, w8: *const i8, _w16: *const i16) -> V {
        // SAFETY: caller.
        _mm256_dpbusd_avx_epi32(acc, x, unsafe { _mm256_loadu_si256(w8.cast()) })
    }

    dw_body!("avx2,avxvnni");
    dw_flat!("avx2,avxvnni");
}

/// ymm AVX2: `vpdpbusd` as two exact `vpmaddwd` (even and odd bytes of each pair).
#[cfg(target_arch = "x86_64")]
mod yavx2 {
    use super::*;
    use crate::requant::Rq256;
    use std::arch::x86_64::*;

    ymm_common!("avx2");
    ymm_unmasked!("avx2");

    /// # Safety
    /// `w16` holds `W` i16 (even then odd halves).
    #[inline]
    #[target_feature(enable = "avx2")]
    unsafe fn dot(acc: V, x: V, _w8: *const i8, w16: *const i16) -> V {
        // u8 in i16 lanes times s8 in i16: products and pair sums are exact in i32.
        let even = _mm256_and_si256(x, _mm256_set1_epi16(0xff));
        let odd = _mm256_srli_epi16::<8>(x);
        // SAFETY: caller.
        let (we, wo) = unsafe {
            (
                _mm256_loadu_si256(w16.cast()),
                _mm256_loadu_si256(w16.add(W / 2).cast()),
            )
        };
        let s = _mm256_add_epi32(_mm256_madd_epi16(even, we), _mm256_madd_epi16(odd, wo));
        _mm256_add_epi32(acc, s)
    }

    dw_body!("avx2");
    dw_flat!("avx2");
}

/// The reference loop: per pixel, channel and tap inside the image.
fn pixels_scalar(
    input: &[u8],
    iv: Nhwc,
    w: &QDwWeights,
    rq: &QRequant,
    out: &mut [u8],
    os: usize,
    (oh, ow): (usize, usize),
    pixels: Range<usize>,
) {
    let g = w.geom;
    let taps = g.kh * g.kw;
    let zp = w.a_zp as i32;
    for (i, q) in pixels.enumerate() {
        let (b, rem) = (q / (oh * ow), q % (oh * ow));
        let (oy, ox) = (rem / ow, rem % ow);
        for ch in 0..w.c {
            let mut acc = w.p.bias[ch];
            for ky in 0..g.kh {
                let iy = (oy * g.sh + ky * g.dh) as isize - g.ph as isize;
                if iy < 0 || iy as usize >= iv.h {
                    continue;
                }
                for kx in 0..g.kw {
                    let ix = (ox * g.sw + kx * g.dw) as isize - g.pw as isize;
                    if ix < 0 || ix as usize >= iv.w {
                        continue;
                    }
                    let pix = (b * iv.h + iy as usize) * iv.w + ix as usize;
                    let x = input[pix * iv.stride + ch] as i32 - zp;
                    acc = acc.wrapping_add(x * w.p.w[ch * taps + ky * g.kw + kx] as i32);
                }
            }
            out[i * os + ch] = rq.apply(acc, ch);
        }
    }
}

/// Computes output pixels `pixels` of `out = requant(dwconv(input - a_zp, w) + bias)`;
/// `out` starts at the first pixel of the range.
pub fn qdwconv_u8s8(
    path: QPath,
    input: &[u8],
    in_view: Nhwc,
    w: &QDwWeights,
    rq: &QRequant,
    out: &mut [u8],
    out_view: Nhwc,
    pixels: Range<usize>,
) {
    path.assert_supported();
    let path = path.vector_path();
    let g = w.geom;
    let (oh, ow) = g
        .output_size(in_view.h, in_view.w)
        .expect("qdw window fits");
    assert_eq!(
        (out_view.n, out_view.h, out_view.w, out_view.c),
        (in_view.n, oh, ow, w.c),
        "qdw output view"
    );
    assert_eq!(in_view.c, w.c, "qdw channels");
    assert_eq!(rq.channels(), w.c, "qdw requant channels");
    assert!(
        rq.residual().is_none(),
        "qdw: the depthwise kernels add no fused residual"
    );
    assert!(pixels.end <= out_view.pixels() && out_view.stride >= out_view.c);
    in_view.check(input.len(), "qdw input");
    let npix = pixels.len();
    if npix == 0 || w.c == 0 {
        return;
    }
    assert!(
        out.len() >= (npix - 1) * out_view.stride + w.c,
        "qdw output too short"
    );
    if path == QPath::Scalar || g.kh > MAX_KH {
        pixels_scalar(
            input,
            in_view,
            w,
            rq,
            out,
            out_view.stride,
            (oh, ow),
            pixels,
        );
        return;
    }
    #[cfg(target_arch = "x86_64")]
    {
        let (lo, hi, ozp) = rq.bounds();
        let cx = Ctx {
            inp: input.as_ptr(),
            in_len: input.len(),
            ih: in_view.h,
            iw: in_view.w,
            is: in_view.stride,
            os: out_view.stride,
            c: w.c,
            g,
            zp: w.a_zp,
            mult: rq.mult_padded().as_ptr(),
            lo,
            hi,
            ozp,
            act: rq.act(),
        };
        let c = w.c;
        // The flat sweep: small channel counts, dense views, stride 1, no dilation.
        let flat_ok = in_view.stride == c && out_view.stride == c && g.sw == 1 && g.dw == 1;
        let flat = match path {
            QPath::Avx512Vnni => w.p.fz.as_ref(),
            _ => w.p.fy.as_ref(),
        }
        .filter(|_| flat_ok);
        let mut q = pixels.start;
        while q < pixels.end {
            let (b, rem) = (q / (oh * ow), q % (oh * ow));
            let (oy, ox0) = (rem / ow, rem % ow);
            let ox1 = ow.min(ox0 + (pixels.end - q));
            // SAFETY: pixel `q` of the range is inside `out` (length checked above).
            let o = unsafe { out.as_mut_ptr().add((q - pixels.start) * out_view.stride) };
            if let Some(pk) = flat {
                // SAFETY: as below; the flat conditions were checked just above.
                unsafe {
                    match path {
                        QPath::Avx512Vnni => z512::flat_row(&cx, pk, b, oy, ox0, ox1, o),
                        QPath::AvxVnni => yvnni::flat_row(&cx, pk, b, oy, ox0, ox1, o),
                        _ => yavx2::flat_row(&cx, pk, b, oy, ox0, ox1, o),
                    }
                }
                q += ox1 - ox0;
                continue;
            }
            let mut c0 = 0;
            while c0 < c {
                // SAFETY: the path is supported (asserted), so are its features; the
                // views were checked against the slices; `o` holds the segment's
                // `ox1 - ox0` pixels; blocks start below `c`.
                unsafe {
                    match path {
                        QPath::Avx512Vnni if c - c0 > 32 => {
                            z512::block_row(&cx, &w.p.z, c0, b, oy, ox0, ox1, o);
                            c0 += 64;
                        }
                        QPath::Avx512Vnni => {
                            y512::block_row(&cx, &w.p.y, c0, b, oy, ox0, ox1, o);
                            c0 += 32;
                        }
                        QPath::AvxVnni => {
                            yvnni::block_row(&cx, &w.p.y, c0, b, oy, ox0, ox1, o);
                            c0 += 32;
                        }
                        _ => {
                            yavx2::block_row(&cx, &w.p.y, c0, b, oy, ox0, ox1, o);
                            c0 += 32;
                        }
                    }
                }
            }
            q += ox1 - ox0;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::qconv_igemm_u8s8::qconv2d_u8s8_ref;
    use crate::qgemm_u8s8::{test_bytes, test_weights};

    #[test]
    fn qdwconv_matches_reference_on_every_path() {
        let zps = [0u8, 128, 255, 9];
        let mut case = 0u32;
        // (h, w, c, k, stride, pad, dil)
        let shapes = [
            (7, 9, 1, 3, 1, 1, 1),
            (7, 9, 15, 3, 2, 1, 1),
            (8, 8, 16, 5, 1, 2, 1),
            (9, 6, 17, 5, 2, 2, 1),
            (5, 5, 31, 3, 1, 1, 1),
            (6, 5, 32, 3, 2, 1, 1),
            (4, 7, 33, 3, 1, 0, 1),
            (5, 4, 63, 5, 2, 2, 1),
            (4, 4, 64, 3, 1, 1, 1),
            (3, 5, 65, 3, 2, 1, 1),
            (6, 6, 100, 3, 1, 2, 2),
            (3, 3, 200, 5, 1, 2, 1),
            (2, 2, 2, 3, 1, 1, 1),
            (6, 19, 16, 3, 1, 1, 1),
            (7, 21, 24, 3, 2, 1, 1),
            (5, 17, 58, 3, 1, 1, 1),
            (6, 13, 72, 5, 2, 2, 1),
            (7, 11, 120, 5, 1, 2, 1),
            (5, 12, 130, 3, 2, 1, 1),
            (6, 10, 48, 5, 1, 0, 1),
            (9, 9, 40, 3, 2, 0, 1),
            (3, 14, 97, 5, 1, 1, 1),
            (1, 1, 33, 5, 1, 2, 1),
            (8, 15, 7, 3, 1, 3, 1),
            (6, 9, 66, 7, 1, 3, 1),
            (5, 16, 35, 3, 3, 1, 1),
            (8, 18, 29, 3, 1, 1, 3),
            (5, 23, 16, 3, 1, 1, 1),
            (4, 9, 8, 5, 1, 2, 1),
            (6, 11, 32, 3, 1, 1, 1),
            (3, 7, 4, 3, 1, 0, 1),
            (5, 13, 16, 5, 1, 2, 1),
            (7, 6, 16, 3, 1, 1, 1),
            (4, 5, 1, 3, 1, 1, 1),
            (10, 12, 5, 9, 1, 4, 1),
        ];
        for &(h, wd, c, k, s, p, d) in &shapes {
            for &n in &[1usize, 2] {
                case += 1;
                let mut geom = ConvGeom::square(k, s, p);
                geom.dh = d;
                geom.dw = d;
                if case % 8 == 5 {
                    // A non-square window with its own vertical stride.
                    geom.kh = k - 2;
                    geom.sh = 1 + s % 2;
                    geom.ph = p.min(geom.kh);
                }
                let (oh, ow) = geom.output_size(h, wd).expect("test shape fits");
                // Dense views in two cases of three (the flat sweep needs them).
                let strided = case.is_multiple_of(3);
                let iv = Nhwc {
                    n,
                    h,
                    w: wd,
                    c,
                    stride: c + if strided { 1 + case as usize % 3 } else { 0 },
                };
                let ov = Nhwc {
                    n,
                    h: oh,
                    w: ow,
                    c,
                    stride: c + if strided && case.is_multiple_of(2) {
                        2
                    } else {
                        0
                    },
                };
                let a_zp = zps[case as usize % 4];
                let x = if case % 7 == 3 {
                    vec![255u8; iv.min_len()]
                } else {
                    test_bytes(iv.min_len(), case)
                };
                let wt = if case % 5 == 2 {
                    vec![-127i8; c * geom.kh * geom.kw]
                } else {
                    test_weights(c * geom.kh * geom.kw, case + 3)
                };
                let bias: Vec<i32> = (0..c).map(|o| (o as i32 - 30) * 331).collect();
                let mult: Vec<f32> = (0..c)
                    .map(|o| 0.5 / (k * k) as f32 / 50.0 * (1.0 + (o % 7) as f32 * 0.1))
                    .collect();
                let ozp = zps[(case as usize + 2) % 4];
                let (lo, hi) = if case.is_multiple_of(2) {
                    (ozp, 255)
                } else {
                    (3, 250)
                };
                let rq = QRequant::new(&mult, ozp.clamp(lo, hi), lo, hi)
                    .with_act(crate::requant::test_act(case as u64), 0.05);
                let mut want = vec![0xC3u8; ov.min_len()];
                qconv2d_u8s8_ref(
                    &x, iv, a_zp, &wt, c, c, geom, &bias, &rq, &mut want, ov, None,
                );
                let dw = QDwWeights::from_oihw(&wt, c, geom, &bias, a_zp);
                for path in QPath::supported() {
                    let mut got = vec![0xC3u8; ov.min_len()];
                    let total = ov.pixels();
                    let mid = (total / 3).max(1).min(total);
                    let (a, b) = got.split_at_mut((mid * ov.stride).min(ov.min_len()));
                    qdwconv_u8s8(path, &x, iv, &dw, &rq, a, ov, 0..mid);
                    qdwconv_u8s8(path, &x, iv, &dw, &rq, b, ov, mid..total);
                    assert_eq!(
                        got,
                        want,
                        "case {case} {:?} {path}",
                        (h, wd, c, k, s, p, d, n)
                    );
                }
            }
        }
    }
}
