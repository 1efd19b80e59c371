//! f16 GEMM with a fused epilogue: pointwise (1x1) convolution and the linear head.
//!
//! `C[m, n] = f16(epilogue(sum_k A[m, k] * B[k, n]))` with A and C f16 row-major with
//! their own row strides, B packed once at plan time from f32 weights into f16 column
//! panels ([`PackedBF16`]), zero-padded to a whole panel.
//!
//! Paths ([`HalfPath`]) and register tiles (`MR` rows x `NR` columns):
//!
//! | path         | tile  | math                                                     |
//! |--------------|-------|----------------------------------------------------------|
//! | `Avx512Fp16` | 8x64  | `vfmadd231ph`, 16 zmm of half accumulators, A broadcast straight from the f16 row |
//! | `Avx512`     | 14x32 | the f32 AVX-512 microkernel, B rows widened by `vcvtph2ps` |
//! | `F16c`       | 6x16  | the f32 AVX2 microkernel, B rows widened by `vcvtph2ps`  |
//! | `Scalar`     | 4x8   | the portable f32 microkernel, `half` conversions         |
//! | `AmxBf16x3`  | 32x32 | AMX `tdpbf16ps` on bf16 hi/lo splits, f32 tiles ([`crate::gemm_f16_amx`]) |
//!
//! The f32-accumulating paths run the f32 GEMM's microkernels and driver
//! ([`crate::ukernel_f32`] with `f16` elements, the same L2 panel blocking): each tile
//! of `MR` A rows is widened once into an f32 buffer, then multiplied by every panel
//! of the block; the epilogue (f32 bias, f16 residual, activation) runs on the f32
//! accumulators and narrows at the single store.
//!
//! **Accumulation.** Half has an 11-bit significand: summing K products in half adds
//! a rounding error of up to half an ulp of the running sum per step, so the error
//! grows with K (a 3x3 conv over 512 channels has K = 4608). The native path
//! therefore accumulates in half for at most [`KC_F16`] steps, widens the chunk's
//! partial sums to f32 (`vcvtph2ps`) and adds them into an f32 tile; the epilogue runs
//! on that f32 tile and narrows once. The f32 paths accumulate in f32 throughout. The
//! measured errors that chose `KC_F16` are in the `f16_kc_sweep` test's output and
//! the crate's f16 report.

// Kernel signatures mirror the f32 kernels: raw slices, views, strides, a range.
#![allow(clippy::too_many_arguments)]
// The AVX-512 (Rust 1.89) and AVX512-FP16 (1.94) intrinsics are newer than the
// workspace's declared `rust-version` (1.80); this crate needs the toolchain it is
// built with (1.95), and the MSRV bump belongs to the workspace manifest.
#![allow(clippy::incompatible_msrv)]

use crate::epilogue_f16::{store_row, EpilogueF16};
use crate::gemm_f16_amx::AmxB;
use crate::gemm_f32::{run_tiles, Panels, TileOut};
use crate::isa_f16::HalfPath;
use crate::ukernel_f32::{Family, MAX_MR};
use half::f16;

/// Half-precision accumulation chunk of the native path: at most this many products
/// are summed in half before the partial sums are added into f32.
///
/// Chosen by measurement (`f16_kc_sweep`, 64x64 outputs, He-uniform weights, signed
/// and ReLU-like inputs; max-abs error over max |ref|):
///
/// | K    | KC=8   | KC=16  | KC=32  | KC=64  | KC=128 | KC=256 | all-half |
/// |------|--------|--------|--------|--------|--------|--------|----------|
/// | 58   | 7.5e-4 | 1.1e-3 | 1.5e-3 | 2.3e-3 | 2.3e-3 | 2.3e-3 | 2.3e-3   |
/// | 160  | 7.0e-4 | 8.4e-4 | 1.7e-3 | 2.3e-3 | 4.9e-3 | 6.0e-3 | 6.0e-3   |
/// | 464  | 6.0e-4 | 6.0e-4 | 8.9e-4 | 1.3e-3 | 2.1e-3 | 3.0e-3 | 5.9e-3   |
/// | 1024 | 6.6e-4 | 6.6e-4 | 9.9e-4 | 1.3e-3 | 2.0e-3 | 3.3e-3 | 8.9e-3   |
/// | 4608 | 7.6e-4 | 7.6e-4 | 1.1e-3 | 1.5e-3 | 2.0e-3 | 3.2e-3 | 2.0e-2   |
///
/// (The f32 paths measure 5e-4 to 6e-4: the final rounding to half.) The error is set
/// by the chunk, not by K, once chunked; at 16 it is within 1.5x of the f32 paths
/// for every K, at 32 and above it approaches or exceeds the 2e-3 budget at short K.
/// Each flush costs two `vcvtph2ps` and an f32 add per 32 lanes, ~1/8 of the chunk's
/// FMA work at 16.
pub const KC_F16: usize = 16;

/// Largest tile height of any path (the f32 tile buffer is sized for it).
pub(crate) const MR_MAX: usize = 8;
/// Largest panel width of any path.
pub(crate) const NR_MAX: usize = 64;

/// B (`k x n`) packed into `ceil(n / nr)` f16 panels, each `k x nr`, row-major,
/// zero-padded; `nr` depends on the path it was packed for. Panel 0 starts at
/// `data[offset]`, on a 64-byte boundary (a 32-wide half row is one cache line).
#[derive(Debug)]
pub struct PackedBF16 {
    /// Reduction length.
    pub k: usize,
    /// Output columns.
    pub n: usize,
    /// Panel width.
    pub nr: usize,
    /// The path this packing is laid out for.
    pub path: HalfPath,
    /// `offset` padding halves, then `panels * k * nr` packed halves (empty for
    /// `AmxBf16x3`, which packs into `amx`).
    pub data: Vec<f16>,
    /// Index of panel 0 in `data`.
    pub offset: usize,
    /// The bf16 hi/lo AMX packing, for `AmxBf16x3` only.
    pub amx: Option<AmxB>,
}

