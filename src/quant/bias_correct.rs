//! Empirical bias correction (after Nagel et al., "Data-Free Quantization", ICCV 2019,
//! section 4.2): the int8 network's convolutions are biased, per output channel, by
//! their weight rounding and by the mean shift their quantised input already carries;
//! the expected error of each pre-activation is measured on the calibration images and
//! subtracted from that layer's bias before it is quantised.
//!
//! Only the linear part of a convolution is involved, so the expectation is exact from
//! per-tap input means: for tap `(ky, kx)` of input channel `i`, `M[i][ky][kx]` is the
//! mean over output pixels of the input at that tap (zero where it falls in the
//! padding). Then `E[pre_q - pre_f]_o = sum Wq[o, i, k] Mq[i, k] - sum W[o, i, k] Mf[i, k]`
//! with `Wq` the dequantised s8 weights, `Mq` the means of the int8 network's
//! (dequantised) input to the layer and `Mf` those of the f32 network's. (The data-free
//! variant of the paper needs the BatchNorm statistics, gone once BN is folded.)
//!
//! Layers are corrected one at a time in execution order, the int8 network being
//! re-run after each, so that a layer's `Mq` already reflects the corrections upstream
//! (one int8 pass over the images per quantised layer, one f32 pass in all). The
//! cheaper fixed-point alternative, correcting every layer at once from one int8 pass
//! and repeating, diverges: each layer also compensates for the upstream shift that the
//! upstream layers remove in the same step (on the tiny MobileNetV3 fixture the summed
//! mean error went from 33.5 to 1284 in four such sweeps, and to 0 layer by layer).

use super::collect::Images;
use super::qmodel::QuantModel;
use super::qplan::{dequantize, lower};
use crate::error::{Error, Result};
use crate::exec::Executor;
use crate::ir::{ConvOp, Graph, Op, TensorId};
use crate::plan::{build_plan, build_qplan, Plan, PlanOptions};
use crate::{Isa, Precision};
use std::sync::Arc;

/// Per-tap input means of convolution `c` from a dense NHWC `[h, w, ch]` input:
/// `[c.ic][kh][kw]`, added (weighted `1 / (oh ow)`) to `acc`. A one-channel input of
/// a three-channel convolution (a grey image fed to an RGB stem) stands for all three.
fn add_tap_means(c: &ConvOp, x: &[f32], (h, w, ch): (usize, usize, usize), acc: &mut [f64]) {
    let g = c.geom;
    let k = g.kh * g.kw;
    let eh = g.dh * (g.kh - 1) + 1;
    let ew = g.dw * (g.kw - 1) + 1;
    if h + 2 * g.ph < eh || w + 2 * g.pw < ew {
        return;
    }
    let oh = (h + 2 * g.ph - eh) / g.sh + 1;
    let ow = (w + 2 * g.pw - ew) / g.sw + 1;
    let inv = 1.0 / (oh * ow) as f64;
    let mut rows = vec![0.0f64; w * ch];
    for ky in 0..g.kh {
        rows.iter_mut().for_each(|v| *v = 0.0);
        for oy in 0..oh {
            let iy = (oy * g.sh + ky * g.dh) as isize - g.ph as isize;
            if iy < 0 || iy >= h as isize {
                continue;
            }
            let r = &x[iy as usize * w * ch..(iy as usize + 1) * w * ch];
            for (a, &v) in rows.iter_mut().zip(r) {
                *a += v as f64;
            }
        }
        for kx in 0..g.kw {
            for ox in 0..ow {
                let ix = (ox * g.sw + kx * g.dw) as isize - g.pw as isize;
                if ix < 0 || ix >= w as isize {
                    continue;
                }
                let px = &rows[ix as usize * ch..(ix as usize + 1) * ch];
                for i in 0..c.ic {
                    acc[i * k + ky * g.kw + kx] += px[i % ch] * inv;
                }
            }
        }
    }
}

/// `E[pre]_o - bias_o` for weights `w` (`[oc][ic/groups][k]`) and tap means `m`.
fn expected(c: &ConvOp, w: impl Fn(usize) -> f64, m: &[f64]) -> Vec<f64> {
    let icg = c.ic / c.groups;
    let ocg = c.oc / c.groups;
    let k = c.geom.kh * c.geom.kw;
    (0..c.oc)
        .map(|o| {
            let g = o / ocg;
            let mut s = 0.0;
            for j in 0..icg {
                let mb = (g * icg + j) * k;
                let wb = (o * icg + j) * k;
                for t in 0..k {
                    s += w(wb + t) * m[mb + t];
                }
            }
            s
        })
        .collect()
}

