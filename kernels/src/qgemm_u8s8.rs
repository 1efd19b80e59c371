//! u8 x s8 -> u8 GEMM with fused requantisation: int8 pointwise (1x1) convolution and
//! linear layers, and the engine of the int8 implicit-GEMM convolution.
//!
//! `C[m, n] = requant(bias[n] + sum_k (A[m, k] - a_zp) * B[k, n])`, A (u8) and C (u8)
//! row-major with their own row strides, B (s8) packed once at plan time
//! ([`QPackedB`]). Requantisation is [`crate::requant::requantize_ref`], per column.
//!
//! **Zero-point trick** (XNNPACK): `sum (a - a_zp) w = sum a w - a_zp sum w`, so packing
//! stores `bias[n] - a_zp * sum_k B[k, n]` and the inner loop is a pure u8 x s8 dot
//! product, which `vpdpbusd` computes directly. All i32 arithmetic wraps (mod 2^32), in
//! the kernels and in the reference alike, so the identity holds bit for bit whatever
//! the values; real layers stay far from wrapping (`k * 255 * 127 < 2^31` for k < 66k).
//!
//! **Packed layout.** K is a sequence of `segs` segments of `seg_k` values (one segment
//! for a GEMM; one per filter tap for the convolution, so each tap's A row can be a
//! separate pointer). Each segment is padded with zero weights to a multiple of 4 (a
//! `vpdpbusd` group). Columns are split into panels of up to `nr` columns ([`QNR`] = 64,
//! or 16 when packed for [`QPath::Amx`]), the last one narrowed to a multiple of 16
//! (`wp`), and with each panel's k-groups padded to a multiple of 16 for AMX. Inside a panel, for each k-group `g` (4 values), column `j` holds its 4
//! weights in 4 consecutive bytes: `panel[(g * wp + j) * 4 + t] = B[4 g + t, j]`. One
//! 64-byte zmm load is thus 16 columns x 4 k (the `vpdpbusd` operand), and a 32-byte
//! ymm load 8 columns x 4 k. With 16-column panels an AMX B tile (16 k-groups x 16
//! columns) is 1 KB of consecutive bytes, which streams through the prefetchers where
//! the 256-byte row stride of 64-column panels did not. Every path runs on either
//! panel width (the VNNI kernels are slower on 16-column panels), so the `path` given
//! at pack time does not constrain the path used at run time.
//!
//! **Tiling.** A tile is [`QMR`] = 6 rows; a tile with fewer rows repeats its last row
//! pointer (computed, not stored). For every k-group each row broadcasts 4 A bytes (one
//! 32-bit load). A k-group that straddles the end of a segment loads only the valid
//! bytes (no read past a row's `seg_k` values; padded weights are zero).
//! - AVX-512 VNNI: 6 rows x up to 64 columns (24 zmm accumulators, 4 B loads and 6
//!   broadcasts per 24 `vpdpbusd`), the panel's width chosen by a const generic.
//! - AVX-VNNI: 6 rows x 16 columns (12 ymm accumulators), walking a panel in 16s.
//! - AVX2: 6 rows x 8 columns. `vpmaddubsw` (u8 x s8 pairs summed into **saturating**
//!   i16) is NOT used: `255 * 127 * 2 = 64770` overflows i16, so it is inexact for
//!   general weights. Instead B bytes are sign-extended and the broadcast A bytes
//!   zero-extended to i16 (`vpmovsxbw` / `vpmovzxbw`), and `vpmaddwd` sums pairs into
//!   i32 exactly. Each i32 lane then holds half of a column's 4-k group; a `vphaddd` in
//!   the epilogue joins the halves. Exact for any s8 weight, including -128.
//! - Scalar: the same layout in plain loops.
//!
//! The packed bias seeds the accumulators (VNNI paths) or is added in the epilogue
//! (AVX2, scalar); the epilogue requantises in f32 (see `requant`) and stores the
//! tile's valid columns only (masked stores on AVX-512, a bounce buffer on AVX2).

// AVX-512 intrinsics and the `avx512*` / `avxvnni` target features are stable since
// Rust 1.89, above the workspace's declared rust-version (1.80): this module needs
// 1.89. Kernel entry points take shapes, strides and parameters explicitly, hence the
// long argument lists.
#![allow(clippy::incompatible_msrv, clippy::too_many_arguments)]

use crate::qpath::QPath;
use crate::requant::{Epi, QRequant};
#[cfg(target_arch = "x86_64")]
use crate::requant::{Rq256, Rq512};
#[cfg(target_arch = "x86_64")]
use std::arch::x86_64::*;

/// Widest column panel.
pub const QNR: usize = 64;
/// Rows of a register tile (every path).
pub const QMR: usize = 6;

/// K bytes (k-groups x 4) below which AMX plans keep the VNNI layout and kernels: with
/// K = 16 or 24 the tile epilogue (C tiles stored and reloaded for requantisation)
/// outweighs the products, and `benches/qgemm.rs` measured the VNNI row tiles as fast
/// or faster (K = 16: 82 against 53 GOP/s); from K = 58 up AMX is 1.8-3x faster.
const AMX_MIN_K: usize = 32;

/// Whether weights packed for `path` with `kg` k-groups use the AMX layout.
fn amx_layout_for(path: QPath, kg: usize) -> bool {
    path == QPath::Amx && kg * 4 >= AMX_MIN_K
}