/// A zeroed buffer of `len` halves whose element `offset` is 64-byte aligned.
fn aligned_zeros(len: usize) -> (Vec<f16>, usize) {
    let mut data = vec![f16::ZERO; len + 31];
    let offset = data.as_ptr().align_offset(64).min(31);
    data.truncate(offset + len);
    (data, offset)
}

impl Clone for PackedBF16 {
    fn clone(&self) -> PackedBF16 {
        let len = self.data.len() - self.offset;
        let (mut data, offset) = aligned_zeros(len);
        data[offset..].copy_from_slice(&self.data[self.offset..]);
        PackedBF16 {
            data,
            offset,
            amx: self.amx.clone(),
            ..*self
        }
    }
}

/// The f32 microkernel family an f32-accumulating path runs on (`None` for the
/// native half path and the AMX path, which have their own kernels).
pub(crate) fn family_for(path: HalfPath) -> Option<Family> {
    match path {
        HalfPath::Scalar => Some(Family::Scalar),
        HalfPath::F16c => Some(Family::Avx2),
        HalfPath::Avx512 => Some(Family::Avx512),
        HalfPath::Avx512Fp16 | HalfPath::AmxBf16x3 => None,
    }
}

impl PackedBF16 {
    /// Panel width of a path's microkernel.
    pub fn nr_for(path: HalfPath) -> usize {
        match family_for(path) {
            Some(f) => f.nr(),
            None if path == HalfPath::AmxBf16x3 => 16,
            None => 64,
        }
    }

    /// Tile height of a path's microkernel.
    pub fn mr_for(path: HalfPath) -> usize {
        match family_for(path) {
            Some(f) => f.mr(),
            None if path == HalfPath::AmxBf16x3 => 32,
            None => MR_MAX,
        }
    }

    /// Packs a B given by `b(k, n)` (f32, rounded to nearest-even half).
    pub fn pack_with(
        k: usize,
        n: usize,
        path: HalfPath,
        b: impl Fn(usize, usize) -> f32,
    ) -> PackedBF16 {
        let nr = Self::nr_for(path);
        if path == HalfPath::AmxBf16x3 {
            return PackedBF16 {
                k,
                n,
                nr,
                path,
                data: Vec::new(),
                offset: 0,
                amx: Some(AmxB::pack_with(k, n, b)),
            };
        }
        let panels = n.div_ceil(nr);
        let (mut data, offset) = aligned_zeros(panels * k * nr);
        let packed = &mut data[offset..];
        for p in 0..panels {
            for kk in 0..k {
                for j in 0..nr.min(n - p * nr) {
                    packed[(p * k + kk) * nr + j] = f16::from_f32(b(kk, p * nr + j));
                }
            }
        }
        PackedBF16 {
            k,
            n,
            nr,
            path,
            data,
            offset,
            amx: None,
        }
    }

    /// Packs PyTorch-layout weights `w[n][k]` (a Linear's or 1x1 conv's `[out][in]`).
    pub fn from_out_in(w: &[f32], n: usize, k: usize, path: HalfPath) -> PackedBF16 {
        assert_eq!(w.len(), n * k);
        PackedBF16::pack_with(k, n, path, |kk, col| w[col * k + kk])
    }

    /// Number of column panels.
    pub fn panels(&self) -> usize {
        self.n.div_ceil(self.nr)
    }

    /// Panel `p` (`k * nr` halves).
    #[inline]
    pub fn panel(&self, p: usize) -> &[f16] {
        let len = self.k * self.nr;
        &self.data[self.offset + p * len..self.offset + (p + 1) * len]
    }

    /// The panels as the f32 tile driver sees them (checked to hold every panel).
    pub(crate) fn view(&self) -> Panels<'_, f16> {
        let data = &self.data[self.offset..];
        assert_eq!(
            data.len(),
            self.panels() * self.k * self.nr,
            "PackedBF16 length"
        );
        Panels {
            k: self.k,
            n: self.n,
            nr: self.nr,
            data,
        }
    }
}

/// Checks an f16 epilogue against a `rows x n` output and returns its raw form.
pub(crate) fn tile_out_f16(
    ep: &EpilogueF16,
    rows: usize,
    n: usize,
    c: *mut f16,
    ldc: usize,
) -> TileOut<f16> {
    ep.check(rows, n);
    let (res, res_stride) = match ep.residual {
        Some((r, rs)) => (r.as_ptr(), rs),
        None => (std::ptr::null(), 0),
    };
    TileOut {
        bias: ep.bias.map_or(std::ptr::null(), |b| b.as_ptr()),
        res,
        res_stride,
        act: ep.act,
        c,
        ldc,
        ilv: std::ptr::null(),
        ilv_stride: 0,
    }
}

type Tile = [[f32; NR_MAX]; MR_MAX];

