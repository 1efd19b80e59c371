//! The planner: from an optimised [`Graph`] to an executable [`Plan`] for one batch
//! size and input size.
//!
//! It resolves every tensor's shape, picks a kernel per node for the chosen ISA and
//! packs its weights once, and lays out all activations in one arena:
//!
//! * **Layout: NHWC.** Channels innermost means a SIMD vector covers consecutive
//!   channels of one pixel, so 1x1 convolutions are plain GEMMs over pixels, depthwise
//!   convolutions vectorise over channels without any transposition, and a channel
//!   slice of a tensor is just a pixel stride (XNNPACK's choice; see ANCHORS.md).
//! * **Views instead of copies.** A channel slice (ShuffleNet's split) is a view of its
//!   input; a concat's inputs are written by their producers straight into their place
//!   in the concat buffer whenever the producer is a kernel with a strided output.
//!   ShuffleNetV2's `channel_shuffle(cat(a, b), 2)` (one interleave after the passes)
//!   is written by the epilogue of the 1x1 convolution that produces `b` (f32), so
//!   neither `b` nor the interleave pass exists.
//! * **Memory reuse by liveness.** Each buffer lives from the step that first writes it
//!   to the step that last reads it; buffers are placed greedily (largest first, lowest
//!   offset that does not collide with a buffer alive at the same time), so the arena
//!   is far smaller than the sum of all activations. [`Plan::arena_bytes`] reports it.

use crate::error::{Error, Result};
use crate::ir::{Graph, Op, TensorId};
use crate::model::Precision;
use crate::quant::{qplan, QParams, QuantModel};
use edgelpr_kernels::conv_igemm_f16::ConvWeightsF16;
use edgelpr_kernels::conv_igemm_f32::ConvWeights;
use edgelpr_kernels::conv_stem_f32::StemWeights;
use edgelpr_kernels::conv_winograd_f32::{
    winograd_applicable, winograd_pays, winograd_variant_for, Variant, WinogradWeights,
};
use edgelpr_kernels::dwconv_f16::DwWeightsF16;
use edgelpr_kernels::dwconv_f32::DwWeights;
use edgelpr_kernels::expand_dw_f16::ExpandDwWeightsF16;
use edgelpr_kernels::expand_dw_f32::ExpandDwWeights;
use edgelpr_kernels::gemm_f16::{gemm_f16_interleaves, PackedBF16};
use edgelpr_kernels::gemm_f32::PackedB;
use edgelpr_kernels::isa_f16::HalfPath;
use edgelpr_kernels::qconv_igemm_u8s8::QConvWeights;
use edgelpr_kernels::qdwconv_u8s8::QDwWeights;
use edgelpr_kernels::qeltwise_u8::QAddParams;
use edgelpr_kernels::qgemm_u8s8::QPackedB;
use edgelpr_kernels::qpath::QPath;
use edgelpr_kernels::requant::QRequant;
use edgelpr_kernels::{Activation, ConvGeom, Isa, Nhwc};
use std::sync::Arc;

/// Arena offsets are multiples of this many bytes (one cache line, one zmm register).
pub const ARENA_ALIGN: usize = 64;

/// The storage type of an activation in the arena.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Elem {
    /// IEEE single.
    F32,
    /// IEEE half.
    F16,
    /// Quantised unsigned byte.
    U8,
}

impl Elem {
    /// Bytes per element.
    pub fn size(self) -> usize {
        match self {
            Elem::F32 => 4,
            Elem::F16 => 2,
            Elem::U8 => 1,
        }
    }
}

/// Largest activation buffer, in bytes (1 TiB): far beyond any real plan.
const MAX_BUFFER: usize = 1 << 40;

/// What a plan is built for.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct PlanOptions {
    /// Images per run.
    pub batch: usize,
    /// Input channels: 3, or 1 for a BEV image the network would see replicated to 3
    /// (the first convolution's weights are then summed over input channels: exact,
    /// and a third of the work).
    pub in_channels: usize,
    /// Input height.
    pub height: usize,
    /// Input width.
    pub width: usize,
    /// Kernel path.
    pub isa: Isa,
    /// Keep the graph's taps (intermediate module outputs) readable after a run.
    pub keep_taps: bool,
    /// Keep every tensor readable after a run (no memory reuse): what calibration
    /// needs to see all activations of one run.
    pub keep_all: bool,
    /// Weights and activations in f32 or f16 (int8 plans are built by
    /// [`crate::quant`]).
    pub precision: Precision,
    /// Use Winograd F(4x4,3x3) / F(2x2,3x3) for 3x3 stride-1 convolutions where it
    /// applies (f32 only).
    pub winograd: bool,
}

/// Where a tensor lives: a byte offset in the arena, its NHWC view (in elements) and
/// its element type.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Region {
    /// First element, in bytes from the arena start (a multiple of the element size).
    pub offset: usize,
    /// Shape and pixel stride, in elements.
    pub view: Nhwc,
    /// Element type.
    pub elem: Elem,
}

impl Region {
    /// Arena byte range `[start, end)` this region touches.
    pub fn span(&self) -> (usize, usize) {
        (
            self.offset,
            self.offset + self.view.min_len() * self.elem.size(),
        )
    }

    /// The same region starting `pixels` pixels later (a thread's share of it).
    pub fn skip_pixels(&self, pixels: usize) -> usize {
        self.offset + pixels * self.view.stride * self.elem.size()
    }
}

/// Packed weights of a dense (implicit-GEMM) convolution, per precision.
#[derive(Clone, Debug)]
pub enum ConvW {
    /// f32.
    F32(ConvWeights),
    /// f16.
    F16(ConvWeightsF16),
}

/// Packed weights of a GEMM (pointwise conv, linear), per precision.
#[derive(Clone, Debug)]
pub enum GemmW {
    /// f32.
    F32(PackedB),
    /// f16.
    F16(PackedBF16),
}

/// Packed weights of a depthwise convolution, per precision.
#[derive(Clone, Debug)]
pub enum DwW {
    /// f32.
    F32(DwWeights),
    /// f16, with the path the plan runs it on.
    F16(DwWeightsF16, HalfPath),
}

/// Packed weights of a fused expansion + depthwise pair, per precision.
#[derive(Clone, Debug)]
pub enum ExpandDwW {
    /// f32.
    F32(ExpandDwWeights),
    /// f16 (the GEMM and the depthwise conv each on the path its unfused step takes).
    F16(ExpandDwWeightsF16),
}

