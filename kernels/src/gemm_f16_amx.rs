//! f16 GEMM on the AMX-BF16 tile unit (`tdpbf16ps`) by the bf16x3 split: the
//! [`HalfPath::AmxBf16x3`](crate::isa_f16::HalfPath::AmxBf16x3) path of the pointwise
//! convolutions, the linear head and the implicit-GEMM convolutions.
//!
//! **Arithmetic.** Every finite f16 value `x` is exactly `hi + lo` in bf16: `hi` is
//! `x` truncated to bf16 (its top 8 of 11 significant bits) and the remainder
//! `lo = x - hi`, a multiple of `x`'s ulp below `hi`'s, has at most 3 significant
//! bits; bf16 has f32's exponent range, so f16 subnormals split exactly too. The
//! weights are split from f32 at plan time, both parts rounded to nearest
//! (`w = hi + lo` to 2^-16: the split needs 4 bytes a weight anyway, so B keeps 16
//! significant bits rather than a half's 11). The kernel computes `hi(A) hi(B) +
//! hi(A) lo(B) + lo(A) hi(B)` with f32 accumulation (three `tdpbf16ps` per tile pair
//! and k chunk; bf16 x bf16 products are exact in f32) and drops `lo(A) lo(B)`, below
//! 2^-15 of its product. Both that and B's remainder are far below the final
//! rounding to f16 (up to 2^-11), which dominates the error; on the MobileNetV3
//! fixture the path is closer to the golden than the f32-accumulating AVX-512 path
//! with f16 weights (BENCHMARKS.md).
//!
//! **Layout.** B is packed at plan time ([`AmxB`]) into 16-column panels; per k chunk
//! a hi block then a lo block, each `kc / 2` rows of 16 columns x 2 consecutive k
//! (the AMX B-tile layout, 64 bytes a row), zero padded in k and n. A rows (NHWC
//! pixels with a stride, or a convolution's gathered taps, handed over in runs by a
//! row source) are split per 32-row M block into a scratch buffer of 16-row A tiles,
//! hi and lo, 64 bytes a row.
//!
//! **Tiling.** `tmm0..3` hold a 2 x 2 block of 16 x 16 f32 C tiles (32 rows x 32
//! columns), `tmm4/5` the two A tiles, `tmm6/7` the two B tiles: per k chunk
//! `hi(A) lo(B)`, then `hi(A) hi(B)` (reloading B), then `lo(A) hi(B)` (reloading A),
//! 8 tile loads for 12 `tdpbf16ps`. K is cut into `ceil(K / 32)` equal chunks of an
//! even `kc <= 32`, so padding wastes at most one k per chunk plus one pair. Column
//! tails use a 16-column panel pair with zero columns (or a single panel), row tails
//! a single row tile; a call with fewer than 16 rows configures its tiles with that
//! many rows, so a 1-row GEMM runs 1-row tiles. Rows past the valid ones in a tail
//! tile are zero and never stored.
//!
//! **Blocking.** The A buffer holds one 32-row M block of up to 32 chunks (K <= 1024,
//! 128 KB). N goes in blocks of 256 columns whose C tiles are stored to
//! an f32 buffer (both in the caller's scratch, `AMX_SCRATCH_F32` values), where the epilogue (bias, residual, activation, one rounding
//! to f16) runs over whole rows through `epilogue_f16::store_row`. A longer K is swept in K
//! blocks of 32 chunks, the C tiles parked in that buffer between them; then the N
//! and K blocks go outside the M blocks of a 128-row super block (the buffer is
//! 128 x 256), so each block of B is read once per 128 rows, not per 32: the deep
//! ResNet layers' B (4608 x 512 x 4 bytes) streams from memory. The buffers are not
//! zeroed: the packing writes every A row a tile reads (tail rows as zeros) and tile
//! stores write every accumulator element read. No heap allocation per call.
//!
//! Tile state is per thread: every call loads its configuration and releases the
//! tiles before it returns.

// Kernel signatures mirror the f32 kernels: raw slices, views, strides, a range.
#![allow(clippy::too_many_arguments)]
// The AVX-512 intrinsics (Rust 1.89) are newer than the workspace's declared
// `rust-version` (1.80); this crate needs the toolchain it is built with (1.95).
#![allow(clippy::incompatible_msrv)]

use half::{bf16, f16};

