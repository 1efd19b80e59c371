//! f32 GEMM with a fused epilogue: pointwise (1x1) convolution and the linear head.
//!
//! `C[m, n] = epilogue(sum_k A[m, k] * B[k, n])`, A and C row-major with their own row
//! strides (A rows are NHWC pixels, possibly a channel slice of a wider tensor; C rows
//! may be written into a channel slice of a concat buffer), B packed once at plan time
//! into column panels of `nr` ([`PackedB`]), zero-padded to a whole panel.
//!
//! Tiling: an `MR x NR` register tile of accumulators walks K once per tile (the
//! microkernels and their shapes per ISA are in [`crate::ukernel_f32`]); the epilogue
//! (bias, residual, activation) is applied to the tile in registers before its only
//! store. The same microkernels serve the implicit-GEMM convolution
//! (`conv_igemm_f32`), which feeds them one A row pointer per output pixel and tap.
//! [`gemm_f32_interleave_panels`] stores each C row interleaved with a row of a second
//! tensor (ShuffleNetV2's concat + 2-group channel shuffle) from the same epilogue.
//! On AVX2 and AVX-512 a plain GEMM's whole row tiles run as one strip per panel block
//! ([`crate::ukernel_f32::run_gemm_strip`]): one call instead of one a tile. The
//! driver and dispatch around each tile were the largest share of a short-K tile's
//! non-FMA instructions (about 280 of 608 at K = 16, callgrind).
//!
//! Cache blocking: panels are taken in blocks whose packed B fits half of this core's
//! L2 ([`b_block_bytes`]); within a block each MR-row tile of A (which stays in L1) is
//! multiplied by every panel of the block. K is not blocked: for the layer shapes of
//! the target networks a whole-K row tile fits L1 or streams well from L2 (measured in
//! `benches/gemm.rs`), and an unblocked K keeps the epilogue a single pass.

use crate::ukernel_f32::{
    has_gemm_strips, has_panel_runs, has_row_tiles, has_tall_half_tile, run_gemm_strip,
    run_row_tiles, run_tall_half_tile, run_tile, run_tile_panels, Family, Strip, TileArgs,
    TileElem, AVX2_TALL_MR, MAX_MR, ROW_PANELS,
};
use crate::{Activation, Epilogue, Isa};
use std::ops::Range;

/// Bytes of packed B a panel block may take: half of one core's L2
/// ([`crate::isa::l2_bytes_per_core`]), so a block read from L3 once serves every row
/// tile from L2. 1 MiB on a 2 MiB-L2 core; on a 512 KiB-L2 Zen 3, 256 KiB instead of
/// 1 MiB made MobileNetV3's 8 x 8 layers (B 614 KB, 64 rows) 6-8% faster.
pub fn b_block_bytes() -> usize {
    crate::isa::l2_bytes_per_core() / 2
}

/// B (`k x n`) packed into `ceil(n / nr)` panels, each `k x nr`, row-major, zero-padded.
///
/// Panel 0 starts at `data[offset]`, on a 64-byte boundary (`offset < 16` leading zeros):
/// an AVX-512 microkernel loads each B row of a 32-wide panel as two whole cache lines
/// instead of two line-splitting loads (measured 7-15% on the layer shapes). `Clone`
/// re-aligns the copy.
#[derive(Debug)]
pub struct PackedB {
    /// Reduction length.
    pub k: usize,
    /// Output columns.
    pub n: usize,
    /// Panel width (columns per panel).
    pub nr: usize,
    /// `offset` padding values, then `panels * k * nr` packed values.
    pub data: Vec<f32>,
    /// Index of panel 0 in `data`.
    pub offset: usize,
}

/// A zeroed buffer of `len` values whose element `offset` is 64-byte aligned.
fn aligned_zeros(len: usize) -> (Vec<f32>, usize) {
    let mut data = vec![0.0f32; len + 15];
    let offset = data.as_ptr().align_offset(64).min(15);
    data.truncate(offset + len);
    (data, offset)
}

impl Clone for PackedB {
    fn clone(&self) -> PackedB {
        let len = self.data.len() - self.offset;
        let (mut data, offset) = aligned_zeros(len);
        data[offset..].copy_from_slice(&self.data[self.offset..]);
        PackedB {
            k: self.k,
            n: self.n,
            nr: self.nr,
            data,
            offset,
        }
    }
}

impl PackedB {
    /// Panel width for an ISA's microkernel (8 portable, 16 AVX2, 32 AVX-512).
    pub fn nr_for(isa: Isa) -> usize {
        Family::for_isa(isa).nr()
    }

    /// Packs a B given by a function `b(k, n)` (so callers can pack transposed or
    /// strided sources without a temporary).
    pub fn pack_with(k: usize, n: usize, nr: usize, b: impl Fn(usize, usize) -> f32) -> PackedB {
        assert!(nr > 0, "panel width 0");
        let panels = n.div_ceil(nr);
        let (mut data, offset) = aligned_zeros(panels * k * nr);
        let packed = &mut data[offset..];
        for p in 0..panels {
            for kk in 0..k {
                for j in 0..nr {
                    let col = p * nr + j;
                    if col < n {
                        packed[(p * k + kk) * nr + j] = b(kk, col);
                    }
                }
            }
        }
        PackedB {
            k,
            n,
            nr,
            data,
            offset,
        }
    }

