//! u8 x s8 -> u8 GEMM on the AMX tile unit (`tdpbusd`): the [`QPath::Amx`] engine of
//! the int8 pointwise / linear layers (`qgemm_u8s8`) and dense convolutions
//! (`qconv_igemm_u8s8`).
//!
//! Same contract, packed weights ([`QPackedB`]) and requantisation as the VNNI
//! kernels, so the result is bit for bit the scalar reference's: the tile unit
//! computes the same wrapping i32 dot products, and the epilogue is the AVX-512
//! one.
//!
//! **Tiling.** Blocks of up to 32 output rows (two A tiles of 16 rows, `tmm4`/`tmm5`)
//! by 32 columns (two B tiles of 16 columns, `tmm6`/`tmm7`) accumulate in four i32 C
//! tiles (`tmm0..tmm3`) over K in chunks of 64 bytes (16 k-groups of 4); a block of 16
//! rows or fewer, or a last column block of 16, runs the 1-tile variants. Column blocks
//! are the outer loop and row blocks the inner one, so one column block's weights
//! (K x 32 bytes) stay in L1/L2 while the rows stream past.
//! - **A**: a dense GEMM over [`QPackedB::amx_layout`] weights loads its tiles straight
//!   from A's rows (bytes past K meet the layout's zero weights), except for a last
//!   block whose tile rows would run past A. Otherwise rows are gathered, up to
//!   `CHUNK_BYTES` at a time, into `kpad`-byte rows of the caller's scratch (K rounded
//!   up to whole chunks, each segment's tail group and the K padding zeroed), from one
//!   pointer per (row, segment): the conv's taps or kernel rows. Padded, strided and
//!   multi-tap rows all become one dense tile load.
//! - **B** tiles load straight from the packed panels ([`QPackedB::amx_layout`]
//!   only): rows are k-groups, 64 bytes apart, so a tile is 1 KB of consecutive bytes;
//!   each panel's k-groups are padded with zero weights to whole chunks, so the last
//!   chunk stays inside its panel.
//! - **Epilogue:** each C tile is stored to a stack buffer, then every row gets the
//!   packed bias and the AVX-512 requantisation, stored with a byte mask.
//!
//! The A buffer is the caller's scratch (sized by the entry points' `*_scratch_len`):
//! the kernel allocates nothing. Tile state is configured on entry and released on
//! exit.

#![allow(clippy::incompatible_msrv)]

use crate::qgemm_u8s8::QPackedB;
use crate::qgemm_u8s8::ResRows;
use crate::requant::QRequant;
#[cfg(target_arch = "x86_64")]
use crate::requant::Rq512;
#[cfg(target_arch = "x86_64")]
use std::arch::x86_64::*;

/// Rows of an A block (two tiles).
const MB: usize = 32;

/// Where a GEMM block's A rows come from.
pub(crate) trait ARows {
    /// Writes row `row`'s segments into `dst`, segment `s` at `dst + s * seg_b` (with
    /// [`put_seg`]).
    ///
    /// # Safety
    /// `row` is below the GEMM's row count; `dst` is writable for `segs * seg_b` bytes.
    unsafe fn gather(&self, row: usize, dst: *mut u8, seg_k: usize, seg_b: usize);
}

/// Copies one segment's `seg_k` bytes from `src` to `dst` and zeroes the rest of its
/// `seg_b` bytes (the tail of its last k-group).
///
/// # Safety
/// `src` is readable for `seg_k` bytes, `dst` writable for `seg_b >= seg_k`.
#[cfg(target_arch = "x86_64")]
#[inline]
#[target_feature(enable = "avx512f,avx512bw")]
pub(crate) unsafe fn put_seg(src: *const u8, dst: *mut u8, seg_k: usize, seg_b: usize) {
    // SAFETY: by the caller's contract; the masked load reads the first `seg_k` bytes
    // only (zeros in the other lanes), the masked store writes the first `seg_b`.
    unsafe {
        if seg_b <= 64 {
            let v = _mm512_maskz_loadu_epi8(low_mask(seg_k), src.cast());
            _mm512_mask_storeu_epi8(dst.cast(), low_mask(seg_b), v);
        } else {
            std::ptr::copy_nonoverlapping(src, dst, seg_k);
            zero_bytes(dst.add(seg_k), seg_b - seg_k);
        }
    }
}