/// Packed s8 weights of an int8 convolution (with the folded i32 bias).
#[derive(Clone, Debug)]
pub enum QConvW {
    /// Dense KxK implicit GEMM.
    Dense(QConvWeights),
    /// 1x1 stride-1: a GEMM over pixels.
    Pointwise(QPackedB),
    /// Depthwise.
    Depthwise(QDwWeights),
}

/// The kernel a step runs, with its packed weights.
#[derive(Clone, Debug)]
pub enum Kernel {
    /// int8 convolution: u8 in, requantised u8 out.
    QConv {
        /// Packed weights.
        w: QConvW,
        /// Requantisation (ReLU fused as the clamp, hardswish / hardsigmoid in f32
        /// before the rounding).
        rq: QRequant,
    },
    /// Quantised `act(a + b)`.
    QAdd(QAddParams),
    /// Quantised global average pooling.
    QGap {
        /// Input zero point.
        in_zp: u8,
        /// `in_scale / (h * w * out_scale)`.
        mult: f32,
        /// Output zero point.
        out_zp: u8,
    },
    /// Global average pooling of a u8 tensor into f32 (for a float reader).
    QGapF32 {
        /// Input zero point.
        in_zp: u8,
        /// `in_scale / (h * w)`.
        scale: f32,
    },
    /// Quantised squeeze-excitation `x * s`.
    QScale {
        /// `x`'s zero point.
        x_zp: u8,
        /// `s`'s zero point.
        s_zp: u8,
        /// `x_scale * s_scale / out_scale`.
        k: f32,
        /// Output zero point.
        out_zp: u8,
    },
    /// f32 -> u8.
    Quantize(QParams),
    /// u8 -> f32.
    Dequantize(QParams),
    /// Dense KxK (or strided 1x1) convolution as an implicit GEMM.
    Conv {
        /// Packed weights.
        w: ConvW,
        /// Folded bias.
        bias: Option<Vec<f32>>,
        /// Fused activation.
        act: Activation,
    },
    /// Direct convolution over few input channels (the first layer, f32).
    Stem {
        /// Packed weights.
        w: StemWeights,
        /// Folded bias.
        bias: Option<Vec<f32>>,
        /// Fused activation.
        act: Activation,
    },
    /// 3x3 stride-1 convolution by Winograd's minimal filtering (f32 or f16 tensors).
    Winograd {
        /// Transformed weights.
        w: WinogradWeights,
        /// Folded bias.
        bias: Option<Vec<f32>>,
        /// Fused activation.
        act: Activation,
    },
    /// A 1x1 stride-1 convolution whose output `b` only the two-way interleave after
    /// it reads: its GEMM epilogue writes `channel_shuffle(cat(a, b), 2)` with `a =
    /// inputs[1]`, so `b` is never stored and no interleave pass runs (f16: only on
    /// the f32-compute GEMM paths).
    PointwiseInterleave {
        /// Packed `[in][out]` weights.
        w: GemmW,
        /// Folded bias.
        bias: Option<Vec<f32>>,
        /// Fused activation (applied to `b`).
        act: Activation,
    },
    /// 1x1 stride-1 convolution: a GEMM over pixels.
    Pointwise {
        /// Packed `[in][out]` weights.
        w: GemmW,
        /// Folded bias.
        bias: Option<Vec<f32>>,
        /// Fused activation.
        act: Activation,
    },
    /// Depthwise convolution.
    Depthwise {
        /// Packed weights.
        w: DwW,
        /// Folded bias.
        bias: Option<Vec<f32>>,
        /// Fused activation.
        act: Activation,
    },
    /// A pointwise expansion and the depthwise convolution that alone reads it: the
    /// expanded tensor exists only as per-thread bands of rows (`expand_dw_f32`,
    /// `expand_dw_f16`).
    ExpandDw {
        /// Packed weights of both.
        w: ExpandDwW,
        /// The expansion's folded bias.
        pw_bias: Option<Vec<f32>>,
        /// The expansion's activation.
        pw_act: Activation,
        /// The depthwise conv's folded bias.
        bias: Option<Vec<f32>>,
        /// The depthwise conv's activation.
        act: Activation,
    },
    /// Max pooling.
    MaxPool(ConvGeom),
    /// Global average pooling.
    GlobalAvgPool,
    /// `act(a + b)`.
    Add(Activation),
    /// Copies the input into channels `ch0..` of the output (the part of a concat no
    /// producer could write in place).
    CopyChannels(usize),
    /// Channel shuffle.
    Shuffle(usize),
    /// Two-way channel interleave (concat + shuffle).
    Interleave,
    /// Squeeze-excitation scaling (`inputs = [x, s]`).
    Scale,
    /// Copy (converting to f32) then L2-normalise each image's vector.
    L2Norm,
}

impl Kernel {
    /// Short name for listings.
    pub fn name(&self) -> &'static str {
        match self {
            Kernel::Conv { .. } => "conv_igemm",
            Kernel::Winograd { .. } => "winograd",
            Kernel::Stem { .. } => "conv_stem",
            Kernel::Pointwise { .. } => "gemm",
            Kernel::PointwiseInterleave { .. } => "gemm_interleave",
            Kernel::Depthwise { .. } => "dwconv",
            Kernel::ExpandDw { .. } => "expand_dw",
            Kernel::MaxPool(_) => "maxpool",
            Kernel::GlobalAvgPool => "gap",
            Kernel::Add(_) => "add",
            Kernel::CopyChannels(_) => "copy",
            Kernel::Shuffle(_) => "shuffle",
            Kernel::Interleave => "interleave",
            Kernel::Scale => "scale",
            Kernel::L2Norm => "l2norm",
            Kernel::QConv {
                w: QConvW::Dense(_),
                ..
            } => "qconv_igemm",
            Kernel::QConv {
                w: QConvW::Pointwise(_),
                ..
            } => "qgemm",
            Kernel::QConv {
                w: QConvW::Depthwise(_),
                ..
            } => "qdwconv",
            Kernel::QAdd(_) => "qadd",
            Kernel::QGap { .. } => "qgap",
            Kernel::QGapF32 { .. } => "qgap_f32",
            Kernel::QScale { .. } => "qscale",
            Kernel::Quantize(_) => "quantize",
            Kernel::Dequantize(_) => "dequantize",
        }
    }
}