/// B (`k x n`, s8) packed for [`qgemm_u8s8`] and the int8 convolutions, with the
/// zero-point-corrected bias.
#[derive(Clone, Debug)]
pub struct QPackedB {
    /// Logical reduction length (`segs * seg_k`).
    pub k: usize,
    /// Output columns.
    pub n: usize,
    /// K segments (1 for a GEMM, filter taps for a convolution).
    pub segs: usize,
    /// Values per segment.
    pub seg_k: usize,
    /// Activation zero point folded into the bias.
    pub a_zp: u8,
    /// The path this was packed for (it sets the panel width; every path runs on
    /// either layout).
    pub path: QPath,
    /// Columns per panel (the last may be narrower).
    nr: usize,
    /// k-groups each panel holds: all of them, rounded up to whole AMX chunks (16)
    /// when packed for AMX, with zero weights in the padding.
    kg_stride: usize,
    seg_kg: usize,
    data: Vec<i8>,
    bias: Vec<i32>,
}

impl QPackedB {
    /// Packs B given by `w(seg, kk, col)` (`kk < seg_k`), with `bias[col]` (length `n`)
    /// and the activation zero point `a_zp`.
    pub fn pack_with(
        segs: usize,
        seg_k: usize,
        n: usize,
        bias: &[i32],
        a_zp: u8,
        path: QPath,
        w: impl Fn(usize, usize, usize) -> i8,
    ) -> QPackedB {
        assert_eq!(bias.len(), n, "qpack: bias length");
        let seg_kg = seg_k.div_ceil(4);
        let kg = segs * seg_kg;
        let amx = amx_layout_for(path, kg);
        let nr = if amx { 16 } else { QNR };
        let kg_stride = if amx { kg.div_ceil(16) * 16 } else { kg };
        let panels = n.div_ceil(nr);
        let mut data = vec![0i8; panels * nr * kg_stride * 4];
        // Padded to whole 64-column blocks whatever `nr` (the kernels load 16 or 64).
        let mut b_eff = vec![0i32; n.div_ceil(QNR).max(1) * QNR];
        for (col, be) in b_eff.iter_mut().enumerate().take(n) {
            let (p, j) = (col / nr, col % nr);
            let wp = width_of(n, nr, p);
            let base = p * nr * kg_stride * 4;
            let mut colsum = 0i32;
            for s in 0..segs {
                for kk in 0..seg_k {
                    let v = w(s, kk, col);
                    colsum = colsum.wrapping_add(v as i32);
                    let g = s * seg_kg + kk / 4;
                    data[base + (g * wp + j) * 4 + kk % 4] = v;
                }
            }
            *be = bias[col].wrapping_sub((a_zp as i32).wrapping_mul(colsum));
        }
        QPackedB {
            k: segs * seg_k,
            n,
            segs,
            seg_k,
            a_zp,
            path,
            nr,
            kg_stride,
            seg_kg,
            data,
            bias: b_eff,
        }
    }

    /// Packs PyTorch-layout weights `w[n][k]` (a Linear's or 1x1 conv's `[out][in]`).
    pub fn from_out_in(
        w_s8: &[i8],
        n: usize,
        k: usize,
        bias_i32: &[i32],
        a_zp: u8,
        path: QPath,
    ) -> QPackedB {
        assert_eq!(w_s8.len(), n * k, "qpack: weight length");
        QPackedB::pack_with(1, k, n, bias_i32, a_zp, path, |_, kk, col| {
            w_s8[col * k + kk]
        })
    }

    /// Number of column panels.
    pub fn panels(&self) -> usize {
        self.n.div_ceil(self.nr)
    }

    /// Columns per panel (the last panel may be narrower).
    pub fn panel_cols(&self) -> usize {
        self.nr
    }

    /// The corrected bias `bias[n] - a_zp * sum_k B[k, n]` (`n` values).
    pub fn bias_eff(&self) -> &[i32] {
        &self.bias[..self.n]
    }

    /// The corrected bias padded with zeros to whole panels.
    pub(crate) fn bias_padded(&self) -> &[i32] {
        &self.bias
    }

    /// K groups (of 4) over all segments.
    pub(crate) fn kgroups(&self) -> usize {
        self.segs * self.seg_kg
    }

    /// K groups per segment.
    pub(crate) fn seg_kgroups(&self) -> usize {
        self.seg_kg
    }

    /// Whether this is the AMX layout (16-column panels, every panel's k-groups padded
    /// with zero weights to whole AMX chunks, so A bytes past K may hold anything): what
    /// [`QPath::Amx`] plans pack unless K is below `AMX_MIN_K`; the AMX path runs the
    /// tile kernel on it and the VNNI row tiles otherwise.
    pub(crate) fn amx_layout(&self) -> bool {
        self.nr == 16
    }

    /// Panel `p`'s first byte and width (a multiple of 16). The panel spans
    /// `kg_stride * width * 4` bytes (in the AMX layout, whole 16-group chunks).
    pub(crate) fn panel(&self, p: usize) -> (*const i8, usize) {
        assert!(p < self.panels());
        // In bounds: the panels before `p` are full width.
        let start = &self.data[p * self.nr * self.kg_stride * 4..];
        (start.as_ptr(), width_of(self.n, self.nr, p))
    }
}

/// Width of panel `p` of `n` columns in panels of `nr` (a multiple of 16).
fn width_of(n: usize, nr: usize, p: usize) -> usize {
    (n - p * nr).min(nr).div_ceil(16) * 16
}

