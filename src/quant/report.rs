//! Per-layer int8 sensitivity: for each quantised convolution of a calibrated model,
//! how much quantising that one layer costs when every other convolution runs in f32.
//!
//! One calibration serves every variant: the activation ranges do not depend on which
//! layers are kept in float, so the variant for layer L is the calibrated model with
//! only L's s8 weights left (all other convolutions in `keep_float`). Additions,
//! pooling and squeeze-excitation scaling stay in int8 in every variant (the int8 plan
//! always runs them quantised), so the report also gives that floor: the descriptor
//! cosine with no convolution quantised.
//!
//! Per layer it measures, over the evaluation images:
//! - the SQNR of the layer's output tensor, `10 log10(sum x^2 / sum (x - xq)^2)` with
//!   `x` the f32 run's activation and `xq` the variant's dequantised output (for a
//!   convolution whose residual add the int8 plan fuses, the add's output);
//! - the mean (and smallest) cosine between the variant's descriptor and the f32 one;
//! - the mean cosine of the whole int8 model with only this layer moved to float.
//!
//! Rows are sorted by the last (what keeping the layer in float buys, most first), and
//! [`most_sensitive`] takes the first `K` (`CalibOptions::auto_keep`). The one-layer
//! measures say where quantisation noise enters, but they do not predict that: on the
//! trained MobileNetV3 the convolutions in f32 between int8 adds and SE scalings pass
//! on more error than int8 convolutions, so the worst layer alone
//! (`features.2.block.1.0`, cosine 0.875) lowers the whole model's cosine when it is
//! the one kept in float (0.9611 vs 0.9626).

use super::collect::Images;
use super::qmodel::QuantModel;
use crate::error::{Error, Result};
use crate::exec::Executor;
use crate::ir::{Op, TensorId};
use crate::plan::{build_plan, build_qplan, PlanOptions};
use crate::{Isa, Precision};
use std::collections::BTreeMap;
use std::sync::Arc;

/// Reference activations are kept for every layer and image when they fit in this
/// many f32 values (256 MiB); beyond it the f32 network is rerun per layer instead.
const CACHE_VALUES: usize = 64 << 20;

/// One quantised convolution's sensitivity.
#[derive(Clone, Debug, PartialEq)]
pub struct LayerSensitivity {
    /// Node name (as for `--keep-float`).
    pub name: String,
    /// `conv KxK/S`, `pwconv`, `dwconv KxK/S`.
    pub kind: String,
    /// Multiply-accumulates per image at the evaluation size.
    pub macs: u64,
    /// SQNR of the layer's output in dB (`+inf` when it is exact).
    pub sqnr_db: f64,
    /// Mean descriptor cosine to f32 over the evaluation images.
    pub cosine: f64,
    /// Smallest descriptor cosine to f32.
    pub min_cosine: f64,
    /// Mean descriptor cosine to f32 of the whole calibrated model with only this
    /// layer moved to float (what keeping it in float buys, against
    /// [`SensitivityReport::full_cosine`]).
    pub keep_float_cosine: f64,
}

/// The sensitivity report of a calibrated model (see the module docs).
#[derive(Clone, Debug, PartialEq)]
pub struct SensitivityReport {
    /// One row per quantised convolution, the one whose move to float helps most first.
    pub layers: Vec<LayerSensitivity>,
    /// Mean descriptor cosine with no convolution quantised (adds, pooling and
    /// squeeze-excitation scaling still in int8).
    pub floor_cosine: f64,
    /// Mean descriptor cosine of the model as calibrated (every layer it quantises).
    pub full_cosine: f64,
    /// Evaluation images.
    pub samples: usize,
}

fn cosine(a: &[f32], b: &[f32]) -> f64 {
    let dot: f64 = a.iter().zip(b).map(|(x, y)| *x as f64 * *y as f64).sum();
    let na: f64 = a.iter().map(|x| (*x as f64).powi(2)).sum::<f64>().sqrt();
    let nb: f64 = b.iter().map(|x| (*x as f64).powi(2)).sum::<f64>().sqrt();
    if na == 0.0 && nb == 0.0 {
        1.0
    } else {
        (dot / (na * nb).max(1e-300)).clamp(-1.0, 1.0)
    }
}

fn kind(op: &Op) -> String {
    match op {
        Op::Conv(c) => {
            let k = format!("{}x{}/{}", c.geom.kh, c.geom.kw, c.geom.sh);
            match op.kind() {
                "pwconv" if c.geom.sh == 1 => "pwconv".to_string(),
                other => format!("{other} {k}"),
            }
        }
        o => o.kind().to_string(),
    }
}

/// `qm` with `layer` moved to float.
fn without(qm: &QuantModel, layer: &str) -> QuantModel {
    let mut q = qm.clone();
    q.layers.remove(layer);
    q.keep_float.push(layer.to_string());
    q
}