    /// Packs PyTorch-layout weights `w[n][k]` (a Linear's or 1x1 conv's `[out][in]`).
    pub fn from_out_in(w: &[f32], n: usize, k: usize, isa: Isa) -> PackedB {
        assert_eq!(w.len(), n * k);
        PackedB::pack_with(k, n, Self::nr_for(isa), |kk, col| w[col * k + kk])
    }

    /// Number of column panels.
    pub fn panels(&self) -> usize {
        self.n.div_ceil(self.nr)
    }

    /// Panel `p` (`k * nr` values).
    #[inline]
    pub fn panel(&self, p: usize) -> &[f32] {
        let len = self.k * self.nr;
        &self.data[self.offset + p * len..self.offset + (p + 1) * len]
    }

    /// The panels as the tile driver sees them.
    pub(crate) fn view(&self) -> Panels<'_, f32> {
        Panels {
            k: self.k,
            n: self.n,
            nr: self.nr,
            data: &self.data[self.offset..],
        }
    }
}

/// Packed B panels of any [`TileElem`]: `ceil(n / nr)` panels of `k x nr`, back to
/// back from `data[0]`.
pub(crate) struct Panels<'a, E> {
    pub k: usize,
    pub n: usize,
    pub nr: usize,
    pub data: &'a [E],
}

impl<E> Panels<'_, E> {
    fn count(&self) -> usize {
        self.n.div_ceil(self.nr)
    }
}

/// The output side of a tiled product: where C, bias and residual start for column 0
/// of `b` (a group's first channel in a grouped convolution), and the tensor C's columns
/// are interleaved with (null for none; see [`TileArgs::ilv`]).
pub(crate) struct TileOut<E = f32> {
    pub bias: *const f32,
    pub res: *const E,
    pub res_stride: usize,
    pub act: Activation,
    pub c: *mut E,
    pub ldc: usize,
    pub ilv: *const E,
    pub ilv_stride: usize,
}

impl<E> TileOut<E> {
    /// The same output `ch` columns further right (a group's first channel); C moves
    /// `2 * ch` when interleaved.
    pub fn shifted(&self, ch: usize) -> TileOut<E> {
        let bias = if self.bias.is_null() {
            self.bias
        } else {
            self.bias.wrapping_add(ch)
        };
        let res = if self.res.is_null() {
            self.res
        } else {
            self.res.wrapping_add(ch)
        };
        let (c, ilv) = if self.ilv.is_null() {
            (self.c.wrapping_add(ch), self.ilv)
        } else {
            (self.c.wrapping_add(2 * ch), self.ilv.wrapping_add(ch))
        };
        TileOut {
            bias,
            res,
            res_stride: self.res_stride,
            act: self.act,
            c,
            ldc: self.ldc,
            ilv,
            ilv_stride: self.ilv_stride,
        }
    }
}

