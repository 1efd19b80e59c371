//! The executor: runs a [`Plan`]'s steps over one arena, splitting each convolution's
//! output pixels across a rayon thread pool.
//!
//! Nothing is allocated per run: the arena is allocated when the [`Executor`] is built
//! and every activation lives in it at the offset the planner chose.

use crate::error::{Error, Result};
use crate::plan::{Kernel, Plan, Region, Step};
use edgelpr_kernels::conv_igemm_f32::conv2d_igemm_f32;
use edgelpr_kernels::dwconv_f32::dwconv_f32;
use edgelpr_kernels::eltwise_f32::{
    add_f32, channel_shuffle_f32, copy_channels_f32, l2_normalize_rows_f32, nchw_to_nhwc_f32,
    scale_channels_f32,
};
use edgelpr_kernels::gemm_f32::gemm_f32;
use edgelpr_kernels::pool_f32::{global_avgpool_f32, maxpool_f32};
use edgelpr_kernels::{Epilogue, Nhwc};
use rayon::prelude::*;
use std::sync::Arc;

/// Smallest number of output pixels worth handing to a thread.
const MIN_PIXELS_PER_TASK: usize = 32;

/// Runs one plan; owns its arena and thread pool. One executor serves one caller at a
/// time (`run` takes `&mut self`); make one per worker thread to run in parallel.
pub struct Executor {
    plan: Arc<Plan>,
    arena: Vec<f32>,
    pool: rayon::ThreadPool,
    threads: usize,
}

/// A raw arena pointer that may cross into rayon tasks.
#[derive(Clone, Copy)]
struct ArenaPtr(*mut f32);
// SAFETY: the pointer is only dereferenced through `region`/`region_mut`, whose callers
// uphold the disjointness the planner verified (see `Executor::run_step`).
unsafe impl Send for ArenaPtr {}
// SAFETY: as above; shared use only ever creates shared slices of read-only regions.
unsafe impl Sync for ArenaPtr {}

impl ArenaPtr {
    /// # Safety
    /// `offset..offset + len` is inside the arena and nothing writes it meanwhile.
    unsafe fn slice<'a>(self, offset: usize, len: usize) -> &'a [f32] {
        // SAFETY: guaranteed by the caller.
        unsafe { std::slice::from_raw_parts(self.0.add(offset), len) }
    }

    /// # Safety
    /// `offset..offset + len` is inside the arena and nobody else reads or writes it
    /// meanwhile.
    #[allow(clippy::mut_from_ref)]
    unsafe fn slice_mut<'a>(self, offset: usize, len: usize) -> &'a mut [f32] {
        // SAFETY: guaranteed by the caller.
        unsafe { std::slice::from_raw_parts_mut(self.0.add(offset), len) }
    }
}

impl Executor {
    /// An executor for `plan` running on `threads` threads (at least 1).
    pub fn new(plan: Arc<Plan>, threads: usize) -> Result<Executor> {
        let threads = threads.max(1);
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .thread_name(|i| format!("edgelpr-{i}"))
            .build()
            .map_err(|e| Error::input(format!("cannot start {threads} threads: {e}")))?;
        let arena = zeroed_arena(plan.arena_len)?;
        Ok(Executor {
            plan,
            arena,
            pool,
            threads,
        })
    }

    /// The plan this executor runs.
    pub fn plan(&self) -> &Plan {
        &self.plan
    }

    /// Threads used.
    pub fn threads(&self) -> usize {
        self.threads
    }

