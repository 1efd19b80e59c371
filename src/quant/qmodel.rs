//! The quantised model: the optimised f32 graph with its residual adds split back out
//! (an int8 convolution cannot add a residual of another scale in its epilogue), one
//! [`QParams`] per tensor, s8 weights with per-output-channel scales per quantised
//! convolution, and the layers kept in float.
//!
//! Calibration ([`calibrate`]) runs the split graph in f32 over the calibration images
//! (so the pre-add tensors get statistics of their own), picks each tensor's range with
//! a [`Method`], then gives every group of tensors joined by pure data movement (slice,
//! concat, interleave, shuffle, max pool) one common range, so that those ops copy
//! bytes and never requantise. Optionally (both on by default) the float graph is
//! first equalised ([`super::equalize`]) and the int8 biases are corrected afterwards
//! ([`super::bias_correct`]).

use super::calib::{weight_scales, Method, QParams};
use super::collect::{collect_stats_graph, Images};
use crate::error::{Error, Result};
use crate::ir::{Graph, Node, Op, TensorInfo};
use crate::model::Model;
use edgelpr_kernels::Activation;
use edgelpr_weights::quant_format::{QuantLayer, QuantTables};
use std::collections::BTreeMap;

/// s8 weights of one layer (`[oc][ic / groups][kh][kw]`) and their scales.
#[derive(Clone, Debug, PartialEq)]
pub struct QLayer {
    /// Values in `[-127, 127]`.
    pub weight: Vec<i8>,
    /// Per output channel, > 0.
    pub scale: Vec<f32>,
    /// The f32 bias the int8 kernel quantises instead of the graph's, when calibration
    /// changed it ([`super::bias_correct`]; also set after [`super::equalize`], so
    /// that a file records it): the graph keeps the float network's own.
    pub bias: Option<Vec<f32>>,
}

/// How weight scales are chosen.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum WeightScales {
    /// Minimise the squared rounding + clipping error per channel (default).
    #[default]
    Mse,
    /// The channel's largest magnitude maps to 127.
    MaxAbs,
}

impl WeightScales {
    /// `mse` or `maxabs`.
    pub fn name(self) -> &'static str {
        match self {
            WeightScales::Mse => "mse",
            WeightScales::MaxAbs => "maxabs",
        }
    }
}

impl std::str::FromStr for WeightScales {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        match s.trim() {
            "mse" => Ok(WeightScales::Mse),
            "maxabs" | "max" => Ok(WeightScales::MaxAbs),
            o => Err(Error::input(format!(
                "unknown weight scale choice `{o}` (expected mse or maxabs)"
            ))),
        }
    }
}

/// A calibrated int8 model (see the module docs).
#[derive(Clone, Debug)]
pub struct QuantModel {
    /// The int8 graph: the model's optimised graph with residual adds split out.
    pub graph: Graph,
    /// Per tensor of `graph`.
    pub act: Vec<QParams>,
    /// Quantised convolutions, by node name.
    pub layers: BTreeMap<String, QLayer>,
    /// Layers run in float.
    pub keep_float: Vec<String>,
    /// Range-choice method used.
    pub method: String,
    /// Calibration images.
    pub samples: usize,
    /// Weight scale choice.
    pub weight_scales: WeightScales,
    /// Whether cross-layer equalisation rewrote the float weights ([`super::equalize`]).
    pub equalized: bool,
    /// Whether the biases were corrected ([`super::bias_correct`]).
    pub bias_corrected: bool,
}