/// Runs every `MR x NR` tile of a `rows x b.n` product whose panel lies in
/// `panel_range`.
///
/// `fill(i0, rows, ptrs)` writes the A row pointers of output rows `i0..i0 + rows`:
/// `ptrs[t * MR + r]` for tap `t < taps`, row `r < rows`, each valid for `kc` reads;
/// `b.k == taps * kc`. `rows` is at most MR, or at most `fill_rows` when that is
/// larger (a fill that writes only pointers, with one tap, can serve the tall tiles of
/// a half-width last panel: [`run_tall_half_tile`]).
///
/// `lda` is `Some` when A is plain rows at that stride (one tap, row `i`'s pointer
/// `ptrs[0] + i * lda` after `fill(0, 1, ptrs)`): the whole row tiles of each panel
/// block then run in one call where the family has it ([`run_gemm_strip`]), and only
/// the rows after them tile by tile (a partial row tile, and with the tall panel in
/// the block an odd last whole one).
///
/// # Safety
/// `family` must run on this CPU and match `b.nr`; `b.data` must hold every panel; the
/// pointers `fill` writes must be valid as stated; `out.c` (and `out.res`, `out.bias`
/// when non-null) must be valid for rows `0..rows` (stride `ldc` / `res_stride`) of
/// `b.n` values (C: `2 * b.n` when `out.ilv` is set, which is valid like the residual
/// with stride `ilv_stride`; f32 only), C not aliasing inputs.
pub(crate) unsafe fn run_tiles<E: TileElem, B: TileElem>(
    family: Family,
    rows: usize,
    b: &Panels<'_, B>,
    taps: usize,
    kc: usize,
    out: &TileOut<E>,
    ptrs: &mut [*const f32],
    panel_range: Range<usize>,
    fill_rows: usize,
    lda: Option<usize>,
    mut fill: impl FnMut(usize, usize, &mut [*const f32]),
) {
    let (mr, nr) = (family.mr(), family.nr());
    debug_assert_eq!(b.nr, nr);
    debug_assert_eq!(b.k, taps * kc);
    debug_assert!(ptrs.len() >= taps * mr);
    let panels = panel_range.end.min(b.count());
    debug_assert!(b.data.len() >= b.count() * b.k * nr);
    let panel_bytes = (b.k * nr * std::mem::size_of::<B>()).max(1);
    let block = (b_block_bytes() / panel_bytes).clamp(1, b.count().max(1));
    // A half-width last panel runs as tall tiles (AVX2: 12 x 8, twice the rows) on
    // every other row tile, when there are rows enough and one row pointer per row.
    let last = b.count().saturating_sub(1);
    let tall = (taps == 1
        && fill_rows >= AVX2_TALL_MR
        && rows > mr
        && panels == b.count()
        && panel_range.start <= last
        && has_tall_half_tile(family, b.n - last * nr))
    .then_some(last);
    debug_assert!(tall.is_none() || (AVX2_TALL_MR == 2 * mr && ptrs.len() >= AVX2_TALL_MR));
    // Columns of panel `p`.
    let cols = |p: usize| (b.n - p * nr).min(nr);
    // Tile `(panel p, rows from i0)`, its A row pointers at `a`.
    let args = |p: usize, i0: usize, a: *const *const f32| {
        let ch0 = p * nr;
        let o = out.shifted(ch0);
        let res = if o.res.is_null() {
            o.res
        } else {
            o.res.wrapping_add(i0 * out.res_stride)
        };
        let ilv = if o.ilv.is_null() {
            o.ilv
        } else {
            o.ilv.wrapping_add(i0 * out.ilv_stride)
        };
        TileArgs {
            taps,
            kc,
            a,
            b: b.data[p * b.k * nr..].as_ptr(),
            bias: o.bias,
            res,
            res_stride: out.res_stride,
            act: out.act,
            c: o.c.wrapping_add(i0 * out.ldc),
            ldc: out.ldc,
            cols: cols(p),
            ilv,
            ilv_stride: out.ilv_stride,
        }
    };
    if rows == 1 && has_row_tiles(family, nr) {
        // One row (a GEMV): up to ROW_PANELS full panels side by side, a half-width
        // last panel alone. No panel blocks: the one A row stays in L1 regardless.
        fill(0, 1, ptrs);
        let a = ptrs.as_ptr();
        let mut p = panel_range.start;
        while p < panels {
            let mut g = 0;
            while g < ROW_PANELS && p + g < panels && has_row_tiles(family, cols(p + g)) {
                g += 1;
            }
            if g == 0 {
                // SAFETY: as the general case below, for row 0 and panel `p`.
                unsafe { run_tile(family, 1, &args(p, 0, a)) };
                p += 1;
                continue;
            }
            let mut ts = [args(p, 0, a); ROW_PANELS];
            for (j, t) in ts.iter_mut().enumerate().take(g).skip(1) {
                *t = args(p + j, 0, a);
            }
            // SAFETY: as the general case below, for row 0 and panels `p..p + g`, whose
            // widths `has_row_tiles` accepted.
            unsafe { run_row_tiles(family, &ts[..g]) };
            p += g;
        }
        return;
    }
    let mut p0 = panel_range.start;
    while p0 < panels {
        let p1 = (p0 + block).min(panels);
        let mut i0 = 0;
        if let Some(lda) = lda.filter(|_| taps == 1 && has_gemm_strips(family)) {
            // Whole row tiles in one strip; an even count with the tall panel in this
            // block, so the row tile after the strip starts a tall pair as below.
            let tall = tall.is_some_and(|t| (p0..p1).contains(&t));
            let tiles = rows / mr - if tall { (rows / mr) % 2 } else { 0 };
            if tiles > 0 {
                fill(0, 1, ptrs);
                let s = Strip {
                    a: ptrs[0],
                    lda,
                    tiles,
                    panels: p1 - p0,
                    stride: b.k * nr,
                    last_cols: cols(p1 - 1),
                    tall,
                };
                // SAFETY: as `run_tile` below, for row tiles `0..tiles` and panels
                // `p0..p1` (all full but the last of B), the A rows at stride `lda`
                // (caller); `tall` only with an even `tiles` and the tall panel, which
                // `has_tall_half_tile` accepted.
                unsafe { run_gemm_strip(family, &args(p0, 0, ptrs.as_ptr()), &s) };
                i0 = tiles * mr;
            }
        }
        while i0 < rows {
            let tr = (rows - i0).min(mr);
            // On even row tiles with the tall panel in this block, the pointers of
            // the next row tile too (with one tap, row `r`'s pointer is `ptrs[r]`).
            let tall_rows = match tall {
                Some(t) if (p0..p1).contains(&t) && (i0 / mr).is_multiple_of(2) => {
                    (rows - i0).min(2 * mr)
                }
                _ => 0,
            };
            fill(i0, tr.max(tall_rows), ptrs);
            let mut next = p0;
            for p in p0..p1 {
                if p < next {
                    // Done by the panel run below.
                    continue;
                }
                // A run of full panels (not the tall one) in one call.
                let run = (p..p1)
                    .take_while(|&q| tall != Some(q) && (q + 1) * nr <= b.n)
                    .count();
                if run > 1 && has_panel_runs(family) {
                    let t = args(p, i0, ptrs.as_ptr());
                    // SAFETY: as `run_tile` below, for panels `p..p + run`, each full.
                    unsafe { run_tile_panels(family, tr, &t, run, b.k * nr) };
                    next = p + run;
                    continue;
                }
                if tall == Some(p) && tall_rows == 0 {
                    // Done by the previous (even) row tile.
                    continue;
                }
                let t = args(p, i0, ptrs.as_ptr());
                if tall == Some(p) {
                    // SAFETY: as below, for rows `i0..i0 + tall_rows` (`fill` set their
                    // pointers; one tap), and `has_tall_half_tile` held for `cols`.
                    unsafe { run_tall_half_tile(family, tall_rows, &t) };
                    continue;
                }
                // SAFETY: rows `i0..i0 + tr` and columns `ch0..ch0 + cols` lie inside
                // the extents the caller guarantees; `fill` set `tr` row pointers per
                // tap; the panel holds `taps * kc * nr` values.
                unsafe { run_tile(family, tr, &t) };
            }
            i0 += tr;
        }
        p0 = p1;
    }
}