/// The first `n` (<= 64) lanes.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
fn low_mask(n: usize) -> __mmask64 {
    if n >= 64 {
        !0
    } else {
        (1u64 << n) - 1
    }
}

/// Zeroes `n` bytes with masked 64-byte stores.
///
/// # Safety
/// `dst` is writable for `n` bytes.
#[cfg(target_arch = "x86_64")]
#[inline]
#[target_feature(enable = "avx512f,avx512bw")]
pub(crate) unsafe fn zero_bytes(dst: *mut u8, n: usize) {
    let z = _mm512_setzero_si512();
    let mut i = 0;
    while i < n {
        // SAFETY: the mask covers bytes `i..min(i + 64, n)`, inside the caller's range.
        unsafe { _mm512_mask_storeu_epi8(dst.add(i).cast(), low_mask(n - i), z) };
        i += 64;
    }
}

/// Copies `n` bytes, short runs with one masked 64-byte move.
///
/// # Safety
/// `src` is readable and `dst` writable for `n` bytes; they do not overlap.
#[cfg(target_arch = "x86_64")]
#[inline]
#[target_feature(enable = "avx512f,avx512bw")]
pub(crate) unsafe fn copy_bytes(src: *const u8, dst: *mut u8, n: usize) {
    // SAFETY: by the caller's contract; the masked load and store touch only the
    // first `n` bytes.
    unsafe {
        if n <= 64 {
            let k = low_mask(n);
            let v = _mm512_maskz_loadu_epi8(k, src.cast());
            _mm512_mask_storeu_epi8(dst.cast(), k, v);
        } else {
            std::ptr::copy_nonoverlapping(src, dst, n);
        }
    }
}

/// Bytes of gathered A rows one chunk of blocks may hold: the chunk is reused by
/// every column block, so it stays in L2 while a block's weights stream through L1.
const CHUNK_BYTES: usize = 512 * 1024;

/// Rows of one gathered chunk for `m` rows over `kpad`-byte rows: whole blocks, as many
/// as fit [`CHUNK_BYTES`] (at least one), no more than `m` needs.
fn chunk_rows(m: usize, kpad: usize) -> usize {
    ((CHUNK_BYTES / kpad / MB).max(1) * MB).min(m.div_ceil(MB) * MB)
}

/// Scratch bytes [`qgemm_amx`] needs for up to `m` rows of B `b` (the gathered A chunk,
/// plus slack to align it to 64 bytes).
pub(crate) fn abuf_len(b: &QPackedB, m: usize) -> usize {
    let kpad = b.kgroups().div_ceil(16).max(1) * 64;
    chunk_rows(m.max(1), kpad) * kpad + 63
}