    /// Runs the network on an NCHW input of `batch x in_channels x height x width`.
    pub fn run(&mut self, input_nchw: &[f32]) -> Result<()> {
        let o = self.plan.options;
        let want = o.batch * o.in_channels * o.height * o.width;
        if input_nchw.len() != want {
            return Err(Error::input(format!(
                "input has {} values; the plan expects {} x {} x {} x {} = {want}",
                input_nchw.len(),
                o.batch,
                o.in_channels,
                o.height,
                o.width
            )));
        }
        let plan = Arc::clone(&self.plan);
        let r = plan.input;
        nchw_to_nhwc_f32(
            input_nchw,
            o.batch,
            o.in_channels,
            o.height,
            o.width,
            &mut self.arena[r.offset..r.offset + r.view.min_len()],
        );
        let arena = ArenaPtr(self.arena.as_mut_ptr());
        let threads = self.threads;
        let isa = o.isa;
        self.pool.install(|| {
            for step in &plan.steps {
                // SAFETY: `build_plan` checked that every step's output span is inside
                // the arena and disjoint from its input spans; steps run one after
                // another, so during a step nothing else touches these regions; the
                // arena outlives this loop (it is `self.arena`, borrowed mutably).
                unsafe { run_step(step, arena, threads, isa) };
            }
        });
        Ok(())
    }

    /// A copy of named output or tap `name` as a dense NHWC (`[n, h, w, c]`) vector.
    pub fn read(&self, name: &str) -> Option<(Nhwc, Vec<f32>)> {
        let r = self.plan.output(name)?;
        Some((
            Nhwc::dense(r.view.n, r.view.h, r.view.w, r.view.c),
            gather(&self.arena, r),
        ))
    }

    /// Copies named output `name` (an `[n, 1, 1, d]` vector output) into `out` (`n * d`).
    pub fn read_into(&self, name: &str, out: &mut [f32]) -> Result<()> {
        let r = self
            .plan
            .output(name)
            .ok_or_else(|| Error::input(format!("no output `{name}`")))?;
        let v = r.view;
        if out.len() != v.pixels() * v.c {
            return Err(Error::input(format!(
                "output buffer for `{name}` has {} values, needs {}",
                out.len(),
                v.pixels() * v.c
            )));
        }
        for p in 0..v.pixels() {
            let s = r.offset + p * v.stride;
            out[p * v.c..(p + 1) * v.c].copy_from_slice(&self.arena[s..s + v.c]);
        }
        Ok(())
    }
}

/// A zeroed arena of `len` f32s, or an error when the allocator refuses it: a model
/// with huge channel counts must not abort the process (`vec!` would, via
/// `handle_alloc_error`). Zeroed pages come from the OS lazily, as with `vec!`.
fn zeroed_arena(len: usize) -> Result<Vec<f32>> {
    if len == 0 {
        return Ok(Vec::new());
    }
    let refuse = || {
        Error::input(format!(
            "cannot allocate the {} MiB activation arena: the model is too wide for this input size",
            (len as u128 * 4) >> 20
        ))
    };
    let layout = std::alloc::Layout::array::<f32>(len).map_err(|_| refuse())?;
    // SAFETY: `layout` has a non-zero size (len > 0).
    let p = unsafe { std::alloc::alloc_zeroed(layout) }.cast::<f32>();
    if p.is_null() {
        return Err(refuse());
    }
    // SAFETY: `p` was allocated by the global allocator with the layout of `[f32; len]`
    // (what `Vec<f32>` with capacity `len` uses), and all-zero bytes are `len` valid f32s.
    Ok(unsafe { Vec::from_raw_parts(p, len, len) })
}

fn gather(arena: &[f32], r: Region) -> Vec<f32> {
    let v = r.view;
    let mut out = Vec::with_capacity(v.pixels() * v.c);
    for p in 0..v.pixels() {
        let s = r.offset + p * v.stride;
        out.extend_from_slice(&arena[s..s + v.c]);
    }
    out
}

/// Splits `0..total` into at most `threads * 4` chunks of at least
/// [`MIN_PIXELS_PER_TASK`] (multiples of 8).
fn chunks(total: usize, threads: usize) -> Vec<std::ops::Range<usize>> {
    if threads <= 1 || total < 2 * MIN_PIXELS_PER_TASK {
        return vec![0..total];
    }
    let n = (threads * 4).min(total / MIN_PIXELS_PER_TASK).max(1);
    let per = total.div_ceil(n).div_ceil(8) * 8;
    (0..total)
        .step_by(per)
        .map(|s| s..(s + per).min(total))
        .collect()
}