/// Rows and columns of a C tile (and rows of an A tile).
const T: usize = 16;
/// Largest k chunk: one 64-byte A tile row of bf16.
const KC_MAX: usize = 32;
/// Chunks per K block (the A buffer's capacity).
const KB_CHUNKS: usize = 32;
/// Columns per N block (the accumulator buffer's width).
const NB: usize = 256;
/// Rows per M super block when K spans several K blocks (the accumulator's height).
const MS: usize = 128;
/// f32 per accumulator buffer row: `NB` plus one tile row of padding, so the 16 rows
/// of a tile do not share 4 KB-aliased cache sets.
const PR: usize = NB + T;
/// `u16`s per buffer row (64 bytes).
const ROW: usize = 32;
/// `u16`s per A tile in the buffer.
const A_TILE: usize = T * ROW;
/// `u16`s per chunk in the A buffer: two row tiles, hi and lo each.
const A_CHUNK: usize = 4 * A_TILE;

/// Bytes of the split A buffer.
const ABUF_BYTES: usize = KB_CHUNKS * A_CHUNK * 2;

/// The f32 scratch [`gemm_amx`] takes: the split A buffer, the f32 accumulator buffer
/// (`MS x PR`), and slack to align them to 64 bytes. About 270 KB: the caller's
/// scratch (the executor's per-thread workspace), not the stack, so a caller thread
/// with a small stack is safe.
pub(crate) const AMX_SCRATCH_F32: usize = (ABUF_BYTES + MS * PR * 4 + 64).div_ceil(4);

/// B (`k x n`) split into bf16 hi and lo parts in the AMX B-tile layout (see the
/// module header), panel 0 at `data[offset]` on a 64-byte boundary.
#[derive(Debug)]
pub struct AmxB {
    /// Reduction length.
    pub k: usize,
    /// Output columns.
    pub n: usize,
    /// k per chunk (even, `<= 32`).
    pub kc: usize,
    /// Chunks (`chunks * kc >= k`).
    pub chunks: usize,
    data: Vec<u16>,
    offset: usize,
}

/// A zeroed buffer of `len` `u16`s whose element `offset` is 64-byte aligned.
fn aligned_zeros(len: usize) -> (Vec<u16>, usize) {
    let mut data = vec![0u16; len + 31];
    let offset = data.as_ptr().align_offset(64).min(31);
    data.truncate(offset + len);
    (data, offset)
}

impl Clone for AmxB {
    fn clone(&self) -> AmxB {
        let len = self.data.len() - self.offset;
        let (mut data, offset) = aligned_zeros(len);
        data[offset..].copy_from_slice(&self.data[self.offset..]);
        AmxB {
            data,
            offset,
            ..*self
        }
    }
}

/// `(bf16(x), bf16(x - bf16(x)))` as bit patterns, both rounded to nearest even: the
/// B split, of f32 weights (16 significant bits, within 2^-17 of `x`). An infinity
/// keeps `lo = 0`.
pub fn split_rne(x: f32) -> (u16, u16) {
    let hi = bf16::from_f32(x);
    let lo = if x.is_infinite() {
        bf16::ZERO
    } else {
        bf16::from_f32(x - hi.to_f32())
    };
    (hi.to_bits(), lo.to_bits())
}

/// The A split of a half `x` (as f32): `hi` truncated to bf16, `lo = x - hi`, which is
/// exact for every finite half (the remainder has at most 3 significant bits). An
/// infinity keeps `lo = 0`. The scalar statement of the kernel's vector split.
pub fn split_trunc(x: f32) -> (u16, u16) {
    let hb = x.to_bits() & 0xFFFF_0000;
    let lo = if x.is_infinite() {
        bf16::ZERO
    } else {
        bf16::from_f32(x - f32::from_bits(hb))
    };
    ((hb >> 16) as u16, lo.to_bits())
}

impl AmxB {
    /// The chunking of a K: `(kc, chunks)`.
    fn chunking(k: usize) -> (usize, usize) {
        let chunks = k.div_ceil(KC_MAX).max(1);
        let kc = k.div_ceil(chunks).next_multiple_of(2).max(2);
        (kc, chunks)
    }