/// One scheduled kernel call.
#[derive(Clone, Debug)]
pub struct Step {
    /// Source node name.
    pub name: String,
    /// What runs (shared: a micro-batched engine's batched tail runs the one-image
    /// plan's kernels, packed weights and all, on a plan for a group of images).
    pub kernel: Arc<Kernel>,
    /// Regions read (the residual, if any, last).
    pub inputs: Vec<Region>,
    /// Region written.
    pub output: Region,
    /// Multiply-accumulates of this step (whole batch).
    pub macs: u64,
}

/// An executable plan: steps in order, and the arena layout they share.
#[derive(Clone, Debug)]
pub struct Plan {
    /// What it was built for.
    pub options: PlanOptions,
    /// The f16 kernel path (meaningful for f16 plans).
    pub half: HalfPath,
    /// The int8 kernel path (meaningful for int8 plans).
    pub qpath: QPath,
    /// The input's quantisation when the input is stored as u8 (int8 plans; a
    /// 1-channel input is then replicated to the model's 3 channels).
    pub input_q: Option<QParams>,
    /// Kernel calls in execution order.
    pub steps: Vec<Step>,
    /// Arena length in bytes.
    pub arena_len: usize,
    /// Where the (NHWC-converted) input goes.
    pub input: Region,
    /// Named outputs (`descriptor`, `descriptor_l2`), as `[n, 1, 1, d]` regions.
    pub outputs: Vec<(String, Region)>,
    /// Every tensor's region, by tensor id (when [`PlanOptions::keep_all`]).
    pub tensors: Vec<(TensorId, Region)>,
    /// Quantisation parameters by tensor id, so that u8 tensors of an int8 plan built
    /// with [`PlanOptions::keep_all`] read back dequantised (empty otherwise).
    pub tensor_q: Vec<QParams>,
    /// Named taps (when [`PlanOptions::keep_taps`]).
    pub taps: Vec<(String, Region)>,
    /// Sum of all activation buffer sizes without reuse, in bytes (for reports).
    pub unshared_len: usize,
    /// The first convolution over one input channel, for runs whose three input
    /// channels turn out to be one image replicated (see [`MonoStem`]).
    pub mono: Option<MonoStem>,
}

/// A 3-channel f32 plan's first convolution as a 1-channel one, for inputs whose
/// three channels are bit for bit the same image (a BEV image replicated, as the
/// networks are fed): the executor checks each run's input and, when every image is
/// replicated, writes only its first channel and runs this step in place of step
/// `index`. It is planned as in a plan built with [`PlanOptions::in_channels`] = 1
/// (weights summed over the input channels, the kernel that plan picks), so its results
/// are that plan's, bit for bit; a third of the first layer's work. Built only where
/// nothing but that conv reads the input and the plan keeps no intermediate tensors
/// readable.
#[derive(Clone, Debug)]
pub struct MonoStem {
    /// The step it replaces.
    pub index: usize,
    /// The replacement: same output, 1-channel weights, reading its one input (where
    /// the 1-channel input goes): dense `[n, h, w, 1]` from the start of
    /// [`Plan::input`].
    pub step: Step,
}

impl Plan {
    /// Arena size in bytes.
    pub fn arena_bytes(&self) -> usize {
        self.arena_len
    }

    /// Total multiply-accumulates per run.
    pub fn macs(&self) -> u64 {
        self.steps.iter().map(|s| s.macs).sum()
    }

    /// The region of output `name`.
    pub fn output(&self, name: &str) -> Option<Region> {
        self.outputs
            .iter()
            .chain(&self.taps)
            .find(|(n, _)| n == name)
            .map(|&(_, r)| r)
    }
}

/// Spatial size `(h, w)` of every tensor for an `h x w` input; errors name the node
/// whose window no longer fits.
pub fn infer_sizes(g: &Graph, h: usize, w: usize) -> Result<Vec<(usize, usize)>> {
    let mut sizes = vec![(0usize, 0usize); g.tensors.len()];
    sizes[g.input] = (h, w);
    for n in &g.nodes {
        let (ih, iw) = sizes[n.inputs[0]];
        let fit = |geom: &ConvGeom| {
            geom.output_size(ih, iw).ok_or_else(|| {
                Error::input(format!(
                    "input {h}x{w} is too small: layer `{}` gets {ih}x{iw}, smaller than its {}x{} window",
                    n.name, geom.kh, geom.kw
                ))
            })
        };
        sizes[n.output] = match &n.op {
            Op::Conv(c) => fit(&c.geom)?,
            Op::MaxPool(geom) => fit(geom)?,
            Op::GlobalAvgPool | Op::Linear { .. } | Op::L2Norm => (1, 1),
            _ => (ih, iw),
        };
        // Extra inputs must match the output: a fused residual is added to the conv's
        // output, which an even kernel or a stride makes smaller than its input.
        let out = sizes[n.output];
        for &i in &n.inputs[1..] {
            let s = sizes[i];
            let ok = match n.op {
                Op::ScaleChannels => s == (1, 1),
                _ => s == out,
            };
            if !ok {
                return Err(Error::model(format!(
                    "layer `{}`: inputs have different sizes {:?} and {:?}",
                    n.name, out, s
                )));
            }
        }
    }
    Ok(sizes)
}

/// Where each tensor's storage comes from.
#[derive(Clone, Copy, Debug)]
struct Alias {
    root: TensorId,
    ch0: usize,
}

/// Builds a plan for `g` (already optimised) with `opts` (f32 or f16).
pub fn build_plan(g: &Graph, opts: PlanOptions) -> Result<Plan> {
    if opts.precision == Precision::Int8 {
        return Err(Error::input(
            "int8 plans are built from a quantised model (see `edgelpr calibrate`)",
        ));
    }
    build_plan_inner(g, opts, None)
}

/// Builds an int8 plan for a quantised model (see [`crate::quant::qplan`]).
pub fn build_qplan(qm: &QuantModel, opts: PlanOptions) -> Result<Plan> {
    let low = qplan::lower(qm)?;
    let opts = PlanOptions {
        precision: Precision::Int8,
        keep_taps: false,
        winograd: false,
        ..opts
    };
    build_plan_inner(&low.graph, opts, Some((&low, qm)))
}