/// `qm` with only `only` quantised (every other convolution in float).
fn variant(qm: &QuantModel, only: Option<&str>) -> QuantModel {
    let layers: BTreeMap<_, _> = qm
        .layers
        .iter()
        .filter(|(k, _)| Some(k.as_str()) == only)
        .map(|(k, v)| (k.clone(), v.clone()))
        .collect();
    let keep_float = qm
        .graph
        .nodes
        .iter()
        .filter(|n| matches!(n.op, Op::Conv(_)) && !layers.contains_key(&n.name))
        .map(|n| n.name.clone())
        .collect();
    QuantModel {
        graph: qm.graph.clone(),
        act: qm.act.clone(),
        layers,
        keep_float,
        method: qm.method.clone(),
        samples: qm.samples,
        weight_scales: qm.weight_scales,
        equalized: qm.equalized,
        bias_corrected: qm.bias_corrected,
    }
}

/// An executor with the descriptor size of its plan.
struct Run {
    exec: Executor,
    d: usize,
}

impl Run {
    fn new(plan: crate::plan::Plan, threads: usize) -> Result<Run> {
        let d = plan.output("descriptor_l2").map_or(0, |r| r.view.c);
        Ok(Run {
            exec: Executor::new(Arc::new(plan), threads)?,
            d,
        })
    }

    fn descriptor(&mut self, image: &[f32]) -> Result<Vec<f32>> {
        self.exec.run(image)?;
        let mut v = vec![0.0; self.d];
        self.exec.read_into("descriptor_l2", &mut v)?;
        Ok(v)
    }

    fn tensor(&self, t: TensorId, name: &str) -> Result<Vec<f32>> {
        self.exec.read_tensor(t).ok_or_else(|| {
            Error::model(format!(
                "quant-report: tensor `{name}` is not readable in the plan"
            ))
        })
    }
}

/// The sensitivity report of `qm` on `eval` (see the module docs). `progress(done,
/// total)` is called after each layer (`total` = quantised layers + 2).
pub fn sensitivity(
    qm: &QuantModel,
    eval: Images,
    threads: usize,
    progress: &mut dyn FnMut(usize, usize),
) -> Result<SensitivityReport> {
    let per = eval.c * eval.h * eval.w;
    if eval.n == 0 || eval.data.len() != eval.n * per {
        return Err(Error::input(format!(
            "quant-report needs at least one image and {} values per image; got {} values for {} images",
            per,
            eval.data.len(),
            eval.n
        )));
    }
    if qm.layers.is_empty() {
        return Err(Error::input(
            "quant-report: the model has no quantised convolution (all kept in float)",
        ));
    }
    let threads = threads.max(1);
    let opts = PlanOptions {
        batch: 1,
        in_channels: eval.c,
        height: eval.h,
        width: eval.w,
        isa: Isa::selected().map_err(Error::input)?,
        keep_taps: false,
        keep_all: true,
        precision: Precision::F32,
        winograd: true,
    };
    let g = &qm.graph;
    let sizes = crate::plan::infer_sizes(g, eval.h, eval.w)?;
    // The tensor each convolution writes in the int8 plan: its output, or the output
    // of the residual add fused into it (whose pre-add value is never materialised).
    let low = super::qplan::lower(qm)?;
    let written = |name: &str, t: TensorId| {
        low.graph
            .nodes
            .iter()
            .find(|m| m.name == name)
            .map_or(t, |m| m.output)
    };
    // The quantised convolutions in graph order: (name, output tensor, macs, kind).
    let convs: Vec<(&str, TensorId, u64, String)> = g
        .nodes
        .iter()
        .filter(|n| qm.layers.contains_key(&n.name))
        .filter_map(|n| match &n.op {
            Op::Conv(c) => {
                let (h, w) = sizes[n.output];
                let macs = (h * w * c.oc * (c.ic / c.groups) * c.geom.kh * c.geom.kw) as u64;
                Some((
                    n.name.as_str(),
                    written(&n.name, n.output),
                    macs,
                    kind(&n.op),
                ))
            }
            _ => None,
        })
        .collect();
    let total = convs.len() + 2;
    let image = |i: usize| &eval.data[i * per..(i + 1) * per];

    let mut reference = Run::new(build_plan(g, opts)?, threads)?;
    let cache_len: usize = convs
        .iter()
        .map(|c| sizes[c.1].0 * sizes[c.1].1 * g.channels(c.1))
        .sum::<usize>()
        .saturating_mul(eval.n);
    let cache = cache_len <= CACHE_VALUES;
    let mut ref_desc = Vec::with_capacity(eval.n);
    let mut ref_taps: Vec<Vec<Vec<f32>>> = Vec::new();
    for i in 0..eval.n {
        ref_desc.push(reference.descriptor(image(i))?);
        if cache {
            ref_taps.push(
                convs
                    .iter()
                    .map(|c| reference.tensor(c.1, c.0))
                    .collect::<Result<_>>()?,
            );
        }
    }

    let cosines = |run: &mut Run| -> Result<(f64, f64)> {
        let (mut sum, mut min) = (0.0, f64::INFINITY);
        for (i, r) in ref_desc.iter().enumerate() {
            let c = cosine(r, &run.descriptor(image(i))?);
            sum += c;
            min = min.min(c);
        }
        Ok((sum / eval.n as f64, min))
    };
    let qopts = PlanOptions {
        keep_all: false,
        ..opts
    };
    let full_cosine = cosines(&mut Run::new(build_qplan(qm, qopts)?, threads)?)?.0;
    progress(1, total);
    let floor_cosine = cosines(&mut Run::new(
        build_qplan(&variant(qm, None), qopts)?,
        threads,
    )?)?
    .0;
    progress(2, total);

    let mut layers = Vec::with_capacity(convs.len());
    for (li, (name, t, macs, kind)) in convs.iter().enumerate() {
        let qv = variant(qm, Some(name));
        let mut run = Run::new(build_qplan(&qv, opts)?, threads)?;
        let (mut signal, mut noise) = (0.0f64, 0.0f64);
        let (mut sum, mut min) = (0.0, f64::INFINITY);
        for i in 0..eval.n {
            let c = cosine(&ref_desc[i], &run.descriptor(image(i))?);
            sum += c;
            min = min.min(c);
            let xq = run.tensor(*t, name)?;
            let fresh;
            let x = if cache {
                &ref_taps[i][li]
            } else {
                reference.exec.run(image(i))?;
                fresh = reference.tensor(*t, name)?;
                &fresh
            };
            for (a, b) in x.iter().zip(&xq) {
                signal += (*a as f64).powi(2);
                noise += (*a as f64 - *b as f64).powi(2);
            }
        }
        let keep_float_cosine = cosines(&mut Run::new(
            build_qplan(&without(qm, name), qopts)?,
            threads,
        )?)?
        .0;
        let sqnr_db = if noise > 0.0 {
            10.0 * (signal / noise).log10()
        } else {
            f64::INFINITY
        };
        layers.push(LayerSensitivity {
            name: name.to_string(),
            kind: kind.clone(),
            macs: *macs,
            sqnr_db,
            cosine: sum / eval.n as f64,
            min_cosine: min,
            keep_float_cosine,
        });
        progress(li + 3, total);
    }
    layers.sort_by(|a, b| {
        b.keep_float_cosine
            .total_cmp(&a.keep_float_cosine)
            .then(a.cosine.total_cmp(&b.cosine))
            .then(a.name.cmp(&b.name))
    });
    Ok(SensitivityReport {
        layers,
        floor_cosine,
        full_cosine,
        samples: eval.n,
    })
}