    /// Packs a B given by `b(k, n)`, split from the f32 values (see [`split_rne`]):
    /// the split needs 4 bytes a weight anyway, so it keeps 16 significant bits
    /// rather than the 11 of a half.
    pub fn pack_with(k: usize, n: usize, b: impl Fn(usize, usize) -> f32) -> AmxB {
        let (kc, chunks) = Self::chunking(k);
        let panels = n.div_ceil(T);
        let blk = kc * T;
        let (mut data, offset) = aligned_zeros(panels * chunks * 2 * blk);
        for p in 0..panels {
            for c in 0..chunks {
                let base = offset + (p * chunks + c) * 2 * blk;
                for kp in 0..kc / 2 {
                    for j in 0..T.min(n - p * T) {
                        for t in 0..2 {
                            let kk = c * kc + 2 * kp + t;
                            if kk >= k {
                                continue;
                            }
                            let x = b(kk, p * T + j);
                            let (hi, lo) = split_rne(x);
                            let at = base + kp * ROW + j * 2 + t;
                            data[at] = hi;
                            data[at + blk] = lo;
                        }
                    }
                }
            }
        }
        AmxB {
            k,
            n,
            kc,
            chunks,
            data,
            offset,
        }
    }

    /// Number of 16-column panels.
    pub fn panels(&self) -> usize {
        self.n.div_ceil(T)
    }

    /// `u16`s per panel.
    fn panel_len(&self) -> usize {
        self.chunks * 2 * self.kc * T
    }

    /// The packed panels (checked to hold every panel).
    fn packed(&self) -> &[u16] {
        let d = &self.data[self.offset..];
        assert_eq!(d.len(), self.panels() * self.panel_len(), "AmxB length");
        d
    }
}

/// A row source: `rows(q, put)` hands output row `q`'s A row (`K` halves) to `put` in
/// runs, `put(offset in the row, Some(values))`, or `put(offset, None)` for a run of
/// `zero_len` zeros (a convolution tap in the padding). Runs cover the row once.
pub(crate) type RowSource<'a> = &'a dyn Fn(usize, &mut dyn FnMut(usize, Option<&[f16]>));

#[cfg(target_arch = "x86_64")]
mod x86 {
    use super::*;
    use crate::amx::TileConfig;
    use crate::amx::{load_config, release, tile_dpbf16ps, tile_load, tile_store, tile_zero};
    use crate::convert_f16::x86::ld_h16;
    use crate::epilogue_f16::{store_row, EpilogueF16};
    use crate::isa_f16::HalfPath;
    use std::arch::x86_64::*;
    use std::ops::Range;

    /// Splits `len <= 32` halves at `src` into bf16 hi parts at `hi` and lo parts at
    /// `lo`. `hi` truncates (the top 8 significant bits, so `x - hi` keeps at most
    /// the 3 low bits of the half's 11 and converts exactly); an infinity keeps
    /// `lo = 0` (`inf - inf` would be NaN). Matches [`split_trunc`].
    ///
    /// # Safety
    /// `src` readable and `hi`, `lo` writable for `len` elements; AVX-512F/BW/VL/DQ
    /// and AVX512-BF16 available.
    #[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512dq,avx512bf16")]
    unsafe fn split_run(src: *const f16, len: usize, hi: *mut u16, lo: *mut u16) {
        debug_assert!(len <= 32);
        let (l0, l1) = (len.min(16), len.saturating_sub(16));
        // SAFETY: the loads and stores touch only the caller's `len` lanes; the
        // conversions are plain register operations.
        unsafe {
            let keep = _mm512_set1_epi32(0xFFFF_0000u32 as i32);
            let x0 = ld_h16(src, l0);
            let x1 = ld_h16(src.add(l0), l1);
            let h0 = _mm512_castsi512_ps(_mm512_and_si512(_mm512_castps_si512(x0), keep));
            let h1 = _mm512_castsi512_ps(_mm512_and_si512(_mm512_castps_si512(x1), keep));
            // fpclass 0x18: +inf or -inf.
            let f0 = !_mm512_fpclass_ps_mask::<0x18>(x0);
            let f1 = !_mm512_fpclass_ps_mask::<0x18>(x1);
            let r0 = _mm512_maskz_sub_ps(f0, x0, h0);
            let r1 = _mm512_maskz_sub_ps(f1, x1, h1);
            let m = if len == 32 {
                u32::MAX
            } else {
                (1u32 << len) - 1
            };
            let hb: __m512i = std::mem::transmute(_mm512_cvtne2ps_pbh(h1, h0));
            let lb: __m512i = std::mem::transmute(_mm512_cvtne2ps_pbh(r1, r0));
            _mm512_mask_storeu_epi16(hi as *mut i16, m, hb);
            _mm512_mask_storeu_epi16(lo as *mut i16, m, lb);
        }
    }