fn build_plan_inner(
    g: &Graph,
    opts: PlanOptions,
    q: Option<(&qplan::Lowered, &QuantModel)>,
) -> Result<Plan> {
    if opts.batch == 0 {
        return Err(Error::input("batch size must be at least 1"));
    }
    let elem_of = |t: TensorId| q.map(|(l, _)| l.elem[t]);
    let input_u8 = elem_of(g.input) == Some(Elem::U8);
    let model_c = g.channels(g.input);
    if opts.in_channels != model_c && !(opts.in_channels == 1 && model_c == 3) {
        return Err(Error::input(format!(
            "input has {} channels; the model takes {model_c} (or 1, a BEV image it would see replicated)",
            opts.in_channels
        )));
    }
    let sizes = infer_sizes(g, opts.height, opts.width)?;
    let nt = g.tensors.len();
    let chans = |t: TensorId| {
        if t == g.input && !input_u8 {
            opts.in_channels
        } else {
            g.channels(t)
        }
    };

    // Aliases: slices view their input; concat inputs produced by a strided-output
    // kernel, read nowhere else, are written in place.
    let uses = g.use_counts();
    let mut alias: Vec<Alias> = (0..nt).map(|t| Alias { root: t, ch0: 0 }).collect();
    let mut in_place = vec![false; nt];
    for n in g.nodes.iter().rev() {
        if let Op::Concat = n.op {
            let mut ch0 = 0;
            for &i in &n.inputs {
                let writes_strided = g
                    .producer(i)
                    .is_some_and(|p| matches!(g.nodes[p].op, Op::Conv(_)));
                let same_elem = elem_of(i) == elem_of(n.output);
                if writes_strided && same_elem && uses[i] == 1 && !g.is_observed(i) && !in_place[i]
                {
                    in_place[i] = true;
                    alias[i] = Alias {
                        root: n.output,
                        ch0,
                    };
                }
                ch0 += g.channels(i);
            }
        }
    }
    for n in &g.nodes {
        if let Op::Slice { start } = n.op {
            alias[n.output] = Alias {
                root: n.inputs[0],
                ch0: start,
            };
        }
    }
    // Resolve chains (slice of a slice, concat into a concat).
    for t in 0..nt {
        let mut a = alias[t];
        while a.root != t && alias[a.root].root != a.root {
            let up = alias[a.root];
            a = Alias {
                root: up.root,
                ch0: up.ch0 + a.ch0,
            };
        }
        alias[t] = a;
    }

    // Native AVX512-FP16 GEMMs sum 16-product chunks in half precision; on the
    // MobileNetV3 fixture that takes the descriptor to 1.6e-2 relative error, past
    // the 1e-2 bound, and even on only its K <= 24 pointwise layers to 1.1e-2
    // (BENCHMARKS.md). The f32-accumulating AVX-512 path stays at 7.9e-3, near the
    // f16-storage floor, so f16 plans use it on such CPUs too; with AMX-BF16 they use
    // the exact bf16 hi/lo split path (6.4e-3).
    let half = match HalfPath::best_for(opts.isa) {
        HalfPath::Avx512Fp16 => HalfPath::Avx512,
        p => p,
    };
    // Pointwise expansions fused into the depthwise conv after them, and pointwise
    // convs fused into the interleave after them: their output is never stored (no
    // buffer, no liveness).
    let mut fused = fused_expansions(g, &sizes, &opts, q.is_some(), &uses, &alias);
    let interleaved = fused_interleaves(g, &sizes, &opts, half, q.is_some(), &uses, &alias);
    fused.iter_mut().zip(interleaved).for_each(|(f, i)| *f |= i);
    let mut unstored = vec![false; nt];
    for (i, n) in g.nodes.iter().enumerate() {
        if fused[i] {
            unstored[n.output] = true;
        }
    }

    // Liveness per root, in step numbers (step 0 = input conversion, node i = step i + 1).
    let forever = usize::MAX;
    let mut first = vec![forever; nt];
    let mut last = vec![0usize; nt];
    let touch = |t: TensorId, s: usize, first: &mut [usize], last: &mut [usize]| {
        let r = alias[t].root;
        first[r] = first[r].min(s);
        last[r] = last[r].max(s);
    };
    touch(g.input, 0, &mut first, &mut last);
    for (i, n) in g.nodes.iter().enumerate() {
        // A fused node's input is read by the step of the node after it.
        let step = i + 1 + fused[i] as usize;
        for &t in n.inputs.iter().filter(|&&t| !unstored[t]) {
            touch(t, step, &mut first, &mut last);
        }
        if !unstored[n.output] {
            touch(n.output, i + 1, &mut first, &mut last);
        }
    }
    let observed: Vec<TensorId> = g
        .outputs
        .iter()
        .chain(if opts.keep_taps { &g.taps[..] } else { &[] })
        .map(|&(_, t)| t)
        .collect();
    for &t in &observed {
        last[alias[t].root] = forever;
    }
    if opts.keep_all {
        last.iter_mut().for_each(|l| *l = forever);
    }

    // Place roots: largest first, lowest non-colliding offset.
    let l2_outputs: Vec<TensorId> = g
        .nodes
        .iter()
        .filter(|n| matches!(n.op, Op::L2Norm))
        .map(|n| n.output)
        .collect();
    let elem = |t: TensorId| match opts.precision {
        _ if q.is_some() => elem_of(t).unwrap_or(Elem::F32),
        Precision::F16 if !l2_outputs.contains(&t) => Elem::F16,
        Precision::F16 | Precision::F32 => Elem::F32,
        Precision::Int8 => Elem::U8,
    };
    let mut roots: Vec<TensorId> = (0..nt)
        .filter(|&t| alias[t].root == t && first[t] != forever)
        .collect();
    // Buffer sizes, checked: a huge input size or channel count is an error, not a
    // wrapped (release) or panicking (debug) product. Capping each buffer at 2^40 bytes
    // also keeps every offset sum below usize::MAX.
    let mut lens = vec![0usize; nt];
    for &t in &roots {
        let (h, w) = sizes[t];
        lens[t] = [h, w, chans(t), elem(t).size()]
            .iter()
            .try_fold(opts.batch, |a, &b| a.checked_mul(b))
            .filter(|&n| n <= MAX_BUFFER)
            .ok_or_else(|| {
                Error::input(format!(
                    "input {}x{} x batch {} is too large: `{}` would need {} x {h} x {w} x {} values",
                    opts.height, opts.width, opts.batch, g.tensors[t].name, opts.batch, chans(t)
                ))
            })?;
    }
    let root_len = |t: TensorId| lens[t];
    roots.sort_by_key(|&t| std::cmp::Reverse(root_len(t)));
    let mut placed: Vec<(usize, usize, usize, usize)> = Vec::new(); // (offset, len, first, last)
    let mut offset_of = vec![0usize; nt];
    let mut arena_len = 0;
    let mut unshared_len = 0;
    for &t in &roots {
        let len = root_len(t).div_ceil(ARENA_ALIGN) * ARENA_ALIGN;
        unshared_len += len;
        let mut clashes: Vec<(usize, usize)> = placed
            .iter()
            .filter(|p| p.2 <= last[t] && first[t] <= p.3)
            .map(|p| (p.0, p.0 + p.1))
            .collect();
        clashes.sort_unstable();
        let mut off = 0;
        for (s, e) in clashes {
            if off + len <= s {
                break;
            }
            off = off.max(e);
        }
        placed.push((off, len, first[t], last[t]));
        offset_of[t] = off;
        arena_len = arena_len.max(off + len);
    }
    let region = |t: TensorId| {
        let a = alias[t];
        let (h, w) = sizes[t];
        let e = elem(a.root);
        Region {
            offset: offset_of[a.root] + a.ch0 * e.size(),
            view: Nhwc {
                n: opts.batch,
                h,
                w,
                c: chans(t),
                stride: chans(a.root),
            },
            elem: e,
        }
    };

    // Kernels.
    // Depthwise convs of at least 32 channels run natively in half where the CPU has
    // AVX512-FP16 (32 lanes a zmm, 2-3x the f32-accumulating kernel's speed on
    // MobileNetV3's layers; fewer channels fill half a register and gain nothing).
    let dw_half = |c: usize| {
        if half.isa() == Isa::Avx512 && c >= 32 && HalfPath::Avx512Fp16.is_supported() {
            HalfPath::Avx512Fp16
        } else {
            half
        }
    };
    let qpath = QPath::best_for(opts.isa);
    let mut steps = Vec::new();
    // A 3-channel f32 plan's first conv is also planned over one channel (`Plan::mono`)
    // where nothing else reads the input and no intermediate tensor is kept readable.
    // f32 only: on the MobileNetV3 fixture the f16 plan's error to the golden went from
    // 6.7e-3 to 1.1e-2 over one channel (past the 1e-2 bound); the network amplifies
    // the first layer's changed f16 roundings (BENCHMARKS.md).
    let mono_wanted = opts.precision == Precision::F32
        && opts.in_channels == 3
        && !input_u8
        && !opts.keep_all
        && !opts.keep_taps
        && uses[g.input] == 1
        && !g.is_observed(g.input);
    let mut mono: Option<(String, Kernel, u64)> = None;
    // A fused expansion's or interleaved conv's step, waiting for the node after it.
    let mut expansion: Option<Step> = None;
    for (ni, n) in g.nodes.iter().enumerate() {
        let out = region(n.output);
        let ins: Vec<Region> = n.inputs.iter().map(|&t| region(t)).collect();
        let pixels = out.view.pixels() as u64;
        // Output rows per image: what an f16 GEMM's path depends on, so that a
        // batch's plan computes each image exactly as a one-image plan does.
        let image_pixels = out.view.h * out.view.w;
        if let Some((low, qm)) =
            q.filter(|_| out.elem == Elem::U8 || n.inputs.iter().any(|&t| elem(t) == Elem::U8))
        {
            let p = |t: TensorId| low.qp[t];
            let qk = match &n.op {
                Op::Conv(c) if out.elem == Elem::U8 => {
                    let layer = qm.layers.get(&n.name).ok_or_else(|| {
                        Error::model(format!("int8 plan: no quantised weights for `{}`", n.name))
                    })?;
                    let macs = pixels * (c.oc * (c.ic / c.groups) * c.geom.kh * c.geom.kw) as u64;
                    Some((
                        qplan::conv_kernel(
                            &n.name,
                            c,
                            layer,
                            p(n.inputs[0]),
                            p(n.output),
                            n.inputs.get(1).map(|&t| p(t)),
                            qpath,
                        )?,
                        macs,
                    ))
                }
                Op::Add(a) if out.elem == Elem::U8 => Some((
                    qplan::add_kernel(*a, p(n.inputs[0]), p(n.inputs[1]), p(n.output)),
                    0,
                )),
                Op::GlobalAvgPool if out.elem == Elem::U8 => {
                    let (h, w) = sizes[n.inputs[0]];
                    Some((qplan::gap_kernel(p(n.inputs[0]), p(n.output), h * w), 0))
                }
                Op::GlobalAvgPool if ins[0].elem == Elem::U8 => {
                    let (h, w) = sizes[n.inputs[0]];
                    let a = p(n.inputs[0]);
                    Some((
                        Kernel::QGapF32 {
                            in_zp: a.zero_point,
                            scale: (a.scale as f64 / (h * w) as f64) as f32,
                        },
                        0,
                    ))
                }
                Op::ScaleChannels if out.elem == Elem::U8 => Some((
                    qplan::scale_kernel(p(n.inputs[0]), p(n.inputs[1]), p(n.output)),
                    0,
                )),
                Op::Concat if n.inputs.len() == 1 && ins[0].elem != out.elem => {
                    let k = if out.elem == Elem::U8 {
                        Kernel::Quantize(p(n.output))
                    } else {
                        Kernel::Dequantize(p(n.inputs[0]))
                    };
                    Some((k, 0))
                }
                Op::Conv(_)
                | Op::Add(_)
                | Op::GlobalAvgPool
                | Op::ScaleChannels
                | Op::Linear { .. }
                | Op::L2Norm => {
                    return Err(Error::model(format!(
                        "internal planning error: float step `{}` reads a quantised tensor",
                        n.name
                    )))
                }
                _ => None,
            };
            if let Some((kernel, macs)) = qk {
                steps.push(Step {
                    name: n.name.clone(),
                    kernel: Arc::new(kernel),
                    inputs: ins,
                    output: out,
                    macs,
                });
                continue;
            }
        }
        let (kernel, macs) = match &n.op {
            Op::Conv(c) => {
                let first = n.inputs[0] == g.input && c.ic == 3;
                let summed = || sum_over_input_channels(&c.weight, c.oc, 3, c.geom.kh * c.geom.kw);
                // The kernel (and its MACs) for this conv over `ic` input channels.
                let plan_conv = |weight: &[f32], ic: usize| {
                    let macs = pixels * (c.oc * (ic / c.groups) * c.geom.kh * c.geom.kw) as u64;
                    let bias = c.bias.clone();
                    let (g1, act, f16) = (c.geom, c.act, opts.precision == Precision::F16);
                    let (ih, iw) = sizes[n.inputs[0]];
                    // Winograd streams its transformed weights once per call: small calls
                    // run as implicit GEMMs (`winograd_pays`: under 1024 pixels a batch on
                    // Intel, 64 an image on AMD's half-rate FMAs). f16 plans take it on
                    // every path, AMX included: ResNet18's 64x64 and 32x32 layers run
                    // 0.78-0.88 ms on it against 1.0-1.9 ms as AMX implicit GEMMs (1
                    // thread, batch 1, Sapphire Rapids).
                    let wino = opts.winograd
                        && winograd_applicable(&g1, c.groups)
                        && c.groups == 1
                        && winograd_pays(opts.batch, ih, iw);
                    // On AMX, f16 plans leave the F(2x2) layers (8x8 images) to the tile
                    // unit: ResNet18's layer4 at batch 32, 2 threads, 12.6 ms a conv as an
                    // AMX GEMM against 17 ms by Winograd (layer3's F(4x4): 10.8 against
                    // 12.7 ms, so it stays).
                    let amx_f16 = f16 && half == HalfPath::AmxBf16x3;
                    let variant = winograd_variant_for(ic, c.oc, ih, iw)
                        .filter(|&v| wino && !(amx_f16 && v == Variant::F2x2));
                    let kernel = if c.groups == ic && c.groups == c.oc && ic > 1 {
                        let w = if f16 { DwW::F16(DwWeightsF16::from_oihw(weight, ic, g1), dw_half(ic)) } else { DwW::F32(DwWeights::from_oihw(weight, ic, g1)) };
                        Kernel::Depthwise { w, bias, act }
                    } else if g1 == ConvGeom::square(1, 1, 0) && c.groups == 1 {
                        let w = if f16 { GemmW::F16(PackedBF16::from_out_in(weight, c.oc, ic, gemm_half(half, ic, c.oc, image_pixels))) } else { GemmW::F32(PackedB::from_out_in(weight, c.oc, ic, opts.isa)) };
                        Kernel::Pointwise { w, bias, act }
                    } else if let Some(v) = variant {
                        // f16: the same variant, transformed weights stored in half and
                        // widened in the tile GEMMs (half the memory of f32 ones; on the
                        // ResNet18 fixture 1.5e-3 relative to the golden vs 5.4e-4 with
                        // f32-stored ones, and faster at 32x32).
                        let w = if f16 {
                            WinogradWeights::from_oihw_variant_f16(weight, c.oc, ic, v, half)
                        } else {
                            WinogradWeights::from_oihw_variant(weight, c.oc, ic, v, opts.isa)
                        };
                        Kernel::Winograd { w, bias, act }
                    } else if StemWeights::preferred(&g1, ic, c.groups, if f16 { half.isa() } else { opts.isa }) {
                        // f16 too: f32-packed weights (a few KB), widened input rows.
                        Kernel::Stem { w: StemWeights::from_oihw(weight, c.oc, ic, g1), bias, act }
                    } else {
                        let w = if f16 {
                            let hp = conv_half(half, ic / c.groups, g1, c.oc / c.groups, image_pixels);
                            ConvW::F16(ConvWeightsF16::from_oihw(weight, c.oc, ic, c.groups, g1, hp))
                        } else {
                            ConvW::F32(ConvWeights::from_oihw(weight, c.oc, ic, c.groups, g1, opts.isa))
                        };
                        Kernel::Conv { w, bias, act }
                    };
                    (kernel, macs)
                };
                if first && opts.in_channels == 1 {
                    if c.groups != 1 {
                        return Err(Error::model(format!("`{}`: grouped first conv cannot take a 1-channel input", n.name)));
                    }
                    plan_conv(&summed(), 1)
                } else {
                    if first && c.groups == 1 && mono_wanted {
                        let (kernel, macs) = plan_conv(&summed(), 1);
                        mono = Some((n.name.clone(), kernel, macs));
                    }
                    plan_conv(&c.weight, c.ic)
                }
            }
            Op::Linear { weight, bias } => {
                let k = g.channels(n.inputs[0]);
                let w = match opts.precision {
                    Precision::F16 => GemmW::F16(PackedBF16::from_out_in(weight, out.view.c, k, gemm_half(half, k, out.view.c, image_pixels))),
                    _ => GemmW::F32(PackedB::from_out_in(weight, out.view.c, k, opts.isa)),
                };
                let kernel = Kernel::Pointwise {
                    w,
                    bias: bias.clone(),
                    act: Activation::None,
                };
                (kernel, pixels * weight.len() as u64)
            }
            Op::MaxPool(geom) => (Kernel::MaxPool(*geom), 0),
            Op::GlobalAvgPool => (Kernel::GlobalAvgPool, 0),
            Op::Add(a) => (Kernel::Add(*a), 0),
            Op::Shuffle(groups) => (Kernel::Shuffle(*groups), 0),
            Op::Interleave => (Kernel::Interleave, 0),
            Op::ScaleChannels => (Kernel::Scale, 0),
            Op::L2Norm => (Kernel::L2Norm, 0),
            Op::Slice { .. } => continue,
            Op::Concat => {
                let mut ch0 = 0;
                for (&t, r) in n.inputs.iter().zip(&ins) {
                    if !in_place[t] {
                        steps.push(Step {
                            name: format!("{} (copy {})", n.name, g.tensors[t].name),
                            kernel: Arc::new(Kernel::CopyChannels(ch0)),
                            inputs: vec![*r],
                            output: out,
                            macs: 0,
                        });
                    }
                    ch0 += r.view.c;
                }
                continue;
            }
            Op::BatchNorm(_) | Op::Act(_) => {
                return Err(Error::model(format!(
                    "layer `{}` ({}) could not be fused into a preceding convolution; this engine runs it only fused",
                    n.name,
                    n.op.kind()
                )))
            }
        };
        let step = Step {
            name: n.name.clone(),
            kernel: Arc::new(kernel),
            inputs: ins,
            output: out,
            macs,
        };
        if fused[ni] {
            expansion = Some(step);
        } else if let Some(e) = expansion.take() {
            steps.push(match *step.kernel {
                Kernel::Interleave => fuse_interleave(e, step)?,
                _ => fuse_expansion(e, step)?,
            });
        } else {
            steps.push(step);
        }
    }

    // Every kernel call must write memory disjoint from what it reads: the executor
    // relies on this to hand out a mutable output slice next to shared input slices.
    for s in &steps {
        let (os, oe) = s.output.span();
        for r in &s.inputs {
            let (is, ie) = r.span();
            if os < ie && is < oe {
                return Err(Error::model(format!(
                    "internal planning error: step `{}` overlaps its input",
                    s.name
                )));
            }
        }
        if oe > arena_len {
            return Err(Error::model(format!(
                "internal planning error: step `{}` outside the arena",
                s.name
            )));
        }
    }

    let mono = mono
        .and_then(|(name, kernel, macs)| mono_stem(&steps, region(g.input), &name, kernel, macs));
    let named =
        |list: &[(String, TensorId)]| list.iter().map(|(k, t)| (k.clone(), region(*t))).collect();
    Ok(Plan {
        mono,
        options: opts,
        half,
        qpath,
        input_q: if input_u8 {
            q.map(|(l, _)| l.qp[g.input])
        } else {
            None
        },
        input: region(g.input),
        outputs: named(&g.outputs),
        taps: if opts.keep_taps {
            named(&g.taps)
        } else {
            Vec::new()
        },
        tensors: if opts.keep_all {
            (0..nt)
                .filter(|&t| first[alias[t].root] != forever)
                .map(|t| (t, region(t)))
                .collect()
        } else {
            Vec::new()
        },
        tensor_q: match q {
            Some((l, _)) if opts.keep_all => l.qp.clone(),
            _ => Vec::new(),
        },
        steps,
        arena_len,
        unshared_len,
    })
}

