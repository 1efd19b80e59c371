//! Graph rewrites, run in order by [`optimize`]:
//!
//! 1. [`fold_batchnorm`]: a BN right after a conv becomes the conv's weights and bias.
//! 2. [`fuse_activations`]: an activation right after a conv or add becomes its epilogue.
//! 3. [`fuse_residual_adds`]: `act(conv(x) + r)` becomes one conv with a residual input,
//!    so the sum is formed in the conv's epilogue, not in a second pass over memory.
//! 4. [`remove_dead_nodes`]: nodes nobody reads are dropped.
//!
//! A rewrite never removes a tensor that is a graph output or a tap.

use crate::ir::{Graph, Op};
use edgelpr_kernels::Activation;

/// Runs every pass; returns how many nodes each removed, for reports.
pub fn optimize(g: &mut Graph) -> PassReport {
    PassReport {
        folded_bn: fold_batchnorm(g),
        fused_act: fuse_activations(g),
        fused_add: fuse_residual_adds(g),
        fused_shuffle: fuse_concat_shuffle(g),
        dead: remove_dead_nodes(g),
    }
}

/// What [`optimize`] did.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct PassReport {
    /// BatchNorms folded into convolutions.
    pub folded_bn: usize,
    /// Activations fused into producers.
    pub fused_act: usize,
    /// Residual adds fused into convolutions.
    pub fused_add: usize,
    /// Concat + 2-group shuffle pairs turned into one interleave.
    pub fused_shuffle: usize,
    /// Dead nodes removed.
    pub dead: usize,
}

/// Index of the node producing `t` when it is a fusable conv: no activation and no
/// residual yet, read only once, and not observed.
fn sole_conv_producer(g: &Graph, uses: &[usize], t: usize) -> Option<usize> {
    let p = g.producer(t)?;
    match &g.nodes[p].op {
        Op::Conv(c)
            if c.act == Activation::None && !c.residual && uses[t] == 1 && !g.is_observed(t) =>
        {
            Some(p)
        }
        _ => None,
    }
}

/// Folds each BatchNorm that directly follows a convolution into it:
/// `w' = w * gamma / sqrt(var + eps)`, `b' = beta + (b - mean) * gamma / sqrt(var + eps)`
/// (computed in f64).
pub fn fold_batchnorm(g: &mut Graph) -> usize {
    let mut folded = 0;
    let mut i = 0;
    while i < g.nodes.len() {
        let Op::BatchNorm(bn) = &g.nodes[i].op else {
            i += 1;
            continue;
        };
        let uses = g.use_counts();
        let Some(p) = sole_conv_producer(g, &uses, g.nodes[i].inputs[0]) else {
            i += 1;
            continue;
        };
        let bn = bn.clone();
        let out = g.nodes[i].output;
        let Op::Conv(conv) = &mut g.nodes[p].op else {
            unreachable!("checked above")
        };
        let per_oc = conv.weight.len() / conv.oc;
        let mut bias = conv.bias.take().unwrap_or_else(|| vec![0.0; conv.oc]);
        for (o, (b, ws)) in bias
            .iter_mut()
            .zip(conv.weight.chunks_exact_mut(per_oc))
            .enumerate()
        {
            let s = bn.gamma[o] as f64 / (bn.var[o] as f64 + bn.eps as f64).sqrt();
            for w in ws {
                *w = (*w as f64 * s) as f32;
            }
            *b = (bn.beta[o] as f64 + (*b as f64 - bn.mean[o] as f64) * s) as f32;
        }
        conv.bias = Some(bias);
        g.nodes[p].output = out;
        g.nodes.remove(i);
        folded += 1;
    }
    folded
}

/// Fuses each activation into the conv or add that produces its input.
pub fn fuse_activations(g: &mut Graph) -> usize {
    let mut fused = 0;
    let mut i = 0;
    while i < g.nodes.len() {
        let Op::Act(act) = g.nodes[i].op else {
            i += 1;
            continue;
        };
        let t = g.nodes[i].inputs[0];
        let uses = g.use_counts();
        let fusable = match g.producer(t) {
            Some(p) if uses[t] == 1 && !g.is_observed(t) => match &mut g.nodes[p].op {
                Op::Conv(c) if c.act == Activation::None => {
                    c.act = act;
                    Some(p)
                }
                Op::Add(a) if *a == Activation::None => {
                    *a = act;
                    Some(p)
                }
                _ => None,
            },
            _ => None,
        };
        match fusable {
            Some(p) => {
                g.nodes[p].output = g.nodes[i].output;
                g.nodes.remove(i);
                fused += 1;
            }
            None => i += 1,
        }
    }
    fused
}