/// One microkernel call: `rows` (<= QMR) rows x `cols` columns of a panel.
#[derive(Clone, Copy)]
pub(crate) struct Uk {
    /// `segs * QMR` row pointers, segment-major; each valid for `seg_k` bytes.
    a: *const *const u8,
    segs: usize,
    seg_k: usize,
    /// First k-group of this column block inside the panel.
    b: *const i8,
    /// Bytes between consecutive k-groups of the panel (`wp * 4`).
    kstride: usize,
    /// Bias and multipliers of the block's first column; valid for a whole block.
    bias: *const i32,
    mult: *const f32,
    /// Clamp, zero point, activation and residual parameters.
    epi: Epi,
    /// Residual of the tile's first row and the block's first column (`ldr` bytes
    /// between rows); read only when `epi` has a residual.
    res: *const u8,
    ldr: usize,
    /// Output of the tile's first row and the block's first column.
    c: *mut u8,
    ldc: usize,
    rows: usize,
    cols: usize,
}

/// Reads `n` (1..=3) bytes at `p` as the low bytes of an i32 (the rest zero).
///
/// # Safety
/// `p` must be valid for `n` bytes.
#[inline(always)]
unsafe fn load_tail(p: *const u8, n: usize) -> i32 {
    // SAFETY: the caller guarantees `n` readable bytes.
    unsafe {
        let mut v = *p as u32;
        if n > 1 {
            v |= (*p.add(1) as u32) << 8;
        }
        if n > 2 {
            v |= (*p.add(2) as u32) << 16;
        }
        v as i32
    }
}

/// The segment's `QMR` row pointers.
///
/// # Safety
/// `u.a` holds `u.segs * QMR` pointers and `s < u.segs`.
#[inline(always)]
unsafe fn seg_rows(u: &Uk, s: usize) -> [*const u8; QMR] {
    let mut rows = [std::ptr::null::<u8>(); QMR];
    for (r, row) in rows.iter_mut().enumerate() {
        // SAFETY: in bounds by the caller's contract.
        *row = unsafe { *u.a.add(s * QMR + r) };
    }
    rows
}

/// The 4 A bytes of k-group `g` of every row, as i32 (little-endian), for broadcasting.
/// A tail group (`rem` in 1..=3 valid bytes) reads only the valid bytes.
///
/// # Safety
/// Each row is valid for `4 * g + 4` bytes (full group) or `4 * g + rem` bytes (tail).
#[inline(always)]
unsafe fn a_group(rows: &[*const u8; QMR], g: usize, rem: usize) -> [i32; QMR] {
    let mut x = [0i32; QMR];
    for (v, &row) in x.iter_mut().zip(rows) {
        // SAFETY: by the caller's contract.
        *v = unsafe {
            if rem == 0 {
                row.add(4 * g).cast::<i32>().read_unaligned()
            } else {
                load_tail(row.add(4 * g), rem)
            }
        };
    }
    x
}

/// Portable microkernel over one panel block of up to 64 columns.
///
/// # Safety
/// The pointers in `u` must be valid as documented on [`Uk`].
unsafe fn uk_scalar(u: &Uk) {
    let mut acc = [[0i32; QNR]; QMR];
    let seg_kg = u.seg_k.div_ceil(4);
    for s in 0..u.segs {
        for (r, accr) in acc.iter_mut().enumerate().take(u.rows) {
            // SAFETY: `a` holds `segs * QMR` pointers, each valid for `seg_k` bytes.
            let row = unsafe { std::slice::from_raw_parts(*u.a.add(s * QMR + r), u.seg_k) };
            for (kk, &x) in row.iter().enumerate() {
                let off = (s * seg_kg + kk / 4) * u.kstride + kk % 4;
                for (j, a) in accr.iter_mut().enumerate().take(u.cols) {
                    // SAFETY: k-group `s * seg_kg + kk / 4` and column `j < cols <= wp`
                    // lie inside the panel.
                    let w = unsafe { *u.b.add(off + j * 4) };
                    *a = a.wrapping_add(x as i32 * w as i32);
                }
            }
        }
    }
    for (r, accr) in acc.iter().enumerate().take(u.rows) {
        for (j, &a) in accr.iter().enumerate().take(u.cols) {
            // SAFETY: bias/mult are valid for the block, C (and the residual, when
            // fused) for `rows x cols`.
            unsafe {
                let rb = if u.epi.res.is_some() {
                    *u.res.add(r * u.ldr + j)
                } else {
                    0
                };
                *u.c.add(r * u.ldc + j) =
                    u.epi
                        .apply(a.wrapping_add(*u.bias.add(j)), *u.mult.add(j), rb);
            }
        }
    }
}