/// Smallest expanded tensor (bytes per image) worth fusing its expansion into the
/// depthwise conv that reads it: a core's L2. Past it the unfused pair writes the
/// tensor to memory and reads it back (MobileNetV3's 128 x 128 x 64, 4 MB: 0.61 ->
/// 0.47 ms on 1 thread); below it the tensor stays in L2 anyway, and fusing ran
/// no faster at 1.2 MB (64 x 64 x 72) and up to 20% slower on the 16 x 16 and 8 x 8 blocks,
/// whose bands are a few pixels of GEMM each (BENCHMARKS.md).
const FUSE_MIN_BYTES: usize = 2 << 20;

/// Which nodes are pointwise expansions to fuse into the depthwise conv that follows
/// them (entry `i` for node `i`): float plans only, where the expansion's output is
/// read by that conv alone, observed nowhere (not a tap, nor kept for calibration) and
/// at least [`FUSE_MIN_BYTES`] large in the plan's precision (MobileNetV3's 128 x 128 x
/// 64 is 4 MiB in f32, 2 MiB in f16).
fn fused_expansions(
    g: &Graph,
    sizes: &[(usize, usize)],
    opts: &PlanOptions,
    quantised: bool,
    uses: &[usize],
    alias: &[Alias],
) -> Vec<bool> {
    let mut fused = vec![false; g.nodes.len()];
    let elem_bytes = match opts.precision {
        Precision::F32 => 4,
        Precision::F16 => 2,
        Precision::Int8 => return fused,
    };
    if quantised || opts.keep_all {
        return fused;
    }
    for (i, pair) in g.nodes.windows(2).enumerate() {
        let (pw, dw) = (&pair[0], &pair[1]);
        let (h, w) = sizes[pw.output];
        let bytes = h
            .saturating_mul(w)
            .saturating_mul(g.channels(pw.output))
            .saturating_mul(elem_bytes);
        let t = pw.output;
        let expansion = matches!(&pw.op, Op::Conv(c)
            if c.groups == 1 && c.geom == ConvGeom::square(1, 1, 0) && pw.inputs[0] != g.input);
        let depthwise = matches!(&dw.op, Op::Conv(c)
            if c.groups == c.ic && c.groups == c.oc && c.ic > 1);
        let alone = dw.inputs[0] == t && uses[t] == 1 && alias[t].root == t && !g.is_observed(t);
        fused[i] = alone && bytes >= FUSE_MIN_BYTES && expansion && depthwise;
    }
    fused
}

