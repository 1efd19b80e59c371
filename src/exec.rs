//! The executor: runs a [`Plan`]'s steps over one arena, splitting each convolution's
//! output pixels across a rayon thread pool.
//!
//! Nothing is allocated per run: the arena is allocated when the [`Executor`] is built
//! and every activation lives in it at the offset the planner chose.

use crate::error::{Error, Result};
use crate::plan::{Elem, Kernel, Plan, Region, Step};
use edgelpr_kernels::conv_igemm_f32::conv2d_igemm_f32;
use edgelpr_kernels::dwconv_f32::dwconv_f32;
use edgelpr_kernels::eltwise_f32::{
    add_f32, channel_shuffle_f32, copy_channels_f32, l2_normalize_rows_f32, nchw_to_nhwc_f32,
    scale_channels_f32,
};
use edgelpr_kernels::gemm_f32::gemm_f32;
use edgelpr_kernels::interleave::interleave2;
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
    arena: Vec<Line>,
    pool: rayon::ThreadPool,
    threads: usize,
}

/// One cache line of arena: the arena is a `Vec` of these, so every planned offset
/// (a multiple of 64 bytes plus a multiple of the element size) is aligned for its type.
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
#[repr(C, align(64))]
struct Line([u8; 64]);

/// A raw arena pointer that may cross into rayon tasks.
#[derive(Clone, Copy)]
struct ArenaPtr(*mut u8);
// SAFETY: the pointer is only dereferenced through `region`/`region_mut`, whose callers
// uphold the disjointness the planner verified (see `Executor::run_step`).
unsafe impl Send for ArenaPtr {}
// SAFETY: as above; shared use only ever creates shared slices of read-only regions.
unsafe impl Sync for ArenaPtr {}

impl ArenaPtr {
    /// `len` elements of `T` from byte `offset`.
    ///
    /// # Safety
    /// The bytes are inside the arena, `offset` is aligned for `T`, and nothing writes
    /// them meanwhile.
    unsafe fn slice<'a, T: bytemuck::Pod>(self, offset: usize, len: usize) -> &'a [T] {
        // SAFETY: guaranteed by the caller; any bit pattern is a valid `T` (Pod).
        unsafe { std::slice::from_raw_parts(self.0.add(offset) as *const T, len) }
    }

    /// `len` elements of `T` from byte `offset`, writable.
    ///
    /// # Safety
    /// As [`ArenaPtr::slice`], and nobody else reads or writes the bytes meanwhile.
    #[allow(clippy::mut_from_ref)]
    unsafe fn slice_mut<'a, T: bytemuck::Pod>(self, offset: usize, len: usize) -> &'a mut [T] {
        // SAFETY: guaranteed by the caller.
        unsafe { std::slice::from_raw_parts_mut(self.0.add(offset) as *mut T, len) }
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
        let arena = vec![Line([0; 64]); plan.arena_len.div_ceil(64)];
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
        self.run_timed(input_nchw, None)
    }

    /// [`Executor::run`], also recording each step's wall time (seconds) into `times`
    /// (resized to the step count; entry `i` is step `i` of the plan).
    pub fn run_profiled(&mut self, input_nchw: &[f32], times: &mut Vec<f64>) -> Result<()> {
        times.clear();
        times.resize(self.plan.steps.len(), 0.0);
        self.run_timed(input_nchw, Some(times))
    }

