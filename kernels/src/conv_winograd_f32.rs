//! Winograd convolution for 3x3, stride 1, padding 1, dense (groups 1) layers.
//!
//! `F(m x m, 3 x 3)` computes an `m x m` output tile from an `a x a` input tile
//! (`a = m + 2`) with `a * a` element-wise products per (input, output) channel pair
//! instead of `9 * m * m` multiply-adds: 2.25x fewer for `F(2x2)`, 4x for `F(4x4)`.
//! With many channels the element-wise products become `a * a` independent GEMMs
//! `(tiles x ic) * (ic x oc)`, one per transform point, which is where the time goes:
//!
//! 1. **Input transform.** A block of tiles is gathered from the NHWC input (taps in the
//!    zero padding or past the image read as zero) and transformed, `V = Bt d B`, into
//!    `V[point][tile][ic]` (channels contiguous, SIMD over channels).
//! 2. **Tile GEMMs.** For each point, `M[point] = V[point] * U[point]` with register-tiled
//!    microkernels (`MR` tiles x `NR` output channels per tile of accumulators); `U` (the
//!    transformed weights, `G g Gt`, computed in f64 at plan time) is packed per point in
//!    column panels of `NR`, so each microkernel call streams one contiguous panel.
//! 3. **Output transform** `Y = At M A`, then bias, residual and activation on the
//!    values in registers, and the only store to the output.
//!
//! Tiles are processed in blocks: as many as possible per pass over `U` when `U` is
//! large (wide layers), otherwise few enough that `V` and `M` stay in L2.
//!
//! Accuracy: `F(4x4)` with the usual points (0, +-1, +-2, inf) amplifies rounding in
//! the tile GEMMs (the output transform cancels large transformed values), so the GEMMs
//! sum in blocks of `KC` (32) channels; with He-scaled weights the error is then about
//! 5e-6 of the output's range at 64-512 channels (tests check 1e-5 against an f64
//! reference, 2e-5 against `conv2d_ref`). `F(2x2)` stays near 3e-7.
//!
//! **f16.** [`conv2d_winograd_f16`] runs the same three stages on f16 tensors (f16
//! input, residual and output; every transform and the tile GEMMs in f32, in the same
//! f32 scratch): the input transform widens its lanes as it loads them (`vcvtph2ps`),
//! the output transform narrows once at the store. Its transformed weights `U` are
//! stored in half ([`WinogradWeights::from_oihw_variant_f16`]), widened as the tile
//! GEMMs load each panel row, which halves their memory (`U` is 16/9 of the raw
//! weights' count for `F(2x2)`, 4x for `F(4x4)`); rounding `U` to half costs accuracy
//! that the output transform amplifies, measured in `conv_winograd_f16_accuracy`.
//!
//! Rows: a call computes any range of output rows (flattened over `n * oh`); tiles
//! start at the range's first row, so any split is correct. Splitting on multiples of
//! [`WINOGRAD_TILE`] within an image avoids partial tiles (wasted work only).

use crate::epilogue_f16::EpilogueF16;
use crate::isa_f16::HalfPath;
use crate::simd::{act, ld, lde, st, ste, Portable, Vf};
#[cfg(target_arch = "x86_64")]
use crate::simd::{V256, V512};
use crate::ukernel_f32::TileElem;
use crate::{Activation, ConvGeom, Epilogue, Isa, Nhwc};
use half::f16;
use std::ops::Range;

/// Output tile height of the default variant (`F(4x4, 3x3)`): the engine should split
/// row ranges on multiples of it (any split is correct, others only waste work).
pub const WINOGRAD_TILE: usize = 4;

/// Reduction chunk of the tile GEMMs: partial sums of `KC` channels start from zero
/// and are then added up, for accuracy (see `gemm_points`).
const KC: usize = 32;

/// Values after each point's plane of V and M, so the 16 or 36 planes a transform
/// touches together do not sit a multiple of 4 KiB apart (all in one L1 set).
const PLANE_PAD: usize = 16;

/// The most tiles one block holds (tile coordinates live on the stack).
const MAX_BLOCK_TILES: usize = 128;

/// Which Winograd transform a [`WinogradWeights`] uses.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Variant {
    /// `F(2x2, 3x3)`: 4x4 input tiles, 16 tile GEMMs, 2.25x fewer multiplies.
    F2x2,
    /// `F(4x4, 3x3)`: 6x6 input tiles, 36 tile GEMMs, 4x fewer multiplies.
    F4x4,
}

impl Variant {
    /// Input tile side `a`.
    pub fn alpha(self) -> usize {
        match self {
            Variant::F2x2 => 4,
            Variant::F4x4 => 6,
        }
    }

    /// Output tile side `m`.
    pub fn out_tile(self) -> usize {
        self.alpha() - 2
    }

    /// Transform points (`a * a`): one GEMM each.
    pub fn points(self) -> usize {
        self.alpha() * self.alpha()
    }
}

/// Whether the Winograd kernel can run a convolution: 3x3, stride 1, padding 1,
/// dilation 1, groups 1.
pub fn winograd_applicable(geom: &ConvGeom, groups: usize) -> bool {
    *geom == ConvGeom::square(3, 1, 1) && groups == 1
}

/// Whether plans run a 3x3 stride-1 conv on a batch of `batch` images of `h x w`
/// output pixels by Winograd rather than the implicit GEMM.
///
/// Winograd streams its transformed weights (36 x ic x oc values for F(4x4), 16 x ic x
/// oc for F(2x2): 9.4 MB at ResNet18's 256 channels, 16.8 MB at 512) once per call and
/// saves 2.25-4x of the multiplies. Where FMAs are cheap that traffic decides: on the
/// Sapphire Rapids Xeon (two 512-bit FMA units a core) ResNet18's 16x16 and 8x8 layers
/// at batch 1 ran slower on Winograd than as implicit GEMMs (layer3 1.17 against 0.98
/// ms, layer4 2.1 against 1.35 ms; BENCHMARKS.md), hence ~1024 pixels a call (the
/// whole batch's) there. On AMD (Zen 4: 512-bit FMAs run as two 256-bit halves, half
/// that FMA rate) the multiplies decide: ResNet18's 16x16 and 8x8 layers at batch 1 on
/// Winograd took the whole network from 45.6 to 39.0 ms at 1 thread and 26.7 to 23.7
/// ms at 2 (f32, AVX-512, best of 5 interleaved rounds; AVX2, best of 4: 48.3 -> 38.7
/// and 33.5 -> 26.4 ms), so there every image of at least 64 pixels takes it. That
/// rule looks at one image, not the batch, so a batch's plan computes each image as
/// the one-image plan does.
pub fn winograd_pays(batch: usize, h: usize, w: usize) -> bool {
    if crate::isa::cpu_is_amd() {
        h * w >= 64
    } else {
        batch * h * w >= 1024
    }
}

/// The variant to use for a layer of `ic -> oc` channels on `h x w` images, or `None`
/// when direct convolution should be used instead.
///
/// Measured on ResNet18's shapes (`benches/winograd.rs`, AVX2 and AVX-512): `F(4x4)` is
/// fastest from 16x16 up; on 8x8 images (4 tiles of 4x4 per image) its weights (36
/// points, 37 MB at 512 channels) are re-streamed for too few tiles and `F(2x2)`
/// (16 points, 4x more tiles) is 2-3x faster at batch 1 and even at batch 32.
/// Below 16 channels the transforms cost as much as the GEMMs they save: `None` there
/// is a judgement, not a measurement (the direct conv had no SIMD path to compare).
pub fn winograd_variant_for(ic: usize, oc: usize, h: usize, w: usize) -> Option<Variant> {
    if ic < 16 || oc < 16 {
        return None;
    }
    if h.min(w) < 12 {
        Some(Variant::F2x2)
    } else {
        Some(Variant::F4x4)
    }
}

/// Transformed 3x3 weights, packed for the tile GEMMs; built once at plan time.
///
/// Layout: `u[((point * panels + panel) * ic + i) * nr + j]` = `U[point][i][panel * nr + j]`,
/// zero for output channels past `oc`.
#[derive(Clone, Debug)]
pub struct WinogradWeights {
    variant: Variant,
    ic: usize,
    oc: usize,
    nr: usize,
    isa: Isa,
    block_tiles: usize,
    u: UData,
}

/// The transformed weights' storage: f32, or half for f16 plans.
#[derive(Clone, Debug)]
enum UData {
    F32(Vec<f32>),
    F16(Vec<f16>),
}