/// The step of a fused expansion `e` (a [`Kernel::Pointwise`]) and the depthwise step
/// `d` that reads it (both f32 or both f16, each keeping its packing and path): `d`'s
/// output and residual, `e`'s input.
fn fuse_expansion(e: Step, d: Step) -> Result<Step> {
    let iw = e.inputs[0].view.w;
    let (
        Kernel::Pointwise {
            w: pw,
            bias: pw_bias,
            act: pw_act,
        },
        Kernel::Depthwise { w: dw, bias, act },
    ) = (
        Arc::unwrap_or_clone(e.kernel),
        Arc::unwrap_or_clone(d.kernel),
    )
    else {
        return Err(Error::model(format!(
            "internal planning error: `{}` fused into `{}` is not a pointwise + depthwise pair",
            e.name, d.name
        )));
    };
    let w = match (pw, dw) {
        (GemmW::F32(pw), DwW::F32(dw)) => ExpandDwW::F32(ExpandDwWeights::new(pw, dw, iw)),
        (GemmW::F16(pw), DwW::F16(dw, path)) => {
            ExpandDwW::F16(ExpandDwWeightsF16::new(pw, dw, path, iw))
        }
        _ => {
            return Err(Error::model(format!(
                "internal planning error: `{}` fused into `{}` mixes precisions",
                e.name, d.name
            )))
        }
    };
    let mut inputs = d.inputs;
    inputs[0] = e.inputs[0];
    Ok(Step {
        name: format!("{} + {}", e.name, d.name),
        kernel: Arc::new(Kernel::ExpandDw {
            w,
            pw_bias,
            pw_act,
            bias,
            act,
        }),
        inputs,
        output: d.output,
        macs: e.macs + d.macs,
    })
}