/// `C = requant(A * B + bias)` for `m` rows whose segments `rows` gives, C row `i` at
/// `c + i * ldc` (`b.n` bytes each).
///
/// `b` must be in [`QPackedB::amx_layout`] (panics otherwise). `dense`, for a plain
/// GEMM, is A itself (`ptr`, row stride, readable bytes): blocks whose tile rows stay inside
/// it load straight from A, with no gather (A bytes past K meet zero weights).
///
/// # Safety
/// `QPath::Amx` is supported; `rows` gathers every row below `m` from readable memory
/// (see [`ARows`]) and `dense` (when given) describes rows `0..m` of that same A; C
/// rows `0..m` are writable for `b.n` bytes at stride `ldc`. `abuf` is scratch of at
/// least [`abuf_len`]`(b, m)` bytes (panics when shorter).
#[cfg(target_arch = "x86_64")]
#[allow(clippy::too_many_arguments)]
pub(crate) unsafe fn qgemm_amx(
    b: &QPackedB,
    rq: &QRequant,
    m: usize,
    rows: &impl ARows,
    dense: Option<(*const u8, usize, usize)>,
    c: *mut u8,
    ldc: usize,
    res: ResRows,
    abuf: &mut [u8],
) {
    assert!(b.amx_layout(), "qgemm (AMX): weights not packed for AMX");
    if m == 0 || b.n == 0 {
        return;
    }
    let chunks = b.kgroups().div_ceil(16).max(1);
    let kpad = chunks * 64;
    // Rows read straight from A: whole blocks whose every tile row (up to `kpad`
    // bytes) lies inside A.
    let mut m_direct = 0;
    if let Some((a, lda, len)) = dense {
        if len >= kpad {
            m_direct = ((len - kpad) / lda + 1).min(m) / MB * MB;
        }
        if m_direct > 0 {
            // SAFETY: rows `0..m_direct` (whole blocks) read `kpad` bytes each, inside
            // A's `len` bytes; C rows below `m`.
            unsafe { run(b, rq, m_direct, c, ldc, res, a, lda, chunks) };
        }
    }
    if m_direct == m {
        return;
    }
    let m_rest = m - m_direct;
    let rows_per = chunk_rows(m_rest, kpad);
    let align = abuf.as_ptr().align_offset(64);
    assert!(
        align < 64 && abuf.len() >= align + rows_per * kpad,
        "qgemm (AMX): scratch too short"
    );
    // SAFETY: `align + rows_per * kpad` bytes are inside `abuf` (asserted).
    let a_buf = unsafe { abuf.as_mut_ptr().add(align) };
    let mut m0 = m_direct;
    while m0 < m {
        let rows_n = (m - m0).min(rows_per);
        // SAFETY: forwarded contract; the buffer holds `rows_per` rows of `kpad` bytes,
        // C rows `m0..m0 + rows_n` are below `m`.
        unsafe {
            gather(b, rows, m0, rows_n, a_buf, kpad);
            run(
                b,
                rq,
                rows_n,
                c.add(m0 * ldc),
                ldc,
                res.skip_rows(m0),
                a_buf,
                kpad,
                chunks,
            );
        }
        m0 += rows_n;
    }
}

/// Gathers rows `m0..m0 + rows_n` into `abuf` (`kpad` bytes per row).
///
/// # Safety
/// As [`qgemm_amx`]; `abuf` holds `rows_n` rows of `kpad` bytes.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw")]
unsafe fn gather(
    b: &QPackedB,
    rows: &impl ARows,
    m0: usize,
    rows_n: usize,
    abuf: *mut u8,
    kpad: usize,
) {
    let (seg_k, seg_b) = (b.seg_k, b.seg_kgroups() * 4);
    let used = b.segs * seg_b;
    for r in 0..rows_n {
        // SAFETY: row `r` of the buffer is `kpad >= used` bytes: the segments fill the
        // first `used`, the rest is zeroed; `m0 + r < m`.
        unsafe {
            let dst = abuf.add(r * kpad);
            rows.gather(m0 + r, dst, seg_k, seg_b);
            zero_bytes(dst.add(used), kpad - used);
        }
    }
}