/// One panel of `U` as a tile GEMM reads it.
#[derive(Clone, Copy)]
enum UPanel<'a> {
    F32(&'a [f32]),
    F16(&'a [f16]),
}

impl UData {
    fn len(&self) -> usize {
        match self {
            UData::F32(u) => u.len(),
            UData::F16(u) => u.len(),
        }
    }

    fn panel(&self, r: Range<usize>) -> UPanel<'_> {
        match self {
            UData::F32(u) => UPanel::F32(&u[r]),
            UData::F16(u) => UPanel::F16(&u[r]),
        }
    }
}

impl WinogradWeights {
    /// Transforms and packs PyTorch OIHW weights (`[oc][ic][3][3]`) with `F(4x4, 3x3)`.
    pub fn from_oihw(w: &[f32], oc: usize, ic: usize, isa: Isa) -> WinogradWeights {
        WinogradWeights::from_oihw_variant(w, oc, ic, Variant::F4x4, isa)
    }

    /// Transforms and packs PyTorch OIHW weights with the given variant (see
    /// [`winograd_variant_for`]).
    pub fn from_oihw_variant(
        w: &[f32],
        oc: usize,
        ic: usize,
        variant: Variant,
        isa: Isa,
    ) -> WinogradWeights {
        WinogradWeights::build(w, oc, ic, variant, isa, false)
    }

    /// Transforms PyTorch OIHW weights for [`conv2d_winograd_f16`] on `path`: `U`
    /// computed in f64 as for f32, then rounded to half and stored so.
    pub fn from_oihw_variant_f16(
        w: &[f32],
        oc: usize,
        ic: usize,
        variant: Variant,
        path: HalfPath,
    ) -> WinogradWeights {
        WinogradWeights::build(w, oc, ic, variant, path.isa(), true)
    }

    fn build(
        w: &[f32],
        oc: usize,
        ic: usize,
        variant: Variant,
        isa: Isa,
        half: bool,
    ) -> WinogradWeights {
        assert!(ic > 0 && oc > 0);
        assert_eq!(
            w.len(),
            oc * ic * 9,
            "winograd weights: expected oc * ic * 9"
        );
        let a = variant.alpha();
        let pts = a * a;
        let nr = nr_for(isa);
        let panels = oc.div_ceil(nr);
        let g: &[[f64; 3]] = match variant {
            Variant::F2x2 => &G2,
            Variant::F4x4 => &G4,
        };
        let mut u = vec![0.0f32; pts * panels * ic * nr];
        for o in 0..oc {
            let (panel, j) = (o / nr, o % nr);
            for i in 0..ic {
                let k = &w[(o * ic + i) * 9..(o * ic + i) * 9 + 9];
                // t = G k (a x 3), then U = t Gt (a x a), in f64 so only the final
                // rounding to f32 remains.
                let mut t = [[0.0f64; 3]; 6];
                for (r, tr) in t.iter_mut().enumerate().take(a) {
                    for (c, tv) in tr.iter_mut().enumerate() {
                        *tv = (0..3).map(|q| g[r][q] * k[q * 3 + c] as f64).sum();
                    }
                }
                for (r, tr) in t.iter().enumerate().take(a) {
                    for (c, gc) in g.iter().enumerate() {
                        let v: f64 = (0..3).map(|q| tr[q] * gc[q]).sum();
                        let p = r * a + c;
                        u[((p * panels + panel) * ic + i) * nr + j] = v as f32;
                    }
                }
            }
        }
        // Block size. Every block streams all of U once, so for wide layers (U is
        // 4 * 9 * ic * oc floats: 37 MB at 512 channels, 9.4 MB at 256) the block is as
        // large as allowed: re-reading U per block costs far more than V and M spilling
        // from L2 to L3 (measured at batch 32). When U itself fits in L2, the block is
        // sized so one point's V (tiles x ic) sits in L1 and the whole V + M in L2.
        let per_tile = pts * (ic + panels * nr);
        let mr = mr_for(isa);
        let u = if half {
            UData::F16(u.iter().map(|&v| f16::from_f32(v)).collect())
        } else {
            UData::F32(u)
        };
        let u_bytes = u.len() * if half { 2 } else { 4 };
        let block_tiles = if u_bytes > 1 << 20 {
            MAX_BLOCK_TILES
        } else {
            let by_l2 = (256 * 1024) / per_tile;
            let by_l1 = (8 * 1024) / ic;
            (by_l2.min(by_l1) / mr * mr).clamp(16, MAX_BLOCK_TILES)
        };
        WinogradWeights {
            variant,
            ic,
            oc,
            nr,
            isa,
            block_tiles,
            u,
        }
    }

    /// Output channels.
    pub fn oc(&self) -> usize {
        self.oc
    }

    /// Input channels.
    pub fn ic(&self) -> usize {
        self.ic
    }

    /// The transform these weights were built for.
    pub fn variant(&self) -> Variant {
        self.variant
    }

    /// Bytes of the transformed weights.
    pub fn weight_bytes(&self) -> usize {
        match &self.u {
            UData::F32(u) => u.len() * 4,
            UData::F16(u) => u.len() * 2,
        }
    }

    fn panels(&self) -> usize {
        self.oc.div_ceil(self.nr)
    }

    /// Output channels rounded up to whole panels: the row stride of `M`.
    fn ocp(&self) -> usize {
        self.panels() * self.nr
    }

    fn per_tile(&self) -> usize {
        self.variant.points() * (self.ic + self.ocp())
    }

    /// Scratch beyond `per_tile` per tile: the padding after every V and M plane.
    fn plane_pads(&self) -> usize {
        2 * self.variant.points() * PLANE_PAD
    }
}

/// `G` of `F(2x2, 3x3)` (4 x 3).
const G2: [[f64; 3]; 4] = [
    [1.0, 0.0, 0.0],
    [0.5, 0.5, 0.5],
    [0.5, -0.5, 0.5],
    [0.0, 0.0, 1.0],
];

/// `G` of `F(4x4, 3x3)` (6 x 3), points 0, 1, -1, 2, -2, inf (Lavin & Gray).
const G4: [[f64; 3]; 6] = [
    [1.0 / 4.0, 0.0, 0.0],
    [-1.0 / 6.0, -1.0 / 6.0, -1.0 / 6.0],
    [-1.0 / 6.0, 1.0 / 6.0, -1.0 / 6.0],
    [1.0 / 24.0, 1.0 / 12.0, 1.0 / 6.0],
    [1.0 / 24.0, -1.0 / 12.0, 1.0 / 6.0],
    [0.0, 0.0, 1.0],
];

/// GEMM panel width (output channels per microkernel call) for an ISA.
fn nr_for(isa: Isa) -> usize {
    match isa {
        Isa::Scalar => 8,
        Isa::Avx2 => 16,
        Isa::Avx512 => 32,
    }
}

/// GEMM rows (tiles) per microkernel call for an ISA.
fn mr_for(isa: Isa) -> usize {
    match isa {
        Isa::Scalar => 4,
        Isa::Avx2 => 6,
        Isa::Avx512 => 14,
    }
}

/// Scratch `f32`s a call computing up to `rows_per_call` output rows needs.
pub fn winograd_scratch_len(w: &WinogradWeights, in_view: Nhwc, rows_per_call: usize) -> usize {
    let m = w.variant.out_tile();
    let (oh, ow) = (in_view.h.max(1), in_view.w);
    // A row range crosses at most ceil(r / oh) + 1 images; each image segment adds at
    // most one partial tile row.
    let tile_rows = rows_per_call.div_ceil(m) + rows_per_call.div_ceil(oh) + 1;
    let tiles = tile_rows * ow.div_ceil(m);
    w.per_tile() * tiles.min(w.block_tiles) + w.plane_pads()
}

/// One output tile: image `b`, top-left output pixel `(y0, x0)`, `rows x cols` of its
/// `m x m` outputs inside the image and the row range.
#[derive(Clone, Copy, Default, Debug)]
struct Tile {
    b: usize,
    y0: usize,
    x0: usize,
    rows: usize,
    cols: usize,
}

/// Tiles covering flattened output rows `r..end`, left to right then down.
struct Tiles {
    r: usize,
    end: usize,
    x0: usize,
    oh: usize,
    ow: usize,
    m: usize,
}