fn plan_options(images: &Images, precision: Precision) -> Result<PlanOptions> {
    Ok(PlanOptions {
        batch: 1,
        in_channels: images.c,
        height: images.h,
        width: images.w,
        isa: Isa::selected().map_err(Error::input)?,
        keep_taps: false,
        keep_all: true,
        precision,
        winograd: false,
    })
}

/// `(h, w, c)` of tensor `t` in `plan` (kept with `keep_all`), when it can be the input
/// of convolution `conv` (`c` equal to its input channels, or 1).
fn dims(plan: &Plan, t: TensorId, conv: &ConvOp) -> Option<(usize, usize, usize)> {
    plan.tensors
        .iter()
        .find(|(id, _)| *id == t)
        .map(|(_, r)| (r.view.h, r.view.w, r.view.c))
        .filter(|&(_, _, c)| c == conv.ic || c == 1)
}

/// The quantised convolutions of `qm`, in execution order: node index in `qm.graph`.
fn quantised_convs(qm: &QuantModel) -> Vec<usize> {
    qm.graph
        .nodes
        .iter()
        .enumerate()
        .filter(|(_, n)| matches!(n.op, Op::Conv(_)) && qm.layers.contains_key(&n.name))
        .map(|(k, _)| k)
        .collect()
}

/// Per-tap means of the f32 inputs of the convolutions `convs` of `g`.
fn f32_means(g: &Graph, convs: &[usize], images: &Images, threads: usize) -> Result<Vec<Vec<f64>>> {
    let plan = Arc::new(build_plan(g, plan_options(images, Precision::F32)?)?);
    let mut exec = Executor::new(plan.clone(), threads)?;
    let per = images.c * images.h * images.w;
    let mut acc: Vec<Vec<f64>> = convs
        .iter()
        .map(|&k| match &g.nodes[k].op {
            Op::Conv(c) => vec![0.0; c.ic * c.geom.kh * c.geom.kw],
            _ => Vec::new(),
        })
        .collect();
    for i in 0..images.n {
        exec.run(&images.data[i * per..(i + 1) * per])?;
        for (a, &k) in acc.iter_mut().zip(convs) {
            let n = &g.nodes[k];
            let Op::Conv(c) = &n.op else { continue };
            let t = n.inputs[0];
            let (Some(d), Some(x)) = (dims(&plan, t, c), exec.read_tensor(t)) else {
                return Err(Error::model(format!(
                    "bias correction: input of `{}` is not materialised",
                    n.name
                )));
            };
            add_tap_means(c, &x, d, a);
        }
    }
    for a in &mut acc {
        a.iter_mut().for_each(|v| *v /= images.n as f64);
    }
    Ok(acc)
}

/// Per-tap means of the int8 network's (dequantised) inputs to the nodes `ks` of
/// `qm.graph` (one int8 pass over the images).
fn int8_means(
    qm: &QuantModel,
    ks: &[usize],
    images: &Images,
    threads: usize,
) -> Result<Vec<Vec<f64>>> {
    let low = lower(qm)?;
    let plan = Arc::new(build_qplan(qm, plan_options(images, Precision::Int8)?)?);
    let mut exec = Executor::new(plan.clone(), threads)?;
    let mut layers = Vec::with_capacity(ks.len());
    for &k in ks {
        let name = &qm.graph.nodes[k].name;
        let Op::Conv(c) = &qm.graph.nodes[k].op else {
            return Err(Error::model(format!(
                "bias correction: `{name}` is not a convolution"
            )));
        };
        let t = low
            .graph
            .nodes
            .iter()
            .find(|n| &n.name == name)
            .map(|n| n.inputs[0])
            .ok_or_else(|| Error::model(format!("bias correction: no int8 node `{name}`")))?;
        let d = dims(&plan, t, c).ok_or_else(|| {
            Error::model(format!(
                "bias correction: input of `{name}` is not materialised"
            ))
        })?;
        let qp = low.qp[t];
        let lut: Vec<f32> = (0..=255u8).map(|v| dequantize(v, qp)).collect();
        layers.push((name, c, t, d, lut));
    }
    let per = images.c * images.h * images.w;
    let mut acc: Vec<Vec<f64>> = layers
        .iter()
        .map(|l| vec![0.0; l.1.ic * l.1.geom.kh * l.1.geom.kw])
        .collect();
    let mut x = Vec::new();
    for i in 0..images.n {
        exec.run(&images.data[i * per..(i + 1) * per])?;
        for ((name, c, t, d, lut), a) in layers.iter().zip(acc.iter_mut()) {
            let codes = exec.read_tensor_u8(*t).ok_or_else(|| {
                Error::model(format!(
                    "bias correction: the int8 input of `{name}` is not stored as uint8"
                ))
            })?;
            x.clear();
            x.extend(codes.iter().map(|&v| lut[v as usize]));
            add_tap_means(c, &x, *d, a);
        }
    }
    for a in &mut acc {
        a.iter_mut().for_each(|v| *v /= images.n as f64);
    }
    Ok(acc)
}

