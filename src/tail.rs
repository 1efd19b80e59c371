//! The batched tail of a micro-batched engine.
//!
//! A micro-batched engine runs a batch of a depthwise-separable network image by
//! image, so that one image's activations stay in a core's L2. The networks' last
//! stage (their smallest feature maps: 8 x 8 at 256 x 256) is the exception: there the
//! weights outweigh the activations. MobileNetV3's squeeze-excitation FCs are one-row
//! products that stream their weights (about 1.8 MB a block in the last stage) from
//! beyond L2 for every image, and its 1x1 convs over 64 pixels read a weight for every
//! 64 multiply-adds. So the engine cuts the network inside its last stage, runs the
//! part before the cut image by image as before, and the part after it (the tail)
//! once over a group of up to [`TAIL_BATCH`] images, on a plan built for that many:
//! each weight is then read once per group.
//!
//! The tail plan is planned from the same graph nodes as the one-image plan's last
//! steps and runs the same kernels (shared, packed weights and all: the tail adds
//! arena, not weights). Every kernel computes an image's rows the same way whatever
//! the rows around them, so results stay the one-image plan's, bit for bit
//! (`tests/engine.rs` checks this).

use crate::exec::Executor;
use crate::ir::{Graph, TensorId};
use crate::plan::{build_plan, infer_sizes, Plan, PlanOptions, Region};
use std::sync::Arc;

/// Images a batched tail runs at once. MobileNetV3-Large f32 at 256 x 256, batch 32,
/// 1 thread, median of 6 alternating runs on a shared 2-vCPU Zen 5 (AVX-512): 211
/// images/s with no tail, 233 with groups of 4, 222 with groups of 8 (a tail from
/// the last stage's first block: 238 with groups of 4, for 1.5 MB of arena an image
/// instead of 0.6).
pub(crate) const TAIL_BATCH: usize = 4;

/// Where a graph's batched tail begins: the node index of the cut, and the one tensor
/// that crosses it (made before the cut, read after it) with its height and width.
/// The cut lies after the first node whose output has the graph's smallest spatial
/// size (over 1 x 1), where a single tensor of that size crosses; the smallest such
/// tensor wins, the earliest on ties (MobileNetV3: after `features.13`, the 8 x 8 x
/// 160 block output). `None` when there is no such cut or a named output is made
/// before it.
pub(crate) fn last_stage_cut(
    g: &Graph,
    h: usize,
    w: usize,
) -> Option<(usize, TensorId, (usize, usize))> {
    let sizes = infer_sizes(g, h, w).ok()?;
    let px = |t: TensorId| sizes[t].0 * sizes[t].1;
    let min_px = g
        .nodes
        .iter()
        .map(|n| px(n.output))
        .filter(|&p| p > 1)
        .min()?;
    let first = g.nodes.iter().position(|n| px(n.output) == min_px)?;
    let nt = g.tensors.len();
    // Node index + 1 of each tensor's producer (0 for the input), and its last reader.
    let mut made = vec![usize::MAX; nt];
    made[g.input] = 0;
    let mut last_read = vec![None; nt];
    for (i, n) in g.nodes.iter().enumerate() {
        made[n.output] = i + 1;
        for &t in &n.inputs {
            last_read[t] = Some(i);
        }
    }
    let mut best: Option<(usize, usize, TensorId)> = None;
    for j in first + 1..g.nodes.len() {
        if g.outputs.iter().any(|&(_, t)| made[t] <= j) {
            continue;
        }
        let mut crossing =
            (0..nt).filter(|&t| made[t] <= j && last_read[t].is_some_and(|r| r >= j));
        let (Some(t), None) = (crossing.next(), crossing.next()) else {
            continue;
        };
        let size = px(t) * g.channels(t);
        if t != g.input && px(t) == min_px && best.is_none_or(|(s, _, _)| size < s) {
            best = Some((size, j, t));
        }
    }
    best.map(|(_, j, t)| (j, t, sizes[t]))
}

/// A batched tail and where it joins the one-image plan.
pub(crate) struct Tail {
    /// The first step of the one-image plan that the tail runs instead.
    pub from: usize,
    /// The crossing tensor in the one-image plan (one image).
    pub src: Region,
    /// The tail's plan, for `images` images; its steps are the one-image plan's from
    /// `from` on.
    pub plan: Arc<Plan>,
}

impl Tail {
    /// Images the tail runs at once.
    pub fn images(&self) -> usize {
        self.plan.options.batch
    }

    /// An executor for the tail (one thread: it runs inside a shard).
    pub fn executor(&self) -> crate::error::Result<Executor> {
        Executor::new(Arc::clone(&self.plan), 1)
    }
}

/// Plans the tail of `g` (see [`last_stage_cut`]) for `images` images, with the
/// options `one` (its one-image plan) was built with. `None` when the graph has no
/// such cut, the tail plan's steps are not exactly `one`'s last steps (a fusion
/// across the cut, say), or no tail step reads the crossing tensor whole
/// (ShuffleNetV2's blocks read it as two channel halves): the engine then runs every
/// step image by image.
pub(crate) fn plan_tail(g: &Graph, one: &Plan, images: usize) -> Option<Tail> {
    let o = one.options;
    let (j, t, (ht, wt)) = last_stage_cut(g, o.height, o.width)?;
    let tail = Graph {
        tensors: g.tensors.clone(),
        nodes: g.nodes[j..].to_vec(),
        input: t,
        outputs: g.outputs.clone(),
        taps: Vec::new(),
    };
    let mut plan = build_plan(
        &tail,
        PlanOptions {
            batch: images,
            in_channels: g.channels(t),
            height: ht,
            width: wt,
            keep_taps: false,
            keep_all: false,
            ..o
        },
    )
    .ok()?;
    let from = one.steps.len().checked_sub(plan.steps.len())?;
    // Per image, the same kernel on tensors of the same shapes and types.
    let shape = |r: &Region| (r.view.h, r.view.w, r.view.c, r.elem);
    let same = one.steps[from..].iter().zip(&plan.steps).all(|(a, b)| {
        a.name == b.name
            && a.kernel.name() == b.kernel.name()
            && shape(&a.output) == shape(&b.output)
            && a.inputs.len() == b.inputs.len()
            && a.inputs
                .iter()
                .zip(&b.inputs)
                .all(|(x, y)| shape(x) == shape(y))
    });
    // The tail's first reader of its input, and the same read in the one-image plan.
    let (i, m) = plan.steps.iter().enumerate().find_map(|(i, s)| {
        s.inputs
            .iter()
            .position(|r| r.offset == plan.input.offset && r.view == plan.input.view)
            .map(|m| (i, m))
    })?;
    let src = *one.steps.get(from + i)?.inputs.get(m)?;
    let (a, b) = (src.view, plan.input.view);
    let fits = a.n == 1 && (a.h, a.w, a.c) == (b.h, b.w, b.c) && src.elem == plan.input.elem;
    if !(same && fits && plan.mono.is_none()) {
        return None;
    }
    // The kernels' packed weights depend on an image's shapes, not on the batch: run
    // the one-image plan's own, so the tail adds no weight memory.
    for (a, b) in one.steps[from..].iter().zip(&mut plan.steps) {
        b.kernel = Arc::clone(&a.kernel);
    }
    Some(Tail {
        from,
        src,
        plan: Arc::new(plan),
    })
}