    /// [`split_run`] for the tests, one run of `len <= 32`.
    ///
    /// # Safety
    /// As [`split_run`].
    #[cfg(test)]
    pub(super) unsafe fn split_run_for_test(
        src: *const f16,
        len: usize,
        hi: *mut u16,
        lo: *mut u16,
    ) {
        // SAFETY: forwarded caller contract.
        unsafe { split_run(src, len, hi, lo) }
    }

    /// Writes `len` elements of row `rr` of row tile `rt` of the A buffer from K
    /// position `g` on (relative to the block's first k), hi and lo, from `src` or
    /// zeros, across chunk boundaries.
    ///
    /// # Safety
    /// `abuf` holds the block's chunks; `g + len` within them; `src` (if any)
    /// readable for `len`; AVX-512F/BW/VL and AVX512-BF16 available.
    #[inline]
    unsafe fn put_run(
        abuf: *mut u16,
        kc: usize,
        rt: usize,
        rr: usize,
        mut g: usize,
        mut len: usize,
        mut src: Option<*const f16>,
    ) {
        while len > 0 {
            let (c, kk) = (g / kc, g % kc);
            let s = len.min(kc - kk);
            // SAFETY: chunk `c` is inside the buffer and `kk + s <= kc <= 32` stays in
            // row `rr` of the chunk's hi and lo tiles (caller contract).
            unsafe {
                let hi = abuf.add((c * 4 + rt * 2) * A_TILE + rr * ROW + kk);
                let lo = hi.add(A_TILE);
                match src {
                    Some(p) => {
                        split_run(p, s, hi, lo);
                        src = Some(p.add(s));
                    }
                    None => {
                        std::ptr::write_bytes(hi, 0, s);
                        std::ptr::write_bytes(lo, 0, s);
                    }
                }
            }
            g += s;
            len -= s;
        }
    }

    /// The `tdpbf16ps` set of one split product into the `R x C` C tiles.
    macro_rules! mma {
        ($r:expr, $c:expr) => {
            tile_dpbf16ps!(0, 4, 6);
            if $c == 2 {
                tile_dpbf16ps!(1, 4, 7);
            }
            if $r == 2 {
                tile_dpbf16ps!(2, 5, 6);
                if $c == 2 {
                    tile_dpbf16ps!(3, 5, 7);
                }
            }
        };
    }

    /// One op (`tile_load` / `tile_store`) on the `R x C` C tiles of an accumulator
    /// buffer at `p` (f32, `PR` a row): tile `(rt, ct)` at row `16 rt`, column `16 ct`.
    macro_rules! c_tiles {
        ($op:ident, $r:expr, $c:expr, $p:expr) => {{
            let (p, s): (*mut f32, usize) = ($p, PR * 4);
            $op!(0, p, s);
            if $c == 2 {
                $op!(1, p.add(T), s);
            }
            if $r == 2 {
                $op!(2, p.add(PR * T), s);
                if $c == 2 {
                    $op!(3, p.add(PR * T + T), s);
                }
            }
        }};
    }

    /// Accumulates `nch` chunks of the split product into the `R x C` C tiles: A
    /// chunks at `a` (buffer layout), B panel 0's first chunk at `b`, panel 1 at
    /// `b + pstride`.
    ///
    /// # Safety
    /// Tiles configured for this call; all chunks readable.
    #[inline(always)]
    unsafe fn dot<const R: usize, const C: usize>(
        nch: usize,
        a: *const u16,
        b: *const u16,
        pstride: usize,
        blk: usize,
    ) {
        const S: usize = 64;
        for c in 0..nch {
            // SAFETY: every pointer addresses a whole tile inside the A buffer or the
            // packed panels (caller contract); tiles 4..8 are A and B tiles of the
            // configured shapes.
            unsafe {
                let ah = a.add(c * A_CHUNK);
                let bh = b.add(c * 2 * blk);
                // B streams from memory on the deep layers (4608 x 512: 9 MB) and the
                // tile loads stalled on it (36% of this kernel's samples on one B load):
                // fetch the hi and lo blocks of both panels two chunks ahead. A
                // prefetch never faults, so running past the panels is harmless.
                let ahead = bh.wrapping_add(4 * blk);
                for l in (0..2 * blk).step_by(32) {
                    _mm_prefetch::<_MM_HINT_T0>(ahead.wrapping_add(l) as *const i8);
                    if C == 2 {
                        _mm_prefetch::<_MM_HINT_T0>(ahead.wrapping_add(pstride + l) as *const i8);
                    }
                }
                tile_load!(4, ah, S);
                if R == 2 {
                    tile_load!(5, ah.add(2 * A_TILE), S);
                }
                tile_load!(6, bh.add(blk), S);
                if C == 2 {
                    tile_load!(7, bh.add(pstride + blk), S);
                }
                mma!(R, C);
                tile_load!(6, bh, S);
                if C == 2 {
                    tile_load!(7, bh.add(pstride), S);
                }
                mma!(R, C);
                tile_load!(4, ah.add(A_TILE), S);
                if R == 2 {
                    tile_load!(5, ah.add(3 * A_TILE), S);
                }
                mma!(R, C);
            }
        }
    }