macro_rules! by_rows {
    ($rows:expr, $f:ident ( $($arg:expr),* )) => {
        match $rows {
            1 => $f::<1>($($arg),*),
            2 => $f::<2>($($arg),*),
            3 => $f::<3>($($arg),*),
            4 => $f::<4>($($arg),*),
            5 => $f::<5>($($arg),*),
            6 => $f::<6>($($arg),*),
            7 => $f::<7>($($arg),*),
            8 => $f::<8>($($arg),*),
            _ => unreachable!("tile rows"),
        }
    };
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use super::Tile;
    use half::f16;
    use std::arch::x86_64::*;

    /// Widens the 32 half lanes of `v` and stores (or adds) them to `dst[..32]`.
    #[target_feature(enable = "avx512fp16,avx512f,avx512bw,avx512vl")]
    #[inline]
    unsafe fn flush_ph(v: __m512h, dst: *mut f32, add: bool) {
        let bits = _mm512_castph_si512(v);
        let mut lo = _mm512_cvtph_ps(_mm512_castsi512_si256(bits));
        let mut hi = _mm512_cvtph_ps(_mm512_extracti64x4_epi64::<1>(bits));
        // SAFETY: `dst..dst + 32` is inside a tile row (caller).
        unsafe {
            if add {
                lo = _mm512_add_ps(lo, _mm512_loadu_ps(dst));
                hi = _mm512_add_ps(hi, _mm512_loadu_ps(dst.add(16)));
            }
            _mm512_storeu_ps(dst, lo);
            _mm512_storeu_ps(dst.add(16), hi);
        }
    }

    /// Native AVX512-FP16 microkernel, 64 columns (2 zmm of 32 halves) x R rows of
    /// half accumulators, flushed into the f32 tile every `kc` steps.
    ///
    /// # Safety
    /// `a + r * lda` readable for `k` halves (`r < R`); `b` readable for `64 * k`;
    /// AVX512-FP16 available.
    #[target_feature(enable = "avx512fp16,avx512f,avx512bw,avx512vl")]
    pub unsafe fn ukr_fp16<const R: usize>(
        k: usize,
        kc: usize,
        a: *const f16,
        lda: usize,
        b: *const f16,
        acc: &mut Tile,
    ) {
        let mut k0 = 0;
        let mut add = false;
        while k0 < k {
            let kend = (k0 + kc).min(k);
            let mut c0 = [_mm512_setzero_ph(); R];
            let mut c1 = [_mm512_setzero_ph(); R];
            for kk in k0..kend {
                // SAFETY: row `kk` of the panel (64 halves) and A element `(r, kk)`
                // are readable (caller).
                unsafe {
                    let bp = b.add(kk * 64) as *const __m512i;
                    let b0 = _mm512_castsi512_ph(_mm512_loadu_si512(bp));
                    let b1 = _mm512_castsi512_ph(_mm512_loadu_si512(bp.add(1)));
                    for r in 0..R {
                        let bits = *(a.add(r * lda + kk) as *const i16);
                        let x = _mm512_castsi512_ph(_mm512_set1_epi16(bits));
                        c0[r] = _mm512_fmadd_ph(x, b0, c0[r]);
                        c1[r] = _mm512_fmadd_ph(x, b1, c1[r]);
                    }
                }
            }
            for r in 0..R {
                // SAFETY: `acc[r]` holds 64 f32.
                unsafe {
                    flush_ph(c0[r], acc[r].as_mut_ptr(), add);
                    flush_ph(c1[r], acc[r].as_mut_ptr().add(32), add);
                }
            }
            add = true;
            k0 = kend;
        }
        if k == 0 {
            for row in acc.iter_mut().take(R) {
                row.fill(0.0);
            }
        }
    }
}

/// Native path: computes `rows` rows of A (f16, row `r` at `a + r * lda`) times every
/// panel of `b` and stores them through the epilogue. Row `r` is output pixel `p0 + r`
/// of `c` (row stride `ldc`); panel columns are output channels `ch_base + ...` (the
/// group's first channel, for grouped conv).
///
/// # Safety
/// `rows <= MR_MAX`; A rows readable for `b.k` halves; `c` writable at
/// `(p0 + r) * ldc + ch_base .. + b.n` for `r < rows`; `ep` checked to cover those
/// pixels and channels; the CPU supports AVX512-FP16 and `b.path` is `Avx512Fp16`.
#[cfg(target_arch = "x86_64")]
pub(crate) unsafe fn row_block_fp16(
    rows: usize,
    a: *const f16,
    lda: usize,
    b: &PackedBF16,
    kc: usize,
    p0: usize,
    ch_base: usize,
    ep: &EpilogueF16,
    c: *mut f16,
    ldc: usize,
) {
    debug_assert_eq!(b.path, HalfPath::Avx512Fp16);
    let mut acc: Tile = [[0f32; NR_MAX]; MR_MAX];
    let k = b.k;
    for p in 0..b.panels() {
        let panel = b.panel(p).as_ptr();
        let ch0 = p * b.nr;
        let cols = (b.n - ch0).min(b.nr);
        // SAFETY: forwarded caller contract (A rows, 64-wide panels, CPU support).
        unsafe {
            use x86::ukr_fp16;
            by_rows!(rows, ukr_fp16(k, kc.max(1), a, lda, panel, &mut acc))
        }
        let ch = ch_base + ch0;
        for (r, row) in acc.iter().enumerate().take(rows) {
            let q = p0 + r;
            // SAFETY: the bias covers `ch + cols` channels and the residual pixel `q`
            // (checked by the caller); `c` row `q` is writable at `ch..ch + cols`.
            unsafe {
                store_row(
                    HalfPath::Avx512Fp16,
                    row.as_ptr(),
                    cols,
                    ep.bias.map(|bv| bv.as_ptr().add(ch)),
                    ep.residual.map(|(rv, rs)| rv.as_ptr().add(q * rs + ch)),
                    ep.act,
                    c.add(q * ldc + ch),
                );
            }
        }
    }
}

/// `C = f16(epilogue(A * B))` for `m` rows. A row `i` starts at `a[i * lda]` (`k`
/// halves); C row `i` at `c[i * ldc]` (`b.n` halves); the residual, if any, is indexed
/// like C with its own stride. `b` must have been packed for `path`.
///
/// The f32-compute paths widen each tile of `MR` A rows once into an `MR * k` f32
/// buffer that every panel of the block reuses: `scratch`, the caller's, at least
/// [`gemm_f16_scratch_len`] values (contents ignored), so the kernel allocates nothing.
pub fn gemm_f16(
    path: HalfPath,
    m: usize,
    a: &[f16],
    lda: usize,
    b: &PackedBF16,
    ep: &EpilogueF16,
    c: &mut [f16],
    ldc: usize,
    scratch: &mut [f32],
) {
    gemm_f16_kc(path, m, a, lda, b, ep, c, ldc, KC_F16, scratch)
}