/// Calibration settings. The default: MSE ranges, MSE weight scales, nothing kept in
/// float, cross-layer equalisation and bias correction on (measured in BENCHMARKS.md:
/// together they bring both trained models' KITTI 05 / 06 Recall@1 within a point of
/// f32 and raise every model's int8-vs-f32 cosine).
#[derive(Clone, Debug)]
pub struct CalibOptions {
    /// Activation range method.
    pub method: Method,
    /// Weight scale choice.
    pub weights: WeightScales,
    /// Layers (node names) to keep in float.
    pub keep_float: Vec<String>,
    /// Threads for the f32 statistics runs.
    pub threads: usize,
    /// Also keep this many more layers in float: the first rows of the
    /// [`super::report`] on (up to [`AUTO_KEEP_IMAGES`] of) the calibration images,
    /// whose move to float helps the descriptor most.
    pub auto_keep: usize,
    /// Cross-layer equalisation of the float graph before the statistics
    /// ([`super::equalize`]).
    pub equalize: bool,
    /// Empirical bias correction after the ranges are fixed ([`super::bias_correct`]).
    pub bias_correct: bool,
    /// Keep the convolutions on a one-pixel input in float ([`one_pixel_convs`]: the
    /// squeeze-excitation layers after the global pool, then pooled from u8 straight
    /// into f32), and give the hardsigmoid gates exact 1/255 steps. They cost nothing
    /// and raise the fixture MobileNetV3's int8 cosine (0.9890 -> 0.9902), but moved
    /// the trained MobileNetV3's KITTI 06 Recall@1 from 0.815 to 0.796 (f32 0.822) at
    /// the same cosine, so they are off by default (BENCHMARKS.md).
    pub float_1px: bool,
}

impl Default for CalibOptions {
    fn default() -> Self {
        CalibOptions {
            method: Method::default(),
            weights: WeightScales::default(),
            keep_float: Vec::new(),
            threads: 1,
            auto_keep: 0,
            equalize: true,
            bias_correct: true,
            float_1px: false,
        }
    }
}

/// Sweeps of cross-layer equalisation.
pub const EQUALIZE_SWEEPS: usize = 20;

/// Calibration images the `auto_keep` sensitivity ranking evaluates on (evenly spaced).
pub const AUTO_KEEP_IMAGES: usize = 16;

/// The int8 graph of an optimised graph: every convolution with a fused residual
/// becomes `conv` (no activation) into a new tensor `<name>.preadd`, then
/// `Add(act)(preadd, residual)` into the original output. Existing tensor ids keep
/// their meaning; new tensors are appended.
pub fn int8_graph(g: &Graph) -> Graph {
    let mut out = g.clone();
    out.nodes.clear();
    for n in &g.nodes {
        match &n.op {
            Op::Conv(c) if c.residual => {
                let pre = out.tensors.len();
                out.tensors.push(TensorInfo {
                    name: format!("{}.preadd", n.name),
                    c: c.oc,
                });
                let mut conv = c.clone();
                conv.residual = false;
                conv.act = Activation::None;
                out.nodes.push(Node {
                    name: n.name.clone(),
                    op: Op::Conv(conv),
                    inputs: vec![n.inputs[0]],
                    output: pre,
                });
                out.nodes.push(Node {
                    name: format!("{}.add", n.name),
                    op: Op::Add(c.act),
                    inputs: vec![pre, n.inputs[1]],
                    output: n.output,
                });
            }
            _ => out.nodes.push(n.clone()),
        }
    }
    out
}

/// The convolutions of `g` that run on a one-pixel input whatever the image size:
/// those reading a global average pool's output, or another such convolution's
/// (MobileNetV3's squeeze-excitation `fc1` and `fc2`).
pub fn one_pixel_convs(g: &Graph) -> Vec<String> {
    let mut pixel = vec![false; g.tensors.len()];
    let mut out = Vec::new();
    for n in &g.nodes {
        match &n.op {
            Op::GlobalAvgPool => pixel[n.output] = true,
            Op::Conv(_) if pixel[n.inputs[0]] => {
                pixel[n.output] = true;
                out.push(n.name.clone());
            }
            _ => {}
        }
    }
    out
}

/// Union-find root.
fn find(p: &mut [usize], mut x: usize) -> usize {
    while p[x] != x {
        p[x] = p[p[x]];
        x = p[x];
    }
    x
}