    /// One `R x C` tile block over one K block: zero the C tiles (or, with `resume`,
    /// load them from `acc`), accumulate, store them back to `acc`.
    ///
    /// # Safety
    /// As [`dot`]; `acc` holds `16 R` rows of `16 C` f32 at `PR` f32 a row.
    #[inline(always)]
    unsafe fn block<const R: usize, const C: usize>(
        resume: bool,
        nch: usize,
        a: *const u16,
        b: *const u16,
        pstride: usize,
        blk: usize,
        acc: *mut f32,
    ) {
        // SAFETY: forwarded caller contract; C tiles 0..4 are 16 x 64-byte tiles.
        unsafe {
            if resume {
                c_tiles!(tile_load, R, C, acc);
            } else {
                tile_zero!(0);
                tile_zero!(1);
                tile_zero!(2);
                tile_zero!(3);
            }
            dot::<R, C>(nch, a, b, pstride, blk);
            c_tiles!(tile_store, R, C, acc);
        }
    }

    /// `C[q][ch_base + j] = f16(epilogue(sum_k A[q][k] B[k][j]))` for rows `q < m`
    /// and columns `j` in `col_range` (its start a multiple of 16; clipped to `b.n`),
    /// A rows from `rows` (runs of `zero_len` zeros where it says so).
    ///
    /// # Safety
    /// AMX-BF16 usable and AVX-512F/BW/VL/DQ + AVX512-BF16 available; `rows` hands
    /// each row `q < m` as runs covering `b.k` halves exactly once; `c` writable at
    /// `q * ldc + ch_base + col_range` for `q < m`; `ep` checked to cover those rows and
    /// channels `ch_base + b.n`.
    #[allow(clippy::too_many_arguments)]
    pub(crate) unsafe fn gemm_amx(
        m: usize,
        b: &AmxB,
        rows: RowSource<'_>,
        zero_len: usize,
        ch_base: usize,
        col_range: Range<usize>,
        ep: &EpilogueF16,
        c: *mut f16,
        ldc: usize,
        scratch: &mut [f32],
    ) {
        let (k, kc, chunks) = (b.k, b.kc, b.chunks);
        let n = col_range.end.min(b.n);
        let n_start = col_range.start;
        assert!(
            n_start.is_multiple_of(T),
            "gemm_f16 (AMX): column block start"
        );
        if m == 0 || n <= n_start {
            return;
        }
        let packed = b.packed().as_ptr();
        let (blk, pstride) = (kc * T, b.panel_len());
        let tr = m.min(T) as u8;
        let cfg = TileConfig::new()
            .tile(0, tr, 64)
            .tile(1, tr, 64)
            .tile(2, tr, 64)
            .tile(3, tr, 64)
            .tile(4, tr, (2 * kc) as u16)
            .tile(5, tr, (2 * kc) as u16)
            .tile(6, (kc / 2) as u8, 64)
            .tile(7, (kc / 2) as u8, 64);
        // Not cleared (zeroing 270 KB per call would cost microseconds): every A tile
        // row a tile load reads is written by the packing below (tail rows as zeros),
        // and every accumulator element read was stored by a tile store.
        assert!(
            scratch.len() >= AMX_SCRATCH_F32,
            "gemm_f16 (AMX): scratch too short"
        );
        let base = scratch.as_mut_ptr().cast::<u8>();
        let align = base.align_offset(64);
        assert!(align < 64, "gemm_f16 (AMX): scratch cannot be aligned");
        // SAFETY: `align + ABUF_BYTES + MS * PR * 4` bytes lie inside the scratch
        // (length asserted); the accumulator starts 64-byte aligned (`ABUF_BYTES` is a
        // multiple of 64).
        let (abuf, acc) = unsafe {
            let a = base.add(align);
            (a.cast::<u16>(), a.add(ABUF_BYTES).cast::<f32>())
        };
        let kblocks = chunks.div_ceil(KB_CHUNKS);
        // SAFETY: AMX usable (caller); the configuration is a valid palette-1 block.
        unsafe { load_config(&cfg) };
        // One K block: 32-row M blocks, each packed once for all N blocks. Several:
        // the N and K blocks go outside the M blocks of a super block, so each block of
        // B is read once per `MS` rows (a B of 4608 x 512 is 9 MB, streamed from
        // memory) at the cost of repacking A per N block.
        let ms = if kblocks > 1 { MS } else { 2 * T };
        for s0 in (0..m).step_by(ms) {
            let s1 = (s0 + ms).min(m);
            for n0 in (n_start..n).step_by(NB) {
                let (p0, p1) = (n0 / T, (n0 + NB).min(n).div_ceil(T));
                for kb in 0..kblocks {
                    let c0 = kb * KB_CHUNKS;
                    let nch = (chunks - c0).min(KB_CHUNKS);
                    let (k0, kend) = (c0 * kc, (c0 + nch) * kc);
                    for m0 in (s0..s1).step_by(2 * T) {
                        let mrows = (s1 - m0).min(2 * T);
                        let rt = if mrows > T { 2 } else { 1 };
                        // With one K block and one M block per super block, the A
                        // buffer still holds this block for every N block.
                        if kblocks > 1 || n0 == n_start {
                            for r in 0..mrows {
                                let (t, rr) = (r / T, r % T);
                                let mut put = |off: usize, run: Option<&[f16]>| {
                                    let len = run.map_or(zero_len, |s| s.len());
                                    let (lo, hi) = (off.max(k0), (off + len).min(kend).min(k));
                                    if lo < hi {
                                        let src = run.map(|s| s[lo - off..].as_ptr());
                                        // SAFETY: `lo - k0 .. hi - k0` lies in this block's
                                        // chunks, the run is readable there, the CPU has
                                        // AVX-512 + BF16 (caller).
                                        unsafe { put_run(abuf, kc, t, rr, lo - k0, hi - lo, src) };
                                    }
                                };
                                rows(m0 + r, &mut put);
                                if kend > k {
                                    let z0 = k.max(k0);
                                    // SAFETY: the K padding `z0..kend` of this block's chunks.
                                    unsafe { put_run(abuf, kc, t, rr, z0 - k0, kend - z0, None) };
                                }
                            }
                            // Rows past the last one in the block's row tiles: zeros.
                            for r in mrows..rt * T {
                                let (t, rr) = (r / T, r % T);
                                // SAFETY: row `rr` of row tile `t`, this block's chunks.
                                unsafe { put_run(abuf, kc, t, rr, 0, kend - k0, None) };
                            }
                        }
                        let resume = kb > 0;
                        let mut p = p0;
                        while p < p1 {
                            let ct = if p + 1 < p1 { 2 } else { 1 };
                            // SAFETY: panels `p .. p + ct` exist; chunks `c0 .. c0 + nch`
                            // of each and of the A buffer were written; `acc` columns
                            // `(p - p0) * 16 .. + 16 ct <= NB` of rows
                            // `m0 - s0 .. + 32 <= MS`.
                            unsafe {
                                let bp = packed.add(p * pstride + c0 * 2 * blk);
                                let ap = acc.add((m0 - s0) * PR + (p - p0) * T);
                                match (rt, ct) {
                                    (2, 2) => {
                                        block::<2, 2>(resume, nch, abuf, bp, pstride, blk, ap)
                                    }
                                    (2, _) => {
                                        block::<2, 1>(resume, nch, abuf, bp, pstride, blk, ap)
                                    }
                                    (_, 2) => {
                                        block::<1, 2>(resume, nch, abuf, bp, pstride, blk, ap)
                                    }
                                    _ => block::<1, 1>(resume, nch, abuf, bp, pstride, blk, ap),
                                }
                            }
                            p += ct;
                        }
                    }
                }
                let cols = (n - n0).min(NB);
                let ch = ch_base + n0;
                for q in s0..s1 {
                    // SAFETY: `acc` row `q - s0` holds `cols` finished sums; bias, residual
                    // and `c` cover pixel `q`, channels `ch .. ch + cols` (caller).
                    unsafe {
                        store_row(
                            HalfPath::Avx512,
                            acc.add((q - s0) * PR),
                            cols,
                            ep.bias.map(|bv| bv.as_ptr().add(ch)),
                            ep.residual.map(|(rv, rs)| rv.as_ptr().add(q * rs + ch)),
                            ep.act,
                            c.add(q * ldc + ch),
                        )
                    };
                }
            }
        }
        // SAFETY: AMX usable; this call's tile work is done.
        unsafe { release() };
    }
}