/// The f32 scratch [`gemm_f16`] needs on `path` for a reduction of `k`: one widened
/// tile of A and [`WIDE_B_F32`] values of widened B panels (none on the native f16
/// path, which reads A in place); on the AMX path the tile kernel's split-A and
/// accumulator buffers.
pub fn gemm_f16_scratch_len(path: HalfPath, k: usize) -> usize {
    #[cfg(target_arch = "x86_64")]
    if path == HalfPath::AmxBf16x3 {
        return crate::gemm_f16_amx::AMX_SCRATCH_F32;
    }
    family_for(path).map_or(0, |f| f.mr() * k + WIDE_B_F32)
}

/// f32 values of widened B panels the f32-compute paths of [`gemm_f16`] keep (256
/// KB): a GEMM with more than one row tile widens its half panels once, in blocks of
/// this size, instead of two `vcvtph2ps` per K step in every tile (against 12 ymm FMAs
/// in the 6x16 AVX2 tile, that is what held the F16C path at 1.1-1.3x the f32 GEMM).
pub const WIDE_B_F32: usize = 64 * 1024;

/// [`gemm_f16`] with an explicit half-accumulation chunk for the native path (the
/// accuracy experiment that picked [`KC_F16`]; other paths ignore `kc`).
#[doc(hidden)]
pub fn gemm_f16_kc(
    path: HalfPath,
    m: usize,
    a: &[f16],
    lda: usize,
    b: &PackedBF16,
    ep: &EpilogueF16,
    c: &mut [f16],
    ldc: usize,
    kc: usize,
    scratch: &mut [f32],
) {
    gemm_f16_driver(path, m, a, lda, b, ep, None, c, ldc, kc, scratch)
}

/// Whether [`gemm_f16_interleave`] runs on `path`: the f32-compute paths, whose
/// microkernels have the interleaving epilogue (not the native half or AMX tiles).
pub fn gemm_f16_interleaves(path: HalfPath) -> bool {
    family_for(path).is_some()
}

/// [`gemm_f16`] with the result interleaved with `x` (`m` rows of `b.n` halves at row
/// stride `x_stride`): C row `i` gets `2 * b.n` halves, `x[i][j]` at column `2j` and
/// the product's column `j` (after the epilogue) at `2j + 1`, which is
/// `channel_shuffle(cat(x, C), 2)` without the unshuffled C ever being stored;
/// `x`'s values are copied exactly. Only on paths where [`gemm_f16_interleaves`].
pub fn gemm_f16_interleave(
    path: HalfPath,
    m: usize,
    a: &[f16],
    lda: usize,
    b: &PackedBF16,
    ep: &EpilogueF16,
    x: &[f16],
    x_stride: usize,
    c: &mut [f16],
    ldc: usize,
    scratch: &mut [f32],
) {
    gemm_f16_driver(
        path,
        m,
        a,
        lda,
        b,
        ep,
        Some((x, x_stride)),
        c,
        ldc,
        KC_F16,
        scratch,
    )
}