/// Rows of the register tile [`gemm_f32`] and [`crate::conv_igemm_f32`] use for panels
/// of width `nr` on `isa` (callers that split work align pixel ranges to it).
pub fn tile_rows(isa: Isa, nr: usize) -> usize {
    Family::for_panels(isa, nr).mr()
}

/// `C = epilogue(A * B)` for `m` rows. A row `i` starts at `a[i * lda]` (`k` values);
/// C row `i` at `c[i * ldc]` (`b.n` values); a residual, if any, is indexed like C with
/// its own stride.
///
/// `b` must be packed with `PackedB::nr_for(isa)` (or for a narrower ISA's width).
pub fn gemm_f32(
    isa: Isa,
    m: usize,
    a: &[f32],
    lda: usize,
    b: &PackedB,
    ep: &Epilogue,
    c: &mut [f32],
    ldc: usize,
) {
    if m > 0 && b.n > 0 {
        assert!(c.len() >= (m - 1) * ldc + b.n, "gemm: C too short");
    }
    // SAFETY: `c` is a unique borrow of at least the rows and columns written.
    unsafe {
        gemm_f32_panels(
            isa,
            m,
            a,
            lda,
            b,
            ep,
            c.as_mut_ptr(),
            c.len(),
            ldc,
            0..b.panels(),
        )
    }
}

/// [`gemm_f32`] for the output columns of the panels in `panels` only (columns
/// `panels.start * b.nr .. min(panels.end * b.nr, b.n)`), through a raw C pointer, so
/// that threads can compute disjoint column blocks of the same rows (a layer with few
/// output pixels and many channels).
///
/// # Safety
/// `c` is valid for reads and writes of `c_len` values; while this runs, no other code
/// accesses the columns of `panels` in rows `0..m` (stride `ldc`) of `c`.
pub unsafe fn gemm_f32_panels(
    isa: Isa,
    m: usize,
    a: &[f32],
    lda: usize,
    b: &PackedB,
    ep: &Epilogue,
    c: *mut f32,
    c_len: usize,
    ldc: usize,
    panels: Range<usize>,
) {
    // SAFETY: forwarded contract.
    unsafe { gemm_panels(isa, m, a, lda, b, ep, None, c, c_len, ldc, panels) }
}

/// [`gemm_f32_panels`] with the result interleaved with `x` (`m` rows of `b.n` values
/// at row stride `x_stride`): C row `i` gets `2 * b.n` values, `x[i][j]` at column
/// `2j` and the product's column `j` (after the epilogue) at `2j + 1`, which is
/// `channel_shuffle(cat(x, C), 2)` without the unshuffled C ever being stored. A panel
/// block covers C columns `2 * panels.start * b.nr ..`.
///
/// # Safety
/// As [`gemm_f32_panels`], for the C columns of the panels' pairs.
pub unsafe fn gemm_f32_interleave_panels(
    isa: Isa,
    m: usize,
    a: &[f32],
    lda: usize,
    b: &PackedB,
    ep: &Epilogue,
    x: &[f32],
    x_stride: usize,
    c: *mut f32,
    c_len: usize,
    ldc: usize,
    panels: Range<usize>,
) {
    // SAFETY: forwarded contract.
    unsafe {
        gemm_panels(
            isa,
            m,
            a,
            lda,
            b,
            ep,
            Some((x, x_stride)),
            c,
            c_len,
            ldc,
            panels,
        )
    }
}