/// AVX-512 VNNI microkernel: QMR rows x `NB * 16` columns (`kstride == NB * 64`).
///
/// # Safety
/// CPU has AVX-512 F/BW/VL/VNNI; pointers as documented on [`Uk`].
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512vnni")]
unsafe fn uk_avx512vnni<const NB: usize>(u: &Uk) {
    // Accumulators start at the packed bias (i32 addition is associative mod 2^32), which
    // takes an add per output vector out of the epilogue.
    let mut acc = [[_mm512_setzero_si512(); NB]; QMR];
    for j in 0..NB {
        // SAFETY: the bias is padded to whole 64-column panels.
        let b = unsafe { _mm512_loadu_si512(u.bias.add(16 * j).cast()) };
        for accr in acc.iter_mut() {
            accr[j] = b;
        }
    }
    let full = u.seg_k / 4;
    let rem = u.seg_k % 4;
    let mut bp = u.b;
    // One k-group: NB B vectors, QMR broadcasts, QMR * NB dot products.
    macro_rules! group {
        ($x:expr) => {{
            let x = $x;
            let mut bv = [_mm512_setzero_si512(); NB];
            for (j, v) in bv.iter_mut().enumerate() {
                // SAFETY: the k-group holds `NB * 64` bytes at `bp`.
                *v = unsafe { _mm512_loadu_si512(bp.add(64 * j).cast()) };
            }
            for r in 0..QMR {
                let av = _mm512_set1_epi32(x[r]);
                for j in 0..NB {
                    acc[r][j] = _mm512_dpbusd_epi32(acc[r][j], av, bv[j]);
                }
            }
            // SAFETY: stays within (or one past) the panel.
            bp = unsafe { bp.add(u.kstride) };
        }};
    }
    for s in 0..u.segs {
        // SAFETY: `s < segs`; rows hold `seg_k` bytes: full groups read 4 of them,
        // the tail group only the `rem` valid ones.
        let rows = unsafe { seg_rows(u, s) };
        for g in 0..full {
            // SAFETY: group `g < seg_k / 4` lies inside every row.
            group!(unsafe { a_group(&rows, g, 0) });
        }
        if rem != 0 {
            // SAFETY: the tail reads bytes `4 * full..seg_k` of every row.
            group!(unsafe { a_group(&rows, full, rem) });
        }
    }
    // Hand the accumulators to the epilogue in a separate array, so that its
    // row/column loops (which need not unroll) never force `acc` out of registers.
    let mut fin = [[_mm512_setzero_si512(); NB]; QMR];
    for r in 0..QMR {
        for j in 0..NB {
            fin[r][j] = acc[r][j];
        }
    }
    let acc = fin;
    let rq = Rq512::from_epi(u.epi);
    for j in 0..NB {
        let col0 = 16 * j;
        if col0 >= u.cols {
            break;
        }
        let n = (u.cols - col0).min(16);
        let mask: __mmask16 = if n == 16 { 0xffff } else { (1u16 << n) - 1 };
        // SAFETY: the multipliers are padded to whole 64-column panels.
        let mult = unsafe { _mm512_loadu_ps(u.mult.add(col0)) };
        for (r, accr) in acc.iter().enumerate() {
            if r < u.rows {
                // SAFETY: the mask reads (residual) and writes (C) only columns
                // `col0..col0 + n` of row `r`, all inside both.
                unsafe {
                    let res = u.res.wrapping_add(r * u.ldr + col0);
                    let v = rq.requant_res(accr[j], mult, res, mask);
                    _mm_mask_storeu_epi8(u.c.add(r * u.ldc + col0).cast(), mask, v)
                };
            }
        }
    }
}

/// Stores the low `n` (<= 8) bytes of `v` at `dst`.
///
/// # Safety
/// AVX2; `dst` valid for `n` bytes.
#[cfg(target_arch = "x86_64")]
#[inline]
#[target_feature(enable = "avx2")]
pub(crate) unsafe fn store_low_bytes(dst: *mut u8, v: __m128i, n: usize) {
    // SAFETY: the caller guarantees `n` writable bytes; the bounce buffer holds 16.
    unsafe {
        if n == 8 {
            _mm_storel_epi64(dst.cast(), v);
        } else {
            let mut tmp = [0u8; 16];
            _mm_storeu_si128(tmp.as_mut_ptr().cast(), v);
            std::ptr::copy_nonoverlapping(tmp.as_ptr(), dst, n);
        }
    }
}

/// AVX-VNNI microkernel: QMR rows x 16 columns.
///
/// # Safety
/// CPU has AVX2 and AVX-VNNI; pointers as documented on [`Uk`].
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,avxvnni")]
unsafe fn uk_avxvnni(u: &Uk) {
    // Accumulators start at the packed bias, as in the AVX-512 kernel.
    // SAFETY: the bias is padded to whole panels.
    let bias = unsafe {
        [
            _mm256_loadu_si256(u.bias.cast()),
            _mm256_loadu_si256(u.bias.add(8).cast()),
        ]
    };
    let mut acc = [bias; QMR];
    let full = u.seg_k / 4;
    let rem = u.seg_k % 4;
    let mut bp = u.b;
    macro_rules! group {
        ($x:expr) => {{
            let x = $x;
            // SAFETY: the block's 16 columns of the k-group are 64 bytes at `bp`.
            let (b0, b1) = unsafe {
                (
                    _mm256_loadu_si256(bp.cast()),
                    _mm256_loadu_si256(bp.add(32).cast()),
                )
            };
            for r in 0..QMR {
                let av = _mm256_set1_epi32(x[r]);
                acc[r][0] = _mm256_dpbusd_avx_epi32(acc[r][0], av, b0);
                acc[r][1] = _mm256_dpbusd_avx_epi32(acc[r][1], av, b1);
            }
            // SAFETY: stays within (or one past) the panel.
            bp = unsafe { bp.add(u.kstride) };
        }};
    }
    for s in 0..u.segs {
        // SAFETY: as in the AVX-512 kernel.
        let rows = unsafe { seg_rows(u, s) };
        for g in 0..full {
            // SAFETY: group `g < seg_k / 4` lies inside every row.
            group!(unsafe { a_group(&rows, g, 0) });
        }
        if rem != 0 {
            // SAFETY: the tail reads bytes `4 * full..seg_k` of every row.
            group!(unsafe { a_group(&rows, full, rem) });
        }
    }
    let mut fin = [[_mm256_setzero_si256(); 2]; QMR];
    for r in 0..QMR {
        fin[r] = [acc[r][0], acc[r][1]];
    }
    let acc = fin;
    let rq = Rq256::from_epi(u.epi);
    for h in 0..2 {
        let col0 = 8 * h;
        if col0 >= u.cols {
            break;
        }
        let n = (u.cols - col0).min(8);
        // SAFETY: the multipliers are padded to whole panels.
        let mult = unsafe { _mm256_loadu_ps(u.mult.add(col0)) };
        for (r, accr) in acc.iter().enumerate() {
            if r < u.rows {
                // SAFETY: reads `n` residual bytes and writes `n` bytes of row `r`,
                // inside the residual and C.
                unsafe {
                    let res = u.res.wrapping_add(r * u.ldr + col0);
                    let v = rq.requant_res(accr[h], mult, res, n);
                    store_low_bytes(u.c.add(r * u.ldc + col0), v, n)
                };
            }
        }
    }
}