/// The driver behind [`gemm_f16_kc`] and [`gemm_f16_interleave`] (C rows of `2 *
/// b.n` halves with `ilv`, which only the f32-compute paths take).
fn gemm_f16_driver(
    path: HalfPath,
    m: usize,
    a: &[f16],
    lda: usize,
    b: &PackedBF16,
    ep: &EpilogueF16,
    ilv: Option<(&[f16], usize)>,
    c: &mut [f16],
    ldc: usize,
    kc: usize,
    scratch: &mut [f32],
) {
    let (k, n) = (b.k, b.n);
    let cn = if ilv.is_some() { 2 * n } else { n };
    assert!(lda >= k && ldc >= cn, "gemm_f16: stride too small");
    assert_eq!(b.path, path, "gemm_f16: B packed for another path");
    path.assert_supported();
    if m == 0 || n == 0 {
        return;
    }
    assert!(a.len() >= (m - 1) * lda + k, "gemm_f16: A too short");
    assert!(c.len() >= (m - 1) * ldc + cn, "gemm_f16: C too short");
    let mut out = tile_out_f16(ep, m, n, c.as_mut_ptr(), ldc);
    if let Some((x, xs)) = ilv {
        assert!(
            gemm_f16_interleaves(path),
            "gemm_f16_interleave: path {path} has no interleaving epilogue"
        );
        assert!(
            xs >= n && x.len() >= (m - 1) * xs + n,
            "gemm_f16: interleaved input too short"
        );
        out.ilv = x.as_ptr();
        out.ilv_stride = xs;
    }
    #[cfg(target_arch = "x86_64")]
    if path == HalfPath::AmxBf16x3 {
        let bx = b.amx.as_ref().expect("AmxBf16x3 packing");
        let rows = |q: usize, put: &mut dyn FnMut(usize, Option<&[f16]>)| {
            put(0, Some(&a[q * lda..q * lda + k]))
        };
        // SAFETY: the path is supported (AMX-BF16 usable, AVX-512 + BF16); rows
        // `q < m` of A hold `k` halves (length checked); C and the epilogue were
        // checked for `m` rows of `n` channels at stride `ldc`.
        unsafe {
            crate::gemm_f16_amx::gemm_amx(m, bx, &rows, 0, 0, 0..bx.n, ep, out.c, ldc, scratch)
        };
        return;
    }
    let Some(family) = family_for(path) else {
        #[cfg(target_arch = "x86_64")]
        for i in (0..m).step_by(MR_MAX) {
            let rows = (m - i).min(MR_MAX);
            // SAFETY: rows `i..i + rows` of A hold `k` halves each, C and the
            // epilogue were checked for `m` rows of `n` channels; path supported and
            // matching the packing.
            unsafe {
                row_block_fp16(
                    rows,
                    a.as_ptr().add(i * lda),
                    lda,
                    b,
                    kc,
                    i,
                    0,
                    ep,
                    out.c,
                    ldc,
                )
            };
        }
        return;
    };
    let mr = family.mr();
    assert!(scratch.len() >= mr * k, "gemm_f16 scratch too short");
    let (abuf, wbuf) = scratch.split_at_mut(mr * k);
    let mut ptrs = [std::ptr::null::<f32>(); MAX_MR];
    let mut fill = |i0: usize, rows: usize, ptrs: &mut [*const f32]| {
        if lda == k {
            // Contiguous rows: one conversion for the whole tile.
            let src = &a[i0 * k..(i0 + rows) * k];
            crate::convert_f16::f16_to_f32(path, src, &mut abuf[..rows * k]);
        } else {
            for r in 0..rows {
                let src = &a[(i0 + r) * lda..(i0 + r) * lda + k];
                crate::convert_f16::f16_to_f32(path, src, &mut abuf[r * k..(r + 1) * k]);
            }
        }
        let base = abuf.as_ptr();
        for (r, p) in ptrs.iter_mut().enumerate().take(rows) {
            *p = base.wrapping_add(r * k);
        }
    };
    let view = b.view();
    let (nr, panels) = (b.nr, b.panels());
    let per_block = wbuf.len().min(WIDE_B_F32) / (k * nr).max(1);
    if m <= mr || per_block == 0 {
        // One row tile (or no room): each B row is read once, widened as it is loaded.
        // SAFETY: `family` runs on this CPU (the path was asserted supported) and
        // matches the packing's panel width; `fill` points row `r` at `k` widened
        // values of `abuf`, rewritten only by the next `fill`, after the tiles that
        // read them; `tile_out_f16` checked bias and residual, and the interleaved
        // input was checked above; `c` is a unique borrow of `m` rows of `n` (`2n`
        // interleaved) at stride `ldc`.
        unsafe {
            run_tiles(
                family,
                m,
                &view,
                1,
                k,
                &out,
                &mut ptrs,
                0..panels,
                family.mr(),
                None,
                &mut fill,
            )
        };
        return;
    }
    // Blocks of panels widened once into `wbuf` (exact: every half is an f32), then
    // the same tiles over them: the same products in the same order, bit for bit.
    let mut p0 = 0;
    while p0 < panels {
        let p1 = (p0 + per_block).min(panels);
        let src = &view.data[p0 * k * nr..p1 * k * nr];
        let wide = &mut wbuf[..src.len()];
        crate::convert_f16::f16_to_f32(path, src, wide);
        let block = Panels {
            k,
            n: n - p0 * nr,
            nr,
            data: &*wide,
        };
        // SAFETY: as above, with the block's panels `0..p1 - p0` (f32, `k * nr` each)
        // writing C columns `p0 * nr..` through the shifted output.
        unsafe {
            run_tiles(
                family,
                m,
                &block,
                1,
                k,
                &out.shifted(p0 * nr),
                &mut ptrs,
                0..p1 - p0,
                family.mr(),
                None,
                &mut fill,
            )
        };
        p0 = p1;
    }
}

/// Scalar reference of [`gemm_f16_interleave`]: [`gemm_f16_ref`]'s row `i`
/// interleaved with `x`'s (`x[i * x_stride + j]` to `c[i * ldc + 2j]`, the product's
/// column `j` to `c[i * ldc + 2j + 1]`).
pub fn gemm_f16_interleave_ref(
    m: usize,
    k: usize,
    n: usize,
    a: &[f16],
    lda: usize,
    b: &[f32],
    ep: &EpilogueF16,
    x: &[f16],
    x_stride: usize,
    c: &mut [f16],
    ldc: usize,
) {
    let mut row = vec![f16::ZERO; n];
    for i in 0..m {
        let ep_i = EpilogueF16 {
            residual: ep.residual.map(|(r, rs)| (&r[i * rs..], rs)),
            ..*ep
        };
        gemm_f16_ref(1, k, n, &a[i * lda..], lda, b, &ep_i, &mut row, n);
        for j in 0..n {
            c[i * ldc + 2 * j] = x[i * x_stride + j];
            c[i * ldc + 2 * j + 1] = row[j];
        }
    }
}

