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
//! Activation fusion in int8: ReLU is the requantisation clamp (`qmin = zero point`);
//! hardswish and hardsigmoid requantise to a pre-activation range, then a 256-entry
//! table maps codes to the output's codes. That range is `[-3, max(hi, 3)]` for
//! hardswish (every input below -3 gives 0, above 3 gives itself, `hi` being the
//! output's largest value) and `[-3, 3]` for hardsigmoid (constant outside), so no
//! statistics of the never-materialised pre-activation are needed and nothing that
//! matters is clipped.

use super::calib::QParams;
use super::qmodel::{QLayer, QuantModel};
use crate::error::{Error, Result};
use crate::ir::{ConvOp, Graph, Node, Op, TensorId, TensorInfo};
use crate::plan::{Elem, Kernel, QConvW};
use edgelpr_kernels::qconv_igemm_u8s8::QConvWeights;
use edgelpr_kernels::qdwconv_u8s8::QDwWeights;
use edgelpr_kernels::qeltwise_u8::{build_lut_u8, QAddParams};
use edgelpr_kernels::qgemm_u8s8::QPackedB;
use edgelpr_kernels::qpath::QPath;
use edgelpr_kernels::requant::QRequant;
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

/// Decides storage and inserts conversions (see the module docs).
pub fn lower(qm: &QuantModel) -> Result<Lowered> {
    let g = &qm.graph;
    let mut out = g.clone();
    out.nodes.clear();
    out.taps.clear();
    let mut elem = vec![Elem::F32; g.tensors.len()];
    let mut qp = qm.act.clone();
    let first = g.nodes.iter().find(|n| n.inputs.contains(&g.input));
    if first.is_some_and(|n| mode(qm, n) != Some(false)) {
        elem[g.input] = Elem::U8;
    }
    let mut converted: HashMap<(TensorId, Elem), TensorId> = HashMap::new();
    for n in &g.nodes {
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

/// The int8 kernel of convolution `name` reading params `a`, writing params `o`.
pub fn conv_kernel(
    name: &str,
    c: &ConvOp,
    layer: &QLayer,
    a: QParams,
    o: QParams,
    path: QPath,
) -> Result<Kernel> {
    if c.residual {
        return Err(Error::model(format!(
            "int8 plan: `{name}` still has a fused residual (use the int8 graph)"
        )));
    }
    let (rq_out, lut) = match c.act {
        Activation::None | Activation::Relu => (o, None),
        act => {
            let hi = o.range().1.max(3.0);
            let pre = if act == Activation::Hardsigmoid {
                QParams::from_range(-3.0, 3.0)
            } else {
                QParams::from_range(-3.0, hi)
            };
            let t = build_lut_u8((pre.scale, pre.zero_point), (o.scale, o.zero_point), |x| {
                act.apply(x)
            });
            (pre, Some(Box::new(t)))
        }
    };
    let rq = QRequant::from_scales(
        a.scale,
        &layer.scale,
        rq_out.scale,
        rq_out.zero_point,
        c.act == Activation::Relu,
    );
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
    Ok(Kernel::QConv { w, rq, lut })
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