/// AVX2 microkernel (exact, `vpmaddwd` on widened values): QMR rows x 8 columns.
///
/// # Safety
/// CPU has AVX2; pointers as documented on [`Uk`].
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn uk_avx2(u: &Uk) {
    // acc[r][0]: columns 0..4, acc[r][1]: columns 4..8; each column's two i32 lanes hold
    // the (k0, k1) and (k2, k3) halves of its k-groups.
    let mut acc = [[_mm256_setzero_si256(); 2]; QMR];
    let full = u.seg_k / 4;
    let rem = u.seg_k % 4;
    let mut bp = u.b;
    macro_rules! group {
        ($x:expr) => {{
            let x = $x;
            // SAFETY: the block's 8 columns of the k-group are 32 bytes at `bp`.
            let braw = unsafe { _mm256_loadu_si256(bp.cast()) };
            let b_lo = _mm256_cvtepi8_epi16(_mm256_castsi256_si128(braw));
            let b_hi = _mm256_cvtepi8_epi16(_mm256_extracti128_si256::<1>(braw));
            for r in 0..QMR {
                // [a0 a1 a2 a3] repeated, as i16: pairs (a0, a1), (a2, a3) per i32 lane.
                let av = _mm256_cvtepu8_epi16(_mm_set1_epi32(x[r]));
                acc[r][0] = _mm256_add_epi32(acc[r][0], _mm256_madd_epi16(av, b_lo));
                acc[r][1] = _mm256_add_epi32(acc[r][1], _mm256_madd_epi16(av, b_hi));
            }
            // SAFETY: stays within (or one past) the panel.
            bp = unsafe { bp.add(u.kstride) };
        }};
    }
    for s in 0..u.segs {
        // SAFETY: as in the AVX-512 kernel.
        let rows = unsafe { seg_rows(u, s) };
        for g in 0..full {
            // SAFETY: group `g < seg_k / 4` lies inside every row.
            group!(unsafe { a_group(&rows, g, 0) });
        }
        if rem != 0 {
            // SAFETY: the tail reads bytes `4 * full..seg_k` of every row.
            group!(unsafe { a_group(&rows, full, rem) });
        }
    }
    let mut fin = [[_mm256_setzero_si256(); 2]; QMR];
    for r in 0..QMR {
        fin[r] = [acc[r][0], acc[r][1]];
    }
    let acc = fin;
    let rq = Rq256::from_epi(u.epi);
    // SAFETY: bias and multipliers are padded to whole panels.
    let (bias, mult) = unsafe { (_mm256_loadu_si256(u.bias.cast()), _mm256_loadu_ps(u.mult)) };
    for (r, accr) in acc.iter().enumerate() {
        if r < u.rows {
            // hadd: [c0 c1 c4 c5 | c2 c3 c6 c7]; the permute restores column order.
            let s = _mm256_hadd_epi32(accr[0], accr[1]);
            let s = _mm256_permute4x64_epi64::<0b11_01_10_00>(s);
            // SAFETY: reads `cols` (<= 8) residual bytes and writes `cols` bytes of row
            // `r`, inside the residual and C.
            unsafe {
                let res = u.res.wrapping_add(r * u.ldr);
                let v = rq.requant_res(_mm256_add_epi32(s, bias), mult, res, u.cols);
                store_low_bytes(u.c.add(r * u.ldc), v, u.cols)
            };
        }
    }
}

/// The rows of a fused residual: row `i` at `ptr + i * ld` (`ptr` null without one).
#[derive(Clone, Copy, Debug)]
pub(crate) struct ResRows {
    pub ptr: *const u8,
    pub ld: usize,
}

impl ResRows {
    /// No residual.
    pub const NONE: ResRows = ResRows {
        ptr: std::ptr::null(),
        ld: 0,
    };

    /// From the public argument: `n`-byte rows of `(data, stride)` for `m` rows, length
    /// checked against `rq` having a residual (panics on a mismatch: engine bugs).
    pub(crate) fn check(
        res: Option<(&[u8], usize)>,
        rq: &QRequant,
        m: usize,
        n: usize,
        what: &str,
    ) -> ResRows {
        match (res, rq.residual()) {
            (None, None) => ResRows::NONE,
            (Some((data, ld)), Some(_)) => {
                assert!(ld >= n, "{what}: residual stride");
                assert!(
                    m == 0 || data.len() >= (m - 1) * ld + n,
                    "{what}: residual too short"
                );
                ResRows {
                    ptr: data.as_ptr(),
                    ld,
                }
            }
            (None, Some(_)) => panic!("{what}: the requantisation adds a residual, none given"),
            (Some(_), None) => panic!("{what}: a residual given, the requantisation has none"),
        }
    }

    /// Rows from `i` on.
    #[inline]
    pub(crate) fn skip_rows(self, i: usize) -> ResRows {
        ResRows {
            ptr: self.ptr.wrapping_add(i * self.ld),
            ld: self.ld,
        }
    }
}