/// The names of the `k` layers of `report` whose move to float helps most (its first
/// `k` rows), or an error when it has fewer quantised layers than that.
pub fn most_sensitive(report: &SensitivityReport, k: usize) -> Result<Vec<String>> {
    if k > report.layers.len() {
        return Err(Error::input(format!(
            "--auto-keep {k}: the model has only {} quantised convolutions",
            report.layers.len()
        )));
    }
    Ok(report.layers[..k].iter().map(|l| l.name.clone()).collect())
}

impl SensitivityReport {
    /// One JSON object: `samples`, `full_cosine`, `floor_cosine` and `layers` (an array
    /// of `name`, `kind`, `macs`, `sqnr_db`, `cosine`, `min_cosine`, `keep_float_cosine`,
    /// in report order; only
    /// the first `top` rows when given). A non-finite SQNR is `null`.
    pub fn to_json(&self, top: Option<usize>) -> String {
        let num = |v: f64| {
            if v.is_finite() {
                format!("{v:.6}")
            } else {
                "null".to_string()
            }
        };
        let rows: Vec<String> = self
            .layers
            .iter()
            .take(top.unwrap_or(usize::MAX))
            .map(|l| {
                format!(
                    "{{\"name\":\"{}\",\"kind\":\"{}\",\"macs\":{},\"sqnr_db\":{},\"cosine\":{},\"min_cosine\":{},\"keep_float_cosine\":{}}}",
                    l.name.replace('\\', "\\\\").replace('"', "\\\""),
                    l.kind,
                    l.macs,
                    num(l.sqnr_db),
                    num(l.cosine),
                    num(l.min_cosine),
                    num(l.keep_float_cosine)
                )
            })
            .collect();
        format!(
            "{{\"samples\":{},\"quantised_layers\":{},\"full_cosine\":{},\"floor_cosine\":{},\"layers\":[{}]}}",
            self.samples,
            self.layers.len(),
            num(self.full_cosine),
            num(self.floor_cosine),
            rows.join(",")
        )
    }
}

/// Evenly spaced images `[0, n)` of `images`, at most `max` of them.
pub fn subsample(images: &Images, max: usize) -> (Vec<f32>, usize) {
    let per = images.c * images.h * images.w;
    let take = max.clamp(1, images.n.max(1)).min(images.n);
    let mut data = Vec::with_capacity(take * per);
    for i in 0..take {
        let j = i * images.n / take;
        data.extend_from_slice(&images.data[j * per..(j + 1) * per]);
    }
    (data, take)
}