/// Calibrates `model` on `images`: equalisation, statistics, ranges, shared ranges,
/// weights, bias correction (as `opts` asks). With `opts.auto_keep`, the model is
/// calibrated once, the sensitivity report ([`super::report`], on up to
/// [`AUTO_KEEP_IMAGES`] of the images) ranks its layers by how much moving each to
/// float helps the descriptor, and the model is calibrated again with the first
/// `auto_keep` of them kept in float, so that equalisation and bias correction are
/// computed for the final split between int8 and float layers.
/// `progress(done, total)` as in [`collect_stats_graph`], per calibration pass.
pub fn calibrate(
    model: &Model,
    images: Images,
    opts: &CalibOptions,
    progress: &mut dyn FnMut(usize, usize),
) -> Result<QuantModel> {
    if opts.auto_keep == 0 {
        return calibrate_once(model, images, opts, progress);
    }
    let convs = model
        .graph()
        .nodes
        .iter()
        .filter(|n| matches!(n.op, Op::Conv(_)) && !opts.keep_float.contains(&n.name))
        .count();
    if opts.auto_keep > convs {
        return Err(Error::input(format!(
            "--auto-keep {}: the model has only {convs} convolutions to quantise{}",
            opts.auto_keep,
            if opts.keep_float.is_empty() {
                String::new()
            } else {
                format!(
                    " besides the {} kept by --keep-float",
                    opts.keep_float.len()
                )
            }
        )));
    }
    let first = CalibOptions {
        auto_keep: 0,
        ..opts.clone()
    };
    let qm = calibrate_once(model, images, &first, progress)?;
    let (data, n) = super::report::subsample(&images, AUTO_KEEP_IMAGES);
    let eval = Images {
        data: &data,
        n,
        ..images
    };
    let report = super::report::sensitivity(&qm, eval, opts.threads, progress)?;
    let mut keep = first;
    keep.keep_float
        .extend(super::report::most_sensitive(&report, opts.auto_keep)?);
    calibrate_once(model, images, &keep, progress)
}

/// One calibration pass of [`calibrate`] (`opts.auto_keep` is not looked at).
fn calibrate_once(
    model: &Model,
    images: Images,
    opts: &CalibOptions,
    progress: &mut dyn FnMut(usize, usize),
) -> Result<QuantModel> {
    let mut g = int8_graph(model.graph());
    for k in &opts.keep_float {
        if !g
            .nodes
            .iter()
            .any(|n| &n.name == k && matches!(n.op, Op::Conv(_)))
        {
            let convs: Vec<&str> = g
                .nodes
                .iter()
                .filter(|n| matches!(n.op, Op::Conv(_)))
                .map(|n| n.name.as_str())
                .take(8)
                .collect();
            return Err(Error::input(format!(
                "--keep-float: `{k}` is not a convolution of this model (e.g. {}, ...)",
                convs.join(", ")
            )));
        }
    }
    let mut keep_float = opts.keep_float.clone();
    if opts.float_1px {
        for k in one_pixel_convs(&g) {
            if !keep_float.contains(&k) {
                keep_float.push(k);
            }
        }
    }
    // Layers in float keep the file's weights (only int8 layers are stored), so
    // equalisation leaves them alone.
    if opts.equalize {
        super::equalize::equalize(&mut g, &keep_float, EQUALIZE_SWEEPS);
    }
    let stats = collect_stats_graph(&g, images, opts.threads.max(1), progress)?;
    let nt = g.tensors.len();
    let mut act: Vec<QParams> = (0..nt)
        .map(|t| match &stats.hist[t] {
            Some(h) => h.choose(opts.method),
            None => QParams::from_range(0.0, 1.0),
        })
        .collect();
    // The input: exact 1/255 steps for images in [0, 1].
    if let Some(h) = &stats.hist[g.input] {
        act[g.input] = if h.lo >= 0.0 && h.hi <= 1.0 {
            QParams::from_range(0.0, 1.0)
        } else {
            QParams::from_range(h.lo, h.hi)
        };
    }
    // With the squeeze path in float, the hardsigmoid gates (in [0, 1]) get exact
    // 1/255 steps, never clipped (the MSE range cut the fixture MobileNetV3's first
    // gates at 0.71).
    for n in g.nodes.iter().filter(|_| opts.float_1px) {
        if matches!(
            n.op,
            Op::Conv(crate::ir::ConvOp {
                act: Activation::Hardsigmoid,
                ..
            }) | Op::Act(Activation::Hardsigmoid)
        ) {
            act[n.output] = QParams::from_range(0.0, 1.0);
        }
    }
    // One range per group joined by data movement.
    let mut parent: Vec<usize> = (0..nt).collect();
    for n in &g.nodes {
        if matches!(
            n.op,
            Op::Slice { .. } | Op::Concat | Op::Interleave | Op::Shuffle(_) | Op::MaxPool(_)
        ) {
            for &i in &n.inputs {
                let (a, b) = (find(&mut parent, i), find(&mut parent, n.output));
                parent[a] = b;
            }
        }
    }
    let mut range: BTreeMap<usize, (f64, f64)> = BTreeMap::new();
    for (t, q) in act.iter().enumerate() {
        if stats.hist[t].is_none() {
            continue;
        }
        let r = find(&mut parent, t);
        let (lo, hi) = q.range();
        let e = range.entry(r).or_insert((lo, hi));
        *e = (e.0.min(lo), e.1.max(hi));
    }
    let roots: Vec<usize> = (0..nt).map(|t| find(&mut parent, t)).collect();
    let mut members: BTreeMap<usize, usize> = BTreeMap::new();
    for &r in &roots {
        *members.entry(r).or_default() += 1;
    }
    for t in 0..nt {
        if members[&roots[t]] > 1 {
            if let Some(&(lo, hi)) = range.get(&roots[t]) {
                act[t] = QParams::from_range(lo, hi);
            }
        }
    }
    let mut layers = BTreeMap::new();
    for n in &g.nodes {
        if let Op::Conv(c) = &n.op {
            if keep_float.contains(&n.name) {
                continue;
            }
            let mut l = quantise_weights(&c.weight, c.oc, opts.weights);
            if opts.equalize || opts.bias_correct {
                l.bias = Some(c.bias.clone().unwrap_or_else(|| vec![0.0; c.oc]));
            }
            layers.insert(n.name.clone(), l);
        }
    }
    let mut qm = QuantModel {
        graph: g,
        act,
        layers,
        keep_float,
        method: opts.method.to_string(),
        samples: stats.samples,
        weight_scales: opts.weights,
        equalized: opts.equalize,
        bias_corrected: opts.bias_correct,
    };
    if opts.bias_correct {
        super::bias_correct::bias_correct(&mut qm, images, opts.threads.max(1), &mut |_, _| {})?;
    }
    Ok(qm)
}

