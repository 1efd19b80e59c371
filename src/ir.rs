//! The graph IR: typed nodes with explicit input and output tensors.
//!
//! Model builders emit it straight from the torchvision module structure (conv, then
//! BatchNorm, then activation, ...); passes ([`crate::passes`]) rewrite it (fold BN,
//! fuse activations and residual adds, drop dead nodes); the planner
//! ([`crate::plan`]) resolves shapes for a batch and an input size and lays out memory.
//!
//! Tensors carry only their channel count: spatial sizes follow from the input size,
//! so one graph serves every resolution the network accepts. Weights are f32 in
//! PyTorch's own layouts (OIHW convs, `[out][in]` linears); packing for the kernels
//! happens at plan time, for the ISA chosen then.

use edgelpr_kernels::{Activation, ConvGeom};

/// Index of a tensor in [`Graph::tensors`].
pub type TensorId = usize;

/// A tensor of the graph: a name (for plans and errors) and its channel count.
#[derive(Clone, Debug)]
pub struct TensorInfo {
    /// Producer-derived name (`stage2.0.branch2.5`).
    pub name: String,
    /// Channels.
    pub c: usize,
}

/// A convolution, possibly with BN folded in and an epilogue fused.
#[derive(Clone, Debug)]
pub struct ConvOp {
    /// `[oc][ic / groups][kh][kw]`.
    pub weight: Vec<f32>,
    /// Per output channel, or none.
    pub bias: Option<Vec<f32>>,
    /// Output channels.
    pub oc: usize,
    /// Input channels.
    pub ic: usize,
    /// Group count (`ic` for depthwise).
    pub groups: usize,
    /// Window.
    pub geom: ConvGeom,
    /// Fused activation (applied after the residual, if any).
    pub act: Activation,
    /// Whether `inputs[1]` is a residual added before the activation.
    pub residual: bool,
}

/// Inference-mode BatchNorm: `y = (x - mean) / sqrt(var + eps) * gamma + beta`.
#[derive(Clone, Debug)]
pub struct BatchNormOp {
    /// Scale (`weight`).
    pub gamma: Vec<f32>,
    /// Shift (`bias`).
    pub beta: Vec<f32>,
    /// `running_mean`.
    pub mean: Vec<f32>,
    /// `running_var`.
    pub var: Vec<f32>,
    /// Epsilon.
    pub eps: f32,
}

/// An operation.
#[derive(Clone, Debug)]
pub enum Op {
    /// 2-D convolution (`inputs = [x]` or `[x, residual]`).
    Conv(ConvOp),
    /// BatchNorm (folded away by [`crate::passes::fold_batchnorm`]).
    BatchNorm(BatchNormOp),
    /// A stand-alone activation (fused away where possible).
    Act(Activation),
    /// Max pooling.
    MaxPool(ConvGeom),
    /// Mean over all pixels: `[c, h, w] -> [c, 1, 1]`.
    GlobalAvgPool,
    /// Fully connected on a `[k, 1, 1]` tensor: `weight` is `[n][k]`.
    Linear {
        /// `[out][in]`.
        weight: Vec<f32>,
        /// Per output.
        bias: Option<Vec<f32>>,
    },
    /// `act(a + b)`.
    Add(Activation),
    /// Channel concatenation of all inputs, in order.
    Concat,
    /// Channels `start..start + len` of the input (ShuffleNet's split): a view, no copy.
    Slice {
        /// First channel.
        start: usize,
    },
    /// Channel shuffle with `groups` groups.
    Shuffle(usize),
    /// `shuffle(concat(a, b), 2)` in one pass: `out[2j] = a[j]`, `out[2j + 1] = b[j]`
    /// (made by [`crate::passes::fuse_concat_shuffle`]).
    Interleave,
    /// `x * s` with `s` a `[c, 1, 1]` tensor (`inputs = [x, s]`): squeeze-excitation.
    ScaleChannels,
    /// L2 normalisation of a `[d, 1, 1]` tensor.
    L2Norm,
}