/// The tile loops over `m` rows of A at `a` (rows `lda` bytes apart; gathered, or A
/// itself): column blocks outer, row blocks inner, so a block's weights are reused
/// across the rows.
///
/// # Safety
/// As [`qgemm_amx`]; `a` is readable for `m` rows, rounded up to a whole block, of
/// `chunks * 64` bytes at stride `lda`; C rows `0..m` are writable.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw,avx512vl")]
#[allow(clippy::too_many_arguments)]
unsafe fn run(
    b: &QPackedB,
    rq: &QRequant,
    m: usize,
    c: *mut u8,
    ldc: usize,
    res: ResRows,
    a: *const u8,
    lda: usize,
    chunks: usize,
) {
    use crate::amx::{tile_dpbusd, tile_load, tile_store, tile_zero, TileConfig};
    const CFG: TileConfig = TileConfig::new()
        .tile(0, 16, 64)
        .tile(1, 16, 64)
        .tile(2, 16, 64)
        .tile(3, 16, 64)
        .tile(4, 16, 64)
        .tile(5, 16, 64)
        .tile(6, 16, 64)
        .tile(7, 16, 64);
    let q = Rq512::from_epi(rq.epi());
    let mut cbuf = [[0i32; 256]; 4];
    // SAFETY: AMX is usable (the caller's contract); CFG is a valid palette-1 block.
    unsafe { crate::amx::load_config(&CFG) };
    // Column block `t` (16 columns): its first k-group's bytes and the k-group stride.
    let block = |t: usize| {
        let col = 16 * t;
        let (panel, wp) = b.panel(col / b.panel_cols());
        // In bounds: column `col % nr` is inside its panel.
        (panel.wrapping_add(col % b.panel_cols() * 4), wp * 4)
    };
    let nblk = b.n.div_ceil(16);
    let mut t = 0;
    while t < nblk {
        let two_b = t + 1 < nblk;
        let (b0, s0) = block(t);
        let (b1, s1) = if two_b { block(t + 1) } else { (b0, s0) };
        let mut m0 = 0;
        while m0 < m {
            let rows_n = (m - m0).min(MB);
            let two_a = rows_n > 16;
            // SAFETY: the block's two A tiles are rows `m0..m0 + 32` of A (rows past `m`
            // hold stale bytes: computed, never stored).
            let (a0, a1) = unsafe { (a.add(m0 * lda), a.add((m0 + 16) * lda)) };
            // SAFETY: every tile row read is inside the A rows (gathered or dense) or
            // the block's panels (whole chunks in the AMX layout); tiles are configured
            // by CFG.
            unsafe {
                tile_zero!(0);
                tile_zero!(1);
                tile_zero!(2);
                tile_zero!(3);
                for kc in 0..chunks {
                    tile_load!(4, a0.add(kc * 64), lda);
                    tile_load!(6, b0.add(kc * 16 * s0), s0);
                    tile_dpbusd!(0, 4, 6);
                    if two_b {
                        tile_load!(7, b1.add(kc * 16 * s1), s1);
                        tile_dpbusd!(1, 4, 7);
                    }
                    if two_a {
                        tile_load!(5, a1.add(kc * 64), lda);
                        tile_dpbusd!(2, 5, 6);
                        if two_b {
                            tile_dpbusd!(3, 5, 7);
                        }
                    }
                }
                tile_store!(0, cbuf[0].as_mut_ptr(), 64usize);
                if two_b {
                    tile_store!(1, cbuf[1].as_mut_ptr(), 64usize);
                }
                if two_a {
                    tile_store!(2, cbuf[2].as_mut_ptr(), 64usize);
                    if two_b {
                        tile_store!(3, cbuf[3].as_mut_ptr(), 64usize);
                    }
                }
            }
            for (i, cb) in cbuf.iter().enumerate() {
                let (ti, tj) = (i / 2, i % 2);
                if (tj == 1 && !two_b) || (ti == 1 && !two_a) {
                    continue;
                }
                let col = 16 * (t + tj);
                let ncol = (b.n - col).min(16);
                let mask: __mmask16 = if ncol == 16 {
                    0xffff
                } else {
                    (1u16 << ncol) - 1
                };
                // SAFETY: bias and multipliers are padded to whole 64-column blocks.
                let (bias, mult) = unsafe {
                    (
                        _mm512_loadu_si512(b.bias_padded().as_ptr().add(col).cast()),
                        _mm512_loadu_ps(rq.mult_padded().as_ptr().add(col)),
                    )
                };
                let r_end = (rows_n - 16 * ti).min(16);
                for r in 0..r_end {
                    // SAFETY: row `r` of the C tile is 16 i32; the masked load (a fused
                    // residual) and store touch columns `col..col + ncol` of output row
                    // `m0 + 16 ti + r` (below `m`), inside the residual and C.
                    unsafe {
                        let acc = _mm512_loadu_si512(cb.as_ptr().add(16 * r).cast());
                        let row = m0 + 16 * ti + r;
                        let rp = res.ptr.wrapping_add(row * res.ld + col);
                        let v = q.requant_res(_mm512_add_epi32(acc, bias), mult, rp, mask);
                        let dst = c.add((m0 + 16 * ti + r) * ldc + col);
                        _mm_mask_storeu_epi8(dst.cast(), mask, v);
                    }
                }
            }
            m0 += rows_n;
        }
        t += 2;
    }
    // SAFETY: AMX is usable; the tiles are no longer needed.
    unsafe { crate::amx::release() };
}