/// Per-output-channel symmetric s8 quantisation of `w` (`oc` rows).
pub fn quantise_weights(w: &[f32], oc: usize, mode: WeightScales) -> QLayer {
    let scale = weight_scales(w, oc, mode == WeightScales::Mse);
    let per = w.len() / oc.max(1);
    let weight = w
        .iter()
        .enumerate()
        .map(|(i, &v)| {
            (v as f64 / scale[i / per.max(1)] as f64)
                .round_ties_even()
                .clamp(-127.0, 127.0) as i8
        })
        .collect();
    QLayer {
        weight,
        scale,
        bias: None,
    }
}

impl QuantModel {
    /// The file tables of this model (`arch` names the family).
    pub fn to_tables(&self, arch: &str) -> QuantTables {
        QuantTables {
            layers: self
                .layers
                .iter()
                .map(|(name, l)| {
                    let shape = self
                        .graph
                        .nodes
                        .iter()
                        .find(|n| &n.name == name)
                        .and_then(|n| match &n.op {
                            Op::Conv(c) => Some(vec![c.oc, c.ic / c.groups, c.geom.kh, c.geom.kw]),
                            _ => None,
                        })
                        .unwrap_or_else(|| {
                            vec![l.scale.len(), l.weight.len() / l.scale.len().max(1)]
                        });
                    QuantLayer {
                        name: name.clone(),
                        shape,
                        weight: l.weight.clone(),
                        scale: l.scale.clone(),
                        bias: l.bias.clone(),
                    }
                })
                .collect(),
            act_names: self.graph.tensors.iter().map(|t| t.name.clone()).collect(),
            act_scale: self.act.iter().map(|q| q.scale).collect(),
            act_zero_point: self.act.iter().map(|q| q.zero_point).collect(),
            keep_float: self.keep_float.clone(),
            arch: arch.to_string(),
            calibration_method: self.method.clone(),
            calibration_samples: self.samples,
            weight_scales: self.weight_scales.name().to_string(),
            equalize: self.equalized,
            bias_correct: self.bias_corrected,
        }
    }