#[cfg(target_arch = "x86_64")]
pub(crate) use x86::gemm_amx;

#[cfg(all(test, target_arch = "x86_64"))]
mod tests {
    use super::*;
    use crate::conv_ref::test_values;
    use crate::epilogue_f16::testing::{rel_err_f16, to_f16};
    use crate::epilogue_f16::EpilogueF16;
    use crate::gemm_f16::{gemm_f16, gemm_f16_scratch_len, PackedBF16};
    use crate::isa_f16::HalfPath;
    use crate::Activation;

    fn joined(h: u16, l: u16) -> f32 {
        bf16::from_bits(h).to_f32() + bf16::from_bits(l).to_f32()
    }

    /// The A split is exact for every non-NaN half, and the vector split (run over
    /// all 65536 patterns, 32 at a time and in odd-length runs) matches the scalar one
    /// bit for bit.
    #[test]
    fn a_split_is_exact_for_every_half() {
        let all: Vec<f16> = (0..=u16::MAX).map(f16::from_bits).collect();
        for x in all.iter().filter(|x| !x.is_nan()) {
            let v = x.to_f32();
            let (h, l) = split_trunc(v);
            assert_eq!(joined(h, l), v, "{v:e}");
        }
        if !HalfPath::AmxBf16x3.is_supported() {
            return;
        }
        let (mut hi, mut lo) = (vec![0u16; all.len()], vec![0u16; all.len()]);
        let mut at = 0;
        for (i, len) in [32usize, 7, 1, 16, 17, 31].into_iter().cycle().enumerate() {
            let len = len.min(all.len() - at);
            // SAFETY: `at + len <= all.len()`; AVX-512 + BF16 present (path supported).
            unsafe {
                x86::split_run_for_test(
                    all[at..].as_ptr(),
                    len,
                    hi[at..].as_mut_ptr(),
                    lo[at..].as_mut_ptr(),
                )
            };
            at += len;
            if at == all.len() || i > 100_000 {
                break;
            }
        }
        assert_eq!(at, all.len());
        for (i, x) in all.iter().enumerate() {
            if x.is_nan() {
                assert!(bf16::from_bits(hi[i]).is_nan(), "NaN {i:#x} stays NaN");
                continue;
            }
            assert_eq!((hi[i], lo[i]), split_trunc(x.to_f32()), "{:e}", x.to_f32());
        }
    }