/// Which nodes are 1x1 convolutions to fuse into the two-way interleave right after
/// them (entry `i` for node `i`): float plans only, where the conv has no residual and its
/// output is that interleave's second input, read nowhere else, observed nowhere, and
/// stored in its own buffer; in f16 plans only where the conv's GEMM path (by
/// [`gemm_half`] from `half`) has the interleaving epilogue, not on AMX or native half
/// tiles. In every ShuffleNetV2 unit this is branch2's last conv (the downsampling
/// units' branch1 output, `a`, is computed before it); fusing `b`'s producer rather
/// than `a`'s works for both unit kinds, as `a` of a stride-1 unit is a slice of the
/// unit's input.
fn fused_interleaves(
    g: &Graph,
    sizes: &[(usize, usize)],
    opts: &PlanOptions,
    half: HalfPath,
    quantised: bool,
    uses: &[usize],
    alias: &[Alias],
) -> Vec<bool> {
    let mut fused = vec![false; g.nodes.len()];
    if quantised || opts.precision == Precision::Int8 || opts.keep_all {
        return fused;
    }
    for (i, pair) in g.nodes.windows(2).enumerate() {
        let (pw, il) = (&pair[0], &pair[1]);
        let t = pw.output;
        let pointwise = match &pw.op {
            Op::Conv(c) if c.groups == 1 && c.geom == ConvGeom::square(1, 1, 0) => {
                let (h, w) = sizes[t];
                let path = gemm_half(half, c.ic, c.oc, h * w);
                pw.inputs.len() == 1
                    && (opts.precision == Precision::F32 || gemm_f16_interleaves(path))
            }
            _ => false,
        };
        let second = matches!(il.op, Op::Interleave) && il.inputs[1] == t && il.inputs[0] != t;
        let alone = uses[t] == 1 && alias[t].root == t && !g.is_observed(t);
        fused[i] = pointwise && second && alone;
    }
    fused
}