impl Iterator for Tiles {
    type Item = Tile;
    fn next(&mut self) -> Option<Tile> {
        if self.r >= self.end || self.ow == 0 {
            return None;
        }
        let b = self.r / self.oh;
        let y0 = self.r % self.oh;
        let seg_end = (self.end - b * self.oh).min(self.oh);
        let rows = (seg_end - y0).min(self.m);
        let t = Tile {
            b,
            y0,
            x0: self.x0,
            rows,
            cols: (self.ow - self.x0).min(self.m),
        };
        self.x0 += self.m;
        if self.x0 >= self.ow {
            self.x0 = 0;
            self.r += rows;
        }
        Some(t)
    }
}

/// Computes output rows `rows` (flattened over `n * oh`: row `r` is image `r / oh`,
/// row `r % oh`) of `out = epilogue(conv3x3_s1_p1(input, w))`.
///
/// `out` (and the epilogue's residual) start at the first pixel of row `rows.start`.
/// `scratch` holds at least [`winograd_scratch_len`]`(w, in_view, rows.len())` values;
/// nothing is allocated. `isa` must be the one `w` was built for.
#[allow(clippy::too_many_arguments)]
pub fn conv2d_winograd_f32(
    isa: Isa,
    input: &[f32],
    in_view: Nhwc,
    w: &WinogradWeights,
    ep: &Epilogue,
    out: &mut [f32],
    out_view: Nhwc,
    rows: Range<usize>,
    scratch: &mut [f32],
) {
    assert!(
        matches!(w.u, UData::F32(_)),
        "winograd: f16 weights in an f32 call"
    );
    let tail = Tail {
        bias: ep.bias,
        act: ep.act,
        residual: ep.residual,
    };
    conv_winograd(isa, input, in_view, w, &tail, out, out_view, rows, scratch)
}

/// [`conv2d_winograd_f32`] on f16 tensors: f16 input, residual and output, f32 math
/// in `scratch` (the same [`winograd_scratch_len`]). The weights may hold `U` in half
/// ([`WinogradWeights::from_oihw_variant_f16`] for `path`) or in f32
/// ([`WinogradWeights::from_oihw_variant`] for `path.isa()`).
#[allow(clippy::too_many_arguments)]
pub fn conv2d_winograd_f16(
    path: HalfPath,
    input: &[f16],
    in_view: Nhwc,
    w: &WinogradWeights,
    ep: &EpilogueF16,
    out: &mut [f16],
    out_view: Nhwc,
    rows: Range<usize>,
    scratch: &mut [f32],
) {
    path.assert_supported();
    let tail = Tail {
        bias: ep.bias,
        act: ep.act,
        residual: ep.residual,
    };
    conv_winograd(
        path.isa(),
        input,
        in_view,
        w,
        &tail,
        out,
        out_view,
        rows,
        scratch,
    )
}

/// The epilogue of either precision: f32 bias, activation, a residual of the output's
/// element type.
struct Tail<'a, E> {
    bias: Option<&'a [f32]>,
    act: Activation,
    residual: Option<(&'a [E], usize)>,
}

#[allow(clippy::too_many_arguments)]
fn conv_winograd<E: TileElem>(
    isa: Isa,
    input: &[E],
    in_view: Nhwc,
    w: &WinogradWeights,
    ep: &Tail<E>,
    out: &mut [E],
    out_view: Nhwc,
    rows: Range<usize>,
    scratch: &mut [f32],
) {
    assert_eq!(isa, w.isa, "winograd weights were packed for {}", w.isa);
    assert!(
        isa.is_supported(),
        "winograd: {isa} not supported by this CPU"
    );
    assert_eq!(in_view.c, w.ic, "winograd: input channels");
    assert_eq!(
        (out_view.n, out_view.h, out_view.w, out_view.c),
        (in_view.n, in_view.h, in_view.w, w.oc),
        "winograd: output shape"
    );
    let (oh, ow) = (out_view.h, out_view.w);
    assert!(rows.start <= rows.end && rows.end <= out_view.n * oh);
    in_view.check(input.len(), "winograd input");
    if rows.is_empty() || ow == 0 {
        return;
    }
    let npix = rows.len() * ow;
    assert!(
        out.len() >= (npix - 1) * out_view.stride + out_view.c,
        "winograd output too short"
    );
    if let Some(b) = ep.bias {
        assert!(b.len() >= w.oc, "winograd bias too short");
    }
    if let Some((r, rs)) = ep.residual {
        assert!(
            rs >= w.oc && r.len() >= (npix - 1) * rs + w.oc,
            "winograd residual too short"
        );
    }
    let m = w.variant.out_tile();
    let tiles = Tiles {
        r: rows.start,
        end: rows.end,
        x0: 0,
        oh,
        ow,
        m,
    };
    let total = tiles_in(&rows, oh, ow, m);
    let per_tile = w.per_tile();
    let need = per_tile * total.min(w.block_tiles) + w.plane_pads();
    assert!(
        scratch.len() >= need,
        "winograd scratch: {} < {need} values",
        scratch.len()
    );
    let block = w
        .block_tiles
        .min((scratch.len() - w.plane_pads()) / per_tile);
    let ctx = Ctx {
        input,
        iv: in_view,
        w,
        ep,
        os: out_view.stride,
        oh,
        ow,
        row0: rows.start,
    };
    let mut iter = tiles;
    let mut buf = [Tile::default(); MAX_BLOCK_TILES];
    loop {
        let mut t = 0;
        for slot in buf.iter_mut().take(block) {
            match iter.next() {
                Some(tile) => {
                    *slot = tile;
                    t += 1;
                }
                None => break,
            }
        }
        if t == 0 {
            break;
        }
        run_block(isa, &ctx, &buf[..t], out, scratch);
    }
}

/// Tiles a call over `rows` covers.
fn tiles_in(rows: &Range<usize>, oh: usize, ow: usize, m: usize) -> usize {
    let mut n = 0;
    let mut r = rows.start;
    while r < rows.end {
        let b = r / oh;
        let seg_end = rows.end.min((b + 1) * oh);
        n += (seg_end - r).div_ceil(m);
        r = seg_end;
    }
    n * ow.div_ceil(m)
}

/// What every block of a call shares.
struct Ctx<'a, E> {
    input: &'a [E],
    iv: Nhwc,
    w: &'a WinogradWeights,
    ep: &'a Tail<'a, E>,
    os: usize,
    oh: usize,
    ow: usize,
    row0: usize,
}

fn run_block<E: TileElem>(
    isa: Isa,
    ctx: &Ctx<E>,
    tiles: &[Tile],
    out: &mut [E],
    scratch: &mut [f32],
) {
    match isa {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: `conv_winograd` asserted that this CPU supports `isa`; the called
        // functions only need its features.
        Isa::Avx512 => unsafe { block_avx512(ctx, tiles, out, scratch) },
        #[cfg(target_arch = "x86_64")]
        // SAFETY: as above, for AVX2 + FMA + F16C (which `Isa::Avx2` includes).
        Isa::Avx2 => unsafe { block_avx2(ctx, tiles, out, scratch) },
        // SAFETY: the portable vector has no feature requirement.
        _ => unsafe {
            block_generic::<Portable, E>(
                ctx,
                tiles,
                out,
                scratch,
                &mut |rows, k, a, lda, b, c, ldc, accum| match b {
                    UPanel::F32(b) => gemm_scalar(rows, k, a, lda, b, c, ldc, accum),
                    UPanel::F16(b) => gemm_scalar(rows, k, a, lda, b, c, ldc, accum),
                },
            )
        },
    }
}