/// Computes one row tile (`rows <= QMR` rows) over every column panel of `b`.
///
/// # Safety
/// `path` is supported by the CPU; `a` holds `b.segs * QMR` pointers, each valid for
/// `b.seg_k` bytes; `c` is valid for `rows` rows of `b.n` bytes at stride `ldc`, and
/// so is `res` when `rq` fuses a residual.
#[allow(clippy::too_many_arguments)]
pub(crate) unsafe fn run_row_tile(
    path: QPath,
    b: &QPackedB,
    rq: &QRequant,
    a: &[*const u8],
    rows: usize,
    c: *mut u8,
    ldc: usize,
    res: ResRows,
) {
    debug_assert!(a.len() >= b.segs * QMR && (1..=QMR).contains(&rows));
    let epi = rq.epi();
    for p in 0..b.panels() {
        let wp = width_of(b.n, b.nr, p);
        let col0 = p * b.nr;
        let cols_p = (b.n - col0).min(b.nr);
        // SAFETY: panel `p` starts at `p * nr * kg_stride * 4` bytes of `data` (the
        // panels before it are full width); bias and multipliers are padded to whole
        // 64-column blocks, and column `col0` of C's first row is inside C.
        let mut u = unsafe {
            Uk {
                a: a.as_ptr(),
                segs: b.segs,
                seg_k: b.seg_k,
                b: b.data.as_ptr().add(p * b.nr * b.kg_stride * 4),
                kstride: wp * 4,
                bias: b.bias.as_ptr().add(col0),
                mult: rq.mult_padded().as_ptr().add(col0),
                epi,
                res: res.ptr.wrapping_add(col0),
                ldr: res.ld,
                c: c.add(col0),
                ldc,
                rows,
                cols: cols_p,
            }
        };
        match path.vector_path() {
            QPath::Scalar => {
                // SAFETY: as documented on `Uk`.
                unsafe { uk_scalar(&u) }
            }
            #[cfg(target_arch = "x86_64")]
            QPath::Avx512Vnni | QPath::Amx => {
                // SAFETY: the caller checked the CPU; `kstride == wp * 4 == NB * 64`.
                unsafe {
                    match wp / 16 {
                        1 => uk_avx512vnni::<1>(&u),
                        2 => uk_avx512vnni::<2>(&u),
                        3 => uk_avx512vnni::<3>(&u),
                        _ => uk_avx512vnni::<4>(&u),
                    }
                }
            }
            #[cfg(target_arch = "x86_64")]
            QPath::AvxVnni | QPath::Avx2 => {
                let bw = if path == QPath::AvxVnni { 16 } else { 8 };
                let base = u;
                let mut j = 0;
                while j < cols_p {
                    // SAFETY: block `j` is inside the panel (`j < cols_p <= wp`); bias,
                    // multipliers and C are offset by the same columns.
                    unsafe {
                        u.b = base.b.add(j * 4);
                        u.bias = base.bias.add(j);
                        u.mult = base.mult.add(j);
                        u.c = base.c.add(j);
                        u.res = base.res.wrapping_add(j);
                        u.cols = (cols_p - j).min(bw);
                        if path == QPath::AvxVnni {
                            uk_avxvnni(&u)
                        } else {
                            uk_avx2(&u)
                        }
                    }
                    j += bw;
                }
            }
            #[cfg(not(target_arch = "x86_64"))]
            _ => unreachable!("x86 path on another architecture"),
        }
    }
}

/// Scratch bytes [`qgemm_u8s8`] needs on `path` for up to `m` rows of `b` (0 but on
/// the AMX path, which gathers A rows it cannot load in place).
pub fn qgemm_u8s8_scratch_len(path: QPath, b: &QPackedB, m: usize) -> usize {
    amx_scratch_len(path, b, m)
}

/// Scratch bytes of the AMX kernel for up to `m` rows of `b` on `path` (0 elsewhere).
pub(crate) fn amx_scratch_len(path: QPath, b: &QPackedB, m: usize) -> usize {
    #[cfg(target_arch = "x86_64")]
    if path == QPath::Amx && b.amx_layout() {
        return crate::qgemm_u8s8_amx::abuf_len(b, m);
    }
    let _ = (path, b, m);
    0
}