/// The f32 GEMM driver behind [`gemm_f32_panels`] and [`gemm_f32_interleave_panels`].
///
/// # Safety
/// As [`gemm_f32_panels`] (C rows of `2 * b.n` values with `ilv`).
unsafe fn gemm_panels(
    isa: Isa,
    m: usize,
    a: &[f32],
    lda: usize,
    b: &PackedB,
    ep: &Epilogue,
    ilv: Option<(&[f32], usize)>,
    c: *mut f32,
    c_len: usize,
    ldc: usize,
    panels: Range<usize>,
) {
    let (k, n) = (b.k, b.n);
    let cn = if ilv.is_some() { 2 * n } else { n };
    assert!(
        lda >= k && ldc >= cn,
        "gemm: lda {lda} < k {k} or ldc {ldc} < {cn} output columns"
    );
    assert_eq!(
        b.data.len(),
        b.offset + b.panels() * k * b.nr,
        "gemm: PackedB data length"
    );
    if m == 0 || n == 0 || panels.is_empty() {
        return;
    }
    assert!(a.len() >= (m - 1) * lda + k, "gemm: A too short");
    assert!(c_len >= (m - 1) * ldc + cn, "gemm: C too short");
    let mut out = tile_out(ep, m, n, c, ldc);
    if let Some((x, xs)) = ilv {
        assert!(
            xs >= n && x.len() >= (m - 1) * xs + n,
            "gemm: interleaved input too short"
        );
        out.ilv = x.as_ptr();
        out.ilv_stride = xs;
    }
    let family = Family::for_panels(isa, b.nr);
    let mut ptrs = [std::ptr::null::<f32>(); MAX_MR];
    let a = a.as_ptr();
    // SAFETY: `family` was checked against the CPU and `b.nr`; `fill` points row `i`
    // at `a[i * lda..i * lda + k]`, in bounds by the asserts above; `tile_out` checked
    // bias and residual, and the interleaved input was checked above; `c` holds `m`
    // rows of `cn` at stride `ldc` (asserted) and the columns of `panels` are ours
    // alone (caller).
    unsafe {
        run_tiles(
            family,
            m,
            &b.view(),
            1,
            k,
            &out,
            &mut ptrs,
            panels,
            MAX_MR,
            Some(lda),
            |i0, rows, ptrs| {
                for (r, p) in ptrs.iter_mut().enumerate().take(rows) {
                    *p = a.wrapping_add((i0 + r) * lda);
                }
            },
        )
    };
}

/// Checks an epilogue against a `rows x n` output and returns its raw form.
pub(crate) fn tile_out(ep: &Epilogue, rows: usize, n: usize, c: *mut f32, ldc: usize) -> TileOut {
    let bias = match ep.bias {
        Some(b) => {
            assert!(b.len() >= n, "epilogue: bias of {} < {n} channels", b.len());
            b.as_ptr()
        }
        None => std::ptr::null(),
    };
    let (res, res_stride) = match ep.residual {
        Some((r, rs)) => {
            assert!(
                rows == 0 || r.len() >= (rows - 1) * rs + n,
                "epilogue: residual too short"
            );
            (r.as_ptr(), rs)
        }
        None => (std::ptr::null(), 0),
    };
    TileOut {
        bias,
        res,
        res_stride,
        act: ep.act,
        c,
        ldc,
        ilv: std::ptr::null(),
        ilv_stride: 0,
    }
}

/// Scalar reference: `C = epilogue(A * B)` with B row-major `k x n` (`b[kk * n + j]`).
pub fn gemm_f32_ref(
    m: usize,
    k: usize,
    n: usize,
    a: &[f32],
    lda: usize,
    b: &[f32],
    ep: &Epilogue,
    c: &mut [f32],
    ldc: usize,
) {
    let mut row = vec![0.0f32; n];
    for i in 0..m {
        for (j, r) in row.iter_mut().enumerate() {
            let mut s = 0.0f32;
            for kk in 0..k {
                s += a[i * lda + kk] * b[kk * n + j];
            }
            *r = s;
        }
        ep.apply_row(&mut row, i, 0);
        c[i * ldc..i * ldc + n].copy_from_slice(&row);
    }
}