/// The expected pre-activation error `E[pre_q - pre_f]` per output channel of node `k`,
/// biases included (the int8 layer's own, [`super::QLayer::bias`], when it has one).
fn layer_error(qm: &QuantModel, k: usize, mq: &[f64], mf: &[f64]) -> Vec<f64> {
    let n = &qm.graph.nodes[k];
    let (Op::Conv(c), Some(l)) = (&n.op, qm.layers.get(&n.name)) else {
        return Vec::new();
    };
    let per = c.weight.len() / c.oc.max(1);
    let eq = expected(
        c,
        |i| l.weight[i] as f64 * l.scale[i / per.max(1)] as f64,
        mq,
    );
    let ef = expected(c, |i| c.weight[i] as f64, mf);
    let bf = |o: usize| c.bias.as_ref().map_or(0.0, |b| b[o] as f64);
    let bq = |o: usize| l.bias.as_ref().map_or(bf(o), |b| b[o] as f64);
    (0..c.oc)
        .map(|o| (eq[o] + bq(o)) - (ef[o] + bf(o)))
        .collect()
}

/// What [`bias_correct`] did, per corrected layer in execution order.
#[derive(Clone, Debug, Default)]
pub struct BiasReport {
    /// `(layer, largest correction, largest |bias| before)`.
    pub layers: Vec<(String, f32, f32)>,
}

/// Corrects the biases of every quantised convolution of `qm` in place (see the module
/// docs). `progress(done, total)` after each layer.
pub fn bias_correct(
    qm: &mut QuantModel,
    images: Images,
    threads: usize,
    progress: &mut dyn FnMut(usize, usize),
) -> Result<BiasReport> {
    let convs = quantised_convs(qm);
    let mf = f32_means(&qm.graph, &convs, &images, threads.max(1))?;
    let mut report = BiasReport::default();
    for (j, &k) in convs.iter().enumerate() {
        let mq = int8_means(qm, &[k], &images, threads.max(1))?;
        let err = layer_error(qm, k, &mq[0], &mf[j]);
        let n = &qm.graph.nodes[k];
        if let (Op::Conv(c), Some(l)) = (&n.op, qm.layers.get_mut(&n.name)) {
            let b = l
                .bias
                .get_or_insert_with(|| c.bias.clone().unwrap_or_else(|| vec![0.0; c.oc]));
            let big = b.iter().fold(0.0f32, |m, v| m.max(v.abs()));
            let mut most = 0.0f32;
            for (v, e) in b.iter_mut().zip(&err) {
                *v -= *e as f32;
                most = most.max(e.abs() as f32);
            }
            report.layers.push((n.name.clone(), most, big));
        }
        progress(j + 1, convs.len());
    }
    Ok(report)
}

