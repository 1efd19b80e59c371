//! Cross-layer equalisation (Nagel et al., "Data-Free Quantization Through Weight
//! Equalization and Bias Correction", ICCV 2019, section 4.1), as an exact rewrite of
//! the float graph before calibration.
//!
//! For a convolution `P` whose activation is positively homogeneous (`relu(x / s) =
//! relu(x) / s` for `s > 0`: ReLU or none), output channel `i` of `P` (its weights and
//! bias) is divided by `s_i` and every linear reader of that channel multiplies its
//! weights for input channel `i` by `s_i`; the network computes the same function.
//! Readers are found through ops that commute with a per-channel scale: global average
//! pooling (MobileNetV3's squeeze path) and the squeeze-excitation multiply `x * se`
//! (as its `x`). Any other reader (an add, a concat, a slice, a graph output, a
//! residual input, a layer kept in float) leaves `P` alone.
//!
//! `s_i = sqrt(r1_i / r2_i)` with `r1_i` the largest magnitude of `P`'s output channel
//! `i` and `r2_i` the largest magnitude of input channel `i` over the readers' weights,
//! which makes both ranges `sqrt(r1_i r2_i)`. Pairs overlap (a depthwise convolution
//! reads one pair's output and writes the next), so the sweep is repeated.
//!
//! With per-output-channel weight scales `P`'s own quantisation does not care about
//! its row scaling; what changes is the readers' rows (their input channels become
//! comparable) and the per-tensor activation range of the tensor in between.

use crate::ir::{Graph, Op, TensorId};
use edgelpr_kernels::Activation;

/// Collects into `out` the node indices of the convolutions that absorb a per-channel
/// scale of tensor `t`; false when some reader cannot.
fn absorbers(g: &Graph, t: TensorId, keep_float: &[String], out: &mut Vec<usize>) -> bool {
    if g.outputs.iter().any(|&(_, o)| o == t) {
        return false;
    }
    for (k, n) in g.nodes.iter().enumerate() {
        for (pos, &i) in n.inputs.iter().enumerate() {
            if i != t {
                continue;
            }
            let ok = match &n.op {
                Op::Conv(_) if pos == 0 && !keep_float.contains(&n.name) => {
                    out.push(k);
                    true
                }
                Op::GlobalAvgPool => absorbers(g, n.output, keep_float, out),
                Op::ScaleChannels if pos == 0 => absorbers(g, n.output, keep_float, out),
                _ => false,
            };
            if !ok {
                return false;
            }
        }
    }
    !out.is_empty()
}

/// Largest magnitude of input channel `i` in conv weights `w` (`[oc][ic/groups][k]`).
fn in_channel_absmax(c: &crate::ir::ConvOp, i: usize) -> f32 {
    let icg = c.ic / c.groups;
    let ocg = c.oc / c.groups;
    let k = c.geom.kh * c.geom.kw;
    let g = i / icg;
    let j = i % icg;
    let mut m = 0.0f32;
    for o in g * ocg..(g + 1) * ocg {
        let base = (o * icg + j) * k;
        for &v in &c.weight[base..base + k] {
            m = m.max(v.abs());
        }
    }
    m
}

/// Multiplies input channel `i`'s weights of `c` by `s`.
fn scale_in_channel(c: &mut crate::ir::ConvOp, i: usize, s: f32) {
    let icg = c.ic / c.groups;
    let ocg = c.oc / c.groups;
    let k = c.geom.kh * c.geom.kw;
    let g = i / icg;
    let j = i % icg;
    for o in g * ocg..(g + 1) * ocg {
        let base = (o * icg + j) * k;
        for v in &mut c.weight[base..base + k] {
            *v *= s;
        }
    }
}

/// What [`equalize`] did.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct EqualizeReport {
    /// Convolutions whose output channels were rescaled.
    pub pairs: usize,
    /// Sweeps run.
    pub sweeps: usize,
    /// Largest relative change of any scale in the last sweep (convergence).
    pub last_change: f32,
}