/// Turns `act(conv(x) + r)` into a conv with residual `r` and activation `act`, when
/// `r` is computed before the conv runs.
pub fn fuse_residual_adds(g: &mut Graph) -> usize {
    let mut fused = 0;
    let mut i = 0;
    while i < g.nodes.len() {
        let Op::Add(act) = g.nodes[i].op else {
            i += 1;
            continue;
        };
        let uses = g.use_counts();
        let (a, b) = (g.nodes[i].inputs[0], g.nodes[i].inputs[1]);
        let ready_before = |r: usize, p: usize| g.producer(r).is_none_or(|q| q < p);
        let choice = [(a, b), (b, a)].into_iter().find_map(|(c, r)| {
            sole_conv_producer(g, &uses, c)
                .filter(|&p| ready_before(r, p))
                .map(|p| (p, r))
        });
        match choice {
            Some((p, r)) => {
                let out = g.nodes[i].output;
                let node = &mut g.nodes[p];
                if let Op::Conv(c) = &mut node.op {
                    c.residual = true;
                    c.act = act;
                }
                node.inputs.push(r);
                node.output = out;
                g.nodes.remove(i);
                fused += 1;
            }
            None => i += 1,
        }
    }
    fused
}

/// Turns `shuffle(concat(a, b), 2)` with equal halves into one [`Op::Interleave`], when
/// the concat result is read only by the shuffle.
pub fn fuse_concat_shuffle(g: &mut Graph) -> usize {
    let mut fused = 0;
    let mut i = 0;
    while i < g.nodes.len() {
        let Op::Shuffle(2) = g.nodes[i].op else {
            i += 1;
            continue;
        };
        let t = g.nodes[i].inputs[0];
        let uses = g.use_counts();
        let cat = g.producer(t).filter(|&p| {
            let n = &g.nodes[p];
            matches!(n.op, Op::Concat)
                && n.inputs.len() == 2
                && g.channels(n.inputs[0]) == g.channels(n.inputs[1])
                && uses[t] == 1
                && !g.is_observed(t)
        });
        match cat {
            Some(p) => {
                let inputs = g.nodes[p].inputs.clone();
                g.nodes[i].op = Op::Interleave;
                g.nodes[i].inputs = inputs;
                g.nodes.remove(p);
                fused += 1;
            }
            None => i += 1,
        }
    }
    fused
}

/// Removes nodes whose output nobody reads (repeatedly, so chains go too).
pub fn remove_dead_nodes(g: &mut Graph) -> usize {
    let mut removed = 0;
    loop {
        let uses = g.use_counts();
        let before = g.nodes.len();
        g.nodes.retain(|n| uses[n.output] > 0);
        if g.nodes.len() == before {
            return removed;
        }
        removed += before - g.nodes.len();
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ir::{BatchNormOp, ConvOp};
    use edgelpr_kernels::ConvGeom;

    fn conv(oc: usize, ic: usize) -> Op {
        Op::Conv(ConvOp {
            weight: vec![1.0; oc * ic],
            bias: None,
            oc,
            ic,
            groups: 1,
            geom: ConvGeom::square(1, 1, 0),
            act: Activation::None,
            residual: false,
        })
    }

    #[test]
    fn conv_bn_relu_add_chain_fuses_to_one_node() {
        let mut g = Graph::with_input(2);
        let c = g.push("conv", conv(2, 2), vec![0], 2);
        let bn = Op::BatchNorm(BatchNormOp {
            gamma: vec![2.0, 1.0],
            beta: vec![1.0, 0.0],
            mean: vec![0.5, 0.0],
            var: vec![1.0 - 1e-5, 3.0],
            eps: 1e-5,
        });
        let b = g.push("bn", bn, vec![c], 2);
        let s = g.push("add", Op::Add(Activation::None), vec![b, 0], 2);
        let r = g.push("relu", Op::Act(Activation::Relu), vec![s], 2);
        let dead = g.push("dead", Op::Act(Activation::Relu), vec![r], 2);
        let _ = dead;
        g.outputs.push(("out".into(), r));
        let rep = optimize(&mut g);
        assert_eq!(
            rep,
            PassReport {
                folded_bn: 1,
                fused_act: 1,
                fused_add: 1,
                fused_shuffle: 0,
                dead: 1
            }
        );
        assert_eq!(g.nodes.len(), 1);
        let Op::Conv(c) = &g.nodes[0].op else {
            panic!("conv expected")
        };
        assert_eq!(c.act, Activation::Relu);
        assert!(c.residual);
        assert_eq!(g.nodes[0].inputs, vec![0, 0]);
        assert_eq!(g.nodes[0].output, r);
        assert_eq!(c.weight[0], 2.0);
        assert!((c.bias.as_ref().unwrap()[0] - 0.0).abs() < 1e-6); // 1 + (0 - 0.5) * 2
        assert!((c.weight[2] - 1.0 / 3f32.sqrt()).abs() < 1e-4);
    }

    #[test]
    fn observed_tensors_are_not_fused_away() {
        let mut g = Graph::with_input(2);
        let c = g.push("conv", conv(2, 2), vec![0], 2);
        let r = g.push("relu", Op::Act(Activation::Relu), vec![c], 2);
        g.taps.push(("conv".into(), c));
        g.outputs.push(("out".into(), r));
        assert_eq!(fuse_activations(&mut g), 0);
        assert_eq!(g.nodes.len(), 2);
    }
}