/// Scalar reference of [`gemm_f32_interleave_panels`]: [`gemm_f32_ref`]'s row `i`
/// interleaved with `x`'s (`x[i * x_stride + j]` to `c[i * ldc + 2j]`, the product's
/// column `j` to `c[i * ldc + 2j + 1]`).
pub fn gemm_f32_interleave_ref(
    m: usize,
    k: usize,
    n: usize,
    a: &[f32],
    lda: usize,
    b: &[f32],
    ep: &Epilogue,
    x: &[f32],
    x_stride: usize,
    c: &mut [f32],
    ldc: usize,
) {
    let mut row = vec![0.0f32; n];
    for i in 0..m {
        gemm_f32_ref(
            1,
            k,
            n,
            &a[i * lda..],
            lda,
            b,
            &Epilogue::none(),
            &mut row,
            n,
        );
        ep.apply_row(&mut row, i, 0);
        for j in 0..n {
            c[i * ldc + 2 * j] = x[i * x_stride + j];
            c[i * ldc + 2 * j + 1] = row[j];
        }
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::channels::interleave2;
    use crate::conv_ref::{max_rel_err, test_values};
    use crate::Nhwc;

    const ACTS: [Activation; 4] = Activation::ALL;

    /// Tolerance of the `max(1, |ref|)`-relative error: 1e-5, widened for long K by
    /// the growth of f32 dot-product rounding (the kernels use FMA and a different
    /// summation split than the plain reference; both round).
    fn tol(k: usize) -> f32 {
        1e-5 * (k as f32 / 256.0).sqrt().max(1.0)
    }

    /// One GEMM case against the reference on every supported path (and, on each path,
    /// with B packed for every narrower path too): strided A, C and residual, bias,
    /// residual and activation as given. C's gap columns must stay untouched.
    fn check(m: usize, k: usize, n: usize, case: u32, act: Activation, bias: bool, res: bool) {
        let lda = k + (case as usize % 3);
        let ldc = n + (case as usize % 2) * 5;
        let rs = n + (case as usize % 4);
        let a = test_values(m * lda, case, 1.0);
        let b = test_values(k * n, case + 1000, 1.0);
        let bias_v = test_values(n, case + 2000, 1.0);
        let res_v = test_values(m * rs, case + 3000, 2.0);
        let ep = Epilogue {
            bias: bias.then_some(&bias_v[..]),
            act,
            residual: res.then_some((&res_v[..], rs)),
        };
        let mut want = vec![0.5f32; m * ldc];
        gemm_f32_ref(m, k, n, &a, lda, &b, &ep, &mut want, ldc);
        for isa in Isa::supported() {
            for pack_isa in Isa::supported().into_iter().filter(|&p| p <= isa) {
                let packed =
                    PackedB::pack_with(k, n, PackedB::nr_for(pack_isa), |kk, j| b[kk * n + j]);
                let mut got = vec![0.5f32; m * ldc];
                gemm_f32(isa, m, &a, lda, &packed, &ep, &mut got, ldc);
                let e = max_rel_err(&got, &want);
                assert!(
                    e <= tol(k),
                    "m={m} k={k} n={n} lda={lda} ldc={ldc} rs={rs} {act:?} bias={bias} \
                     res={res} isa={isa} packed for {pack_isa}: err {e}"
                );
                // Column blocks of uneven panel counts through the raw entry point
                // equal the whole product bit for bit.
                let mut split = vec![0.5f32; m * ldc];
                let cuts = [
                    0,
                    1.min(packed.panels()),
                    packed.panels().div_ceil(2),
                    packed.panels(),
                ];
                for w in cuts.windows(2) {
                    // SAFETY: `split` is a unique borrow; one block at a time.
                    unsafe {
                        gemm_f32_panels(
                            isa,
                            m,
                            &a,
                            lda,
                            &packed,
                            &ep,
                            split.as_mut_ptr(),
                            split.len(),
                            ldc,
                            w[0]..w[1],
                        )
                    };
                }
                assert_eq!(split, got, "m={m} k={k} n={n} isa={isa}: panel split");
                // Calls of at most 5 rows (less than a row tile of AVX2 and AVX-512,
                // so never a strip: `run_gemm_strip`) equal the whole product bit for
                // bit.
                let mut chunks = vec![0.5f32; m * ldc];
                for i0 in (0..m).step_by(5) {
                    let rows = (m - i0).min(5);
                    let ep = Epilogue {
                        residual: ep.residual.map(|(r, rs)| (&r[i0 * rs..], rs)),
                        ..ep
                    };
                    let c = &mut chunks[i0 * ldc..(i0 + rows - 1) * ldc + n];
                    gemm_f32(isa, rows, &a[i0 * lda..], lda, &packed, &ep, c, ldc);
                }
                assert_eq!(chunks, got, "m={m} k={k} n={n} isa={isa}: 5-row calls");
            }
        }
    }

    /// [`check`] with the activation, bias and residual chosen by `case`; returns the
    /// activation.
    fn check_seeded(m: usize, k: usize, n: usize, case: u32) -> Activation {
        let act = ACTS[case as usize % 4];
        check(
            m,
            k,
            n,
            case,
            act,
            !case.is_multiple_of(3),
            case.is_multiple_of(2),
        );
        act
    }

    /// One interleaved GEMM case on every supported path (and packing): against
    /// [`gemm_f32_interleave_ref`]; `x`'s columns copied exactly and C's gap columns
    /// untouched; equal bit for bit to the plain GEMM followed by `interleave2`, to
    /// uneven column-block splits, and to row splits (threads' pixel ranges).
    fn check_interleave(m: usize, k: usize, n: usize, case: u32, act: Activation, res: bool) {
        let lda = k + (case as usize % 3);
        let ldc = 2 * n + (case as usize % 2) * 3;
        // `x` as a channel slice of a wider tensor (ShuffleNet's split) or dense.
        let xs = if case.is_multiple_of(2) { 2 * n } else { n + 1 };
        let rs = n + (case as usize % 4);
        let a = test_values(m * lda, case, 1.0);
        let b = test_values(k * n, case + 1000, 1.0);
        let bias_v = test_values(n, case + 2000, 1.0);
        let res_v = test_values(m * rs, case + 3000, 2.0);
        let x = test_values(m * xs, case + 4000, 3.0);
        let ep = Epilogue {
            bias: (!case.is_multiple_of(3)).then_some(&bias_v[..]),
            act,
            residual: res.then_some((&res_v[..], rs)),
        };
        let mut want = vec![0.5f32; m * ldc];
        gemm_f32_interleave_ref(m, k, n, &a, lda, &b, &ep, &x, xs, &mut want, ldc);
        let what = format!("m={m} k={k} n={n} lda={lda} ldc={ldc} xs={xs} {act:?} res={res}");
        for isa in Isa::supported() {
            for pack_isa in Isa::supported().into_iter().filter(|&p| p <= isa) {
                let packed =
                    PackedB::pack_with(k, n, PackedB::nr_for(pack_isa), |kk, j| b[kk * n + j]);
                let run = |rows: Range<usize>, panels: Range<usize>, c: &mut [f32]| {
                    let (r0, mr) = (rows.start, rows.len());
                    let cl = c.len() - r0 * ldc;
                    // The residual sliced to the rows, as the executor does.
                    let ep = Epilogue {
                        residual: ep.residual.map(|(r, rs)| (&r[r0 * rs..], rs)),
                        ..ep
                    };
                    // SAFETY: `c` is a unique borrow holding rows `r0..` at stride
                    // `ldc`; one call at a time.
                    unsafe {
                        gemm_f32_interleave_panels(
                            isa,
                            mr,
                            &a[r0 * lda..],
                            lda,
                            &packed,
                            &ep,
                            &x[r0 * xs..],
                            xs,
                            c.as_mut_ptr().add(r0 * ldc),
                            cl,
                            ldc,
                            panels,
                        )
                    }
                };
                let all = 0..packed.panels();
                let mut got = vec![0.5f32; m * ldc];
                run(0..m, all.clone(), &mut got);
                let e = max_rel_err(&got, &want);
                assert!(
                    e <= tol(k),
                    "{what} isa={isa} packed for {pack_isa}: err {e}"
                );
                for i in 0..m {
                    for j in 0..n {
                        assert_eq!(got[i * ldc + 2 * j], x[i * xs + j], "{what} x copy");
                    }
                    assert!(got[i * ldc + 2 * n..(i + 1) * ldc]
                        .iter()
                        .all(|&g| g == 0.5));
                }
                // The unfused pair: the plain GEMM into a dense tensor, then the
                // interleave kernel.
                let mut plain = vec![0.0f32; m * n];
                gemm_f32(isa, m, &a, lda, &packed, &ep, &mut plain, n);
                let mut two = vec![0.5f32; m * ldc];
                for i in 0..m {
                    let (xv, pv) = (Nhwc::dense(1, 1, 1, n), Nhwc::dense(1, 1, 1, n));
                    let ov = Nhwc::dense(1, 1, 1, 2 * n);
                    let o = &mut two[i * ldc..i * ldc + 2 * n];
                    interleave2(&x[i * xs..i * xs + n], xv, &plain[i * n..][..n], pv, o, ov);
                }
                assert_eq!(got, two, "{what} isa={isa}: fused != gemm + interleave2");
                // Column blocks of uneven panel counts, then row splits at a tile edge
                // and at odd places.
                let p = packed.panels();
                let mut split = vec![0.5f32; m * ldc];
                for w in [0, 1.min(p), p.div_ceil(2), p].windows(2) {
                    run(0..m, w[0]..w[1], &mut split);
                }
                assert_eq!(split, got, "{what} isa={isa}: panel split");
                let mut rows = vec![0.5f32; m * ldc];
                let cuts = [0, (m / 3).min(m), (m / 3 + 7).min(m), m];
                for w in cuts.windows(2).filter(|w| w[0] < w[1]) {
                    run(w[0]..w[1], all.clone(), &mut rows);
                }
                assert_eq!(rows, got, "{what} isa={isa}: row split");
            }
        }
    }

    /// The interleaving epilogue at every tile edge: rows around MR, columns around NR
    /// and half of it (one-vector kernels) and ShuffleNetV2's branch widths (24, 58,
    /// 116, 232: not multiples of 16 or 32), with and without a residual.
    #[test]
    fn gemm_interleave_matches_reference() {
        for (m, k, n, case) in interleave_cases() {
            let act = ACTS[case as usize % 4];
            check_interleave(m, k, n, case, act, case.is_multiple_of(5));
        }
    }

    /// The interleaved GEMMs' `(m, k, n, case)` sweep, shared by the f32 and f16
    /// tests: rows around every MR, columns around every NR and its half plus
    /// ShuffleNetV2's branch widths, short and odd K; `case` seeds the values.
    pub(crate) fn interleave_cases() -> Vec<(usize, usize, usize, u32)> {
        let ms = [1usize, 2, 3, 5, 6, 7, 13, 14, 15, 29, 100];
        let ns = [
            1usize, 2, 3, 7, 8, 9, 12, 15, 16, 17, 24, 31, 32, 33, 58, 65, 116, 232,
        ];
        let ks = [0usize, 1, 3, 17, 58];
        let mut cases = Vec::new();
        for &m in &ms {
            for &n in &ns {
                for &k in &ks {
                    cases.push((m, k, n, 9001 + cases.len() as u32));
                }
            }
        }
        cases
    }

    /// Every tile edge of every family: rows around MR (4, 6, 14), columns around NR
    /// (8, 16, 32) and its half (the one-vector kernels), short and odd K; odd and even
    /// counts of AVX2 row tiles (13, 19 and 29 rows: 2, 3 and 4 tiles and a rest), as
    /// the strips pair them for the tall half-panel tiles.
    #[test]
    fn gemm_matches_reference_at_tile_edges() {
        let ms = [1usize, 2, 3, 4, 5, 6, 7, 11, 13, 14, 15, 19, 29];
        let ns = [1usize, 2, 3, 7, 8, 9, 15, 16, 17, 31, 32, 33, 65];
        let ks = [0usize, 1, 2, 3, 17, 64];
        let mut case = 0u32;
        for &m in &ms {
            for &n in &ns {
                for &k in &ks {
                    case += 1;
                    check_seeded(m, k, n, case);
                }
            }
        }
    }

    /// Large dimensions (many row tiles, many panels, long K, panel blocking) with
    /// every activation.
    #[test]
    fn gemm_matches_reference_large() {
        let shapes = [
            (1000, 37, 100),
            (1000, 3, 33),
            (37, 1000, 65),
            (13, 1000, 1000),
            (64, 464, 1024),
            (100, 4608, 40),
        ];
        let mut case = 5000u32;
        for &(m, k, n) in &shapes {
            for act in ACTS {
                case += 1;
                check(m, k, n, case, act, true, case.is_multiple_of(2));
            }
        }
    }

    /// One-row products (the GEMV path: up to four panels side by side, a half-width
    /// last panel alone) against the reference over panel counts that leave every
    /// group size and tail, and equal to their row of a taller product bit for bit: a
    /// batch-1 descriptor must not depend on the batch it ran in.
    #[test]
    fn one_row_products_match_reference_and_their_row() {
        let ns = [
            9usize, 17, 24, 33, 48, 49, 65, 72, 96, 120, 129, 168, 240, 1000,
        ];
        let (m, mut case) = (13usize, 7000u32);
        for &n in &ns {
            for k in [0usize, 1, 5, 120, 961] {
                case += 1;
                let act = check_seeded(1, k, n, case);
                let (lda, rs) = (k + 1, n + 3);
                let a = test_values(m * lda, case, 1.0);
                let bias_v = test_values(n, case + 2000, 1.0);
                let res_v = test_values(m * rs, case + 3000, 2.0);
                let b = test_values(k * n, case + 1000, 1.0);
                for isa in Isa::supported() {
                    let packed =
                        PackedB::pack_with(k, n, PackedB::nr_for(isa), |kk, j| b[kk * n + j]);
                    let ep = |r0: usize| Epilogue {
                        bias: Some(&bias_v[..]),
                        act,
                        residual: Some((&res_v[r0 * rs..], rs)),
                    };
                    let mut all = vec![0.0f32; m * n];
                    gemm_f32(isa, m, &a, lda, &packed, &ep(0), &mut all, n);
                    for i in 0..m {
                        let mut one = vec![0.0f32; n];
                        gemm_f32(isa, 1, &a[i * lda..], lda, &packed, &ep(i), &mut one, n);
                        assert_eq!(
                            one,
                            all[i * n..(i + 1) * n],
                            "k={k} n={n} {act:?} isa={isa}: row {i} alone"
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn from_out_in_is_transpose() {
        let w = test_values(6, 1, 1.0); // n=2, k=3
        for isa in Isa::ALL {
            let p = PackedB::from_out_in(&w, 2, 3, isa);
            let nr = PackedB::nr_for(isa);
            assert_eq!(p.nr, nr);
            assert_eq!(p.data.len(), p.offset + 3 * nr);
            assert_eq!(
                p.panel(0).as_ptr() as usize % 64,
                0,
                "panels are line-aligned"
            );
            assert_eq!(p.panel(0)[0], w[0]);
            assert_eq!(p.panel(0)[1], w[3]);
            assert_eq!(p.panel(0)[nr], w[1]);
            assert_eq!(p.panel(0)[2], 0.0, "padding columns are zero");
        }
    }

    #[test]
    fn clone_realigns_and_keeps_panels() {
        let p = PackedB::pack_with(5, 40, 32, |k, n| (k * 100 + n) as f32);
        let copies: Vec<PackedB> = (0..8).map(|_| p.clone()).collect();
        for q in &copies {
            assert_eq!(q.panel(0).as_ptr() as usize % 64, 0);
            assert_eq!(q.panel(1), p.panel(1));
            assert_eq!(q.panel(0), p.panel(0));
        }
    }

    #[test]
    fn panel_widths_per_isa() {
        assert_eq!(PackedB::nr_for(Isa::Scalar), 8);
        assert_eq!(PackedB::nr_for(Isa::Avx2), 16);
        assert_eq!(PackedB::nr_for(Isa::Avx512), 32);
    }

    #[test]
    #[should_panic(expected = "packed for")]
    fn wider_packing_than_isa_is_rejected() {
        let p = PackedB::pack_with(2, 2, 32, |_, _| 1.0);
        let mut c = vec![0.0; 2];
        gemm_f32(
            Isa::Scalar,
            1,
            &[1.0, 1.0],
            2,
            &p,
            &Epilogue::none(),
            &mut c,
            2,
        );
    }
}
