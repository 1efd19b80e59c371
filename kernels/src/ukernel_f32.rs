//! f32 GEMM register-tile microkernels, one family per ISA, shared by [`gemm_f32`] and
//! the implicit-GEMM convolution.
//!
//! A microkernel computes one `R x cols` tile of `C = epilogue(A * B)` (`R <= MR`,
//! `cols <= NR`) in registers: it walks `taps` groups of `kc` reduction steps, each
//! tap with its own `R` A row pointers (a GEMM has one tap; a KxK convolution has one
//! per kernel position, pointing at input pixels or at a zero row in the padding), and
//! one B panel of `taps * kc` rows of `NR` packed columns. Bias, residual and activation
//! are applied to the accumulators before the tile's single store.
//!
//! A tile may also store its result interleaved with a second tensor `x`
//! ([`TileArgs::ilv`]): computed column `j` goes to C column `2j + 1` and `x`'s column
//! `j` to `2j`, so ShuffleNetV2's `channel_shuffle(cat(x, conv(y)), 2)` is written by
//! the conv's epilogue in one pass (a vector of results and the matching vector of `x`
//! become two vectors of pairs: `vpermt2ps` on AVX-512, `vunpck{l,h}ps` + `vperm2f128`
//! on AVX2, plain code on the portable path; stores are masked at the right edge). With
//! half C the result is narrowed first and paired with `x`'s halves as 16-bit lanes
//! (`vpermt2w` into one 32-half store, `punpck{l,h}wd` on AVX2), so `x` is copied
//! exactly.
//!
//! | family  | ISA        | MR | NR | accumulators                  |
//! |---------|------------|----|----|-------------------------------|
//! | Avx512  | AVX-512F   | 14 | 32 | 14 x 2 zmm (28 of 32)         |
//! | Avx2    | AVX2 + FMA | 6  | 16 | 6 x 2 ymm (12 of 16)          |
//! | Scalar  | portable   | 4  | 8  | 4 x `wide::f32x8`             |
//!
//! Rows are a const generic, so an edge tile with fewer rows runs a kernel compiled for
//! exactly that many rows (no wasted FMAs, no branch in the K loop). A right-edge tile
//! with at most half a panel of columns uses the one-vector variant (`V = 1`), the rest
//! use masked loads and stores in the epilogue only (AVX2 stores a partial vector as
//! plain 4-, 2- and 1-lane stores: its masked store is microcoded on AMD). On AVX2 a
//! plain GEMM (one tap) runs that half panel with twice the rows, `12 x 8`
//! ([`run_tall_half_tile`]), so it keeps 12 accumulators in flight instead of 6. A
//! one-row product (a GEMV: the SE block's linears, the head at batch 1) runs four
//! panels side by side ([`run_row_tiles`]): 8 accumulators and four B streams instead
//! of two and one. A plain GEMM (one tap, A rows at one stride) runs its whole row
//! tiles on AVX2 and AVX-512 as a strip ([`run_gemm_strip`]): the dispatch done once
//! for the strip, the row pointers and arguments once a row tile instead of once a
//! tile.
//!
//! The same kernels serve the f16 GEMM and convolutions ([`TileElem`] = `f16`): B
//! panels, residual and C are then IEEE half, widened with `vcvtph2ps` as each B row is
//! loaded and narrowed with `vcvtps2ph` at the single store; A rows and every
//! accumulator stay f32 (the f16 drivers widen A once per row tile into a buffer).
//! The element type is a generic parameter resolved at compile time, so the f32 code
//! is unchanged by it.
//!
//! [`gemm_f32`]: crate::gemm_f32::gemm_f32

use crate::{Activation, Isa};
use half::f16;

mod sealed {
    pub trait Sealed {}
    impl Sealed for f32 {}
    impl Sealed for half::f16 {}
}

/// The element type of a microkernel's B panel, residual and C: `f32` or `f16`
/// (arithmetic is f32 for both).
pub trait TileElem: Copy + sealed::Sealed + 'static {
    /// Whether the element is IEEE half (selects the converting loads and stores).
    const HALF: bool;
    /// Widens to f32.
    fn to_f32(self) -> f32;
    /// Narrows from f32 (round to nearest-even for half).
    fn from_f32(v: f32) -> Self;
}

impl TileElem for f32 {
    const HALF: bool = false;
    #[inline(always)]
    fn to_f32(self) -> f32 {
        self
    }
    #[inline(always)]
    fn from_f32(v: f32) -> f32 {
        v
    }
}

impl TileElem for f16 {
    const HALF: bool = true;
    #[inline(always)]
    fn to_f32(self) -> f32 {
        f16::to_f32(self)
    }
    #[inline(always)]
    fn from_f32(v: f32) -> f16 {
        f16::from_f32(v)
    }
}

/// Largest MR of any family (sizes the caller's row-pointer arrays).
pub const MAX_MR: usize = 14;

/// A microkernel family: an MR x NR tile shape and the ISA it needs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Family {
    /// `wide::f32x8`, 4 x 8.
    Scalar,
    /// AVX2 + FMA, 6 x 16.
    Avx2,
    /// AVX-512F, 14 x 32.
    Avx512,
}

impl Family {
    /// The native family of an ISA.
    pub fn for_isa(isa: Isa) -> Family {
        match isa {
            Isa::Scalar => Family::Scalar,
            Isa::Avx2 => Family::Avx2,
            Isa::Avx512 => Family::Avx512,
        }
    }

    /// The family that consumes panels of `nr` columns, when `isa` can run it.
    ///
    /// Panics (an engine bug) on a panel width no family uses, or one packed for a
    /// wider ISA than `isa`.
    pub fn for_panels(isa: Isa, nr: usize) -> Family {
        let f = match nr {
            8 => Family::Scalar,
            16 => Family::Avx2,
            32 => Family::Avx512,
            _ => panic!("gemm: no microkernel for panels of {nr} columns"),
        };
        assert!(
            f.isa() <= isa,
            "gemm: B packed for {} ({nr} columns) but running on {isa}",
            f.isa()
        );
        assert!(
            isa.is_supported(),
            "gemm: {isa} is not supported by this CPU"
        );
        f
    }

    /// The ISA this family needs.
    pub fn isa(self) -> Isa {
        match self {
            Family::Scalar => Isa::Scalar,
            Family::Avx2 => Isa::Avx2,
            Family::Avx512 => Isa::Avx512,
        }
    }

    /// Rows of the register tile.
    pub const fn mr(self) -> usize {
        match self {
            Family::Scalar => 4,
            Family::Avx2 => 6,
            Family::Avx512 => 14,
        }
    }

    /// Columns of the register tile (the B panel width).
    pub const fn nr(self) -> usize {
        match self {
            Family::Scalar => 8,
            Family::Avx2 => 16,
            Family::Avx512 => 32,
        }
    }
}

/// One tile's operands, as raw pointers (the safe drivers check every extent); the
/// residual and C hold `E` values, the B panel `B` values (`E` unless a driver widened
/// an f16 panel to f32 once for many tiles).
#[derive(Clone, Copy, Debug)]
pub struct TileArgs<E: TileElem = f32, B: TileElem = E> {
    /// Taps (groups of `kc` reduction steps with their own A rows).
    pub taps: usize,
    /// Reduction steps per tap.
    pub kc: usize,
    /// `taps * MR` row pointers, tap-major (`a[t * MR + r]`), each valid for `kc` reads;
    /// only rows `r < R` are read.
    pub a: *const *const f32,
    /// Start of the B panel: `taps * kc * NR` values.
    pub b: *const B,
    /// Bias for this tile's columns (`cols` values), or null.
    pub bias: *const f32,
    /// Residual row 0 of this tile at its first column, or null; row `r` at
    /// `res + r * res_stride`, `cols` values each.
    pub res: *const E,
    /// Residual row stride.
    pub res_stride: usize,
    /// Activation applied last.
    pub act: Activation,
    /// C row 0 of this tile at its first column; row `r` at `c + r * ldc`.
    pub c: *mut E,
    /// C row stride.
    pub ldc: usize,
    /// Valid columns, `1..=NR`.
    pub cols: usize,
    /// The other half of an interleaved output, or null (the plain store): row `r` at
    /// `ilv + r * ilv_stride`, `cols` values each. When set, C row `r` receives `2 *
    /// cols` values: `ilv`'s column `j` at C column `2j`, the tile's column `j` at `2j +
    /// 1`. f32 tiles only (the f16 drivers pass null).
    pub ilv: *const E,
    /// Row stride of `ilv`.
    pub ilv_stride: usize,
}

