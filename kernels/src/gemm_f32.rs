//! f32 GEMM with a fused epilogue: pointwise (1x1) convolution and the linear head.
//!
//! `C[m, n] = epilogue(sum_k A[m, k] * B[k, n])`, A and C row-major with their own row
//! strides (A rows are NHWC pixels, possibly a channel slice of a wider tensor; C rows
//! may be written into a channel slice of a concat buffer), B packed once at plan time
//! into column panels of `nr` ([`PackedB`]), zero-padded to a whole panel.
//!
//! Tiling: an `MR x nr` register tile of accumulators walks K once per tile; the
//! epilogue (bias, residual, activation) is applied to the tile before its only store.
//! The same microkernel serves the implicit-GEMM convolution (`conv_igemm_f32`), which
//! feeds it one A row pointer per output pixel and tap.

use crate::{Epilogue, Isa};

/// Rows of the register tile.
pub const MR: usize = 4;

/// B (`k x n`) packed into `ceil(n / nr)` panels, each `k x nr`, row-major, zero-padded.
#[derive(Clone, Debug)]
pub struct PackedB {
    /// Reduction length.
    pub k: usize,
    /// Output columns.
    pub n: usize,
    /// Panel width (columns per panel).
    pub nr: usize,
    /// `panels * k * nr` values.
    pub data: Vec<f32>,
}

impl PackedB {
    /// Panel width for an ISA's microkernel.
    pub fn nr_for(_isa: Isa) -> usize {
        8
    }

    /// Packs a B given by a function `b(k, n)` (so callers can pack transposed or
    /// strided sources without a temporary).
    pub fn pack_with(k: usize, n: usize, nr: usize, b: impl Fn(usize, usize) -> f32) -> PackedB {
        let panels = n.div_ceil(nr);
        let mut data = vec![0.0f32; panels * k * nr];
        for p in 0..panels {
            for kk in 0..k {
                for j in 0..nr {
                    let col = p * nr + j;
                    if col < n {
                        data[(p * k + kk) * nr + j] = b(kk, col);
                    }
                }
            }
        }
        PackedB { k, n, nr, data }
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
        &self.data[p * self.k * self.nr..(p + 1) * self.k * self.nr]
    }
}

/// Accumulates `acc[m][j] += sum_kk a_rows[m][kk] * panel[kk][j]` for `m < rows`.
///
/// `a_rows[m]` holds at least `kc` values; `panel` holds `kc * 8` values.
#[inline(always)]
pub fn ukernel_scalar_4x8(
    rows: usize,
    kc: usize,
    a_rows: [&[f32]; MR],
    panel: &[f32],
    acc: &mut [[f32; 8]; MR],
) {
    let panel = &panel[..kc * 8];
    if rows == MR {
        let (a0, a1, a2, a3) = (
            &a_rows[0][..kc],
            &a_rows[1][..kc],
            &a_rows[2][..kc],
            &a_rows[3][..kc],
        );
        for (kk, bw) in panel.chunks_exact(8).enumerate() {
            let (x0, x1, x2, x3) = (a0[kk], a1[kk], a2[kk], a3[kk]);
            for j in 0..8 {
                acc[0][j] += x0 * bw[j];
                acc[1][j] += x1 * bw[j];
                acc[2][j] += x2 * bw[j];
                acc[3][j] += x3 * bw[j];
            }
        }
    } else {
        for m in 0..rows {
            let a = &a_rows[m][..kc];
            for (kk, bw) in panel.chunks_exact(8).enumerate() {
                let x = a[kk];
                for j in 0..8 {
                    acc[m][j] += x * bw[j];
                }
            }
        }
    }
}

