//! From a [`QuantModel`] to an int8 plan.
//!
//! [`lower`] decides each tensor's storage: u8 (with its [`QParams`]) between
//! quantised ops, f32 around the layers that run in float (kept convolutions, the
//! linear head, the L2 normalisation). Where a tensor is read in the other domain a
//! conversion node is inserted: a one-input `Concat` (a copy) whose output has the other
//! element type, which the planner turns into a quantise or dequantise step. Data
//! movement (slice, concat, interleave, shuffle, max pool) follows its first input's
//! domain. A global average pool of a u8 tensor read only by convolutions kept in
//! float (the squeeze-excitation layers, with `float_1px`) writes its f32 means
//! directly, so the pooled vector never rounds to 8 bits. The planner ([`crate::plan`]) then lays out memory as for f32, with each
//! tensor's own element size, and builds the int8 kernels with [`conv_kernel`] & co.
//!
//! A residual add after an int8 convolution (MobileNetV3's and ResNet's shortcuts) is
//! fused into it: the convolution requantises `act(conv(x) + r)` straight to the add's
//! output parameters (see `edgelpr_kernels::requant`), one rounding instead of two and
//! one pass less over the tensor.
//!
//! Activation fusion in int8: ReLU is the requantisation clamp (`qmin = zero point`);
//! hardswish and hardsigmoid are evaluated in f32 inside the requantisation
//! ([`QAct`]), on the scaled accumulator, so the output rounds once (no intermediate
//! 8-bit pre-activation, and no statistics of it are needed).

use super::calib::QParams;
use super::qmodel::{QLayer, QuantModel};
use crate::error::{Error, Result};
use crate::ir::{ConvOp, Graph, Node, Op, TensorId, TensorInfo};
use crate::plan::{Elem, Kernel, QConvW};
use edgelpr_kernels::qconv_igemm_u8s8::QConvWeights;
use edgelpr_kernels::qdwconv_u8s8::QDwWeights;
use edgelpr_kernels::qeltwise_u8::QAddParams;
use edgelpr_kernels::qgemm_u8s8::QPackedB;
use edgelpr_kernels::qpath::QPath;
use edgelpr_kernels::requant::{QAct, QRequant};
use edgelpr_kernels::{Activation, ConvGeom};
use std::collections::HashMap;

/// A graph ready for int8 planning: conversions inserted, every tensor's element type
/// and quantisation parameters.
#[derive(Clone, Debug)]
pub struct Lowered {
    /// The graph with conversion nodes.
    pub graph: Graph,
    /// Per tensor: `U8` or `F32`.
    pub elem: Vec<Elem>,
    /// Per tensor (meaningful for `U8` tensors and conversions).
    pub qp: Vec<QParams>,
}

/// Whether node `n` runs quantised (`Some(true)`), in float (`Some(false)`), or
/// follows its first input (data movement).
fn mode(qm: &QuantModel, n: &Node) -> Option<bool> {
    match &n.op {
        Op::Conv(_) => Some(qm.layers.contains_key(&n.name)),
        Op::Add(a) => Some(matches!(a, Activation::None | Activation::Relu)),
        Op::GlobalAvgPool | Op::ScaleChannels => Some(true),
        Op::Linear { .. } | Op::L2Norm | Op::BatchNorm(_) | Op::Act(_) => Some(false),
        Op::Slice { .. } | Op::Concat | Op::Interleave | Op::Shuffle(_) | Op::MaxPool(_) => None,
    }
}

/// Whether every reader of tensor `t` is a convolution kept in float (and `t` has a
/// reader).
fn float_readers_only(qm: &QuantModel, t: TensorId) -> bool {
    let mut readers = qm.graph.nodes.iter().filter(|n| n.inputs.contains(&t));
    let mut any = false;
    readers.all(|n| {
        any = true;
        matches!(n.op, Op::Conv(_)) && mode(qm, n) == Some(false)
    }) && any
}