/// `C = requant(A * B + bias)` for `m` rows. A row `i` starts at `a[i * lda]` (`b.k`
/// bytes), C row `i` at `c[i * ldc]` (`b.n` bytes); `rq` has `b.n` channels. When `rq`
/// fuses a residual ([`QRequant::with_residual`]), `res = Some((r, ldr))` gives its row
/// `i` at `r[i * ldr]` (`b.n` bytes), and `None` otherwise (panics on a mismatch).
/// `scratch` holds at least [`qgemm_u8s8_scratch_len`] bytes (contents ignored and
/// overwritten).
#[allow(clippy::too_many_arguments)]
pub fn qgemm_u8s8(
    path: QPath,
    m: usize,
    a: &[u8],
    lda: usize,
    b: &QPackedB,
    rq: &QRequant,
    c: &mut [u8],
    ldc: usize,
    res: Option<(&[u8], usize)>,
    scratch: &mut [u8],
) {
    path.assert_supported();
    let k = b.k;
    assert_eq!(b.segs, 1, "qgemm: B packed for a convolution");
    assert!(lda >= k && ldc >= b.n, "qgemm: strides");
    assert_eq!(rq.channels(), b.n, "qgemm: requant channels");
    if m == 0 || b.n == 0 {
        return;
    }
    assert!(a.len() >= (m - 1) * lda + k, "qgemm: A too short");
    assert!(c.len() >= (m - 1) * ldc + b.n, "qgemm: C too short");
    let res = ResRows::check(res, rq, m, b.n, "qgemm");
    #[cfg(target_arch = "x86_64")]
    if path == QPath::Amx && b.amx_layout() {
        /// Row `i` of A.
        struct Dense(*const u8, usize);
        impl crate::qgemm_u8s8_amx::ARows for Dense {
            #[target_feature(enable = "avx512f,avx512bw")]
            unsafe fn gather(&self, row: usize, dst: *mut u8, seg_k: usize, seg_b: usize) {
                // SAFETY: `row < m` (trait contract): `k = seg_k` bytes inside the
                // checked A; `dst` per the trait contract.
                unsafe {
                    crate::qgemm_u8s8_amx::put_seg(self.0.add(row * self.1), dst, seg_k, seg_b)
                }
            }
        }
        // SAFETY: the path is supported (asserted); A rows have `k` readable bytes and
        // C rows `n` writable ones (checked lengths).
        unsafe {
            let dense = Some((a.as_ptr(), lda, a.len()));
            crate::qgemm_u8s8_amx::qgemm_amx(
                b,
                rq,
                m,
                &Dense(a.as_ptr(), lda),
                dense,
                c.as_mut_ptr(),
                ldc,
                res,
                scratch,
            )
        };
        return;
    }
    let mut ptrs = [std::ptr::null::<u8>(); QMR];
    let mut i = 0;
    while i < m {
        let rows = (m - i).min(QMR);
        for (r, p) in ptrs.iter_mut().enumerate() {
            // In bounds: row `i + min(r, rows - 1) < m` starts inside A.
            *p = a[(i + r.min(rows - 1)) * lda..].as_ptr();
        }
        // SAFETY: the path is supported (asserted); each pointer has `k` readable bytes
        // (checked length of A); C rows `i..i + rows` hold `n` bytes each.
        unsafe {
            run_row_tile(
                path,
                b,
                rq,
                &ptrs,
                rows,
                c.as_mut_ptr().add(i * ldc),
                ldc,
                res.skip_rows(i),
            )
        };
        i += rows;
    }
}

/// Scalar reference from the definition: `C[i, j] = requant(bias[j] + sum_kk
/// (A[i, kk] - a_zp) * w[j][kk])` with `w` in `[out][in]` order, i32 wrapping, plus
/// the residual `res[i][j]` when `rq` fuses one.
pub fn qgemm_u8s8_ref(
    m: usize,
    k: usize,
    n: usize,
    a: &[u8],
    lda: usize,
    a_zp: u8,
    w_out_in: &[i8],
    bias: &[i32],
    rq: &QRequant,
    c: &mut [u8],
    ldc: usize,
    res: Option<(&[u8], usize)>,
) {
    for i in 0..m {
        for j in 0..n {
            let mut acc = bias[j];
            for kk in 0..k {
                let x = a[i * lda + kk] as i32 - a_zp as i32;
                acc = acc.wrapping_add(x * w_out_in[j * k + kk] as i32);
            }
            let r = res.map_or(0, |(r, ldr)| r[i * ldr + j]);
            c[i * ldc + j] = rq.apply_res(acc, j, r);
        }
    }
}

/// Deterministic pseudo-random bytes for tests and benchmarks (xorshift32).
pub fn test_bytes(len: usize, seed: u32) -> Vec<u8> {
    let mut s = seed.wrapping_mul(2_654_435_761).max(1);
    (0..len)
        .map(|_| {
            s ^= s << 13;
            s ^= s >> 17;
            s ^= s << 5;
            (s >> 13) as u8
        })
        .collect()
}