/// The step of a 1x1 conv `e` (a [`Kernel::Pointwise`], f32 or f16 on a path that
/// interleaves) and the interleave step `d` that reads its output as its second
/// input: `d`'s output, `e`'s input and `d`'s first input.
fn fuse_interleave(e: Step, d: Step) -> Result<Step> {
    let Kernel::Pointwise { w, bias, act } = Arc::unwrap_or_clone(e.kernel) else {
        return Err(Error::model(format!(
            "internal planning error: `{}` fused into `{}` is not a pointwise conv",
            e.name, d.name
        )));
    };
    if let GemmW::F16(p) = &w {
        if !gemm_f16_interleaves(p.path) {
            return Err(Error::model(format!(
                "internal planning error: `{}` fused into `{}` runs on {}, which does not interleave",
                e.name, d.name, p.path
            )));
        }
    }
    Ok(Step {
        name: format!("{} + {}", e.name, d.name),
        kernel: Arc::new(Kernel::PointwiseInterleave { w, bias, act }),
        inputs: vec![e.inputs[0], d.inputs[0]],
        output: d.output,
        macs: e.macs,
    })
}

/// The 1-channel variant (see [`MonoStem`]) of the step named `name`, the graph's first
/// convolution, planned over one channel as `kernel` doing `macs`: where that step is
/// a step of its own reading the whole input region.
fn mono_stem(
    steps: &[Step],
    input: Region,
    name: &str,
    kernel: Kernel,
    macs: u64,
) -> Option<MonoStem> {
    let index = steps.iter().position(|s| s.name == name)?;
    let old = &steps[index];
    if old.inputs.len() != 1 || old.inputs[0] != input {
        return None;
    }
    let v = input.view;
    let step = Step {
        name: old.name.clone(),
        kernel: Arc::new(kernel),
        inputs: vec![Region {
            view: Nhwc::dense(v.n, v.h, v.w, 1),
            ..input
        }],
        output: old.output,
        macs,
    };
    Some(MonoStem { index, step })
}

/// Sums OIHW weights over the input channels: the exact 1-channel equivalent of a conv
/// fed the same image in every channel.
fn sum_over_input_channels(w: &[f32], oc: usize, ic: usize, taps: usize) -> Vec<f32> {
    let mut out = vec![0.0f32; oc * taps];
    for o in 0..oc {
        for t in 0..taps {
            out[o * taps + t] = (0..ic)
                .map(|i| w[(o * ic + i) * taps + t] as f64)
                .sum::<f64>() as f32;
        }
    }
    out
}

/// The f16 path of a GEMM or dense conv with reduction length `k`, `n` output
/// channels and `m` output rows (pixels) per image in a plan on `half`: on AMX, a GEMM with
/// K, N or M below [`AMX_MIN`] stays on the AVX-512 kernels.
fn gemm_half(half: HalfPath, k: usize, n: usize, m: usize) -> HalfPath {
    if half == HalfPath::AmxBf16x3 && (k < AMX_MIN || n < AMX_MIN || m < AMX_MIN) {
        HalfPath::Avx512
    } else {
        half
    }
}

/// [`gemm_half`] for a dense convolution of `icg` input and `n` output channels per
/// group: off AMX with fewer than [`AMX_MIN_IC`] input channels, and then native
/// AVX512-FP16 where the CPU has it and the reduction is at least 64 long: ResNet18's
/// 7x7 stem over 3 channels (K = 147), 1.14-1.24 ms at 2 threads against 1.43 ms on
/// the f32-accumulating kernel, golden error 1.66e-3 against 1.64e-3 (the
/// accumulation is chunked in f32 as in GEMM; the K <= 24 pointwise layers that make
/// native GEMMs too coarse for MobileNetV3 stay f32-accumulating).
fn conv_half(half: HalfPath, icg: usize, g: ConvGeom, n: usize, m: usize) -> HalfPath {
    let k = icg * g.kh * g.kw;
    if half.isa() == Isa::Avx512 && icg < AMX_MIN_IC {
        if k >= 64 && HalfPath::Avx512Fp16.is_supported() {
            HalfPath::Avx512Fp16
        } else {
            HalfPath::Avx512
        }
    } else {
        gemm_half(half, k, n, m)
    }
}

/// Shortest K, N and M that f16 plans run on AMX (`kernels/examples/f16_kernels`,
/// BENCHMARKS.md). Below it in K the per-row split and epilogue outweigh the tile
/// products (K = 16: AMX 1.6-1.8x the AVX-512 time); in N the 16-column tiles run
/// a third empty (N = 24: 1.25-1.45x); in M (the SE layers' and the head's single
/// row at batch 1) the 32-row tile is mostly padding and AMX's f32-sized hi/lo
/// weights double the bytes streamed (1 x 960 x 1280: 2.8x).
const AMX_MIN: usize = 32;

/// Fewest input channels (per group) of a dense convolution that f16 plans run on AMX:
/// with fewer, each A row is gathered in runs of a handful of halves and split into
/// bf16 hi/lo run by run, which costs more than the tile products save (ResNet18's
/// 7x7 stem over 3 channels, 2 threads: AMX 2.32 ms, the AVX-512 f16 kernel 1.43 ms).
const AMX_MIN_IC: usize = 16;