// Only the x86 kernels step from panel to panel themselves.
#[cfg(target_arch = "x86_64")]
impl<E: TileElem, B: TileElem> TileArgs<E, B> {
    /// Steps these arguments from one panel's tile to the next one's on the same rows:
    /// B by `stride` values, C by `nr` columns (`2 * nr` interleaved, `il`), and bias,
    /// residual and `ilv` (where set) by `nr`. Wrapping arithmetic, so a step past
    /// the last panel is harmless until dereferenced.
    #[inline(always)]
    fn next_panel(&mut self, nr: usize, stride: usize, il: bool) {
        let step = |p: *const E| if p.is_null() { p } else { p.wrapping_add(nr) };
        self.b = self.b.wrapping_add(stride);
        self.c = self.c.wrapping_add(if il { 2 * nr } else { nr });
        if !self.bias.is_null() {
            self.bias = self.bias.wrapping_add(nr);
        }
        self.res = step(self.res);
        self.ilv = step(self.ilv);
    }
}

macro_rules! dispatch_rows {
    ($rows:expr, $v:literal, $il:literal, $kern:ident, $t:expr, [$($r:literal)*]) => {
        match $rows {
            $($r => $kern::<$r, $v, $il, E, B>($t),)*
            _ => unreachable!("tile rows out of range"),
        }
    };
}

/// [`dispatch_rows`] for the interleaving (`true`) or plain (`false`) store: a const of
/// the whole tile kernel, so each kernel has one store loop and keeps its accumulators
/// in registers (with the choice a runtime branch inside one kernel, LLVM kept the
/// accumulator array in memory and stored it on every K step: every f32 GEMM ran 2x
/// slower).
macro_rules! dispatch_il {
    ($il:expr, $rows:expr, $v:literal, $kern:ident, $t:expr, $rs:tt) => {
        if $il {
            dispatch_rows!($rows, $v, true, $kern, $t, $rs)
        } else {
            dispatch_rows!($rows, $v, false, $kern, $t, $rs)
        }
    };
}

/// Runs the `family` microkernel on a `rows x t.cols` tile.
///
/// # Safety
/// `family.isa()` must be supported by the CPU; `1 <= rows <= family.mr()`,
/// `1 <= t.cols <= family.nr()`, and every pointer in `t` must be valid for the
/// extents documented on [`TileArgs`] (reads for `a`, `b`, `bias`, `res`, `ilv`; writes
/// of `cols` values, or `2 * cols` with `ilv`, on each of `rows` rows for `c`).
#[inline]
pub unsafe fn run_tile<E: TileElem, B: TileElem>(family: Family, rows: usize, t: &TileArgs<E, B>) {
    let il = !t.ilv.is_null();
    match family {
        Family::Scalar => {
            // SAFETY: forwarded contract; the portable kernel needs no CPU feature.
            unsafe { dispatch_il!(il, rows, 1, scalar_tile, t, [1 2 3 4]) }
        }
        #[cfg(target_arch = "x86_64")]
        Family::Avx2 => {
            // SAFETY: forwarded contract, which includes AVX2 + FMA (+ F16C, which
            // `Isa::Avx2` requires) support.
            unsafe {
                if t.cols > 8 {
                    dispatch_il!(il, rows, 2, avx2_tile, t, [1 2 3 4 5 6])
                } else {
                    dispatch_il!(il, rows, 1, avx2_tile, t, [1 2 3 4 5 6])
                }
            }
        }
        #[cfg(target_arch = "x86_64")]
        Family::Avx512 => {
            // SAFETY: forwarded contract, which includes AVX-512F/BW/VL support.
            unsafe {
                if t.cols > 16 {
                    dispatch_il!(il, rows, 2, avx512_tile, t, [1 2 3 4 5 6 7 8 9 10 11 12 13 14])
                } else {
                    dispatch_il!(il, rows, 1, avx512_tile, t, [1 2 3 4 5 6 7 8 9 10 11 12 13 14])
                }
            }
        }
        #[cfg(not(target_arch = "x86_64"))]
        _ => unreachable!("x86 family on a non-x86 target"),
    }
}

/// Whether `family` runs a row of full panels in one call ([`run_tile_panels`]).
pub fn has_panel_runs(family: Family) -> bool {
    cfg!(target_arch = "x86_64") && family == Family::Avx2
}