    fn run_timed(&mut self, input_nchw: &[f32], mut times: Option<&mut Vec<f64>>) -> Result<()> {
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
        let arena = ArenaPtr(self.arena.as_mut_ptr() as *mut u8);
        // SAFETY: the input region is inside the arena (planned), f32-aligned, and
        // nothing else holds a reference into the arena here (`&mut self`).
        let dst = unsafe { arena.slice_mut::<f32>(r.offset, r.view.min_len()) };
        nchw_to_nhwc_f32(
            o.isa,
            input_nchw,
            o.batch,
            o.in_channels,
            o.height,
            o.width,
            dst,
        );
        let threads = self.threads;
        let isa = o.isa;
        self.pool.install(|| {
            for (i, step) in plan.steps.iter().enumerate() {
                let t0 = times.as_ref().map(|_| std::time::Instant::now());
                // SAFETY: `build_plan` checked that every step's output span is inside
                // the arena and disjoint from its input spans; steps run one after
                // another, so during a step nothing else touches these regions; the
                // arena outlives this loop (it is `self.arena`, borrowed mutably).
                unsafe { run_step(step, arena, threads, isa) };
                if let (Some(t), Some(t0)) = (times.as_deref_mut(), t0) {
                    t[i] += t0.elapsed().as_secs_f64();
                }
            }
        });
        Ok(())
    }

    /// A copy of named output or tap `name` as a dense NHWC (`[n, h, w, c]`) vector.
    pub fn read(&self, name: &str) -> Option<(Nhwc, Vec<f32>)> {
        let r = self.plan.output(name)?;
        Some((
            Nhwc::dense(r.view.n, r.view.h, r.view.w, r.view.c),
            self.gather(r),
        ))
    }

    /// Tensor `t`'s values (dense NHWC f32) after a run of a plan built with
    /// `keep_all`.
    pub fn read_tensor(&self, t: crate::ir::TensorId) -> Option<Vec<f32>> {
        let r = self.plan.tensors.iter().find(|(id, _)| *id == t)?.1;
        Some(self.gather(r))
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
        let all = self.gather(r);
        out.copy_from_slice(&all);
        Ok(())
    }

    /// A region's values as dense f32 (converted from its element type).
    fn gather(&self, r: Region) -> Vec<f32> {
        let v = r.view;
        let bytes: &[u8] = bytemuck::cast_slice(&self.arena);
        let mut out = Vec::with_capacity(v.pixels() * v.c);
        for p in 0..v.pixels() {
            let s = r.offset + p * v.stride * r.elem.size();
            let px = &bytes[s..s + v.c * r.elem.size()];
            match r.elem {
                Elem::F32 => out.extend(
                    px.chunks_exact(4)
                        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])),
                ),
                Elem::F16 => out.extend(
                    px.chunks_exact(2)
                        .map(|b| half::f16::from_le_bytes([b[0], b[1]]).to_f32()),
                ),
                Elem::U8 => unreachable!("quantised outputs are dequantised by their own step"),
            }
        }
        out
    }
}

/// Splits `0..total` into at most `threads * 4` chunks of at least
/// [`MIN_PIXELS_PER_TASK`] (multiples of 8).
fn chunks(total: usize, threads: usize) -> Vec<std::ops::Range<usize>> {
    if threads <= 1 || total < 2 * MIN_PIXELS_PER_TASK {
        return std::iter::once(0..total).collect();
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
                    arena.slice_mut(out.skip_pixels(range.start), (npix - 1) * ov.stride + ov.c)
                };
                let res = residual.map(|r| {
                    // SAFETY: a sub-span of an input span.
                    let s = unsafe {
                        arena.slice(
                            r.skip_pixels(range.start),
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
        Kernel::MaxPool(geom) => {
            maxpool_f32(isa, input(0), step.inputs[0].view, *geom, whole_out(), ov)
        }
        Kernel::GlobalAvgPool => {
            global_avgpool_f32(isa, input(0), step.inputs[0].view, whole_out(), ov.stride)
        }
        Kernel::Add(act) => add_f32(
            isa,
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
            channel_shuffle_f32(isa, input(0), step.inputs[0].view, *groups, whole_out(), ov)
        }
        Kernel::Interleave => interleave2(
            input(0),
            step.inputs[0].view,
            input(1),
            step.inputs[1].view,
            whole_out(),
            ov,
        ),
        Kernel::Scale => {
            let s = step.inputs[1];
            scale_channels_f32(
                isa,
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
            l2_normalize_rows_f32(isa, dst, ov.pixels(), ov.c, ov.stride);
        }
    }
}