/// Stores a register tile through the epilogue: rows `m < rows` of the tile are output
/// pixels `p0 + m`, columns are output channels `ch0..ch0 + cols`.
#[inline(always)]
pub fn store_tile<const W: usize>(
    acc: &mut [[f32; W]; MR],
    rows: usize,
    cols: usize,
    p0: usize,
    ch0: usize,
    ep: &Epilogue,
    c: &mut [f32],
    ldc: usize,
) {
    for (m, row) in acc.iter_mut().enumerate().take(rows) {
        let r = &mut row[..cols];
        ep.apply_row(r, p0 + m, ch0);
        let at = (p0 + m) * ldc + ch0;
        c[at..at + cols].copy_from_slice(r);
    }
}

/// `C = epilogue(A * B)` for `m` rows. A row `i` starts at `a[i * lda]` (`k` values);
/// C row `i` at `c[i * ldc]` (`b.n` values); a residual, if any, is indexed like C with
/// its own stride.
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
    let k = b.k;
    assert!(lda >= k && ldc >= b.n);
    if m == 0 {
        return;
    }
    assert!(a.len() >= (m - 1) * lda + k, "gemm: A too short");
    assert!(c.len() >= (m - 1) * ldc + b.n, "gemm: C too short");
    let _ = isa; // Every ISA uses the portable microkernel until the SIMD ones land.
    assert_eq!(b.nr, 8);
    let zero: &[f32] = &[];
    for p in 0..b.panels() {
        let panel = b.panel(p);
        let ch0 = p * 8;
        let cols = (b.n - ch0).min(8);
        let mut i = 0;
        while i < m {
            let rows = (m - i).min(MR);
            let mut rows_a = [zero; MR];
            for (r, slot) in rows_a.iter_mut().enumerate().take(rows) {
                *slot = &a[(i + r) * lda..(i + r) * lda + k];
            }
            let mut acc = [[0.0f32; 8]; MR];
            ukernel_scalar_4x8(rows, k, rows_a, panel, &mut acc);
            store_tile(&mut acc, rows, cols, i, ch0, ep, c, ldc);
            i += rows;
        }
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::conv_ref::{max_rel_err, test_values};
    use crate::Activation;

    #[test]
    fn gemm_matches_reference_over_shapes() {
        let acts = [Activation::None, Activation::Relu, Activation::Hardswish];
        let mut case = 0u32;
        for &m in &[1usize, 3, 4, 5, 17, 64] {
            for &k in &[1usize, 3, 8, 13, 64, 100] {
                for &n in &[1usize, 7, 8, 9, 24, 33] {
                    case += 1;
                    let lda = k + (case as usize % 3);
                    let ldc = n + (case as usize % 2) * 5;
                    let a = test_values(m * lda, case, 1.0);
                    let b = test_values(k * n, case + 1000, 1.0);
                    let bias = test_values(n, case + 2000, 1.0);
                    let res = test_values(m * ldc, case + 3000, 1.0);
                    let act = acts[case as usize % 3];
                    let with_res = case % 2 == 0;
                    let ep = Epilogue {
                        bias: Some(&bias),
                        act,
                        residual: if with_res { Some((&res, ldc)) } else { None },
                    };
                    let mut want = vec![0.5f32; m * ldc];
                    gemm_f32_ref(m, k, n, &a, lda, &b, &ep, &mut want, ldc);
                    for isa in Isa::supported() {
                        let packed =
                            PackedB::pack_with(k, n, PackedB::nr_for(isa), |kk, j| b[kk * n + j]);
                        let mut got = vec![0.5f32; m * ldc];
                        gemm_f32(isa, m, &a, lda, &packed, &ep, &mut got, ldc);
                        let e = max_rel_err(&got, &want);
                        assert!(e < 1e-5, "m={m} k={k} n={n} isa={isa}: err {e}");
                    }
                }
            }
        }
    }

    #[test]
    fn from_out_in_is_transpose() {
        let w = test_values(6, 1, 1.0); // n=2, k=3
        let p = PackedB::from_out_in(&w, 2, 3, Isa::Scalar);
        assert_eq!(p.panel(0)[0], w[0]);
        assert_eq!(p.panel(0)[1], w[3]);
        assert_eq!(p.panel(0)[8], w[1]);
    }
}