/// Per quantised convolution of `qm` (in execution order): its name and the expected
/// pre-activation error `E[pre_q - pre_f]` per output channel on `images`, each layer
/// measured with the int8 network as it is (for tests and diagnostics).
pub fn pre_activation_errors(
    qm: &QuantModel,
    images: Images,
    threads: usize,
) -> Result<Vec<(String, Vec<f64>)>> {
    let convs = quantised_convs(qm);
    let mf = f32_means(&qm.graph, &convs, &images, threads.max(1))?;
    let mq = int8_means(qm, &convs, &images, threads.max(1))?;
    Ok(convs
        .iter()
        .enumerate()
        .map(|(j, &k)| {
            (
                qm.graph.nodes[k].name.clone(),
                layer_error(qm, k, &mq[j], &mf[j]),
            )
        })
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::Model;
    use crate::quant::{calibrate, CalibOptions};

    /// Per quantised convolution without activation whose output is materialised in
    /// uint8 (its pre-activation; not those whose residual add the int8 plan fuses):
    /// the mean over channels of `|mean(y_q - y_f)|` over the images, summed over those
    /// layers.
    fn output_mean_error(qm: &QuantModel, images: &Images) -> f64 {
        let g = &qm.graph;
        let fp = Arc::new(build_plan(g, plan_options(images, Precision::F32).unwrap()).unwrap());
        let qp = Arc::new(build_qplan(qm, plan_options(images, Precision::Int8).unwrap()).unwrap());
        let mut fe = Executor::new(fp, 1).unwrap();
        let mut qe = Executor::new(qp, 1).unwrap();
        let ks: Vec<usize> = quantised_convs(qm)
            .into_iter()
            .filter(|&k| matches!(&g.nodes[k].op, Op::Conv(c) if c.act == edgelpr_kernels::Activation::None))
            .filter(|&k| qe.read_tensor_u8(g.nodes[k].output).is_some())
            .collect();
        assert!(ks.len() >= 4, "{} layers measured", ks.len());
        let per = images.c * images.h * images.w;
        let mut sums: Vec<Vec<f64>> = ks
            .iter()
            .map(|&k| vec![0.0; g.channels(g.nodes[k].output)])
            .collect();
        for i in 0..images.n {
            let x = &images.data[i * per..(i + 1) * per];
            fe.run(x).unwrap();
            qe.run(x).unwrap();
            for (s, &k) in sums.iter_mut().zip(&ks) {
                let t = g.nodes[k].output;
                let f = fe.read_tensor(t).unwrap();
                let q = qe.read_tensor_u8(t).unwrap();
                let c = s.len();
                let px = (f.len() / c) as f64;
                for (j, (a, &b)) in f.iter().zip(&q).enumerate() {
                    s[j % c] += (dequantize(b, qm.act[t]) as f64 - *a as f64) / px;
                }
            }
        }
        sums.iter()
            .map(|s| s.iter().map(|v| (v / images.n as f64).abs()).sum::<f64>() / s.len() as f64)
            .sum()
    }

    #[test]
    fn bias_correction_removes_the_mean_error_of_every_layer() {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures");
        let m = Model::load(dir.join("tiny_mobilenet_v3_large.safetensors")).unwrap();
        let n = 6;
        let data = crate::bench::bev_like_input(n, 64, 11);
        let images = Images {
            data: &data,
            n,
            c: 3,
            h: 64,
            w: 64,
        };
        let plain = calibrate(
            &m,
            images,
            &CalibOptions {
                equalize: false,
                bias_correct: false,
                ..Default::default()
            },
            &mut |_, _| {},
        )
        .unwrap();
        let fixed = calibrate(
            &m,
            images,
            &CalibOptions {
                equalize: false,
                bias_correct: true,
                ..Default::default()
            },
            &mut |_, _| {},
        )
        .unwrap();
        let total = |qm: &QuantModel| -> f64 {
            pre_activation_errors(qm, images, 1)
                .unwrap()
                .iter()
                .map(|(_, e)| e.iter().map(|v| v.abs()).sum::<f64>() / e.len() as f64)
                .sum()
        };
        let (before, after) = (total(&plain), total(&fixed));
        eprintln!("mean |E[pre_q - pre_f]| summed over layers: {before:.4} -> {after:.4}");
        assert!(before > 0.0);
        // Each layer was measured with every correction upstream in place, so with all of
        // them in place every layer's expected error is (up to rounding) gone.
        assert!(after < 0.05 * before, "{before} -> {after}");
        let (ob, oa) = (
            output_mean_error(&plain, &images),
            output_mean_error(&fixed, &images),
        );
        eprintln!("mean |E[y_q - y_f]| of the linear layers' outputs: {ob:.4} -> {oa:.4}");
        assert!(oa < 0.7 * ob, "{ob} -> {oa}");
    }
}