/// Equalises every valid pair of `g` (see the module docs) in place, skipping layers
/// named in `keep_float`, for up to `sweeps` sweeps (stopping early once no scale
/// moves by more than 1e-4).
pub fn equalize(g: &mut Graph, keep_float: &[String], sweeps: usize) -> EqualizeReport {
    let mut pairs: Vec<(usize, Vec<usize>)> = Vec::new();
    for (k, n) in g.nodes.iter().enumerate() {
        let Op::Conv(c) = &n.op else { continue };
        if c.residual
            || !matches!(c.act, Activation::None | Activation::Relu)
            || keep_float.contains(&n.name)
        {
            continue;
        }
        let mut abs = Vec::new();
        if absorbers(g, n.output, keep_float, &mut abs) {
            abs.sort_unstable();
            abs.dedup();
            pairs.push((k, abs));
        }
    }
    let mut report = EqualizeReport {
        pairs: pairs.len(),
        ..Default::default()
    };
    for _ in 0..sweeps {
        report.sweeps += 1;
        let mut change = 0.0f32;
        for (p, abs) in &pairs {
            let Op::Conv(pc) = &g.nodes[*p].op else {
                continue;
            };
            let oc = pc.oc;
            let per = pc.weight.len() / oc.max(1);
            let r1: Vec<f32> = (0..oc)
                .map(|o| {
                    pc.weight[o * per..(o + 1) * per]
                        .iter()
                        .fold(0.0f32, |m, v| m.max(v.abs()))
                })
                .collect();
            let mut r2 = vec![0.0f32; oc];
            for &a in abs {
                if let Op::Conv(ac) = &g.nodes[a].op {
                    for (i, r) in r2.iter_mut().enumerate() {
                        *r = r.max(in_channel_absmax(ac, i));
                    }
                }
            }
            let s: Vec<f32> = r1
                .iter()
                .zip(&r2)
                .map(|(&a, &b)| {
                    if a > 0.0 && b > 0.0 && (a / b).is_finite() {
                        (a / b).sqrt().clamp(1e-4, 1e4)
                    } else {
                        1.0
                    }
                })
                .collect();
            for &v in &s {
                change = change.max((v - 1.0).abs());
            }
            if let Op::Conv(pc) = &mut g.nodes[*p].op {
                for (o, &v) in s.iter().enumerate() {
                    for w in &mut pc.weight[o * per..(o + 1) * per] {
                        *w /= v;
                    }
                    if let Some(b) = pc.bias.as_mut() {
                        b[o] /= v;
                    }
                }
            }
            for &a in abs {
                if let Op::Conv(ac) = &mut g.nodes[a].op {
                    for (i, &v) in s.iter().enumerate() {
                        scale_in_channel(ac, i, v);
                    }
                }
            }
        }
        report.last_change = change;
        if change < 1e-4 {
            break;
        }
    }
    report
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::exec::Executor;
    use crate::model::Model;
    use crate::plan::{build_plan, PlanOptions};
    use crate::quant::qmodel::int8_graph;
    use crate::{Isa, Precision};
    use std::sync::Arc;

    /// The `descriptor` output of `g` for `n` images of `size`.
    fn descriptors(g: &Graph, data: &[f32], n: usize, size: usize) -> Vec<f32> {
        let opts = PlanOptions {
            batch: 1,
            in_channels: 3,
            height: size,
            width: size,
            isa: Isa::selected().unwrap(),
            keep_taps: false,
            keep_all: false,
            precision: Precision::F32,
            winograd: false,
        };
        let mut ex = Executor::new(Arc::new(build_plan(g, opts).unwrap()), 1).unwrap();
        let per = 3 * size * size;
        let mut out = Vec::new();
        for i in 0..n {
            ex.run(&data[i * per..(i + 1) * per]).unwrap();
            out.extend(ex.read("descriptor").unwrap().1);
        }
        out
    }

    /// Largest per-channel range ratio (max / min over channels) of the readers' input
    /// channels, over all pairs: what equalisation shrinks.
    fn worst_spread(g: &Graph) -> f32 {
        let mut worst = 1.0f32;
        for n in &g.nodes {
            let Op::Conv(c) = &n.op else { continue };
            if c.groups == c.ic && c.ic > 1 {
                let per = c.weight.len() / c.oc;
                let r: Vec<f32> = (0..c.oc)
                    .map(|o| {
                        c.weight[o * per..(o + 1) * per]
                            .iter()
                            .fold(0.0f32, |m, v| m.max(v.abs()))
                    })
                    .filter(|&v| v > 0.0)
                    .collect();
                let (lo, hi) = r
                    .iter()
                    .fold((f32::INFINITY, 0.0f32), |(a, b), &v| (a.min(v), b.max(v)));
                worst = worst.max(hi / lo);
            }
        }
        worst
    }

    fn check(path: &std::path::Path, size: usize) {
        let m = Model::load(path).unwrap();
        let g = int8_graph(m.graph());
        let mut e = g.clone();
        let r = equalize(&mut e, &[], 20);
        assert!(r.pairs > 0, "{}: no pairs", path.display());
        let n = 2;
        let data = crate::bench::bev_like_input(n, size, 3);
        let a = descriptors(&g, &data, n, size);
        let b = descriptors(&e, &data, n, size);
        let scale = a.iter().fold(0.0f32, |m, v| m.max(v.abs()));
        let diff = a
            .iter()
            .zip(&b)
            .fold(0.0f32, |m, (x, y)| m.max((x - y).abs()));
        assert!(
            diff <= 2e-5 * scale.max(1.0),
            "{}: {} pairs, descriptors differ by {diff} (scale {scale})",
            path.display(),
            r.pairs
        );
        // The weights did change, and depthwise ranges did not spread further.
        let changed = g
            .nodes
            .iter()
            .zip(&e.nodes)
            .any(|(x, y)| match (&x.op, &y.op) {
                (Op::Conv(p), Op::Conv(q)) => p.weight != q.weight,
                _ => false,
            });
        assert!(changed, "{}: nothing rescaled", path.display());
        assert!(
            worst_spread(&e) <= worst_spread(&g) * 1.001,
            "{}: depthwise range spread {} -> {}",
            path.display(),
            worst_spread(&g),
            worst_spread(&e)
        );
        eprintln!(
            "{}: {} pairs, {} sweeps (last change {:.1e}), max |diff| {diff:.2e} of {scale:.2e}, dw spread {:.1} -> {:.1}",
            path.display(),
            r.pairs,
            r.sweeps,
            r.last_change,
            worst_spread(&g),
            worst_spread(&e)
        );
    }

    #[test]
    fn equalisation_keeps_the_tiny_models_f32_descriptors() {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures");
        for f in [
            "tiny_mobilenet_v3_large",
            "tiny_shufflenet_v2",
            "tiny_resnet18",
        ] {
            check(&dir.join(format!("{f}.safetensors")), 64);
        }
    }

    #[test]
    fn equalisation_keeps_the_full_size_f32_descriptors() {
        let Some(dir) = std::env::var_os("EDGELPR_FIXTURES") else {
            eprintln!("skipped: EDGELPR_FIXTURES not set");
            return;
        };
        let dir = std::path::PathBuf::from(dir);
        for f in ["mobilenet_v3_large", "shufflenet_v2_x1_0", "resnet18"] {
            check(&dir.join(format!("{f}.safetensors")), 96);
        }
    }

    #[test]
    fn layers_kept_in_float_and_residual_readers_are_left_alone() {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures");
        let m = Model::load(dir.join("tiny_mobilenet_v3_large.safetensors")).unwrap();
        let g = int8_graph(m.graph());
        let keep: Vec<String> = g
            .nodes
            .iter()
            .filter(|n| matches!(n.op, Op::Conv(_)))
            .map(|n| n.name.clone())
            .collect();
        let mut e = g.clone();
        assert_eq!(equalize(&mut e, &keep, 5).pairs, 0);
        // No convolution producing a residual input (a tensor also read by an add) is
        // ever a pair's first layer.
        let mut e = g.clone();
        equalize(&mut e, &[], 5);
        for (x, y) in g.nodes.iter().zip(&e.nodes) {
            let read_by_add = g
                .nodes
                .iter()
                .any(|n| matches!(n.op, Op::Add(_)) && n.inputs.contains(&x.output));
            if let (true, Op::Conv(p), Op::Conv(q)) = (read_by_add, &x.op, &y.op) {
                assert_eq!(p.bias, q.bias, "{}: rescaled", x.name);
            }
        }
    }
}