/// The residual adds an int8 convolution can absorb: `(conv node, add node)` index
/// pairs where the add runs quantised, one input is the output of an int8, ungrouped
/// convolution with no activation that nothing else reads, and the other input exists
/// before that convolution runs.
fn fusable_adds(qm: &QuantModel) -> HashMap<usize, usize> {
    let g = &qm.graph;
    let uses = g.use_counts();
    let mut pairs = HashMap::new();
    for (ai, n) in g.nodes.iter().enumerate() {
        if !matches!(n.op, Op::Add(_)) || mode(qm, n) != Some(true) || n.inputs.len() != 2 {
            continue;
        }
        for (side, &t) in n.inputs.iter().enumerate() {
            let r = n.inputs[1 - side];
            let Some(ci) = g.producer(t) else { continue };
            let conv = &g.nodes[ci];
            let ok = matches!(&conv.op, Op::Conv(c)
                if c.act == Activation::None && !c.residual && c.groups == 1)
                && mode(qm, conv) == Some(true)
                && uses[t] == 1
                && !g.is_observed(t)
                && r != t
                && g.producer(r).is_none_or(|pi| pi < ci);
            if ok && !pairs.contains_key(&ci) {
                pairs.insert(ci, ai);
                break;
            }
        }
    }
    pairs
}

/// Decides storage and inserts conversions (see the module docs).
pub fn lower(qm: &QuantModel) -> Result<Lowered> {
    let g = &qm.graph;
    let mut out = g.clone();
    out.nodes.clear();
    out.taps.clear();
    let fused = fusable_adds(qm);
    let absorbed: Vec<usize> = fused.values().copied().collect();
    let mut elem = vec![Elem::F32; g.tensors.len()];
    let mut qp = qm.act.clone();
    let first = g.nodes.iter().find(|n| n.inputs.contains(&g.input));
    if first.is_some_and(|n| mode(qm, n) != Some(false)) {
        elem[g.input] = Elem::U8;
    }
    let mut converted: HashMap<(TensorId, Elem), TensorId> = HashMap::new();
    for (i, n) in g.nodes.iter().enumerate() {
        if absorbed.contains(&i) {
            continue;
        }
        // A residual add absorbed by its convolution: one node `act(conv(x) + r)`
        // writing the add's output, so the convolution's own output never rounds to
        // 8 bits.
        let fused_node;
        let n = match (fused.get(&i), &n.op) {
            (Some(&ai), Op::Conv(c)) => {
                let add = &g.nodes[ai];
                let Op::Add(act) = add.op else {
                    unreachable!("fusable_adds pairs convolutions with adds")
                };
                let r = if add.inputs[0] == n.output {
                    add.inputs[1]
                } else {
                    add.inputs[0]
                };
                let mut c = c.clone();
                c.residual = true;
                c.act = act;
                fused_node = Node {
                    name: n.name.clone(),
                    op: Op::Conv(c),
                    inputs: vec![n.inputs[0], r],
                    output: add.output,
                };
                &fused_node
            }
            _ => n,
        };
        let want = match mode(qm, n) {
            Some(true) => Elem::U8,
            Some(false) => Elem::F32,
            None => elem[n.inputs[0]],
        };
        // A pooled vector read only by float convolutions is pooled from the codes
        // straight into f32: it never rounds to 8 bits.
        if matches!(n.op, Op::GlobalAvgPool)
            && elem[n.inputs[0]] == Elem::U8
            && float_readers_only(qm, n.output)
        {
            out.nodes.push(n.clone());
            elem[n.output] = Elem::F32;
            continue;
        }
        let mut inputs = Vec::with_capacity(n.inputs.len());
        for &t in &n.inputs {
            if elem[t] == want {
                inputs.push(t);
                continue;
            }
            let id = *converted.entry((t, want)).or_insert_with(|| {
                let id = out.tensors.len();
                let suffix = if want == Elem::U8 {
                    "quantize"
                } else {
                    "dequantize"
                };
                let name = format!("{}.{suffix}", g.tensors[t].name);
                out.tensors.push(TensorInfo {
                    name: name.clone(),
                    c: g.channels(t),
                });
                out.nodes.push(Node {
                    name,
                    op: Op::Concat,
                    inputs: vec![t],
                    output: id,
                });
                elem.push(want);
                qp.push(qm.act[t]);
                id
            });
            inputs.push(id);
        }
        out.nodes.push(Node {
            inputs,
            ..n.clone()
        });
        elem[n.output] = want;
    }
    if let Some((name, _)) = out.outputs.iter().find(|&&(_, t)| elem[t] != Elem::F32) {
        return Err(Error::model(format!(
            "int8 plan: output `{name}` would be quantised (the head must run in float)"
        )));
    }
    Ok(Lowered {
        graph: out,
        elem,
        qp,
    })
}