    /// Rebuilds a quantised model for the optimised graph `g` from file tables,
    /// checking that every name and shape fits the network. `file` names errors.
    pub fn from_tables(g: &Graph, t: &QuantTables, file: &str) -> Result<QuantModel> {
        let graph = int8_graph(g);
        let bad =
            |m: String| Error::model(format!("{file}: quantisation does not fit the model: {m}"));
        if t.act_names.len() != graph.tensors.len() {
            return Err(bad(format!(
                "{} activation entries for a network of {} tensors",
                t.act_names.len(),
                graph.tensors.len()
            )));
        }
        if let Some((i, (a, b))) = t
            .act_names
            .iter()
            .zip(&graph.tensors)
            .enumerate()
            .find(|(_, (a, b))| **a != b.name)
        {
            return Err(bad(format!(
                "activation {i} is `{a}`, the network's tensor {i} is `{}`",
                b.name
            )));
        }
        let mut layers = BTreeMap::new();
        for l in &t.layers {
            let node = graph
                .nodes
                .iter()
                .find(|n| n.name == l.name)
                .ok_or_else(|| {
                    bad(format!(
                        "tensor \"q.{}.weight\": no layer `{}`",
                        l.name, l.name
                    ))
                })?;
            let Op::Conv(c) = &node.op else {
                return Err(bad(format!("layer `{}` is not a convolution", l.name)));
            };
            let want = vec![c.oc, c.ic / c.groups, c.geom.kh, c.geom.kw];
            if l.shape != want {
                return Err(bad(format!(
                    "tensor \"q.{}.weight\": shape {:?} expected {:?}",
                    l.name, l.shape, want
                )));
            }
            layers.insert(
                l.name.clone(),
                QLayer {
                    weight: l.weight.clone(),
                    scale: l.scale.clone(),
                    bias: l.bias.clone(),
                },
            );
        }
        for n in &graph.nodes {
            if matches!(n.op, Op::Conv(_))
                && !layers.contains_key(&n.name)
                && !t.keep_float.contains(&n.name)
            {
                return Err(bad(format!(
                    "convolution `{}` has no quantised weights (\"q.{}.weight\") and is not kept in float",
                    n.name, n.name
                )));
            }
        }
        Ok(QuantModel {
            graph,
            act: t
                .act_scale
                .iter()
                .zip(&t.act_zero_point)
                .map(|(&scale, &zero_point)| QParams { scale, zero_point })
                .collect(),
            layers,
            keep_float: t.keep_float.clone(),
            method: t.calibration_method.clone(),
            samples: t.calibration_samples,
            weight_scales: t.weight_scales.parse()?,
            equalized: t.equalize,
            bias_corrected: t.bias_correct,
        })
    }
}

/// The tensors and metadata of the quantised file of `qm`: the source file's tensors
/// (wrapper prefix stripped, bytes unchanged) plus the quantisation tables.
pub fn quantised_file(
    src: &edgelpr_weights::WeightFile,
    model: &Model,
    qm: &QuantModel,
) -> (Vec<edgelpr_weights::OwnedTensor>, BTreeMap<String, String>) {
    let keys = edgelpr_weights::KeyMap::new(src);
    let prefix = keys.prefix().to_string();
    let mut tensors: Vec<edgelpr_weights::OwnedTensor> = src
        .tensors()
        .filter(|t| !t.name.starts_with(edgelpr_weights::quant_format::PREFIX))
        .map(|t| {
            edgelpr_weights::OwnedTensor::new(
                t.name.strip_prefix(prefix.as_str()).unwrap_or(t.name),
                t.dtype,
                t.shape.to_vec(),
                t.data.to_vec(),
            )
        })
        .collect();
    let (qt, qmeta) = qm.to_tables(model.family().name()).to_tensors();
    tensors.extend(qt);
    let mut meta = src.metadata().clone();
    meta.extend(qmeta);
    (tensors, meta)
}

/// Writes the quantised file of `qm` (see [`quantised_file`]) to `path`.
pub fn save(
    src: &edgelpr_weights::WeightFile,
    model: &Model,
    qm: &QuantModel,
    path: &std::path::Path,
) -> Result<()> {
    let (t, m) = quantised_file(src, model, qm);
    edgelpr_weights::write_safetensors(path, &t, &m)?;
    Ok(())
}