impl Op {
    /// Short name for plan listings.
    pub fn kind(&self) -> &'static str {
        match self {
            Op::Conv(c) if c.groups == c.ic && c.ic > 1 && c.groups == c.oc => "dwconv",
            Op::Conv(c) if c.geom.kh == 1 && c.geom.kw == 1 => "pwconv",
            Op::Conv(_) => "conv",
            Op::BatchNorm(_) => "batchnorm",
            Op::Act(_) => "act",
            Op::MaxPool(_) => "maxpool",
            Op::GlobalAvgPool => "gap",
            Op::Linear { .. } => "linear",
            Op::Add(_) => "add",
            Op::Concat => "concat",
            Op::Slice { .. } => "slice",
            Op::Shuffle(_) => "shuffle",
            Op::Interleave => "interleave",
            Op::ScaleChannels => "scale",
            Op::L2Norm => "l2norm",
        }
    }
}

/// A node: one op reading `inputs` and writing `output`.
#[derive(Clone, Debug)]
pub struct Node {
    /// The torchvision module path it came from (`layer1.0.conv1`).
    pub name: String,
    /// What it computes.
    pub op: Op,
    /// Tensors read.
    pub inputs: Vec<TensorId>,
    /// Tensor written.
    pub output: TensorId,
}

/// A network: tensors, nodes in a valid execution order, the input, and named outputs.
#[derive(Clone, Debug, Default)]
pub struct Graph {
    /// All tensors.
    pub tensors: Vec<TensorInfo>,
    /// Nodes, topologically ordered.
    pub nodes: Vec<Node>,
    /// The image input (`[3, H, W]`).
    pub input: TensorId,
    /// Named results (`descriptor`, `descriptor_l2`).
    pub outputs: Vec<(String, TensorId)>,
    /// Named intermediate tensors (torchvision module outputs) kept for debugging.
    pub taps: Vec<(String, TensorId)>,
}

impl Graph {
    /// A graph with one input tensor of `c` channels.
    pub fn with_input(c: usize) -> Graph {
        Graph {
            tensors: vec![TensorInfo {
                name: "input".into(),
                c,
            }],
            input: 0,
            ..Graph::default()
        }
    }

    /// Adds a node producing a new tensor of `c` channels; returns that tensor.
    pub fn push(
        &mut self,
        name: impl Into<String>,
        op: Op,
        inputs: Vec<TensorId>,
        c: usize,
    ) -> TensorId {
        let name = name.into();
        let id = self.tensors.len();
        self.tensors.push(TensorInfo {
            name: name.clone(),
            c,
        });
        self.nodes.push(Node {
            name,
            op,
            inputs,
            output: id,
        });
        id
    }

    /// Channels of tensor `t`.
    pub fn channels(&self, t: TensorId) -> usize {
        self.tensors[t].c
    }

    /// Index of the node producing `t`, if any.
    pub fn producer(&self, t: TensorId) -> Option<usize> {
        self.nodes.iter().position(|n| n.output == t)
    }

    /// How many times each tensor is read (by nodes, outputs and taps).
    pub fn use_counts(&self) -> Vec<usize> {
        let mut uses = vec![0; self.tensors.len()];
        for n in &self.nodes {
            for &i in &n.inputs {
                uses[i] += 1;
            }
        }
        for &(_, t) in self.outputs.iter().chain(&self.taps) {
            uses[t] += 1;
        }
        uses
    }

    /// Whether `t` is a graph output or tap (must survive every pass).
    pub fn is_observed(&self, t: TensorId) -> bool {
        self.outputs.iter().chain(&self.taps).any(|&(_, o)| o == t)
    }

    /// Multiply-accumulates per image for an `h x w` input (for GMAC/s reports), counting
    /// convolutions and linears.
    pub fn macs(&self, h: usize, w: usize) -> u64 {
        let sizes = crate::plan::infer_sizes(self, h, w).unwrap_or_default();
        let mut macs = 0u64;
        for n in &self.nodes {
            match &n.op {
                Op::Conv(c) => {
                    let (oh, ow) = sizes.get(n.output).copied().unwrap_or((0, 0));
                    macs += (oh * ow * c.oc * (c.ic / c.groups) * c.geom.kh * c.geom.kw) as u64;
                }
                Op::Linear { weight, .. } => macs += weight.len() as u64,
                _ => {}
            }
        }
        macs
    }
}