/// Runs the `rows x NR` tiles of `panels` consecutive full panels: `t` is the first
/// (its `cols == NR`), panel `j`'s B at `t.b + j * stride` and its columns `j * NR`
/// further right (C `2 * j * NR` when interleaved). The same kernel as [`run_tile`],
/// tile after tile, so the same bits; what it saves is the driver's per-tile work
/// (rebuilding the arguments, dispatching on family, rows and store), which shows on
/// short-K layers: best of 200 calls, alternated, 16384 x 16 x 64 494-498 -> 485 us,
/// 256 x 112 x 672 402-403 -> 390-391 us, most other layer shapes within 1%; over 5
/// alternated runs MobileNetV3 at 1 thread 7.98 -> 7.90 ms and ShuffleNetV2 5.47 ->
/// 5.39 ms (medians).
///
/// # Safety
/// As [`run_tile`] for each of the `panels` tiles; [`has_panel_runs`] holds for
/// `family`.
pub unsafe fn run_tile_panels<E: TileElem, B: TileElem>(
    family: Family,
    rows: usize,
    t: &TileArgs<E, B>,
    panels: usize,
    stride: usize,
) {
    debug_assert!(has_panel_runs(family) && t.cols == family.nr());
    let il = !t.ilv.is_null();
    #[cfg(target_arch = "x86_64")]
    // SAFETY: forwarded contract (AVX2 + FMA + F16C, as `Isa::Avx2` requires).
    unsafe {
        macro_rules! rows {
            ($il:literal) => {
                match rows {
                    1 => avx2_panels::<1, $il, E, B>(t, panels, stride),
                    2 => avx2_panels::<2, $il, E, B>(t, panels, stride),
                    3 => avx2_panels::<3, $il, E, B>(t, panels, stride),
                    4 => avx2_panels::<4, $il, E, B>(t, panels, stride),
                    5 => avx2_panels::<5, $il, E, B>(t, panels, stride),
                    6 => avx2_panels::<6, $il, E, B>(t, panels, stride),
                    _ => unreachable!("tile rows out of range"),
                }
            };
        }
        if il {
            rows!(true)
        } else {
            rows!(false)
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        let _ = (family, rows, t, panels, stride, il);
        unreachable!("AVX2 panel runs on a non-x86 target")
    }
}

/// Rows of the tall tile [`run_tall_half_tile`] runs on a half-width AVX2 panel.
pub const AVX2_TALL_MR: usize = 12;

/// Whether `family` has a tall tile for a right-edge panel of `cols` columns: AVX2,
/// at most half its panel. There the `6 x 8` tile keeps only 6 accumulators, fewer than
/// the FMA pipes' latency x throughput (8 on Zen 3), so the FMAs wait on each other;
/// `12 x 8` keeps 12.
pub fn has_tall_half_tile(family: Family, cols: usize) -> bool {
    cfg!(target_arch = "x86_64") && family == Family::Avx2 && cols <= 8
}

/// Runs the `rows x t.cols` tile of a right-edge panel with the tall AVX2 kernel.
///
/// # Safety
/// As [`run_tile`], except `1 <= rows <= AVX2_TALL_MR`; [`has_tall_half_tile`] holds
/// for `family` and `t.cols`, and `t.taps == 1` (the row pointers are `t.a[0..rows]`).
#[inline]
pub unsafe fn run_tall_half_tile<E: TileElem, B: TileElem>(
    family: Family,
    rows: usize,
    t: &TileArgs<E, B>,
) {
    debug_assert!(has_tall_half_tile(family, t.cols) && t.taps == 1);
    let il = !t.ilv.is_null();
    #[cfg(target_arch = "x86_64")]
    // SAFETY: forwarded contract (AVX2 + FMA + F16C, as `Isa::Avx2` requires).
    unsafe {
        dispatch_il!(il, rows, 1, avx2_tile, t, [1 2 3 4 5 6 7 8 9 10 11 12])
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        let _ = (family, rows, il);
        unreachable!("tall AVX2 tile on a non-x86 target")
    }
}

/// Panels a one-row product multiplies side by side ([`run_row_tiles`]).
pub const ROW_PANELS: usize = 4;

/// How far ahead of the row in use the x86 f32 GEMM tiles (here and in the Winograd
/// tile GEMMs) prefetch their B panel, in bytes of f32 rows (f16 panels, where they
/// prefetch, go the same number of rows ahead: half the bytes). Panels that stream from L3 or DRAM need
/// each line asked for about a DRAM latency early, which 1 KB was not. Against 1 KB
/// (Zen 5, batch 1, best of 5-6 alternated runs, BENCHMARKS.md): ResNet18 14.8 ->
/// 12.0 ms on 1 thread, 8.2-8.5 -> 6.9-7.2 ms on 2; MobileNetV3 3% at most.
#[cfg(target_arch = "x86_64")]
pub(crate) const PREFETCH_AHEAD_BYTES: usize = 8 * 1024;

/// Whether `family` has the multi-panel one-row kernel for a panel of `cols` columns:
/// the x86 families, on panels wider than half of `NR` (two vectors a panel).
///
/// A one-row tile (a GEMV: the SE block's two small linears, the descriptor head at
/// batch 1) keeps only two accumulators and walks one panel at a time: each K step
/// waits on the previous FMA and one panel is one memory stream. Side by side, four
/// panels keep 8 accumulators and 4 streams in flight.
pub fn has_row_tiles(family: Family, cols: usize) -> bool {
    cfg!(target_arch = "x86_64") && family != Family::Scalar && 2 * cols > family.nr()
}

/// Runs the one-row tiles `ts` (at most [`ROW_PANELS`], each with its own panel and
/// output columns, all with the same `taps`, `kc` and A row pointers) in one pass over
/// K. Each column's accumulator takes the same FMAs in the same order as in
/// [`run_tile`], and the same epilogue, so results are bit-identical to it.
///
/// # Safety
/// As [`run_tile`] with `rows == 1`, for every tile of `ts`; `1 <= ts.len() <=
/// ROW_PANELS` and [`has_row_tiles`] holds for `family` and each tile's `cols`.
pub unsafe fn run_row_tiles<E: TileElem, B: TileElem>(family: Family, ts: &[TileArgs<E, B>]) {
    debug_assert!((1..=ROW_PANELS).contains(&ts.len()));
    debug_assert!(ts
        .iter()
        .all(|t| has_row_tiles(family, t.cols) && t.taps == ts[0].taps && t.kc == ts[0].kc));
    let il = !ts[0].ilv.is_null();
    macro_rules! groups {
        ($kern:ident) => {
            match (ts.len(), il) {
                (1, false) => $kern::<1, false, E, B>(ts),
                (2, false) => $kern::<2, false, E, B>(ts),
                (3, false) => $kern::<3, false, E, B>(ts),
                (4, false) => $kern::<4, false, E, B>(ts),
                (1, true) => $kern::<1, true, E, B>(ts),
                (2, true) => $kern::<2, true, E, B>(ts),
                (3, true) => $kern::<3, true, E, B>(ts),
                (4, true) => $kern::<4, true, E, B>(ts),
                _ => unreachable!("row tiles: {} panels", ts.len()),
            }
        };
    }
    match family {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: forwarded contract (AVX2 + FMA + F16C, as `Isa::Avx2` requires).
        Family::Avx2 => unsafe { groups!(avx2_row) },
        #[cfg(target_arch = "x86_64")]
        // SAFETY: forwarded contract (AVX-512F/BW/VL).
        Family::Avx512 => unsafe { groups!(avx512_row) },
        _ => unreachable!("no row tiles for {family:?}"),
    }
}

/// A strip of whole row tiles of a one-tap product over a block of panels, run in
/// one call by [`run_gemm_strip`].
#[derive(Clone, Copy, Debug)]
pub struct Strip {
    /// A row 0 of the strip; row `i` at `a + i * lda`, each valid for `kc` reads.
    pub a: *const f32,
    /// A row stride.
    pub lda: usize,
    /// Row tiles of `MR` rows (even when `tall`).
    pub tiles: usize,
    /// Panels of the block, all full but maybe the last.
    pub panels: usize,
    /// B values from one panel to the next.
    pub stride: usize,
    /// Columns of the block's last panel, `1..=NR`.
    pub last_cols: usize,
    /// Run a last panel of at most half `NR` columns as tall tiles
    /// ([`run_tall_half_tile`]) on every even row tile, over it and the next (AVX2
    /// only: the one family with tall tiles).
    pub tall: bool,
}

/// Whether `family` runs a plain GEMM's whole row tiles in one call per panel block
/// ([`run_gemm_strip`]).
pub fn has_gemm_strips(family: Family) -> bool {
    cfg!(target_arch = "x86_64") && matches!(family, Family::Avx2 | Family::Avx512)
}

/// Runs `s.tiles` consecutive `MR`-row tiles of a one-tap product over `s.panels`
/// consecutive panels: tile (row tile `i`, panel `j`) reads A rows `i * MR ..` of the
/// strip and B at `t.b + j * s.stride`, and writes C rows `i * MR ..` from `t.c` (row
/// stride `t.ldc`) at columns `j * NR ..` (`2 * j * NR ..` interleaved); bias,
/// residual and `ilv` advance alike. `t` is the first tile's arguments (its `a` and
/// `cols` are not read).
///
/// The same accumulation and epilogue per output as [`run_tile`], so the same bits;
/// what it saves is the driver's per-tile work (row pointers, arguments, dispatch on
/// family, rows, store and activation): a tile of a 16-deep GEMM took 800
/// instructions and takes 593 (callgrind, 16384 x 16 x 16).
///
/// # Safety
/// As [`run_tile`] for every tile, the A rows as [`Strip::a`] says; when `s.tall`,
/// `s.tiles` is even and `s.last_cols <= NR / 2`; [`has_gemm_strips`] holds for
/// `family`.
pub unsafe fn run_gemm_strip<E: TileElem, B: TileElem>(
    family: Family,
    t: &TileArgs<E, B>,
    s: &Strip,
) {
    debug_assert!(has_gemm_strips(family) && t.taps == 1);
    debug_assert!(!s.tall || (s.tiles.is_multiple_of(2) && 2 * s.last_cols <= family.nr()));
    debug_assert!(
        !s.tall || has_tall_half_tile(family, s.last_cols),
        "tall strip tiles need the family's tall half-tile kernel"
    );
    #[cfg(target_arch = "x86_64")]
    match (family, t.ilv.is_null()) {
        // SAFETY: forwarded contract (AVX2 + FMA + F16C, as `Isa::Avx2` requires).
        (Family::Avx2, true) => unsafe { x86::avx2_strip::<false, E, B>(t, s) },
        // SAFETY: as above.
        (Family::Avx2, false) => unsafe { x86::avx2_strip::<true, E, B>(t, s) },
        // SAFETY: forwarded contract (AVX-512F/BW/VL; `s.tall` is never set, as
        // `has_tall_half_tile` is false for this family).
        (Family::Avx512, true) => unsafe { x86::avx512_strip::<false, E, B>(t, s) },
        // SAFETY: as above.
        (Family::Avx512, false) => unsafe { x86::avx512_strip::<true, E, B>(t, s) },
        _ => unreachable!("no GEMM strips for {family:?}"),
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        let _ = (family, t, s);
        unreachable!("GEMM strips on a non-x86 target")
    }
}

/// Portable kernel: `R x 8` with `wide::f32x8` accumulators (SSE2 pairs on x86-64,
/// NEON pairs on aarch64).
///
/// # Safety
/// As [`run_tile`] with `R <= 4`, `t.cols <= 8`; `IL` iff `t.ilv` is set.
#[inline(always)]
unsafe fn scalar_tile<const R: usize, const V: usize, const IL: bool, E: TileElem, B: TileElem>(
    t: &TileArgs<E, B>,
) {
    use wide::f32x8;
    const MR: usize = Family::Scalar.mr();
    const NR: usize = Family::Scalar.nr();
    let mut acc = [f32x8::ZERO; R];
    // SAFETY: `b` holds `taps * kc * NR` values (contract).
    let panel = unsafe { std::slice::from_raw_parts(t.b, t.taps * t.kc * NR) };
    for tap in 0..t.taps {
        let mut a: [&[f32]; R] = [&[]; R];
        for (r, row) in a.iter_mut().enumerate() {
            // SAFETY: `a` holds `taps * MR` pointers, rows `r < R` valid for `kc` reads.
            *row = unsafe { std::slice::from_raw_parts(*t.a.add(tap * MR + r), t.kc) };
        }
        let bt = &panel[tap * t.kc * NR..(tap + 1) * t.kc * NR];
        for (kk, bw) in bt.chunks_exact(NR).enumerate() {
            let bv = f32x8::new(std::array::from_fn(|j| bw[j].to_f32()));
            for (accr, ar) in acc.iter_mut().zip(&a) {
                *accr = f32x8::splat(ar[kk]).mul_add(bv, *accr);
            }
        }
    }
    let cols = t.cols;
    let bias: &[f32] = if t.bias.is_null() {
        &[]
    } else {
        // SAFETY: a non-null bias holds `cols` values (contract).
        unsafe { std::slice::from_raw_parts(t.bias, cols) }
    };
    for (r, accr) in acc.iter().enumerate() {
        let mut v = accr.to_array();
        let v = &mut v[..cols];
        for (x, &b) in v.iter_mut().zip(bias) {
            *x += b;
        }
        if !t.res.is_null() {
            // SAFETY: residual row `r < R` holds `cols` values (contract).
            let res = unsafe { std::slice::from_raw_parts(t.res.add(r * t.res_stride), cols) };
            for (x, &y) in v.iter_mut().zip(res) {
                *x += y.to_f32();
            }
        }
        t.act.apply_slice(v);
        if !IL {
            // SAFETY: C row `r < R` is valid for `cols` writes and aliases no input
            // (contract).
            let out = unsafe { std::slice::from_raw_parts_mut(t.c.add(r * t.ldc), cols) };
            for (o, &x) in out.iter_mut().zip(v.iter()) {
                *o = E::from_f32(x);
            }
        } else {
            // SAFETY: `ilv` row `r` holds `cols` values, and C row `r` is valid for
            // `2 * cols` writes aliasing no input (contract).
            let (x, out) = unsafe {
                (
                    std::slice::from_raw_parts(t.ilv.add(r * t.ilv_stride), cols),
                    std::slice::from_raw_parts_mut(t.c.add(r * t.ldc), 2 * cols),
                )
            };
            for ((pair, &u), &y) in out.chunks_exact_mut(2).zip(x).zip(v.iter()) {
                pair[0] = u;
                pair[1] = E::from_f32(y);
            }
        }
    }
}

#[cfg(target_arch = "x86_64")]
use x86::{avx2_panels, avx2_row, avx2_tile, avx512_row, avx512_tile};

#[cfg(target_arch = "x86_64")]
mod x86 {
    // Index loops over the const-size accumulator arrays are what LLVM fully unrolls
    // into one register per element; iterator chains obscure that.
    #![allow(clippy::needless_range_loop)]

    use super::{Family, Strip, TileArgs, TileElem};
    use crate::convert_f16::x86::{ld_h8i, st_h8i, ROUND, ROUND_F16C};
    use crate::simd::store_prefix_ps;
    use crate::Activation;
    use std::arch::x86_64::*;

    use super::PREFETCH_AHEAD_BYTES;

    /// [`PREFETCH_AHEAD_BYTES`] in the AVX-512 tiles' B rows (64 rows of 32 f32).
    const PREFETCH_ROWS: usize = PREFETCH_AHEAD_BYTES / (Family::Avx512.nr() * 4);

    /// [`PREFETCH_AHEAD_BYTES`] in the AVX2 tiles' B rows (128 rows of 16 f32).
    const PREFETCH_ROWS_AVX2: usize = PREFETCH_AHEAD_BYTES / (Family::Avx2.nr() * 4);

    /// `$body` once for each listed index below `$n` (a const), bound as `$i`: a loop
    /// unrolled at expansion time, whatever LLVM's unroll threshold.
    macro_rules! unroll {
        ($i:ident < $n:expr, [$($k:literal)*], $body:block) => {
            $(
                if $k < $n {
                    let $i: usize = $k;
                    $body
                }
            )*
        };
    }

    const ACT_NONE: u8 = 0;
    const ACT_RELU: u8 = 1;
    const ACT_HSWISH: u8 = 2;
    const ACT_HSIGMOID: u8 = 3;

    /// `$body` with `$a` bound to the `ACT_*` const of the activation `$act`: one
    /// monomorphised body per activation, picked by one runtime match.
    macro_rules! with_act {
        ($act:expr, $a:ident => $body:expr) => {
            match $act {
                Activation::None => {
                    const $a: u8 = ACT_NONE;
                    $body
                }
                Activation::Relu => {
                    const $a: u8 = ACT_RELU;
                    $body
                }
                Activation::Hardswish => {
                    const $a: u8 = ACT_HSWISH;
                    $body
                }
                Activation::Hardsigmoid => {
                    const $a: u8 = ACT_HSIGMOID;
                    $body
                }
            }
        };
    }

    /// AVX-512 kernel: `R x 32` (`V = 2`) or `R x 16` (`V = 1`) accumulators.
    ///
    /// # Safety
    /// As `run_tile` with `R <= 14`, `t.cols <= 16 * V`, and `t.cols > 16` when `V == 2`;
    /// `IL` iff `t.ilv` is set.
    #[target_feature(enable = "avx512f,avx512bw,avx512vl,fma")]
    pub unsafe fn avx512_tile<
        const R: usize,
        const V: usize,
        const IL: bool,
        E: TileElem,
        B: TileElem,
    >(
        t: &TileArgs<E, B>,
    ) {
        const MR: usize = Family::Avx512.mr();
        const NR: usize = Family::Avx512.nr();
        let mut acc = [[_mm512_setzero_ps(); V]; R];
        for tap in 0..t.taps {
            let mut a = [std::ptr::null::<f32>(); R];
            for r in 0..R {
                // SAFETY: `a` holds `taps * MR` pointers (contract).
                a[r] = unsafe { *t.a.add(tap * MR + r) };
            }
            // SAFETY: tap `tap`'s rows and its `kc` rows of the panel (contract).
            acc = unsafe { avx512_k::<R, V, B>(acc, &a, t.b.wrapping_add(tap * t.kc * NR), t.kc) };
        }
        // SAFETY: forwarded contract (C, bias and residual extents).
        unsafe { with_act!(t.act, ACT => epilogue512::<R, V, ACT, IL, E, B>(acc, t)) }
    }

    /// `kc` reduction steps of an `R x 16V` AVX-512 tile: A rows `a`, the panel's rows
    /// from `b` (the K loop of [`avx512_tile`] and [`avx512_strip`]).
    ///
    /// Not a `target_feature` function, so that it can be `#[inline(always)]`: it is
    /// only called from AVX-512 kernels, where its intrinsics inline.
    ///
    /// # Safety
    /// Each `a[r]` is valid for `kc` reads and `b` for `kc * NR`; AVX-512F/BW/VL and FMA
    /// are available.
    #[inline(always)]
    unsafe fn avx512_k<const R: usize, const V: usize, B: TileElem>(
        mut acc: [[__m512; V]; R],
        a: &[*const f32; R],
        mut b: *const B,
        kc: usize,
    ) -> [[__m512; V]; R] {
        const NR: usize = Family::Avx512.nr();
        for kk in 0..kc {
            let mut bv = [_mm512_setzero_ps(); V];
            for v in 0..V {
                // SAFETY: `b` is at panel row `kk`; `16 * v + 16 <= NR`.
                bv[v] = unsafe {
                    if B::HALF {
                        _mm512_cvtph_ps(_mm256_loadu_si256(b.add(16 * v) as *const __m256i))
                    } else {
                        _mm512_loadu_ps(b.add(16 * v) as *const f32)
                    }
                };
            }
            // Prefetch the B row `PREFETCH_ROWS` steps ahead, both lines (see
            // `PREFETCH_AHEAD_BYTES`). A prefetch never faults, so running past the
            // panel's end is harmless (and the address is never dereferenced). A
            // half row is one line.
            let ahead = b.wrapping_add(PREFETCH_ROWS * NR);
            _mm_prefetch::<_MM_HINT_T0>(ahead as *const i8);
            if !B::HALF {
                _mm_prefetch::<_MM_HINT_T0>(ahead.wrapping_add(16) as *const i8);
            }
            for r in 0..R {
                // SAFETY: row pointer `r` is valid for `kc` reads (contract).
                let x = _mm512_set1_ps(unsafe { *a[r].add(kk) });
                for v in 0..V {
                    acc[r][v] = _mm512_fmadd_ps(x, bv[v], acc[r][v]);
                }
            }
            // SAFETY: stays within (or one past) the panel.
            b = unsafe { b.add(NR) };
        }
        acc
    }

    /// Row tile `i` of strip `s` (of `MR`-row tiles): its A row pointers, and `t` moved
    /// to the tile of its rows and the strip's first panel (C, residual and `ilv` rows
    /// from `i * MR`; `nr` columns).
    #[inline(always)]
    fn strip_row_tile<const MR: usize, E: TileElem, B: TileElem>(
        t: &TileArgs<E, B>,
        s: &Strip,
        i: usize,
        nr: usize,
    ) -> ([*const f32; MR], TileArgs<E, B>) {
        let step = |p: *const E, by: usize| if p.is_null() { p } else { p.wrapping_add(by) };
        let base = s.a.wrapping_add(i * MR * s.lda);
        let mut u = *t;
        u.c = t.c.wrapping_add(i * MR * t.ldc);
        u.res = step(t.res, i * MR * t.res_stride);
        u.ilv = step(t.ilv, i * MR * t.ilv_stride);
        u.cols = nr;
        (std::array::from_fn(|r| base.wrapping_add(r * s.lda)), u)
    }

    /// `run_gemm_strip` on AVX-512: the activation picked once for the whole strip.
    ///
    /// # Safety
    /// As `run_gemm_strip` (never `s.tall`); `IL` iff `t.ilv` is set.
    #[target_feature(enable = "avx512f,avx512bw,avx512vl,fma")]
    pub unsafe fn avx512_strip<const IL: bool, E: TileElem, B: TileElem>(
        t: &TileArgs<E, B>,
        s: &Strip,
    ) {
        // SAFETY: forwarded contract.
        unsafe { with_act!(t.act, ACT => avx512_strip_act::<ACT, IL, E, B>(t, s)) }
    }

    /// The strip loop of [`avx512_strip`] for one activation: row tile after row tile,
    /// and within one the block's panels left to right, each tile [`avx512_k`] and
    /// [`epilogue512`] as in [`avx512_tile`] (a last panel of at most 16 columns with
    /// one vector a row).
    ///
    /// # Safety
    /// As `run_gemm_strip` (never `s.tall`); `IL` iff `t.ilv` is set.
    #[target_feature(enable = "avx512f,avx512bw,avx512vl,fma")]
    #[inline]
    unsafe fn avx512_strip_act<const ACT: u8, const IL: bool, E: TileElem, B: TileElem>(
        t: &TileArgs<E, B>,
        s: &Strip,
    ) {
        const MR: usize = Family::Avx512.mr();
        const NR: usize = Family::Avx512.nr();
        let last = s.panels - 1;
        for i in 0..s.tiles {
            let (a, mut u) = strip_row_tile::<MR, E, B>(t, s, i, NR);
            for _ in 0..last {
                // SAFETY: a full tile (row tile `i`, a panel before the last) inside the
                // extents the caller guarantees.
                unsafe {
                    let acc = avx512_k::<MR, 2, B>([[_mm512_setzero_ps(); 2]; MR], &a, u.b, u.kc);
                    epilogue512::<MR, 2, ACT, IL, E, B>(acc, &u);
                }
                u.next_panel(NR, s.stride, IL);
            }
            u.cols = s.last_cols;
            // SAFETY: the last panel's tile of row tile `i`, inside the extents the
            // caller guarantees.
            unsafe {
                if u.cols > 16 {
                    let acc = avx512_k::<MR, 2, B>([[_mm512_setzero_ps(); 2]; MR], &a, u.b, u.kc);
                    epilogue512::<MR, 2, ACT, IL, E, B>(acc, &u);
                } else {
                    let acc = avx512_k::<MR, 1, B>([[_mm512_setzero_ps(); 1]; MR], &a, u.b, u.kc);
                    epilogue512::<MR, 1, ACT, IL, E, B>(acc, &u);
                }
            }
        }
    }

    /// Bias, residual, activation `ACT` and the masked store of an `R x 16V` tile
    /// (interleaved with `t.ilv` when `IL`). The activation and the
    /// interleave are consts so the loops have no branch and unroll fully, keeping every
    /// accumulator in its register (a dynamically indexed tile would live in memory,
    /// and so would the K loop's accumulators).
    ///
    /// # Safety
    /// As [`avx512_tile`].
    #[target_feature(enable = "avx512f,avx512bw,avx512vl,fma")]
    #[inline]
    unsafe fn epilogue512<
        const R: usize,
        const V: usize,
        const ACT: u8,
        const IL: bool,
        E: TileElem,
        B: TileElem,
    >(
        mut acc: [[__m512; V]; R],
        t: &TileArgs<E, B>,
    ) {
        let mut mask = [0 as __mmask16; V];
        // Interleaved stores: vector `v`'s `n` columns become `2n` values, the low 16
        // (pairs 0..8) and the high 16 (pairs 8..16) of them stored under these masks.
        // Halves: all `2n` of them under one 32-lane mask.
        let (mut ilo, mut ihi) = ([0 as __mmask16; V], [0 as __mmask16; V]);
        let mut imask = [0 as __mmask32; V];
        for v in 0..V {
            let n = t.cols.saturating_sub(16 * v).min(16);
            mask[v] = ((1u32 << n) - 1) as __mmask16;
            ilo[v] = ((1u32 << (2 * n).min(16)) - 1) as __mmask16;
            ihi[v] = ((1u32 << (2 * n).saturating_sub(16)) - 1) as __mmask16;
            imask[v] = ((1u64 << (2 * n)) - 1) as __mmask32;
        }
        // `vpermt2ps` indices: lane `2i` takes `x[i]` (first operand), `2i + 1` takes
        // `y[i]` (second operand, indices 16..32).
        let idx_lo = _mm512_setr_epi32(0, 16, 1, 17, 2, 18, 3, 19, 4, 20, 5, 21, 6, 22, 7, 23);
        let idx_hi =
            _mm512_setr_epi32(8, 24, 9, 25, 10, 26, 11, 27, 12, 28, 13, 29, 14, 30, 15, 31);
        // The 16-bit form for halves: lane `2i` takes `x[i]`, `2i + 1` takes `y[i]`
        // (the second operand's lanes are 32..64).
        let idx_h = _mm512_set_epi16(
            47, 15, 46, 14, 45, 13, 44, 12, 43, 11, 42, 10, 41, 9, 40, 8, 39, 7, 38, 6, 37, 5, 36,
            4, 35, 3, 34, 2, 33, 1, 32, 0,
        );
        if !t.bias.is_null() {
            for v in 0..V {
                // SAFETY: bias holds `cols` values; masked-off lanes are not accessed, and
                // `16 * v < cols` for every `v < V`.
                let bias = unsafe { _mm512_maskz_loadu_ps(mask[v], t.bias.add(16 * v)) };
                for r in 0..R {
                    acc[r][v] = _mm512_add_ps(acc[r][v], bias);
                }
            }
        }
        if !t.res.is_null() {
            for r in 0..R {
                for v in 0..V {
                    // SAFETY: residual row `r` holds `cols` values; lanes past `cols` are
                    // masked off (not accessed).
                    let res = unsafe {
                        let p = t.res.add(r * t.res_stride + 16 * v);
                        if E::HALF {
                            _mm512_cvtph_ps(_mm256_maskz_loadu_epi16(mask[v], p as *const i16))
                        } else {
                            _mm512_maskz_loadu_ps(mask[v], p as *const f32)
                        }
                    };
                    acc[r][v] = _mm512_add_ps(acc[r][v], res);
                }
            }
        }
        let (zero, one) = (_mm512_setzero_ps(), _mm512_set1_ps(1.0));
        let (sixth, half) = (_mm512_set1_ps(1.0 / 6.0), _mm512_set1_ps(0.5));
        for r in 0..R {
            for v in 0..V {
                let x = acc[r][v];
                // Hard-swish as `x * clamp(x / 6 + 1 / 2, 0, 1)`: PyTorch's
                // `x * relu6(x + 3) / 6` up to rounding.
                let y = match ACT {
                    ACT_RELU => _mm512_max_ps(x, zero),
                    ACT_HSWISH | ACT_HSIGMOID => {
                        let s = _mm512_min_ps(
                            _mm512_max_ps(_mm512_fmadd_ps(x, sixth, half), zero),
                            one,
                        );
                        if ACT == ACT_HSWISH {
                            _mm512_mul_ps(x, s)
                        } else {
                            s
                        }
                    }
                    _ => x,
                };
                if IL {
                    acc[r][v] = y;
                    continue;
                }
                // SAFETY: C row `r` is valid for `cols` writes; lanes past `cols` masked.
                unsafe {
                    let p = t.c.add(r * t.ldc + 16 * v);
                    if E::HALF {
                        let h = _mm512_cvtps_ph::<ROUND>(y);
                        _mm256_mask_storeu_epi16(p as *mut i16, mask[v], h)
                    } else {
                        _mm512_mask_storeu_ps(p as *mut f32, mask[v], y)
                    }
                };
            }
        }
        if IL {
            // Unrolled by the macro, not left to LLVM: a rolled loop would index the
            // tile dynamically and so keep it (and the K loop's accumulators) in memory.
            unroll!(r < R, [0 1 2 3 4 5 6 7 8 9 10 11 12 13], {
                unroll!(v < V, [0 1], {
                    let y = acc[r][v];
                    // SAFETY: `ilv` row `r` holds `cols` values and C row `r` is valid
                    // for `2 * cols` writes; masked-off lanes are not accessed.
                    unsafe {
                        let x = t.ilv.add(r * t.ilv_stride + 16 * v);
                        if E::HALF {
                            // Pairs of halves in one `vpermt2w`: `x` exact, no round
                            // trip through f32; 32 lanes under one mask.
                            let x = _mm256_maskz_loadu_epi16(mask[v], x as *const i16);
                            let y = _mm512_castsi256_si512(_mm512_cvtps_ph::<ROUND>(y));
                            let pairs = _mm512_permutex2var_epi16(
                                _mm512_castsi256_si512(x),
                                idx_h,
                                y,
                            );
                            let p = t.c.add(r * t.ldc + 32 * v) as *mut i16;
                            _mm512_mask_storeu_epi16(p, imask[v], pairs);
                        } else {
                            let x = _mm512_maskz_loadu_ps(mask[v], x as *const f32);
                            let p = t.c.add(r * t.ldc + 32 * v) as *mut f32;
                            let lo = _mm512_permutex2var_ps(x, idx_lo, y);
                            let hi = _mm512_permutex2var_ps(x, idx_hi, y);
                            _mm512_mask_storeu_ps(p, ilo[v], lo);
                            _mm512_mask_storeu_ps(p.add(16), ihi[v], hi);
                        }
                    }
                });
            });
        }
    }

    /// Loads 8 values at `p`: plain for a full tile, masked (masked-off lanes are not
    /// accessed) at the right edge.
    ///
    /// # Safety
    /// `p` valid for reads of the lanes `mask` (or, when `full`, all 8) selects.
    #[target_feature(enable = "avx2,fma")]
    #[inline]
    unsafe fn load256(p: *const f32, full: bool, mask: __m256i) -> __m256 {
        // SAFETY: forwarded contract.
        unsafe {
            if full {
                _mm256_loadu_ps(p)
            } else {
                _mm256_maskload_ps(p, mask)
            }
        }
    }

    /// Loads the first `n` (1..=8) of 8 `E` values at `p` as f32 (for f32: the masked
    /// [`load256`]; for half: a whole load or a copy of `n` halves, then `vcvtph2ps`).
    ///
    /// # Safety
    /// `p` valid for `n` reads; `mask` selects the low `n` lanes.
    #[target_feature(enable = "avx2,fma,f16c")]
    #[inline]
    unsafe fn load256e<E: TileElem>(p: *const E, n: usize, mask: __m256i) -> __m256 {
        // SAFETY: forwarded contract.
        unsafe {
            if E::HALF {
                crate::convert_f16::x86::ld_h8(p as *const half::f16, n)
            } else {
                load256(p as *const f32, n == 8, mask)
            }
        }
    }

    /// AVX2 kernel: `R x 16` (`V = 2`) or `R x 8` (`V = 1`) accumulators.
    ///
    /// # Safety
    /// As `run_tile` with `R <= 6`, `t.cols <= 8 * V`, and `t.cols > 8` when `V == 2`;
    /// or, with `V == 1`, `R <= AVX2_TALL_MR` and `t.taps == 1` (as
    /// `run_tall_half_tile`); `IL` iff `t.ilv` is set.
    #[target_feature(enable = "avx2,fma,f16c")]
    pub unsafe fn avx2_tile<
        const R: usize,
        const V: usize,
        const IL: bool,
        E: TileElem,
        B: TileElem,
    >(
        t: &TileArgs<E, B>,
    ) {
        // SAFETY: forwarded contract (A rows, B panel).
        let acc = unsafe { avx2_acc::<R, V, E, B>(t) };
        // SAFETY: forwarded contract (C, bias and residual extents).
        unsafe { with_act!(t.act, ACT => epilogue256::<R, V, ACT, IL, E, B>(acc, t)) }
    }

    /// The K loop of [`avx2_tile`]: the tile's `R x V` accumulators, each the FMAs of
    /// its column over `taps * kc` steps in order from zero.
    ///
    /// Not a `target_feature` function, so that it can be `#[inline(always)]`: it is
    /// only called from AVX2 kernels, where its intrinsics inline.
    ///
    /// # Safety
    /// As [`avx2_tile`] (the A rows and the B panel); AVX2 + FMA + F16C are available.
    #[inline(always)]
    unsafe fn avx2_acc<const R: usize, const V: usize, E: TileElem, B: TileElem>(
        t: &TileArgs<E, B>,
    ) -> [[__m256; V]; R] {
        const MR: usize = Family::Avx2.mr();
        const NR: usize = Family::Avx2.nr();
        let mut acc = [[_mm256_setzero_ps(); V]; R];
        for tap in 0..t.taps {
            let mut a = [std::ptr::null::<f32>(); R];
            for r in 0..R {
                // SAFETY: `a` holds `taps * MR` pointers (contract).
                a[r] = unsafe { *t.a.add(tap * MR + r) };
            }
            // SAFETY: tap `tap`'s rows and its `kc` rows of the panel (contract).
            acc = unsafe { avx2_k::<R, V, B>(acc, &a, t.b.wrapping_add(tap * t.kc * NR), t.kc) };
        }
        acc
    }

    /// `kc` reduction steps of an `R x V` tile: A rows `a`, the panel's rows from `b`.
    ///
    /// # Safety
    /// Each `a[r]` is valid for `kc` reads and `b` for `kc * NR`; AVX2 + FMA + F16C are
    /// available (see [`avx2_acc`]).
    #[inline(always)]
    unsafe fn avx2_k<const R: usize, const V: usize, B: TileElem>(
        mut acc: [[__m256; V]; R],
        a: &[*const f32; R],
        mut b: *const B,
        kc: usize,
    ) -> [[__m256; V]; R] {
        const NR: usize = Family::Avx2.nr();
        for kk in 0..kc {
            let mut bv = [_mm256_setzero_ps(); V];
            for v in 0..V {
                // SAFETY: `b` is at panel row `kk`; `8 * v + 8 <= NR`.
                bv[v] = unsafe {
                    if B::HALF {
                        _mm256_cvtph_ps(_mm_loadu_si128(b.add(8 * v) as *const __m128i))
                    } else {
                        _mm256_loadu_ps(b.add(8 * v) as *const f32)
                    }
                };
            }
            // As on AVX-512, `PREFETCH_ROWS_AVX2` rows ahead (one line a row here).
            _mm_prefetch::<_MM_HINT_T0>(b.wrapping_add(PREFETCH_ROWS_AVX2 * NR) as *const i8);
            for r in 0..R {
                // SAFETY: row pointer `r` is valid for `kc` reads (contract).
                let x = _mm256_set1_ps(unsafe { *a[r].add(kk) });
                for v in 0..V {
                    acc[r][v] = _mm256_fmadd_ps(x, bv[v], acc[r][v]);
                }
            }
            // SAFETY: stays within (or one past) the panel.
            b = unsafe { b.add(NR) };
        }
        acc
    }

    /// `run_gemm_strip` on AVX2: the activation picked once for the whole strip.
    ///
    /// # Safety
    /// As `run_gemm_strip`; `IL` iff `t.ilv` is set.
    #[target_feature(enable = "avx2,fma,f16c")]
    pub unsafe fn avx2_strip<const IL: bool, E: TileElem, B: TileElem>(
        t: &TileArgs<E, B>,
        s: &Strip,
    ) {
        // SAFETY: forwarded contract.
        unsafe { with_act!(t.act, ACT => avx2_strip_act::<ACT, IL, E, B>(t, s)) }
    }

    /// The strip loop of [`avx2_strip`] for one activation: row tile after row tile,
    /// and within one the block's panels left to right, each tile [`avx2_acc`] and
    /// [`epilogue256`] as in [`avx2_tile`] (a half-width last panel as the tall
    /// `12 x 8` tile on even row tiles when `s.tall`, else `6 x 8`).
    ///
    /// # Safety
    /// As `run_gemm_strip`; `IL` iff `t.ilv` is set.
    #[target_feature(enable = "avx2,fma,f16c")]
    #[inline]
    unsafe fn avx2_strip_act<const ACT: u8, const IL: bool, E: TileElem, B: TileElem>(
        t: &TileArgs<E, B>,
        s: &Strip,
    ) {
        const MR: usize = Family::Avx2.mr();
        const NR: usize = Family::Avx2.nr();
        const TALL: usize = super::AVX2_TALL_MR;
        let zero = [[_mm256_setzero_ps(); 2]; MR];
        let last = s.panels - 1;
        for i in 0..s.tiles {
            let (a, mut u) = strip_row_tile::<MR, E, B>(t, s, i, NR);
            for _ in 0..last {
                // SAFETY: a full tile (row tile `i`, a panel before the last) inside the
                // extents the caller guarantees.
                unsafe {
                    let acc = avx2_k::<MR, 2, B>(zero, &a, u.b, u.kc);
                    epilogue256::<MR, 2, ACT, IL, E, B>(acc, &u);
                }
                u.next_panel(NR, s.stride, IL);
            }
            u.cols = s.last_cols;
            // SAFETY: the last panel's tile of row tile `i` (of rows `i * MR ..
            // i * MR + TALL` for the tall one, which `s.tall` allows on even row tiles
            // of an even count), inside the extents the caller guarantees.
            unsafe {
                if u.cols > 8 {
                    let acc = avx2_k::<MR, 2, B>(zero, &a, u.b, u.kc);
                    epilogue256::<MR, 2, ACT, IL, E, B>(acc, &u);
                } else if !s.tall {
                    let acc = avx2_k::<MR, 1, B>([[_mm256_setzero_ps(); 1]; MR], &a, u.b, u.kc);
                    epilogue256::<MR, 1, ACT, IL, E, B>(acc, &u);
                } else if i % 2 == 0 {
                    let a: [*const f32; TALL] =
                        std::array::from_fn(|r| a[0].wrapping_add(r * s.lda));
                    let acc = avx2_k::<TALL, 1, B>([[_mm256_setzero_ps(); 1]; TALL], &a, u.b, u.kc);
                    epilogue256::<TALL, 1, ACT, IL, E, B>(acc, &u);
                }
            }
        }
    }

    /// [`avx2_tile`] (two vectors) over `panels` consecutive full panels.
    ///
    /// # Safety
    /// As `run_tile_panels`.
    #[target_feature(enable = "avx2,fma,f16c")]
    pub unsafe fn avx2_panels<const R: usize, const IL: bool, E: TileElem, B: TileElem>(
        t: &TileArgs<E, B>,
        panels: usize,
        stride: usize,
    ) {
        const NR: usize = Family::Avx2.nr();
        let mut u = *t;
        for _ in 0..panels {
            // SAFETY: tile `j` lies inside the extents the caller guarantees.
            unsafe { avx2_tile::<R, 2, IL, E, B>(&u) };
            u.next_panel(NR, stride, IL);
        }
    }

    /// The one-row kernels of `run_row_tiles`, one per ISA (the same body over that
    /// ISA's vectors): `G` panels side by side, `G x 2` accumulators, each tile's own
    /// epilogue.
    macro_rules! row_kernel {
        (
            $(#[$doc:meta])*
            $name:ident, $feat:literal, $fam:expr, $lanes:literal, $epi:ident,
            $zero:ident, $set1:ident, $fma:ident, $ldps:ident, $cvtph:ident, $ldh:ident, $hty:ty
        ) => {
            $(#[$doc])*
            ///
            /// # Safety
            /// As `run_row_tiles` with `ts.len() == G`; `IL` iff the tiles' `ilv` is set.
            #[target_feature(enable = $feat)]
            pub unsafe fn $name<const G: usize, const IL: bool, E: TileElem, B: TileElem>(
                ts: &[TileArgs<E, B>],
            ) {
                const MR: usize = $fam.mr();
                const NR: usize = $fam.nr();
                let (taps, kc, ap) = (ts[0].taps, ts[0].kc, ts[0].a);
                let mut acc = [[$zero(); 2]; G];
                let mut b = [ts[0].b; G];
                for g in 0..G {
                    b[g] = ts[g].b;
                }
                for tap in 0..taps {
                    // SAFETY: `a` holds `taps * MR` pointers (contract); row 0 is read.
                    let a = unsafe { *ap.add(tap * MR) };
                    for kk in 0..kc {
                        // SAFETY: row 0 is valid for `kc` reads (contract).
                        let x = $set1(unsafe { *a.add(kk) });
                        for g in 0..G {
                            for v in 0..2 {
                                // SAFETY: `b[g]` is at row `tap * kc + kk` of panel `g`.
                                let bv = unsafe {
                                    if B::HALF {
                                        $cvtph($ldh(b[g].add($lanes * v) as *const $hty))
                                    } else {
                                        $ldps(b[g].add($lanes * v) as *const f32)
                                    }
                                };
                                acc[g][v] = $fma(x, bv, acc[g][v]);
                            }
                            // SAFETY: stays within (or one past) the panel.
                            b[g] = unsafe { b[g].add(NR) };
                        }
                    }
                }
                for g in 0..G {
                    let t = &ts[g];
                    let a = [acc[g]];
                    // SAFETY: forwarded contract (tile `g`'s C, bias and residual).
                    unsafe {
                        with_act!(t.act, ACT => $epi::<1, 2, ACT, IL, E, B>(a, t))
                    }
                }
            }
        };
    }

    row_kernel!(
        /// AVX2 one-row kernel over `G` panels side by side.
        avx2_row, "avx2,fma,f16c", Family::Avx2, 8, epilogue256,
        _mm256_setzero_ps, _mm256_set1_ps, _mm256_fmadd_ps, _mm256_loadu_ps,
        _mm256_cvtph_ps, _mm_loadu_si128, __m128i
    );
    row_kernel!(
        /// AVX-512 one-row kernel over `G` panels side by side.
        avx512_row, "avx512f,avx512bw,avx512vl,fma", Family::Avx512, 16, epilogue512,
        _mm512_setzero_ps, _mm512_set1_ps, _mm512_fmadd_ps, _mm512_loadu_ps,
        _mm512_cvtph_ps, _mm256_loadu_si256, __m256i
    );

    /// The AVX2 epilogue (see [`epilogue512`]); full tiles use plain loads and stores,
    /// right-edge tiles masked ones.
    ///
    /// # Safety
    /// As [`avx2_tile`].
    #[inline(always)]
    unsafe fn epilogue256<
        const R: usize,
        const V: usize,
        const ACT: u8,
        const IL: bool,
        E: TileElem,
        B: TileElem,
    >(
        mut acc: [[__m256; V]; R],
        t: &TileArgs<E, B>,
    ) {
        let full = t.cols == 8 * V;
        let mut mask = [_mm256_setzero_si256(); V];
        let mut lanes = [0usize; V];
        let lane = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
        for v in 0..V {
            lanes[v] = t.cols.saturating_sub(8 * v).min(8);
            mask[v] = _mm256_cmpgt_epi32(_mm256_set1_epi32(lanes[v] as i32), lane);
        }
        if !t.bias.is_null() {
            for v in 0..V {
                // SAFETY: bias holds `cols` values and `8 * v < cols` for `v < V`.
                let bias = unsafe { load256(t.bias.add(8 * v), full, mask[v]) };
                for r in 0..R {
                    acc[r][v] = _mm256_add_ps(acc[r][v], bias);
                }
            }
        }
        if !t.res.is_null() {
            for r in 0..R {
                for v in 0..V {
                    // SAFETY: residual row `r` holds `cols` values, `8 * v < cols`.
                    let res =
                        unsafe { load256e(t.res.add(r * t.res_stride + 8 * v), lanes[v], mask[v]) };
                    acc[r][v] = _mm256_add_ps(acc[r][v], res);
                }
            }
        }
        let (zero, one) = (_mm256_setzero_ps(), _mm256_set1_ps(1.0));
        let (sixth, half) = (_mm256_set1_ps(1.0 / 6.0), _mm256_set1_ps(0.5));
        for r in 0..R {
            for v in 0..V {
                let x = acc[r][v];
                let y = match ACT {
                    ACT_RELU => _mm256_max_ps(x, zero),
                    ACT_HSWISH | ACT_HSIGMOID => {
                        let s = _mm256_min_ps(
                            _mm256_max_ps(_mm256_fmadd_ps(x, sixth, half), zero),
                            one,
                        );
                        if ACT == ACT_HSWISH {
                            _mm256_mul_ps(x, s)
                        } else {
                            s
                        }
                    }
                    _ => x,
                };
                if IL {
                    acc[r][v] = y;
                    continue;
                }
                // SAFETY: C row `r` is valid for `cols` writes, `8 * v < cols`; the edge
                // store is masked.
                unsafe {
                    let p = t.c.add(r * t.ldc + 8 * v);
                    if E::HALF {
                        crate::convert_f16::x86::st_h8(p as *mut half::f16, y, lanes[v])
                    } else if full {
                        _mm256_storeu_ps(p as *mut f32, y)
                    } else {
                        store_prefix_ps(p as *mut f32, y, lanes[v])
                    }
                }
            }
        }
        if IL {
            // Unrolled by the macro (see `epilogue512`).
            unroll!(r < R, [0 1 2 3 4 5 6 7 8 9 10 11], {
                unroll!(v < V, [0 1], {
                    let y = acc[r][v];
                    // SAFETY: `ilv` row `r` holds `cols` values, `8 * v < cols`, and C
                    // row `r` is valid for `2 * cols` writes; edge loads and stores
                    // touch only the lanes in range.
                    unsafe {
                        let x = t.ilv.add(r * t.ilv_stride + 8 * v);
                        if E::HALF {
                            // Pairs of halves: `x` exact, `y` narrowed once.
                            let x = ld_h8i(x as *const half::f16, lanes[v]);
                            let y = _mm256_cvtps_ph::<ROUND_F16C>(y);
                            let (lo, hi) = (_mm_unpacklo_epi16(x, y), _mm_unpackhi_epi16(x, y));
                            let p = t.c.add(r * t.ldc + 16 * v) as *mut half::f16;
                            let pairs = 2 * lanes[v];
                            st_h8i(p, lo, pairs.min(8));
                            st_h8i(p.add(8), hi, pairs.saturating_sub(8));
                        } else {
                            let x = load256(x as *const f32, full, mask[v]);
                            // (x0 y0 x1 y1 | x4 y4 x5 y5) and (x2 y2 x3 y3 | x6 y6 x7 y7).
                            let (l, h) = (_mm256_unpacklo_ps(x, y), _mm256_unpackhi_ps(x, y));
                            let lo = _mm256_permute2f128_ps::<0x20>(l, h);
                            let hi = _mm256_permute2f128_ps::<0x31>(l, h);
                            let p = t.c.add(r * t.ldc + 16 * v) as *mut f32;
                            if full {
                                _mm256_storeu_ps(p, lo);
                                _mm256_storeu_ps(p.add(8), hi);
                            } else {
                                // Vector `v`'s `n` columns became `2n` values: the
                                // low 8 (pairs 0..4), then the high 8 (pairs 4..8).
                                let pairs = 2 * lanes[v];
                                store_prefix_ps(p, lo, pairs.min(8));
                                store_prefix_ps(p.add(8), hi, pairs.saturating_sub(8));
                            }
                        }
                    }
                });
            });
        }
    }
}