    /// The B split of f32 weights keeps 16 significant bits: within 2^-16 of each.
    #[test]
    fn b_split_keeps_sixteen_bits() {
        for (i, &w) in test_values(10_000, 3, 10.0).iter().enumerate() {
            let w = w * (1.0 + i as f32 * 1e-3);
            let (h, l) = split_rne(w);
            assert!(
                (joined(h, l) - w).abs() <= w.abs() * 2f32.powi(-16),
                "{w:e}"
            );
        }
        assert_eq!(split_rne(f32::INFINITY), (bf16::INFINITY.to_bits(), 0));
    }

    /// Element `(kk, col)` of B sits where the AMX B-tile layout says, the padding is
    /// zero, and the chunking covers K with even chunks of at most 32.
    #[test]
    fn b_packing_layout() {
        for &(k, n) in &[(1usize, 1usize), (37, 20), (64, 16), (100, 33), (1100, 5)] {
            let w = test_values(k * n, k as u32, 1.0);
            let b = AmxB::pack_with(k, n, |kk, j| w[kk * n + j]);
            assert!(b.kc.is_multiple_of(2) && b.kc <= KC_MAX && b.kc * b.chunks >= k);
            assert!(
                b.kc * (b.chunks - 1) < k.max(1),
                "k {k}: a whole chunk of padding"
            );
            let d = b.packed();
            assert_eq!(d.as_ptr() as usize % 64, 0);
            let blk = b.kc * T;
            for p in 0..b.panels() {
                for c in 0..b.chunks {
                    for kp in 0..b.kc / 2 {
                        for j in 0..T {
                            for t in 0..2 {
                                let (kk, col) = (c * b.kc + 2 * kp + t, p * T + j);
                                let at = (p * b.chunks + c) * 2 * blk + kp * ROW + j * 2 + t;
                                let got = joined(d[at], d[at + blk]);
                                if kk < k && col < n {
                                    assert_eq!((d[at], d[at + blk]), split_rne(w[kk * n + col]));
                                } else {
                                    assert_eq!(got, 0.0, "padding at k {kk} col {col}");
                                }
                            }
                        }
                    }
                }
            }
            let q = b.clone();
            assert_eq!(q.packed(), b.packed());
            assert_eq!(q.packed().as_ptr() as usize % 64, 0, "clone realigned");
        }
    }