/// A tile GEMM: `c[r][0..nr] (+)= sum_k a[r * lda + k] * b[k * nr + 0..nr]` for
/// `r < rows`, `c` rows `ldc` apart; the last argument says whether to add to `c`.
type GemmFn<'g> = dyn FnMut(usize, usize, &[f32], usize, UPanel<'_>, &mut [f32], usize, bool) + 'g;

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw,avx512dq,avx512vl,fma")]
unsafe fn block_avx512<E: TileElem>(
    ctx: &Ctx<E>,
    tiles: &[Tile],
    out: &mut [E],
    scratch: &mut [f32],
) {
    block_generic::<V512, E>(
        ctx,
        tiles,
        out,
        scratch,
        // SAFETY (both arms): `gemm_points` hands rows of `a` holding `k` values `lda`
        // apart, a `k x 32` panel `b` and `rows` rows of 32 values `ldc` apart in `c`
        // (asserted again inside); this CPU has AVX-512 (the caller's contract).
        &mut |rows, k, a, lda, b, c, ldc, accum| match b {
            UPanel::F32(b) => unsafe { gemm_avx512(rows, k, a, lda, b, c, ldc, accum) },
            UPanel::F16(b) => unsafe { gemm_avx512(rows, k, a, lda, b, c, ldc, accum) },
        },
    )
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma,f16c")]
unsafe fn block_avx2<E: TileElem>(
    ctx: &Ctx<E>,
    tiles: &[Tile],
    out: &mut [E],
    scratch: &mut [f32],
) {
    block_generic::<V256, E>(
        ctx,
        tiles,
        out,
        scratch,
        // SAFETY (both arms): as in `block_avx512`, with 16-wide panels and AVX2 + FMA
        // + F16C.
        &mut |rows, k, a, lda, b, c, ldc, accum| match b {
            UPanel::F32(b) => unsafe { gemm_avx2(rows, k, a, lda, b, c, ldc, accum) },
            UPanel::F16(b) => unsafe { gemm_avx2(rows, k, a, lda, b, c, ldc, accum) },
        },
    )
}

/// One block of tiles, all three stages, the transforms on `V` registers (inlined
/// into the callers' `target_feature` functions, so they compile for those features).
///
/// # Safety
/// The CPU has `V`'s features; `conv_winograd` checked the views and sizes.
#[inline(always)]
unsafe fn block_generic<V: Vf, E: TileElem>(
    ctx: &Ctx<E>,
    tiles: &[Tile],
    out: &mut [E],
    scratch: &mut [f32],
    gemm: &mut GemmFn,
) {
    let w = ctx.w;
    let t = tiles.len();
    let pts = w.variant.points();
    let (ic, ocp) = (w.ic, w.ocp());
    let (vs, ms) = (t * ic + PLANE_PAD, t * ocp + PLANE_PAD);
    let (v, rest) = scratch.split_at_mut(pts * vs);
    let mbuf = &mut rest[..pts * ms];
    match w.variant {
        Variant::F4x4 => input_transform::<F43, 6, 4, V, E>(ctx, tiles, v, vs),
        Variant::F2x2 => input_transform::<F23, 4, 2, V, E>(ctx, tiles, v, vs),
    }
    gemm_points(w, t, v, vs, mbuf, ms, gemm);
    match w.variant {
        Variant::F4x4 => output_transform::<F43, 6, 4, V, E>(ctx, tiles, mbuf, ms, out),
        Variant::F2x2 => output_transform::<F23, 4, 2, V, E>(ctx, tiles, mbuf, ms, out),
    }
}

/// `M[p] = V[p] * U[p]` for every point `p`: V is `t x ic`, M is `t x ocp`, point
/// planes `vs` and `ms` apart.
#[inline(always)]
fn gemm_points(
    w: &WinogradWeights,
    t: usize,
    v: &[f32],
    vs: usize,
    m: &mut [f32],
    ms: usize,
    gemm: &mut GemmFn,
) {
    let (ic, nr, ocp, panels) = (w.ic, w.nr, w.ocp(), w.panels());
    // Row blocks of equal size: 16 tiles run as 8 + 8, not 14 + 2 (a 2-row tail is
    // latency-bound on its 4 accumulators; BENCHMARKS.md, fourth session of
    // 2026-12-25).
    let per = t.div_ceil(t.div_ceil(mr_for(w.isa)));
    for p in 0..w.variant.points() {
        let vp = &v[p * vs..p * vs + t * ic];
        let mp = &mut m[p * ms..p * ms + t * ocp];
        for j in 0..panels {
            let panel =
                w.u.panel((p * panels + j) * ic * nr..(p * panels + j + 1) * ic * nr);
            let mut r0 = 0;
            while r0 < t {
                let rows = (t - r0).min(per);
                let c = &mut mp[r0 * ocp + j * nr..(r0 + rows - 1) * ocp + (j + 1) * nr];
                // Blocked summation: each KC-long partial sum starts from zero and is
                // then added to C, which keeps f32 rounding far below one long chain
                // (the transformed values cancel heavily in the output transform).
                let mut k0 = 0;
                while k0 < ic {
                    let kc = (ic - k0).min(KC);
                    let a = &vp[r0 * ic + k0..(r0 + rows - 1) * ic + k0 + kc];
                    let b = match panel {
                        UPanel::F32(u) => UPanel::F32(&u[k0 * nr..]),
                        UPanel::F16(u) => UPanel::F16(&u[k0 * nr..]),
                    };
                    gemm(rows, kc, a, ic, b, c, ocp, k0 > 0);
                    k0 += kc;
                }
                r0 += rows;
            }
        }
    }
}

/// The 1-D transforms of one variant, on registers of `V::W` channels.
trait Transform<const A: usize, const M: usize> {
    /// `Bt d` on one column of `A` values.
    unsafe fn bt<V: Vf>(d: [V; A]) -> [V; A];
    /// `At m` on one column of `A` values.
    unsafe fn at<V: Vf>(m: [V; A]) -> [V; M];
}

/// `a - b`, exactly rounded (one FMA: `b * -1 + a`).
#[inline(always)]
unsafe fn sub<V: Vf>(a: V, b: V) -> V {
    b.fma(V::splat(-1.0), a)
}

/// `a + k * b`, fused.
#[inline(always)]
unsafe fn madd<V: Vf>(a: V, k: f32, b: V) -> V {
    b.fma(V::splat(k), a)
}

struct F43;
struct F23;

impl Transform<6, 4> for F43 {
    #[inline(always)]
    unsafe fn bt<V: Vf>(d: [V; 6]) -> [V; 6] {
        let [d0, d1, d2, d3, d4, d5] = d;
        let s42 = sub(d4, d2); // d4 - d2
        let d13 = sub(d1, d3); // d1 - d3
        [
            madd(madd(d4, 4.0, d0), -5.0, d2),
            madd(d3.add(d4), -4.0, d1.add(d2)),
            madd(sub(d4, d3), 4.0, sub(d1, d2)),
            madd(s42, -2.0, d13),
            madd(s42, 2.0, d13),
            madd(madd(d5, 4.0, d1), -5.0, d3),
        ]
    }

    #[inline(always)]
    unsafe fn at<V: Vf>(m: [V; 6]) -> [V; 4] {
        let [m0, m1, m2, m3, m4, m5] = m;
        let (a, b) = (m1.add(m2), sub(m1, m2));
        let (c, d) = (m3.add(m4), sub(m3, m4));
        [
            m0.add(a).add(c),
            madd(b, 2.0, d),
            madd(a, 4.0, c),
            madd(b.add(m5), 8.0, d),
        ]
    }
}

impl Transform<4, 2> for F23 {
    #[inline(always)]
    unsafe fn bt<V: Vf>(d: [V; 4]) -> [V; 4] {
        let [d0, d1, d2, d3] = d;
        [sub(d0, d2), d1.add(d2), sub(d2, d1), sub(d1, d3)]
    }

    #[inline(always)]
    unsafe fn at<V: Vf>(m: [V; 4]) -> [V; 2] {
        let [m0, m1, m2, m3] = m;
        [m0.add(m1).add(m2), sub(sub(m1, m2), m3)]
    }
}

/// Gathers and transforms every tile of the block into `v[point][tile][ic]`.
///
/// # Safety
/// The CPU has `V`'s features; `ctx.input` holds `ctx.iv` (checked by
/// `conv_winograd`), every tile lies in its images, and `v` holds `A * A` planes of
/// `tiles.len() * ic` values `vs` apart.
#[inline(always)]
unsafe fn input_transform<
    T: Transform<A, M>,
    const A: usize,
    const M: usize,
    V: Vf,
    E: TileElem,
>(
    ctx: &Ctx<E>,
    tiles: &[Tile],
    v: &mut [f32],
    vs: usize,
) {
    let ic = ctx.iv.c;
    assert!(v.len() >= (A * A - 1) * vs + tiles.len() * ic);
    for (ti, tile) in tiles.iter().enumerate() {
        let mut c0 = 0;
        while c0 + V::W <= ic {
            input_tile::<T, A, M, V, E, false>(ctx, tile, c0, V::mask(0), v, ti * ic + c0, vs);
            c0 += V::W;
        }
        if c0 < ic {
            let m = V::mask(ic - c0);
            input_tile::<T, A, M, V, E, true>(ctx, tile, c0, m, v, ti * ic + c0, vs);
        }
    }
}

/// One tile's channels `c0..` (`V::W` of them, or the masked `m` when `TAIL`):
/// columns, then rows, `V = Bt d B`, stored at `off` of every point's plane of `v`.
///
/// # Safety
/// As [`input_transform`]; `off + W` (masked: the lanes of `m`) stays inside a plane.
#[inline(always)]
unsafe fn input_tile<
    T: Transform<A, M>,
    const A: usize,
    const M: usize,
    V: Vf,
    E: TileElem,
    const TAIL: bool,
>(
    ctx: &Ctx<E>,
    tile: &Tile,
    c0: usize,
    m: V::M,
    v: &mut [f32],
    off: usize,
    vs: usize,
) {
    let iv = ctx.iv;
    let (h, wd) = (iv.h as isize, iv.w as isize);
    let inp = ctx.input.as_ptr();
    let mut tmp = [[V::zero(); A]; A];
    for j in 0..A {
        let ix = tile.x0 as isize - 1 + j as isize;
        let mut d = [V::zero(); A];
        if ix >= 0 && ix < wd {
            for (i, dv) in d.iter_mut().enumerate() {
                let iy = tile.y0 as isize - 1 + i as isize;
                if iy >= 0 && iy < h {
                    let at = ((tile.b * iv.h + iy as usize) * iv.w + ix as usize) * iv.stride;
                    // SAFETY: pixel (b, iy, ix) is inside the checked view, and its
                    // channels c0.. (masked on the tail) are below `iv.c`.
                    *dv = unsafe { lde::<V, E, TAIL>(inp.add(at + c0), m) };
                }
            }
        }
        let col = T::bt(d);
        for (row, cv) in tmp.iter_mut().zip(col) {
            row[j] = cv;
        }
    }
    let vp = v.as_mut_ptr();
    for (i, row) in tmp.iter().enumerate() {
        let r = T::bt(*row);
        for (j, rv) in r.into_iter().enumerate() {
            // SAFETY: plane `i * A + j` holds `off + W` values (caller; asserted size).
            unsafe { st::<V, TAIL>(rv, vp.add((i * A + j) * vs + off), m) };
        }
    }
}

/// Transforms `M[point][tile][ocp]` back to output tiles, applies the epilogue and
/// stores the in-range pixels.
///
/// # Safety
/// The CPU has `V`'s features; `mbuf` holds `A * A` planes of `tiles.len() * ocp`
/// values `ms` apart; `out` (and the residual) hold every pixel of the tiles, counted
/// from row `ctx.row0` (checked by `conv_winograd`).
#[inline(always)]
unsafe fn output_transform<
    T: Transform<A, M>,
    const A: usize,
    const M: usize,
    V: Vf,
    E: TileElem,
>(
    ctx: &Ctx<E>,
    tiles: &[Tile],
    mbuf: &[f32],
    ms: usize,
    out: &mut [E],
) {
    let (oc, ocp) = (ctx.w.oc, ctx.w.ocp());
    assert!(mbuf.len() >= (A * A - 1) * ms + tiles.len() * ocp);
    for (ti, tile) in tiles.iter().enumerate() {
        let mut c0 = 0;
        while c0 + V::W <= oc {
            output_tile::<T, A, M, V, E, false>(ctx, tile, c0, V::mask(0), mbuf, ti * ocp, ms, out);
            c0 += V::W;
        }
        if c0 < oc {
            let m = V::mask(oc - c0);
            output_tile::<T, A, M, V, E, true>(ctx, tile, c0, m, mbuf, ti * ocp, ms, out);
        }
    }
}

/// One tile's output channels `c0..` (masked by `m` when `TAIL`): `Y = At M A`, bias,
/// residual, activation, one store per in-range pixel.
///
/// # Safety
/// As [`output_transform`]; `off + c0 + W` stays inside a plane of `mbuf` (`ocp` is a
/// multiple of `W`, so full registers can always be read).
#[allow(clippy::too_many_arguments)]
#[inline(always)]
unsafe fn output_tile<
    T: Transform<A, M>,
    const A: usize,
    const M: usize,
    V: Vf,
    E: TileElem,
    const TAIL: bool,
>(
    ctx: &Ctx<E>,
    tile: &Tile,
    c0: usize,
    m: V::M,
    mbuf: &[f32],
    off: usize,
    ms: usize,
    out: &mut [E],
) {
    let ep = ctx.ep;
    let mp = mbuf.as_ptr().add(off + c0);
    let mut tmp = [[V::zero(); A]; M];
    for j in 0..A {
        // SAFETY: plane `i * A + j` holds `off + c0 + W` values (caller).
        let col = T::at(std::array::from_fn(|i| unsafe {
            V::load(mp.add((i * A + j) * ms))
        }));
        for (row, cv) in tmp.iter_mut().zip(col) {
            row[j] = cv;
        }
    }
    let bias = match ep.bias {
        // SAFETY: the bias holds `oc` values (asserted), `c0 + W` (masked) <= oc.
        Some(b) => unsafe { ld::<V, TAIL>(b.as_ptr().add(c0), m) },
        None => V::zero(),
    };
    let op = out.as_mut_ptr();
    for (i, row) in tmp.iter().enumerate().take(tile.rows) {
        let y = T::at(*row);
        let pix0 = (tile.b * ctx.oh + tile.y0 + i - ctx.row0) * ctx.ow + tile.x0;
        for (j, yv) in y.into_iter().enumerate().take(tile.cols) {
            let p = pix0 + j;
            let mut acc = yv.add(bias);
            if let Some((r, rs)) = ep.residual {
                // SAFETY: the residual holds every pixel of the call's rows (asserted).
                acc = acc.add(unsafe { lde::<V, E, TAIL>(r.as_ptr().add(p * rs + c0), m) });
            }
            acc = act(acc, ep.act);
            // SAFETY: `out` holds every pixel of the call's rows (asserted).
            unsafe { ste::<V, E, TAIL>(acc, op.add(p * ctx.os + c0), m) };
        }
    }
}

/// Portable tile GEMM: 8-wide panels, up to 4 rows, in plain Rust (the compiler
/// vectorises the 8-wide inner loop with whatever the target has).
#[allow(clippy::too_many_arguments)]
fn gemm_scalar<E: TileElem>(
    rows: usize,
    k: usize,
    a: &[f32],
    lda: usize,
    b: &[E],
    c: &mut [f32],
    ldc: usize,
    accum: bool,
) {
    match rows {
        4 => gemm_scalar_rows::<4, E>(k, a, lda, b, c, ldc, accum),
        3 => gemm_scalar_rows::<3, E>(k, a, lda, b, c, ldc, accum),
        2 => gemm_scalar_rows::<2, E>(k, a, lda, b, c, ldc, accum),
        1 => gemm_scalar_rows::<1, E>(k, a, lda, b, c, ldc, accum),
        _ => unreachable!("scalar tile GEMM rows {rows}"),
    }
}

#[inline(always)]
fn gemm_scalar_rows<const R: usize, E: TileElem>(
    k: usize,
    a: &[f32],
    lda: usize,
    b: &[E],
    c: &mut [f32],
    ldc: usize,
    accum: bool,
) {
    let mut acc = [[0.0f32; 8]; R];
    let arows: [&[f32]; R] = std::array::from_fn(|r| &a[r * lda..r * lda + k]);
    for (kk, bw) in b[..k * 8].chunks_exact(8).enumerate() {
        for r in 0..R {
            let x = arows[r][kk];
            for j in 0..8 {
                acc[r][j] += x * bw[j].to_f32();
            }
        }
    }
    for (r, row) in acc.iter().enumerate() {
        let cr = &mut c[r * ldc..r * ldc + 8];
        if accum {
            cr.iter_mut().zip(row).for_each(|(cv, v)| *cv += v);
        } else {
            cr.copy_from_slice(row);
        }
    }
}

#[cfg(target_arch = "x86_64")]
use std::arch::x86_64::*;

/// [`PREFETCH_AHEAD_BYTES`](crate::ukernel_f32) in the AVX-512 tile GEMMs' panel rows
/// (32 f32).
#[cfg(target_arch = "x86_64")]
const AHEAD_512: usize = crate::ukernel_f32::PREFETCH_AHEAD_BYTES / (32 * 4);

/// The same distance in the AVX2 tile GEMMs' panel rows (16 f32).
#[cfg(target_arch = "x86_64")]
const AHEAD_256: usize = crate::ukernel_f32::PREFETCH_AHEAD_BYTES / (16 * 4);

/// AVX-512 tile GEMM, 32-wide panels, up to 14 rows.
///
/// # Safety
/// The CPU supports AVX-512F; the slices hold what `gemm_points` promises (`rows` rows
/// of `k` A values `lda` apart, a `k x 32` panel, `rows` rows of 32 C values `ldc`
/// apart); this is checked here with assertions before any raw access.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,fma")]
#[allow(clippy::too_many_arguments)]
unsafe fn gemm_avx512<E: TileElem>(
    rows: usize,
    k: usize,
    a: &[f32],
    lda: usize,
    b: &[E],
    c: &mut [f32],
    ldc: usize,
    accum: bool,
) {
    assert!((1..=14).contains(&rows));
    assert!(a.len() >= (rows - 1) * lda + k && b.len() >= k * 32);
    assert!(c.len() >= (rows - 1) * ldc + 32);
    let (a, b, c) = (a.as_ptr(), b.as_ptr(), c.as_mut_ptr());
    // SAFETY: bounds asserted above; features guaranteed by the caller.
    unsafe {
        match rows {
            14 => gemm_avx512_rows::<14, E>(k, a, lda, b, c, ldc, accum),
            13 => gemm_avx512_rows::<13, E>(k, a, lda, b, c, ldc, accum),
            12 => gemm_avx512_rows::<12, E>(k, a, lda, b, c, ldc, accum),
            11 => gemm_avx512_rows::<11, E>(k, a, lda, b, c, ldc, accum),
            10 => gemm_avx512_rows::<10, E>(k, a, lda, b, c, ldc, accum),
            9 => gemm_avx512_rows::<9, E>(k, a, lda, b, c, ldc, accum),
            8 => gemm_avx512_rows::<8, E>(k, a, lda, b, c, ldc, accum),
            7 => gemm_avx512_rows::<7, E>(k, a, lda, b, c, ldc, accum),
            6 => gemm_avx512_rows::<6, E>(k, a, lda, b, c, ldc, accum),
            5 => gemm_avx512_rows::<5, E>(k, a, lda, b, c, ldc, accum),
            4 => gemm_avx512_rows::<4, E>(k, a, lda, b, c, ldc, accum),
            3 => gemm_avx512_rows::<3, E>(k, a, lda, b, c, ldc, accum),
            2 => gemm_avx512_rows::<2, E>(k, a, lda, b, c, ldc, accum),
            _ => gemm_avx512_rows::<1, E>(k, a, lda, b, c, ldc, accum),
        }
    }
}

/// # Safety
/// `a + r * lda + kk` for `r < R`, `kk < k`, `b + 0..k * 32` and `c + r * ldc + 0..32`
/// are valid; AVX-512F is available.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,fma")]
#[inline]
// The AVX-512 intrinsics are stable since Rust 1.89, above the workspace's declared
// rust-version (1.80): building the crate needs 1.89.
#[allow(clippy::incompatible_msrv)]
unsafe fn gemm_avx512_rows<const R: usize, E: TileElem>(
    k: usize,
    a: *const f32,
    lda: usize,
    b: *const E,
    c: *mut f32,
    ldc: usize,
    accum: bool,
) {
    let mut acc0 = [_mm512_setzero_ps(); R];
    let mut acc1 = [_mm512_setzero_ps(); R];
    for kk in 0..k {
        // SAFETY: kk < k, so the panel row and each A element are in bounds (caller).
        unsafe {
            let (b0, b1) = if E::HALF {
                let bp = b.add(kk * 32) as *const __m256i;
                // As below, the same number of (half-width) rows ahead.
                _mm_prefetch::<_MM_HINT_T0>(bp.wrapping_add(2 * AHEAD_512) as *const i8);
                (
                    _mm512_cvtph_ps(_mm256_loadu_si256(bp)),
                    _mm512_cvtph_ps(_mm256_loadu_si256(bp.add(1))),
                )
            } else {
                let bp = b.add(kk * 32) as *const f32;
                // The panel streams from L3 or DRAM (wide layers: U is 9.4-16.8 MB
                // at 256-512 channels) on the first row block: ask for it
                // `PREFETCH_AHEAD_BYTES` ahead. A prefetch past the panel's end reads
                // nothing it may not.
                _mm_prefetch::<_MM_HINT_T0>(bp.wrapping_add(AHEAD_512 * 32) as *const i8);
                _mm_prefetch::<_MM_HINT_T0>(bp.wrapping_add(AHEAD_512 * 32 + 16) as *const i8);
                (_mm512_loadu_ps(bp), _mm512_loadu_ps(bp.add(16)))
            };
            for r in 0..R {
                let x = _mm512_set1_ps(*a.add(r * lda + kk));
                acc0[r] = _mm512_fmadd_ps(x, b0, acc0[r]);
                acc1[r] = _mm512_fmadd_ps(x, b1, acc1[r]);
            }
        }
    }
    for r in 0..R {
        // SAFETY: row r < R of C holds 32 values (caller).
        unsafe {
            let (c0, c1) = (c.add(r * ldc), c.add(r * ldc + 16));
            if accum {
                acc0[r] = _mm512_add_ps(acc0[r], _mm512_loadu_ps(c0));
                acc1[r] = _mm512_add_ps(acc1[r], _mm512_loadu_ps(c1));
            }
            _mm512_storeu_ps(c0, acc0[r]);
            _mm512_storeu_ps(c1, acc1[r]);
        }
    }
}

/// AVX2 + FMA tile GEMM, 16-wide panels, up to 6 rows.
///
/// # Safety
/// As [`gemm_avx512`], with 16-wide panels and AVX2 + FMA.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma,f16c")]
#[allow(clippy::too_many_arguments)]
unsafe fn gemm_avx2<E: TileElem>(
    rows: usize,
    k: usize,
    a: &[f32],
    lda: usize,
    b: &[E],
    c: &mut [f32],
    ldc: usize,
    accum: bool,
) {
    assert!((1..=6).contains(&rows));
    assert!(a.len() >= (rows - 1) * lda + k && b.len() >= k * 16);
    assert!(c.len() >= (rows - 1) * ldc + 16);
    let (a, b, c) = (a.as_ptr(), b.as_ptr(), c.as_mut_ptr());
    // SAFETY: bounds asserted above; features guaranteed by the caller.
    unsafe {
        match rows {
            6 => gemm_avx2_rows::<6, E>(k, a, lda, b, c, ldc, accum),
            5 => gemm_avx2_rows::<5, E>(k, a, lda, b, c, ldc, accum),
            4 => gemm_avx2_rows::<4, E>(k, a, lda, b, c, ldc, accum),
            3 => gemm_avx2_rows::<3, E>(k, a, lda, b, c, ldc, accum),
            2 => gemm_avx2_rows::<2, E>(k, a, lda, b, c, ldc, accum),
            _ => gemm_avx2_rows::<1, E>(k, a, lda, b, c, ldc, accum),
        }
    }
}

/// # Safety
/// `a + r * lda + kk` for `r < R`, `kk < k`, `b + 0..k * 16` and `c + r * ldc + 0..16`
/// are valid; AVX2 and FMA are available.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma,f16c")]
#[inline]
unsafe fn gemm_avx2_rows<const R: usize, E: TileElem>(
    k: usize,
    a: *const f32,
    lda: usize,
    b: *const E,
    c: *mut f32,
    ldc: usize,
    accum: bool,
) {
    let mut acc0 = [_mm256_setzero_ps(); R];
    let mut acc1 = [_mm256_setzero_ps(); R];
    for kk in 0..k {
        // SAFETY: kk < k, so the panel row and each A element are in bounds (caller).
        unsafe {
            let (b0, b1) = if E::HALF {
                let bp = b.add(kk * 16) as *const __m128i;
                (
                    _mm256_cvtph_ps(_mm_loadu_si128(bp)),
                    _mm256_cvtph_ps(_mm_loadu_si128(bp.add(1))),
                )
            } else {
                let bp = b.add(kk * 16) as *const f32;
                // As in `gemm_avx512_rows`.
                _mm_prefetch::<_MM_HINT_T0>(bp.wrapping_add(AHEAD_256 * 16) as *const i8);
                (_mm256_loadu_ps(bp), _mm256_loadu_ps(bp.add(8)))
            };
            for r in 0..R {
                let x = _mm256_broadcast_ss(&*a.add(r * lda + kk));
                acc0[r] = _mm256_fmadd_ps(x, b0, acc0[r]);
                acc1[r] = _mm256_fmadd_ps(x, b1, acc1[r]);
            }
        }
    }
    for r in 0..R {
        // SAFETY: row r < R of C holds 16 values (caller).
        unsafe {
            let (c0, c1) = (c.add(r * ldc), c.add(r * ldc + 8));
            if accum {
                acc0[r] = _mm256_add_ps(acc0[r], _mm256_loadu_ps(c0));
                acc1[r] = _mm256_add_ps(acc1[r], _mm256_loadu_ps(c1));
            }
            _mm256_storeu_ps(c0, acc0[r]);
            _mm256_storeu_ps(c1, acc1[r]);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::conv_ref::{conv2d_ref, test_values};

    /// `max |got - want| / max |want|` over the first `c` of every `stride` values.
    fn rel_err(got: &[f32], want: &[f32], c: usize, stride: usize) -> f32 {
        let valid = |i: &usize| i % stride < c;
        let num = (0..got.len())
            .filter(valid)
            .map(|i| (got[i] - want[i]).abs())
            .fold(0.0f32, f32::max);
        let den = (0..want.len())
            .filter(valid)
            .map(|i| want[i].abs())
            .fold(0.0f32, f32::max);
        if den == 0.0 {
            num
        } else {
            num / den
        }
    }

    struct Case {
        n: usize,
        h: usize,
        w: usize,
        ic: usize,
        oc: usize,
        in_pad: usize,
        out_pad: usize,
        residual: bool,
        act: Activation,
        seed: u32,
    }

    /// Runs one case on every supported ISA and both variants, whole and split into
    /// row ranges (as threads would), returning the worst error.
    fn check(cs: &Case) -> f32 {
        let (n, h, w, ic, oc) = (cs.n, cs.h, cs.w, cs.ic, cs.oc);
        let iv = Nhwc {
            n,
            h,
            w,
            c: ic,
            stride: ic + cs.in_pad,
        };
        let ov = Nhwc {
            n,
            h,
            w,
            c: oc,
            stride: oc + cs.out_pad,
        };
        let x = test_values(iv.min_len(), cs.seed, 1.0);
        let scale = (2.0 / (9.0 * ic as f32)).sqrt();
        let wt = test_values(oc * ic * 9, cs.seed + 1, scale * 3f32.sqrt());
        let bias = test_values(oc, cs.seed + 2, 0.1);
        let res = test_values(ov.min_len(), cs.seed + 3, 1.0);
        let ep = Epilogue {
            bias: Some(&bias),
            act: cs.act,
            residual: if cs.residual {
                Some((&res, ov.stride))
            } else {
                None
            },
        };
        let mut want = vec![0.0; ov.min_len()];
        conv2d_ref(
            &x,
            iv,
            &wt,
            oc,
            1,
            ConvGeom::square(3, 1, 1),
            &ep,
            &mut want,
            ov,
        );
        let total = n * h;
        // Splits: whole; halves; a split off a tile boundary; three uneven parts.
        let splits: Vec<Vec<usize>> = vec![
            vec![0, total],
            vec![0, total / 2, total],
            vec![0, (total / 3).max(1).min(total), total],
            vec![0, 1.min(total), (total * 2 / 3).max(1).min(total), total],
        ];
        let mut worst = 0.0f32;
        for isa in Isa::supported() {
            for variant in [Variant::F4x4, Variant::F2x2] {
                let ww = WinogradWeights::from_oihw_variant(&wt, oc, ic, variant, isa);
                for cuts in &splits {
                    let mut got = vec![f32::NAN; ov.min_len()];
                    // Untouched padding channels must stay untouched.
                    for (i, g) in got.iter_mut().enumerate() {
                        if i % ov.stride >= oc {
                            *g = 7.0;
                        }
                    }
                    for part in cuts.windows(2) {
                        let rows = part[0]..part[1];
                        if rows.is_empty() {
                            continue;
                        }
                        let p0 = rows.start * w;
                        let mut scratch = vec![0.0; winograd_scratch_len(&ww, iv, rows.len())];
                        let ep_part = Epilogue {
                            residual: ep.residual.map(|(r, rs)| (&r[p0 * rs..], rs)),
                            ..ep
                        };
                        conv2d_winograd_f32(
                            isa,
                            &x,
                            iv,
                            &ww,
                            &ep_part,
                            &mut got[p0 * ov.stride..],
                            ov,
                            rows,
                            &mut scratch,
                        );
                    }
                    for (i, g) in got.iter().enumerate() {
                        if i % ov.stride >= oc {
                            assert_eq!(*g, 7.0, "padding channel written");
                        } else {
                            assert!(!g.is_nan(), "output {i} not written");
                        }
                    }
                    let e = rel_err(&got, &want, oc, ov.stride);
                    let bound = match variant {
                        Variant::F4x4 => 2e-5,
                        Variant::F2x2 => 5e-6,
                    };
                    assert!(
                        e <= bound,
                        "n{n} {h}x{w} ic{ic} oc{oc} {isa} {variant:?} cuts {cuts:?}: err {e}"
                    );
                    worst = worst.max(e);
                }
            }
        }
        worst
    }

    /// The f16 error budget (max-abs over max |ref|, against `conv2d_f16_ref`, which
    /// rounds the weights and the output to half but computes in f32): 2e-3 as the
    /// f16 implicit GEMM, except `F(4x4)` with half-stored transformed weights, whose
    /// rounding the output transform amplifies (measured up to 8.5e-3 over the shape
    /// sweep, 4-6e-3 on the ResNet18 channel counts: see the output of
    /// `conv_winograd_f16_accuracy_resnet_channels`), hence 1e-2.
    fn bound_f16(variant: Variant, half_u: bool) -> f32 {
        if variant == Variant::F4x4 && half_u {
            1e-2
        } else {
            2e-3
        }
    }

    /// [`check`] for the f16 entry point on every supported [`HalfPath`]: f16 input,
    /// residual and output, transformed weights stored in half and in f32; returns
    /// the worst error per (variant, storage): `[F4x4 half, F2x2 half, F4x4 f32,
    /// F2x2 f32]`.
    fn check_f16(cs: &Case) -> [f32; 4] {
        use crate::conv_igemm_f16::conv2d_f16_ref;
        use crate::epilogue_f16::testing::{rel_err_f16, to_f16};
        let (n, h, w, ic, oc) = (cs.n, cs.h, cs.w, cs.ic, cs.oc);
        let iv = Nhwc {
            n,
            h,
            w,
            c: ic,
            stride: ic + cs.in_pad,
        };
        let ov = Nhwc {
            n,
            h,
            w,
            c: oc,
            stride: oc + cs.out_pad,
        };
        let x = to_f16(&test_values(iv.min_len(), cs.seed, 1.0));
        let scale = (2.0 / (9.0 * ic as f32)).sqrt();
        let wt = test_values(oc * ic * 9, cs.seed + 1, scale * 3f32.sqrt());
        let bias = test_values(oc, cs.seed + 2, 0.1);
        let res = to_f16(&test_values(ov.min_len(), cs.seed + 3, 1.0));
        let ep = EpilogueF16 {
            bias: Some(&bias),
            act: cs.act,
            residual: cs.residual.then_some((&res[..], ov.stride)),
        };
        let fill = f16::from_f32(7.0);
        let mut want = vec![fill; ov.min_len()];
        let geom = ConvGeom::square(3, 1, 1);
        conv2d_f16_ref(&x, iv, &wt, oc, 1, geom, &ep, &mut want, ov);
        let total = n * h;
        let splits: Vec<Vec<usize>> = vec![
            vec![0, total],
            vec![0, (total / 3).max(1).min(total), total],
        ];
        let mut worst = [0.0f32; 4];
        let kinds = [
            (Variant::F4x4, true),
            (Variant::F2x2, true),
            (Variant::F4x4, false),
            (Variant::F2x2, false),
        ];
        for path in HalfPath::supported() {
            for (vi, &(variant, half_u)) in kinds.iter().enumerate() {
                let ww = if half_u {
                    WinogradWeights::from_oihw_variant_f16(&wt, oc, ic, variant, path)
                } else {
                    WinogradWeights::from_oihw_variant(&wt, oc, ic, variant, path.isa())
                };
                let u_bytes = if half_u { 2 } else { 4 };
                assert_eq!(
                    ww.weight_bytes(),
                    variant.points() * ic * ww.ocp() * u_bytes
                );
                for cuts in &splits {
                    let mut got = vec![fill; ov.min_len()];
                    for part in cuts.windows(2) {
                        let rows = part[0]..part[1];
                        if rows.is_empty() {
                            continue;
                        }
                        let p0 = rows.start * w;
                        let mut scratch = vec![0.0; winograd_scratch_len(&ww, iv, rows.len())];
                        let ep_part = EpilogueF16 {
                            residual: ep.residual.map(|(r, rs)| (&r[p0 * rs..], rs)),
                            ..ep
                        };
                        conv2d_winograd_f16(
                            path,
                            &x,
                            iv,
                            &ww,
                            &ep_part,
                            &mut got[p0 * ov.stride..],
                            ov,
                            rows,
                            &mut scratch,
                        );
                    }
                    // Padding channels are untouched (both hold `fill`), so the
                    // whole-buffer error measures the valid channels.
                    let e = rel_err_f16(&got, &want);
                    assert!(
                        e <= bound_f16(variant, half_u),
                        "f16 n{n} {h}x{w} ic{ic} oc{oc} {path} {variant:?} half U {half_u} \
                         cuts {cuts:?}: err {e}"
                    );
                    worst[vi] = worst[vi].max(e);
                }
            }
        }
        worst
    }

    #[test]
    fn conv_winograd_matches_reference_over_shapes() {
        let sizes = [1usize, 2, 3, 4, 5, 7, 8, 13, 16, 33];
        let chans = [1usize, 3, 8, 13, 16, 17, 64, 70];
        let acts = Activation::ALL;
        let mut seed = 1u32;
        let mut worst = 0.0f32;
        let mut worst16 = [0.0f32; 4];
        // Every image size with a rotating channel pair; every channel pair on a few
        // sizes. Larger sizes with the largest channel counts are left to the ResNet
        // test below to keep the reference fast.
        for (si, &h) in sizes.iter().enumerate() {
            for (wi, &w) in sizes.iter().enumerate() {
                if (si + wi) % 3 != 0 && h != w {
                    continue;
                }
                seed += 1;
                let ic = chans[(si + 2 * wi) % 6];
                let oc = chans[(3 * si + wi + 1) % 6];
                let cs = Case {
                    n: 1 + (seed as usize % 2),
                    h,
                    w,
                    ic,
                    oc,
                    in_pad: seed as usize % 3,
                    out_pad: (seed as usize % 2) * 5,
                    residual: seed.is_multiple_of(2),
                    act: acts[seed as usize % 4],
                    seed,
                };
                worst = worst.max(check(&cs));
                for (w16, e) in worst16.iter_mut().zip(check_f16(&cs)) {
                    *w16 = w16.max(e);
                }
            }
        }
        for &ic in &chans {
            for &oc in &chans {
                for &(h, w) in &[(5usize, 7usize), (8, 8), (13, 4)] {
                    seed += 1;
                    let cs = Case {
                        n: 1 + (seed as usize % 2),
                        h,
                        w,
                        ic,
                        oc,
                        in_pad: seed as usize % 4,
                        out_pad: (seed as usize % 3) * 2,
                        residual: !seed.is_multiple_of(3),
                        act: acts[seed as usize % 4],
                        seed,
                    };
                    worst = worst.max(check(&cs));
                    for (w16, e) in worst16.iter_mut().zip(check_f16(&cs)) {
                        *w16 = w16.max(e);
                    }
                }
            }
        }
        eprintln!("conv_winograd worst relative error over shapes: {worst:e}");
        eprintln!(
            "conv_winograd f16 worst error over shapes: half U F4x4 {:.2e} F2x2 {:.2e}, \
             f32 U F4x4 {:.2e} F2x2 {:.2e}",
            worst16[0], worst16[1], worst16[2], worst16[3]
        );
    }

    /// The ResNet18 channel counts at small sizes, where F(4x4) accumulates the most
    /// rounding (long reductions).
    #[test]
    fn conv_winograd_accuracy_resnet_channels() {
        let mut worst = 0.0f32;
        for (i, &(c, hw)) in [(64usize, 16usize), (128, 12), (256, 8), (512, 8)]
            .iter()
            .enumerate()
        {
            let cs = Case {
                n: 1,
                h: hw,
                w: hw,
                ic: c,
                oc: c,
                in_pad: 0,
                out_pad: 0,
                residual: i % 2 == 0,
                act: Activation::None,
                seed: 900 + i as u32,
            };
            let e = check(&cs);
            eprintln!("conv_winograd {c}ch {hw}x{hw}: worst relative error {e:e}");
            worst = worst.max(e);
        }
        eprintln!("conv_winograd worst relative error, ResNet channels: {worst:e}");
    }

    /// The f16 path on the ResNet18 channel counts, signed and ReLU-like (as the
    /// network feeds it) inputs: the measurement behind [`bound_f16`].
    #[test]
    fn conv_winograd_f16_accuracy_resnet_channels() {
        for (i, &(c, hw)) in [(64usize, 16usize), (128, 12), (256, 8), (512, 8)]
            .iter()
            .enumerate()
        {
            let cs = Case {
                n: 1,
                h: hw,
                w: hw,
                ic: c,
                oc: c,
                in_pad: 0,
                out_pad: 0,
                residual: i % 2 == 0,
                act: Activation::Relu,
                seed: 950 + i as u32,
            };
            let [h4, h2, s4, s2] = check_f16(&cs);
            eprintln!(
                "conv_winograd f16 {c}ch {hw}x{hw}: half U F4x4 {h4:.2e} F2x2 {h2:.2e}, \
                 f32 U F4x4 {s4:.2e} F2x2 {s2:.2e}"
            );
        }
    }

    /// Error against an f64 reference (the f32 reference has its own rounding), on
    /// the ResNet18 channel counts with He-scaled weights: the engine's budget.
    #[test]
    fn conv_winograd_accuracy_vs_f64() {
        for &(c, hw) in &[(64usize, 16usize), (256, 8), (512, 8)] {
            let (ic, oc) = (c, c);
            let iv = Nhwc::dense(1, hw, hw, ic);
            let ov = Nhwc::dense(1, hw, hw, oc);
            let x = test_values(iv.min_len(), 3, 1.0);
            let scale = (2.0 / (9.0 * ic as f32)).sqrt() * 3f32.sqrt();
            let wt = test_values(oc * ic * 9, 4, scale);
            let mut want = vec![0.0f64; ov.min_len()];
            for y in 0..hw {
                for xx in 0..hw {
                    for o in 0..oc {
                        let mut s = 0.0f64;
                        for ky in 0..3 {
                            for kx in 0..3 {
                                let (iy, ix) = (y + ky, xx + kx);
                                if iy < 1 || ix < 1 || iy > hw || ix > hw {
                                    continue;
                                }
                                let pix = ((iy - 1) * hw + ix - 1) * ic;
                                for i in 0..ic {
                                    let wv = wt[((o * ic + i) * 3 + ky) * 3 + kx];
                                    s += x[pix + i] as f64 * wv as f64;
                                }
                            }
                        }
                        want[(y * hw + xx) * oc + o] = s;
                    }
                }
            }
            let den = want.iter().fold(0.0f64, |a, b| a.max(b.abs()));
            for isa in Isa::supported() {
                for v in [Variant::F4x4, Variant::F2x2] {
                    let ww = WinogradWeights::from_oihw_variant(&wt, oc, ic, v, isa);
                    let mut got = vec![0.0; ov.min_len()];
                    let mut s = vec![0.0; winograd_scratch_len(&ww, iv, hw)];
                    let ep = Epilogue::none();
                    conv2d_winograd_f32(isa, &x, iv, &ww, &ep, &mut got, ov, 0..hw, &mut s);
                    let e = got
                        .iter()
                        .zip(&want)
                        .fold(0.0f64, |a, (g, w)| a.max((*g as f64 - w).abs()))
                        / den;
                    eprintln!("conv_winograd {c}ch {hw}x{hw} {isa} {v:?}: error vs f64 {e:e}");
                    assert!(e < 1e-5, "{c}ch {isa} {v:?}: {e}");
                }
            }
        }
    }

    #[test]
    fn conv_winograd_applicability() {
        assert!(winograd_applicable(&ConvGeom::square(3, 1, 1), 1));
        assert!(!winograd_applicable(&ConvGeom::square(3, 1, 1), 2));
        assert!(!winograd_applicable(&ConvGeom::square(3, 2, 1), 1));
        assert!(!winograd_applicable(&ConvGeom::square(3, 1, 0), 1));
        assert!(!winograd_applicable(&ConvGeom::square(5, 1, 2), 1));
        let mut g = ConvGeom::square(3, 1, 1);
        g.dh = 2;
        assert!(!winograd_applicable(&g, 1));
        assert_eq!(winograd_variant_for(64, 64, 64, 64), Some(Variant::F4x4));
        assert_eq!(winograd_variant_for(512, 512, 8, 8), Some(Variant::F2x2));
        assert_eq!(winograd_variant_for(3, 64, 64, 64), None);
    }
}