/// Scalar reference: `C = f16(epilogue(A * B))` with B row-major `k x n` f32
/// (`b[kk * n + j]`). Like [`PackedBF16`] it rounds B to half first (so it measures
/// the kernels' arithmetic, not the storage format), then widens everything, sums in
/// f64, applies the epilogue in f32 and rounds once.
pub fn gemm_f16_ref(
    m: usize,
    k: usize,
    n: usize,
    a: &[f16],
    lda: usize,
    b: &[f32],
    ep: &EpilogueF16,
    c: &mut [f16],
    ldc: usize,
) {
    let bh: Vec<f64> = b[..k * n]
        .iter()
        .map(|&v| f16::from_f32(v).to_f64())
        .collect();
    let mut row = vec![0.0f32; n];
    for i in 0..m {
        for (j, r) in row.iter_mut().enumerate() {
            let mut s = 0.0f64;
            for kk in 0..k {
                s += a[i * lda + kk].to_f64() * bh[kk * n + j];
            }
            *r = s as f32;
        }
        ep.apply_row_scalar(&mut row, i, 0, &mut c[i * ldc..i * ldc + n]);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::conv_ref::test_values;
    use crate::epilogue_f16::testing::{rel_err_f16, to_f16};
    use crate::Activation;
    use std::ops::Range;

    /// Scratch of the size the kernel asks for, filled with junk it must overwrite.
    fn scratch(path: HalfPath, k: usize) -> Vec<f32> {
        vec![f32::NAN; gemm_f16_scratch_len(path, k)]
    }

    /// Scratch too short for the reduction is refused, not overrun (the widened-B
    /// part of [`gemm_f16_scratch_len`] is optional: without it B is widened per tile).
    #[test]
    fn short_scratch_is_refused() {
        for path in HalfPath::supported() {
            let optional = if family_for(path).is_some() {
                WIDE_B_F32
            } else {
                0
            };
            let need = gemm_f16_scratch_len(path, 9) - optional;
            if need == 0 {
                continue;
            }
            let packed = PackedBF16::pack_with(9, 5, path, |kk, j| (kk + j) as f32);
            let (a, mut c) = (vec![f16::ONE; 4 * 9], vec![f16::ZERO; 4 * 5]);
            let r = std::panic::catch_unwind(move || {
                let ep = EpilogueF16::none();
                let short = &mut vec![0.0; need - 1];
                gemm_f16(path, 4, &a, 9, &packed, &ep, &mut c, 5, short)
            });
            assert!(r.is_err(), "{path}");
        }
    }

    /// B widened once per block of panels (full scratch, several blocks) gives the
    /// results of B widened per tile (scratch without the widening buffer) bit for bit,
    /// on every f32-compute path: row tails, column tails, residual and activations.
    #[test]
    fn widened_b_blocks_match_per_tile_widening() {
        for path in HalfPath::supported() {
            let Some(family) = family_for(path) else {
                continue;
            };
            for (case, &(m, k, n)) in [
                (2 * family.mr() + 1, 300usize, 250usize),
                (9, 17, 70),
                (40, 64, 33),
            ]
            .iter()
            .enumerate()
            {
                let seed = 40 + case as u32;
                let w = he(n * k, k, seed);
                let packed = PackedBF16::from_out_in(&w, n, k, path);
                let a: Vec<f16> = test_values(m * k, seed + 1, 1.0)
                    .iter()
                    .map(|&v| f16::from_f32(v))
                    .collect();
                let bias = test_values(n, seed + 2, 0.5);
                let res: Vec<f16> = test_values(m * n, seed + 3, 1.0)
                    .iter()
                    .map(|&v| f16::from_f32(v))
                    .collect();
                let ep = EpilogueF16 {
                    bias: Some(&bias),
                    act: ACTS[case % 4],
                    residual: Some((&res, n)),
                };
                let mut per_tile = vec![f16::ZERO; m * n];
                let mut small = vec![0.0; family.mr() * k];
                gemm_f16(path, m, &a, k, &packed, &ep, &mut per_tile, n, &mut small);
                let mut blocked = vec![f16::ZERO; m * n];
                let mut full = scratch(path, k);
                gemm_f16(path, m, &a, k, &packed, &ep, &mut blocked, n, &mut full);
                assert!(
                    blocked
                        .iter()
                        .zip(&per_tile)
                        .all(|(x, y)| x.to_bits() == y.to_bits()),
                    "{path} m{m} k{k} n{n}"
                );
            }
        }
    }

    /// One interleaved f16 GEMM case on every path that interleaves, with B widened
    /// per block (full scratch) and per tile (A's tile only): against
    /// [`gemm_f16_interleave_ref`]; `x` copied bit for bit and C's gap columns
    /// untouched; equal bit for bit to [`gemm_f16`] followed by `interleave2`, and to
    /// row splits (threads' pixel ranges).
    fn check_interleave(m: usize, k: usize, n: usize, case: u32) {
        use crate::channels::interleave2;
        use crate::Nhwc;
        let lda = k + (case as usize % 3);
        let ldc = 2 * n + (case as usize % 2) * 3;
        // `x` as a channel slice of a wider tensor (ShuffleNet's split) or dense.
        let xs = if case.is_multiple_of(2) { 2 * n } else { n + 1 };
        let rs = n + (case as usize % 4);
        let a = to_f16(&test_values(m * lda, case, 1.0));
        let b = he(k * n, k, case + 1000);
        let bias = test_values(n, case + 2000, 0.5);
        let res = to_f16(&test_values(m * rs, case + 3000, 1.0));
        let x = to_f16(&test_values(m * xs, case + 4000, 3.0));
        let ep = EpilogueF16 {
            bias: (!case.is_multiple_of(3)).then_some(&bias[..]),
            act: ACTS[case as usize % 4],
            residual: case.is_multiple_of(5).then_some((&res[..], rs)),
        };
        let fill = f16::from_f32(0.5);
        let mut want = vec![fill; m * ldc];
        gemm_f16_interleave_ref(m, k, n, &a, lda, &b, &ep, &x, xs, &mut want, ldc);
        let what = format!("m={m} k={k} n={n} lda={lda} ldc={ldc} xs={xs} case {case}");
        let bits = |v: &[f16]| v.iter().map(|h| h.to_bits()).collect::<Vec<_>>();
        for path in HalfPath::supported() {
            let Some(family) = family_for(path) else {
                continue;
            };
            let packed = PackedBF16::pack_with(k, n, path, |kk, j| b[kk * n + j]);
            let run = |rows: Range<usize>, c: &mut [f16], scr: &mut [f32]| {
                let r0 = rows.start;
                let ep = EpilogueF16 {
                    residual: ep.residual.map(|(r, rs)| (&r[r0 * rs..], rs)),
                    ..ep
                };
                gemm_f16_interleave(
                    path,
                    rows.len(),
                    &a[r0 * lda..],
                    lda,
                    &packed,
                    &ep,
                    &x[r0 * xs..],
                    xs,
                    &mut c[r0 * ldc..],
                    ldc,
                    scr,
                )
            };
            let mut got = vec![fill; m * ldc];
            run(0..m, &mut got, &mut scratch(path, k));
            let e = rel_err_f16(&got, &want);
            assert!(e <= bound(path, k), "{what} {path}: err {e}");
            for i in 0..m {
                for j in 0..n {
                    let (g, w) = (got[i * ldc + 2 * j], x[i * xs + j]);
                    assert_eq!(g.to_bits(), w.to_bits(), "{what} {path}: x copy");
                }
                let gap = &got[i * ldc + 2 * n..(i + 1) * ldc];
                assert!(gap.iter().all(|&g| g == fill), "{what} {path}: gap");
            }
            // Per-tile widening (no room for widened B) gives the same bits.
            let mut per_tile = vec![fill; m * ldc];
            run(0..m, &mut per_tile, &mut vec![0.0; family.mr() * k]);
            assert_eq!(bits(&per_tile), bits(&got), "{what} {path}: per-tile B");
            // The unfused pair: the plain GEMM into a dense tensor, then interleave2.
            let mut plain = vec![f16::ZERO; m * n];
            gemm_f16(
                path,
                m,
                &a,
                lda,
                &packed,
                &ep,
                &mut plain,
                n,
                &mut scratch(path, k),
            );
            let mut two = vec![fill; m * ldc];
            let (v, ov) = (Nhwc::dense(1, 1, 1, n), Nhwc::dense(1, 1, 1, 2 * n));
            for i in 0..m {
                let o = &mut two[i * ldc..i * ldc + 2 * n];
                interleave2(&x[i * xs..i * xs + n], v, &plain[i * n..][..n], v, o, ov);
            }
            assert_eq!(
                bits(&got),
                bits(&two),
                "{what} {path}: fused != gemm + interleave2"
            );
            // Row splits at a tile edge and at odd places.
            let mut split = vec![fill; m * ldc];
            let cuts = [0, m / 3, (m / 3 + 7).min(m), m];
            for w in cuts.windows(2).filter(|w| w[0] < w[1]) {
                run(w[0]..w[1], &mut split, &mut scratch(path, k));
            }
            assert_eq!(bits(&split), bits(&got), "{what} {path}: row split");
        }
    }

    /// The interleaving f16 epilogue at every tile edge: rows around MR (4, 6, 14),
    /// columns around NR and half of it (8, 16, 32) and ShuffleNetV2's branch widths
    /// (24, 58, 116, 232), odd widths (odd half tails), short and odd K: the f32
    /// interleave test's sweep.
    #[test]
    fn f16_gemm_interleave_matches_reference() {
        for (m, k, n, case) in crate::gemm_f32::tests::interleave_cases() {
            check_interleave(m, k, n, case);
        }
    }

    /// A path without the interleaving epilogue refuses the call instead of writing
    /// an unshuffled result.
    #[test]
    fn f16_interleave_refused_where_unsupported() {
        for path in HalfPath::supported()
            .into_iter()
            .filter(|&p| !gemm_f16_interleaves(p))
        {
            let packed = PackedBF16::pack_with(4, 3, path, |kk, j| (kk + j) as f32);
            let r = std::panic::catch_unwind(move || {
                let (a, x) = (vec![f16::ONE; 2 * 4], vec![f16::ONE; 2 * 3]);
                let mut c = vec![f16::ZERO; 2 * 6];
                let ep = EpilogueF16::none();
                let mut scr = scratch(path, 4);
                gemm_f16_interleave(path, 2, &a, 4, &packed, &ep, &x, 3, &mut c, 6, &mut scr)
            });
            assert!(r.is_err(), "{path}");
        }
    }

    const ACTS: [Activation; 4] = Activation::ALL;

    /// He-uniform weights for fan-in `k` (std sqrt(2 / k)).
    fn he(len: usize, k: usize, seed: u32) -> Vec<f32> {
        test_values(len, seed, (6.0 / k as f32).sqrt())
    }

    /// The accuracy bound (max-abs error over max |ref|): 2e-3 everywhere except the
    /// native path at K < 64, where a single half-accumulated chunk against a result
    /// that cancelled to a few small outputs measured up to 2.3e-3 (whatever the chunk
    /// length: 8 products already do it), so it gets 3e-3.
    pub(crate) fn bound(path: HalfPath, k: usize) -> f32 {
        if path == HalfPath::Avx512Fp16 && k < 64 {
            3e-3
        } else {
            2e-3
        }
    }

    /// Runs one case on every supported path; returns the worst error per path.
    fn run_case(m: usize, k: usize, n: usize, case: u32, relu_input: bool) -> Vec<(HalfPath, f32)> {
        let lda = k + (case as usize % 3);
        let ldc = n + (case as usize % 2) * 5;
        let mut a32 = test_values(m * lda, case, 1.0);
        if relu_input {
            a32.iter_mut().for_each(|v| *v = v.abs());
        }
        let a = to_f16(&a32);
        let b = he(k * n, k, case + 1000);
        let bias = test_values(n, case + 2000, 0.5);
        let res = to_f16(&test_values(m * ldc, case + 3000, 1.0));
        let ep = EpilogueF16 {
            bias: if !case.is_multiple_of(3) {
                Some(&bias)
            } else {
                None
            },
            act: ACTS[case as usize % 4],
            residual: if case.is_multiple_of(2) {
                Some((&res, ldc))
            } else {
                None
            },
        };
        let fill = f16::from_f32(0.5);
        let mut want = vec![fill; m * ldc];
        gemm_f16_ref(m, k, n, &a, lda, &b, &ep, &mut want, ldc);
        let mut errs = Vec::new();
        for path in HalfPath::supported() {
            let packed = PackedBF16::pack_with(k, n, path, |kk, j| b[kk * n + j]);
            let mut got = vec![fill; m * ldc];
            gemm_f16(
                path,
                m,
                &a,
                lda,
                &packed,
                &ep,
                &mut got,
                ldc,
                &mut scratch(path, k),
            );
            let e = rel_err_f16(&got, &want);
            assert!(
                e <= bound(path, k),
                "m={m} k={k} n={n} case {case} path {path}: err {e}"
            );
            errs.push((path, e));
        }
        errs
    }

    #[test]
    fn f16_gemm_matches_reference_over_shapes() {
        // Rows around every tile height (4, 6, 8, 14, 16, 32), columns and K around
        // every panel width (8, 16, 32, 64).
        let ms = [1usize, 2, 3, 5, 6, 7, 8, 13, 14, 15, 16, 17, 29, 33, 100];
        let dims = [1usize, 2, 3, 7, 8, 15, 16, 17, 31, 32, 33, 64, 100];
        let mut case = 0;
        let mut worst: Vec<(HalfPath, f32, (usize, usize, usize))> = Vec::new();
        for &m in &ms {
            for &k in &dims {
                for &n in &dims {
                    case += 1;
                    for (p, e) in run_case(m, k, n, case, case % 5 == 0) {
                        match worst.iter_mut().find(|w| w.0 == p) {
                            Some(w) if w.1 < e => *w = (p, e, (m, k, n)),
                            Some(_) => {}
                            None => worst.push((p, e, (m, k, n))),
                        }
                    }
                }
            }
        }
        for (p, e, mkn) in worst {
            println!("f16 gemm shape sweep worst: path {p:<10} {e:.2e} at (m, k, n) = {mkn:?}");
        }
    }

    #[test]
    fn f16_gemm_long_k_and_wide_n() {
        let mut worst: Vec<(HalfPath, usize, f32)> = Vec::new();
        let mut case = 10_000;
        for &k in &[464usize, 1000, 1024, 4608] {
            for &(m, n) in &[
                (1usize, 1000usize),
                (7, 17),
                (33, 100),
                (100, 64),
                (9, 1000),
            ] {
                for relu in [false, true] {
                    case += 1;
                    for (p, e) in run_case(m, k, n, case, relu) {
                        match worst.iter_mut().find(|w| w.0 == p && w.1 == k) {
                            Some(w) => w.2 = w.2.max(e),
                            None => worst.push((p, k, e)),
                        }
                    }
                }
            }
        }
        for (p, k, e) in worst {
            println!("f16 gemm worst error: path {p:<10} K={k:<5} {e:.2e}");
        }
    }

    #[test]
    fn f16_gemm_row_split_matches_whole() {
        // The engine splits rows across threads by offsetting A, C and the residual.
        let (m, k, n) = (37, 70, 45);
        let a = to_f16(&test_values(m * k, 1, 1.0));
        let b = he(k * n, k, 2);
        let res = to_f16(&test_values(m * n, 3, 1.0));
        for path in HalfPath::supported() {
            let packed = PackedBF16::pack_with(k, n, path, |kk, j| b[kk * n + j]);
            let ep = EpilogueF16 {
                bias: None,
                act: Activation::Relu,
                residual: Some((&res, n)),
            };
            let mut whole = vec![f16::ZERO; m * n];
            let scr = &mut scratch(path, k);
            gemm_f16(path, m, &a, k, &packed, &ep, &mut whole, n, scr);
            let mut split = vec![f16::ZERO; m * n];
            let mid = 13;
            let (lo, hi) = split.split_at_mut(mid * n);
            gemm_f16(path, mid, &a, k, &packed, &ep, lo, n, scr);
            let ep_hi = EpilogueF16 {
                residual: Some((&res[mid * n..], n)),
                ..ep
            };
            gemm_f16(path, m - mid, &a[mid * k..], k, &packed, &ep_hi, hi, n, scr);
            assert_eq!(whole, split, "{path}");
        }
    }

    /// The experiment behind [`KC_F16`]: error of the native path per chunk length.
    #[test]
    fn f16_kc_sweep() {
        if !HalfPath::Avx512Fp16.is_supported() {
            return;
        }
        let path = HalfPath::Avx512Fp16;
        for &k in &[58usize, 160, 464, 1024, 4608] {
            let (m, n) = (64, 64);
            let mut line = format!("f16 kc sweep K={k:<5}");
            for relu in [false, true] {
                let mut a32 = test_values(m * k, k as u32, 1.0);
                if relu {
                    a32.iter_mut().for_each(|v| *v = v.abs());
                }
                let a = to_f16(&a32);
                let b = he(k * n, k, 7);
                let ep = EpilogueF16::none();
                let mut want = vec![f16::ZERO; m * n];
                gemm_f16_ref(m, k, n, &a, k, &b, &ep, &mut want, n);
                let packed = PackedBF16::pack_with(k, n, path, |kk, j| b[kk * n + j]);
                line += if relu {
                    " | relu-input:"
                } else {
                    " | signed-input:"
                };
                for kc in [8usize, 16, 32, 64, 128, 256, 4608] {
                    let mut got = vec![f16::ZERO; m * n];
                    let scr = &mut scratch(path, k);
                    gemm_f16_kc(path, m, &a, k, &packed, &ep, &mut got, n, kc, scr);
                    line += &format!(" kc{kc}={:.1e}", rel_err_f16(&got, &want));
                }
            }
            println!("{line}");
        }
    }

    #[test]
    fn f16_from_out_in_is_transpose() {
        let w = test_values(6, 1, 1.0); // n=2, k=3
                                        // The AMX packing has its own layout and test (`gemm_f16_amx`).
        for path in HalfPath::ALL
            .into_iter()
            .filter(|&p| p != HalfPath::AmxBf16x3)
        {
            let p = PackedBF16::from_out_in(&w, 2, 3, path);
            let nr = PackedBF16::nr_for(path);
            assert_eq!(p.nr, nr);
            assert_eq!(p.data.len(), p.offset + 3 * nr);
            assert_eq!(
                p.panel(0).as_ptr() as usize % 64,
                0,
                "{path}: panels aligned"
            );
            assert_eq!(p.panel(0)[0], f16::from_f32(w[0]));
            assert_eq!(p.panel(0)[1], f16::from_f32(w[3]));
            assert_eq!(p.panel(0)[2], f16::ZERO, "padding columns are zero");
            assert_eq!(p.panel(0)[nr], f16::from_f32(w[1]));
            let q = p.clone();
            assert_eq!(
                q.panel(0).as_ptr() as usize % 64,
                0,
                "{path}: clone realigned"
            );
            assert_eq!(q.panel(0), p.panel(0));
        }
    }
}