    /// Against an f64 reference with the *unrounded* f32 weights (what the B split
    /// approximates to 2^-16): the error is the output's rounding to half (up to 2^-11
    /// of max |C|, 4.9e-4) plus the dropped `lo(A) lo(B)` terms and the B split's
    /// remainder, each below 2^-14 of its product and of random sign, so at most a few
    /// times 2^-14 sqrt(K) of the typical output for these K: the bound is 1e-3. Shapes
    /// cover every block kind: 1-row and sub-16-row calls, row and column tails, more
    /// than one N block (n > 256), K block (k > 1024) and M super block (m > 128), K
    /// chunk padding.
    #[test]
    fn amx_gemm_matches_exact_weights() {
        if !HalfPath::AmxBf16x3.is_supported() {
            eprintln!("AMX-BF16 not usable here: skipped");
            return;
        }
        let acts = Activation::ALL;
        let mut case = 0u32;
        let mut worst = 0f32;
        for &m in &[1usize, 5, 16, 17, 32, 47, 64, 150] {
            for &(k, n) in &[
                (1usize, 3usize),
                (3, 16),
                (16, 64),
                (33, 31),
                (250, 300),
                (1100, 40),
                (2100, 17),
            ] {
                case += 1;
                let (lda, ldc) = (k + case as usize % 3, n + case as usize % 2 * 5);
                let a = to_f16(&test_values(m * lda, case, 1.0));
                let w = test_values(k * n, case + 100, (6.0 / k as f32).sqrt());
                let bias = test_values(n, case + 200, 0.5);
                let res = to_f16(&test_values(m * ldc, case + 300, 1.0));
                let ep = EpilogueF16 {
                    bias: (!case.is_multiple_of(3)).then_some(&bias[..]),
                    act: acts[case as usize % 4],
                    residual: case.is_multiple_of(2).then_some((&res[..], ldc)),
                };
                let fill = f16::from_f32(0.25);
                let mut want = vec![fill; m * ldc];
                let mut row = vec![0f32; n];
                for i in 0..m {
                    for (j, r) in row.iter_mut().enumerate() {
                        *r = (0..k)
                            .map(|kk| a[i * lda + kk].to_f64() * w[kk * n + j] as f64)
                            .sum::<f64>() as f32;
                    }
                    ep.apply_row_scalar(&mut row, i, 0, &mut want[i * ldc..i * ldc + n]);
                }
                let b = PackedBF16::pack_with(k, n, HalfPath::AmxBf16x3, |kk, j| w[kk * n + j]);
                let mut got = vec![fill; m * ldc];
                let mut scratch = vec![f32::NAN; gemm_f16_scratch_len(HalfPath::AmxBf16x3, k)];
                gemm_f16(
                    HalfPath::AmxBf16x3,
                    m,
                    &a,
                    lda,
                    &b,
                    &ep,
                    &mut got,
                    ldc,
                    &mut scratch,
                );
                let e = rel_err_f16(&got, &want);
                assert!(e <= 1e-3, "m {m} k {k} n {n}: err {e:.2e}");
                worst = worst.max(e);
            }
        }
        println!("amx gemm vs exact f32 weights: worst {worst:.2e}");
    }
}