/// Runs one step.
///
/// # Safety
/// The step's output span is inside the arena behind `arena` and disjoint from every
/// input span, and no other code accesses those spans while this runs.
unsafe fn run_step(step: &Step, arena: ArenaPtr, threads: usize, isa: edgelpr_kernels::Isa) {
    let out = step.output;
    let ov = out.view;
    // SAFETY (all `slice` calls below): input spans are inside the arena (checked by the
    // planner) and only read during this step.
    let input =
        |i: usize| unsafe { arena.slice(step.inputs[i].offset, step.inputs[i].view.min_len()) };
    let whole_out = || unsafe { arena.slice_mut(out.offset, ov.min_len()) };
    match &step.kernel {
        Kernel::Conv { bias, act, .. }
        | Kernel::Pointwise { bias, act, .. }
        | Kernel::Depthwise { bias, act, .. } => {
            let x = input(0);
            let iv = step.inputs[0].view;
            let residual = step.inputs.get(1).copied();
            let parts = chunks(ov.pixels(), threads);
            let run = |range: std::ops::Range<usize>| {
                if range.is_empty() {
                    return;
                }
                let npix = range.len();
                // SAFETY: each chunk's pixels are disjoint, so these output slices are
                // disjoint sub-spans of the step's output span.
                let o = unsafe {
                    arena.slice_mut(
                        out.offset + range.start * ov.stride,
                        (npix - 1) * ov.stride + ov.c,
                    )
                };
                let res = residual.map(|r| {
                    // SAFETY: a sub-span of an input span.
                    let s = unsafe {
                        arena.slice(
                            r.offset + range.start * r.view.stride,
                            (npix - 1) * r.view.stride + r.view.c,
                        )
                    };
                    (s, r.view.stride)
                });
                let ep = Epilogue {
                    bias: bias.as_deref(),
                    act: *act,
                    residual: res,
                };
                match &step.kernel {
                    Kernel::Conv { w, .. } => conv2d_igemm_f32(isa, x, iv, w, &ep, o, ov, range),
                    Kernel::Depthwise { w, .. } => dwconv_f32(isa, x, iv, w, &ep, o, ov, range),
                    Kernel::Pointwise { w, .. } => {
                        let a = &x[range.start * iv.stride..];
                        gemm_f32(isa, npix, a, iv.stride, w, &ep, o, ov.stride)
                    }
                    _ => unreachable!("conv kernels only"),
                }
            };
            if parts.len() == 1 {
                run(0..ov.pixels());
            } else {
                parts.into_par_iter().for_each(run);
            }
        }
        Kernel::MaxPool(geom) => maxpool_f32(input(0), step.inputs[0].view, *geom, whole_out(), ov),
        Kernel::GlobalAvgPool => {
            global_avgpool_f32(input(0), step.inputs[0].view, whole_out(), ov.stride)
        }
        Kernel::Add(act) => add_f32(
            input(0),
            step.inputs[0].view,
            input(1),
            step.inputs[1].view,
            *act,
            whole_out(),
            ov,
        ),
        Kernel::CopyChannels(ch0) => {
            copy_channels_f32(input(0), step.inputs[0].view, whole_out(), ov, *ch0)
        }
        Kernel::Shuffle(groups) => {
            channel_shuffle_f32(input(0), step.inputs[0].view, *groups, whole_out(), ov)
        }
        Kernel::Scale => {
            let s = step.inputs[1];
            scale_channels_f32(
                input(0),
                step.inputs[0].view,
                input(1),
                s.view.stride,
                whole_out(),
                ov,
            )
        }
        Kernel::L2Norm => {
            let iv = step.inputs[0].view;
            let dst = whole_out();
            copy_channels_f32(input(0), iv, dst, ov, 0);
            l2_normalize_rows_f32(dst, ov.pixels(), ov.c, ov.stride);
        }
    }
}