/// i32 bias in units of `a_scale * w_scale[o]`.
fn quantise_bias(bias: Option<&[f32]>, a_scale: f32, w_scale: &[f32]) -> Vec<i32> {
    w_scale
        .iter()
        .enumerate()
        .map(|(o, &ws)| {
            let b = bias.map_or(0.0, |b| b[o]) as f64;
            (b / (a_scale as f64 * ws as f64))
                .round_ties_even()
                .clamp(i32::MIN as f64 / 2.0, i32::MAX as f64 / 2.0) as i32
        })
        .collect()
}

/// The int8 kernel of convolution `name` reading params `a`, writing params `o`, with
/// residual params `r` when [`lower`] fused a residual add into it.
pub fn conv_kernel(
    name: &str,
    c: &ConvOp,
    layer: &QLayer,
    a: QParams,
    o: QParams,
    r: Option<QParams>,
    path: QPath,
) -> Result<Kernel> {
    let r = match (c.residual, r) {
        (false, _) => None,
        (true, Some(r)) if c.groups == 1 => Some(r),
        (true, _) => {
            return Err(Error::model(format!(
                "int8 plan: `{name}` has a fused residual the int8 kernels cannot add (grouped, or no residual parameters)"
            )))
        }
    };
    let act = match c.act {
        Activation::None | Activation::Relu => QAct::Identity,
        Activation::Hardswish => QAct::HardSwish,
        Activation::Hardsigmoid => QAct::HardSigmoid,
    };
    let rq = QRequant::from_scales(
        a.scale,
        &layer.scale,
        o.scale,
        o.zero_point,
        c.act == Activation::Relu,
    )
    .with_act(act, o.scale);
    let rq = match r {
        Some(r) => rq.with_residual(r.zero_point, (r.scale as f64 / o.scale as f64) as f32),
        None => rq,
    };
    let bias = quantise_bias(
        layer.bias.as_deref().or(c.bias.as_deref()),
        a.scale,
        &layer.scale,
    );
    let w = if c.groups == c.ic && c.groups == c.oc && c.ic > 1 {
        QConvW::Depthwise(QDwWeights::from_oihw(
            &layer.weight,
            c.oc,
            c.geom,
            &bias,
            a.zero_point,
        ))
    } else if c.groups != 1 {
        return Err(Error::model(format!(
            "int8 plan: `{name}` is a grouped convolution ({} groups); keep it in float",
            c.groups
        )));
    } else if c.geom == ConvGeom::square(1, 1, 0) {
        QConvW::Pointwise(QPackedB::from_out_in(
            &layer.weight,
            c.oc,
            c.ic,
            &bias,
            a.zero_point,
            path,
        ))
    } else {
        QConvW::Dense(QConvWeights::from_oihw(
            &layer.weight,
            c.oc,
            c.ic,
            c.geom,
            &bias,
            a.zero_point,
            path,
        ))
    };
    Ok(Kernel::QConv { w, rq })
}

/// The quantised add `act(a + b)`.
pub fn add_kernel(act: Activation, a: QParams, b: QParams, o: QParams) -> Kernel {
    Kernel::QAdd(QAddParams::from_scales(
        (a.scale, a.zero_point),
        (b.scale, b.zero_point),
        (o.scale, o.zero_point),
        act == Activation::Relu,
    ))
}

/// Global average pooling over `hw` pixels.
pub fn gap_kernel(a: QParams, o: QParams, hw: usize) -> Kernel {
    Kernel::QGap {
        in_zp: a.zero_point,
        mult: (a.scale as f64 / (hw as f64 * o.scale as f64)) as f32,
        out_zp: o.zero_point,
    }
}

/// Squeeze-excitation scaling `x * s`.
pub fn scale_kernel(x: QParams, s: QParams, o: QParams) -> Kernel {
    Kernel::QScale {
        x_zp: x.zero_point,
        s_zp: s.zero_point,
        k: (x.scale as f64 * s.scale as f64 / o.scale as f64) as f32,
        out_zp: o.zero_point,
    }
}

/// `q = clamp(round_half_even(x / scale) + zp, 0, 255)`.
#[inline]
pub fn quantize(x: f32, q: QParams) -> u8 {
    ((x / q.scale).round_ties_even() + q.zero_point as f32).clamp(0.0, 255.0) as u8
}

/// `x = scale * (q - zp)`.
#[inline]
pub fn dequantize(v: u8, q: QParams) -> f32 {
    q.scale * (v as i32 - q.zero_point as i32) as f32
}