/// Deterministic pseudo-random weights in `-127..=127`.
pub fn test_weights(len: usize, seed: u32) -> Vec<i8> {
    test_bytes(len, seed)
        .into_iter()
        .map(|b| (b as i8).max(-127))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    const SIZES: [usize; 16] = [1, 2, 3, 4, 5, 15, 16, 17, 31, 32, 33, 63, 64, 65, 100, 200];

    fn check(
        m: usize,
        k: usize,
        n: usize,
        a: &[u8],
        lda: usize,
        a_zp: u8,
        w: &[i8],
        bias: &[i32],
        rq: &QRequant,
        ldc: usize,
        what: &str,
    ) {
        let fill = 0xA5u8;
        let mut want = vec![fill; (m - 1) * ldc + n + 3];
        // A fused residual: its own stride, exactly sized.
        let ldr = n + 1 + (m + k) % 3;
        let rdata = test_bytes((m - 1) * ldr + n, (m * 131 + k * 7 + n) as u32);
        let res = rq.residual().map(|_| (&rdata[..], ldr));
        qgemm_u8s8_ref(m, k, n, a, lda, a_zp, w, bias, rq, &mut want, ldc, res);
        for path in QPath::supported() {
            let packed = QPackedB::from_out_in(w, n, k, bias, a_zp, path);
            let mut got = vec![fill; want.len()];
            let mut scratch = vec![fill; qgemm_u8s8_scratch_len(path, &packed, m)];
            qgemm_u8s8(
                path,
                m,
                a,
                lda,
                &packed,
                rq,
                &mut got,
                ldc,
                res,
                &mut scratch,
            );
            assert_eq!(got, want, "{what}: m={m} k={k} n={n} path={path}");
        }
    }

    /// Every (m, k, n) from the size list with strides > width, rotating zero points,
    /// multipliers and clamp ranges; bit-exact on every path. The C buffer is sized
    /// exactly (plus a guard tail whose bytes, like the stride gaps, must stay intact).
    #[test]
    fn qgemm_all_paths_bit_exact_over_shapes() {
        let zps = [0u8, 128, 255, 3];
        let mults = [1e-4f32, 0.0023, 0.037, 0.9, 13.0];
        let clamps = [(0u8, 255u8), (0, 255), (20, 230), (128, 140)];
        let mut case = 0u32;
        for &m in &SIZES {
            for &k in &SIZES {
                for &n in &SIZES {
                    case += 1;
                    if (m * k * n > 64 * 64 * 64) && !case.is_multiple_of(5) {
                        continue; // keep the big corner sampled, not exhaustive
                    }
                    let lda = k + (case as usize % 5);
                    let ldc = n + (case as usize % 3) * 2;
                    let a_zp = zps[case as usize % 4];
                    let a = test_bytes((m - 1) * lda + k, case);
                    let w = test_weights(n * k, case + 77);
                    let bias: Vec<i32> = (0..n)
                        .map(|j| (j as i32 * 7919 + case as i32 * 31) % 20001 - 10000)
                        .collect();
                    let mult: Vec<f32> = (0..n)
                        .map(|j| mults[(case as usize + j) % 5] * (1.0 + j as f32 / 64.0))
                        .collect();
                    let (lo, hi) = clamps[case as usize % 4];
                    let ozp = zps[(case as usize / 4) % 4].clamp(lo, hi);
                    let mut rq = QRequant::new(&mult, ozp, lo, hi)
                        .with_act(crate::requant::test_act(case as u64), 0.05);
                    if case % 4 >= 2 {
                        rq =
                            rq.with_residual(zps[(case as usize / 3) % 4], 0.3 + (case % 5) as f32);
                    }
                    check(m, k, n, &a, lda, a_zp, &w, &bias, &rq, ldc, "shapes");
                }
            }
        }
    }

    /// Saturation corners: all-0 and all-255 inputs against all +127 / -127 (and -128)
    /// weights, with every zero point, large k (accumulators near 2^23 and beyond,
    /// where f32 conversion rounds), tiny and huge multipliers.
    #[test]
    fn qgemm_extremes_bit_exact() {
        for &(m, k, n) in &[(7, 1001, 33), (13, 4099, 17), (6, 63, 64), (1, 3, 1)] {
            for &av in &[0u8, 255, 1] {
                for &wv in &[127i8, -127, -128] {
                    for &a_zp in &[0u8, 128, 255] {
                        for &(mult, ozp, lo, hi) in &[
                            (1.0f32, 0u8, 0u8, 255u8),
                            (1e-6, 128, 0, 255),
                            (3.3e-5, 0, 0, 255),
                            (1e6, 255, 0, 255),
                            (0.001, 100, 100, 101),
                        ] {
                            let a = vec![av; m * k];
                            let w = vec![wv; n * k];
                            let bias: Vec<i32> = (0..n).map(|j| (j as i32 - 8) * 100_003).collect();
                            let rq = QRequant::new(&vec![mult; n], ozp, lo, hi);
                            check(m, k, n, &a, k, a_zp, &w, &bias, &rq, n, "extremes");
                        }
                    }
                }
            }
        }
    }

    /// The quantised GEMM approximates the float computation it stands for.
    #[test]
    fn qgemm_approximates_float() {
        let (m, k, n) = (37, 75, 29);
        let (a_scale, a_zp) = (0.02f32, 120u8);
        let a = test_bytes(m * k, 5);
        let w = test_weights(n * k, 6);
        let w_scales: Vec<f32> = (0..n).map(|j| 0.004 + j as f32 * 1e-4).collect();
        let bias_f: Vec<f32> = (0..n).map(|j| (j as f32 - 14.0) * 0.05).collect();
        let bias: Vec<i32> = (0..n)
            .map(|j| (bias_f[j] / (a_scale * w_scales[j])).round() as i32)
            .collect();
        // Float result, to choose an output range.
        let mut yf = vec![0f32; m * n];
        for i in 0..m {
            for j in 0..n {
                let mut s = bias_f[j];
                for kk in 0..k {
                    s += a_scale
                        * (a[i * k + kk] as f32 - a_zp as f32)
                        * (w_scales[j] * w[j * k + kk] as f32);
                }
                yf[i * n + j] = s;
            }
        }
        let (mn, mx) = yf
            .iter()
            .fold((0f32, 0f32), |(a, b), &y| (a.min(y), b.max(y)));
        let out_scale = (mx - mn) / 255.0;
        let out_zp = (-mn / out_scale).round() as u8;
        let rq = QRequant::from_scales(a_scale, &w_scales, out_scale, out_zp, false);
        for path in QPath::supported() {
            let packed = QPackedB::from_out_in(&w, n, k, &bias, a_zp, path);
            let mut c = vec![0u8; m * n];
            let mut scratch = vec![0u8; qgemm_u8s8_scratch_len(path, &packed, m)];
            qgemm_u8s8(path, m, &a, k, &packed, &rq, &mut c, n, None, &mut scratch);
            for (q, y) in c.iter().zip(&yf) {
                let deq = out_scale * (*q as f32 - out_zp as f32);
                assert!((deq - y).abs() <= out_scale * 1.01, "{deq} vs {y} ({path})");
            }
        }
    }

    #[test]
    fn packed_bias_folds_the_zero_point() {
        let w = [1i8, 2, 3, -4, 5, 6]; // n = 2, k = 3
        let p = QPackedB::from_out_in(&w, 2, 3, &[10, 20], 100, QPath::Scalar);
        assert_eq!(p.bias_eff(), &[10 - 100 * 6, 20 - 100 * 7]);
    }
}
