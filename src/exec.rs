//! The executor: runs a [`Plan`]'s steps over one arena, splitting each convolution's
//! output pixels across a thread pool (a spin pool, `spin.rs`).
//!
//! Nothing is allocated per run: the arena is allocated when the [`Executor`] is built
//! and every activation lives in it at the offset the planner chose; each step's task
//! list is computed then too, and every thread owns a workspace (kernel scratch: row
//! pointers, widened tiles, Winograd transforms) sized for the largest need of any
//! step. Kernels take that scratch as arguments and never allocate
//! (`tests/no_alloc.rs` counts).

use crate::error::{Error, Result};
use crate::plan::{ConvW, DwW, Elem, ExpandDwW, GemmW, Kernel, Plan, QConvW, Region, Step};
use crate::quant::qplan::{dequantize, quantize};
use crate::spin::SpinPool;
use edgelpr_kernels::channels::interleave2;
use edgelpr_kernels::conv_igemm_f16::{
    conv2d_igemm_f16_col_align, conv2d_igemm_f16_cols, conv2d_igemm_f16_scratch_len,
};
use edgelpr_kernels::conv_igemm_f32::{conv2d_igemm_f32_panels, conv2d_igemm_f32_scratch_len};
use edgelpr_kernels::conv_stem_f16::{conv_stem_f16, conv_stem_f16_scratch_len};
use edgelpr_kernels::conv_stem_f32::conv_stem_f32;
use edgelpr_kernels::conv_winograd_f32::{
    conv2d_winograd_f16, conv2d_winograd_f32, winograd_scratch_len, WINOGRAD_TILE,
};
use edgelpr_kernels::convert_f16::nchw_f32_to_nhwc_f16;
use edgelpr_kernels::dwconv_f16::dwconv_f16;
use edgelpr_kernels::dwconv_f32::dwconv_f32;
use edgelpr_kernels::eltwise_f16::{
    add_f16, channel_shuffle_f16, copy_channels_f16, scale_channels_f16,
};
use edgelpr_kernels::eltwise_f32::{
    add_f32, channel_shuffle_f32, copy_channels_f32, l2_normalize_rows_f32, nchw_to_nhwc_f32,
    scale_channels_f32,
};
use edgelpr_kernels::epilogue_f16::EpilogueF16;
use edgelpr_kernels::expand_dw_f16::expand_dwconv_f16;
use edgelpr_kernels::expand_dw_f32::expand_dwconv_f32;
use edgelpr_kernels::gemm_f16::{gemm_f16, gemm_f16_interleave, gemm_f16_scratch_len, PackedBF16};
use edgelpr_kernels::gemm_f32::{gemm_f32_interleave_panels, gemm_f32_panels, tile_rows};
use edgelpr_kernels::isa_f16::HalfPath;
use edgelpr_kernels::pool_f16::{global_avgpool_f16, maxpool_f16_rows};
use edgelpr_kernels::pool_f32::{global_avgpool_f32, maxpool_f32_rows};
use edgelpr_kernels::qconv_igemm_u8s8::{
    qconv2d_igemm_byte_scratch_len, qconv2d_igemm_scratch_len, qconv2d_igemm_u8s8,
};
use edgelpr_kernels::qdwconv_u8s8::qdwconv_u8s8;
use edgelpr_kernels::qeltwise_u8::{
    channel_shuffle_u8, copy_channels_u8, qadd_u8, qscale_channels_u8,
};
use edgelpr_kernels::qgemm_u8s8::{qgemm_u8s8, qgemm_u8s8_scratch_len};
use edgelpr_kernels::qpath::QPath;
use edgelpr_kernels::qpool_u8::{qglobal_avgpool_u8, qglobal_avgpool_u8_f32, qmaxpool_u8_rows};
use edgelpr_kernels::{Activation, Epilogue, Isa, Nhwc};
use half::f16;
use std::ops::Range;
use std::sync::Arc;

/// Smallest number of output pixels worth handing to a thread.
const MIN_PIXELS_PER_TASK: usize = 32;

/// Runs one plan; owns its arena and thread pool. One executor serves one caller at a
/// time (`run` takes `&mut self`); make one per worker thread to run in parallel.
pub struct Executor {
    plan: Arc<Plan>,
    arena: Vec<Line>,
    /// Each step's tasks for this executor's thread count (entry `i` is step `i`'s;
    /// empty for steps that split their work as they run, or not at all).
    tasks: Vec<Vec<Task>>,
    /// The tasks of the plan's 1-channel first step ([`Plan::mono`]), if it has one.
    mono_tasks: Vec<Task>,
    /// One workspace per thread (index 0 is the caller's): allocated once, never per run.
    workspaces: Vec<Workspace>,
    /// Worker threads; `None` for one thread, which runs every step on the caller's
    /// thread (so a single-threaded executor can itself be one task of an outer pool).
    pool: Option<SpinPool>,
    threads: usize,
}

/// One task of a step: a range of output pixels (output rows for Winograd) and, for
/// the GEMM-like f32 steps, a range of weight panels (empty otherwise).
type Task = (Range<usize>, Range<usize>);

/// One thread's kernel scratch, sized in [`Executor::new`] for the largest need of any
/// step: tasks running on different threads never share one, and the tasks of one
/// thread run one after another.
struct Workspace {
    /// Row-pointer slots of the implicit GEMMs, kept as addresses (`usize`) so the
    /// executor stays `Send`; handed to kernels as pointer slices by [`Workspace::parts`].
    ptrs: Vec<usize>,
    /// Values: Winograd transforms, f16 gather and widening tiles, the int8 pooling
    /// sums (as `i32`) and SE multipliers.
    vals: Vec<f32>,
}

impl Workspace {
    /// The pointer slots as `*const T` (kernels overwrite them before reading), and
    /// the values.
    fn parts<T>(&mut self) -> (&mut [*const T], &mut [f32]) {
        let (p, n) = (self.ptrs.as_mut_ptr().cast::<*const T>(), self.ptrs.len());
        // SAFETY: `usize` and `*const T` (T: Sized) have the same size and alignment,
        // and every bit pattern is a valid raw pointer; the slice borrows `self.ptrs`
        // mutably for its lifetime.
        (
            unsafe { std::slice::from_raw_parts_mut(p, n) },
            &mut self.vals,
        )
    }

    /// Bytes held.
    fn bytes(&self) -> usize {
        self.ptrs.len() * std::mem::size_of::<usize>() + self.vals.len() * 4
    }
}

/// The workspaces as a pointer the tasks of a step may share (each uses its thread's).
#[derive(Clone, Copy)]
struct Workspaces(*mut Workspace, usize);
// SAFETY: only dereferenced through `Workspaces::get`, whose callers hand workspace `t`
// to thread `t` alone.
unsafe impl Send for Workspaces {}
// SAFETY: as above.
unsafe impl Sync for Workspaces {}

impl Workspaces {
    /// Thread `t`'s workspace.
    ///
    /// # Safety
    /// Only thread `t` (the pool's index for it; 0 for the caller's) uses workspace `t`
    /// while the returned borrow lives, and the executor's workspaces outlive it.
    #[allow(clippy::mut_from_ref)]
    unsafe fn get<'a>(self, t: usize) -> &'a mut Workspace {
        assert!(t < self.1, "thread {t} has no workspace");
        // SAFETY: `t` is in bounds; exclusivity is the caller's guarantee.
        unsafe { &mut *self.0.add(t) }
    }
}

/// One cache line of arena: the arena is a `Vec` of these, so every planned offset
/// (a multiple of 64 bytes plus a multiple of the element size) is aligned for its type.
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
#[repr(C, align(64))]
struct Line([u8; 64]);

/// A raw arena pointer that may cross into pool tasks.
#[derive(Clone, Copy)]
struct ArenaPtr(*mut u8);
// SAFETY: the pointer is only dereferenced through `region`/`region_mut`, whose callers
// uphold the disjointness the planner verified (see `Executor::run_step`).
unsafe impl Send for ArenaPtr {}
// SAFETY: as above; shared use only ever creates shared slices of read-only regions.
unsafe impl Sync for ArenaPtr {}

impl ArenaPtr {
    /// The `npix` pixels of `r` starting at pixel `p0`, writable: one thread's share of
    /// a step's output.
    ///
    /// # Safety
    /// As [`ArenaPtr::slice_mut`]; concurrent callers use disjoint pixel ranges of the
    /// same region (disjoint byte spans, since a pixel's channels lie below the next
    /// pixel's start).
    #[allow(clippy::mut_from_ref)]
    unsafe fn pixels_mut<'a, T: bytemuck::Pod>(
        self,
        r: Region,
        p0: usize,
        npix: usize,
    ) -> &'a mut [T] {
        // SAFETY: guaranteed by the caller.
        unsafe { self.slice_mut(r.skip_pixels(p0), (npix - 1) * r.view.stride + r.view.c) }
    }

    /// The `npix` pixels of `r` starting at pixel `p0` as a raw pointer and length: one
    /// task's share of a step's output when tasks split the channels of the same pixels
    /// (no `&mut` slice may then exist, as the shares' byte spans interleave).
    fn pixels_raw<T>(self, r: Region, p0: usize, npix: usize) -> (*mut T, usize) {
        (
            self.0.wrapping_add(r.skip_pixels(p0)) as *mut T,
            (npix - 1) * r.view.stride + r.view.c,
        )
    }

    /// The `npix` pixels of `r` from pixel `p0` with the region's pixel stride, read-only
    /// (a residual input's share), or `None` for no region.
    ///
    /// # Safety
    /// As [`ArenaPtr::slice`].
    unsafe fn pixels<'a, T: bytemuck::Pod>(
        self,
        r: Option<Region>,
        p0: usize,
        npix: usize,
    ) -> Option<(&'a [T], usize)> {
        // SAFETY: guaranteed by the caller.
        r.map(|r| {
            (
                unsafe { self.slice(r.skip_pixels(p0), (npix - 1) * r.view.stride + r.view.c) },
                r.view.stride,
            )
        })
    }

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
        let pool = if threads > 1 {
            Some(
                SpinPool::new(threads)
                    .map_err(|e| Error::input(format!("cannot start {threads} threads: {e}")))?,
            )
        } else {
            None
        };
        let arena = zeroed_arena(plan.arena_len.div_ceil(64))?;
        let isa = plan.options.isa;
        let tasks: Vec<Vec<Task>> = plan
            .steps
            .iter()
            .map(|s| step_tasks(s, isa, threads))
            .collect();
        let mono_tasks = plan
            .mono
            .as_ref()
            .map_or(Vec::new(), |m| step_tasks(&m.step, isa, threads));
        let (ptrs, vals) = plan
            .steps
            .iter()
            .zip(&tasks)
            .chain(plan.mono.as_ref().map(|m| (&m.step, &mono_tasks)))
            .map(|(s, t)| scratch_len(s, t, &plan))
            .fold((0, 0), |(p, v), (sp, sv)| (p.max(sp), v.max(sv)));
        let workspaces = (0..threads)
            .map(|_| Workspace {
                ptrs: vec![0; ptrs],
                vals: vec![0.0; vals],
            })
            .collect();
        Ok(Executor {
            plan,
            arena,
            tasks,
            mono_tasks,
            workspaces,
            pool,
            threads,
        })
    }

    /// Bytes of kernel scratch this executor holds (all threads' workspaces), besides
    /// the plan's activation arena.
    pub fn workspace_bytes(&self) -> usize {
        self.workspaces.iter().map(Workspace::bytes).sum()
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
        self.run_timed(input_nchw, None, usize::MAX)
    }

    /// Runs only the plan's first `steps` steps (all of them when `steps` is past the
    /// end), recording their wall times into `times` when given (resized to the step
    /// count; the steps not run keep 0): a micro-batched engine runs its shards' steps
    /// up to the batched head this way (see `Engine`).
    pub(crate) fn run_prefix(
        &mut self,
        input_nchw: &[f32],
        steps: usize,
        times: Option<&mut Vec<f64>>,
    ) -> Result<()> {
        match times {
            Some(t) => {
                t.clear();
                t.resize(self.plan.steps.len(), 0.0);
                self.run_timed(input_nchw, Some(t), steps)
            }
            None => self.run_timed(input_nchw, None, steps),
        }
    }

    /// [`Executor::run`], also recording each step's wall time (seconds) into `times`
    /// (resized to the step count; entry `i` is step `i` of the plan).
    pub fn run_profiled(&mut self, input_nchw: &[f32], times: &mut Vec<f64>) -> Result<()> {
        times.clear();
        times.resize(self.plan.steps.len(), 0.0);
        self.run_timed(input_nchw, Some(times), usize::MAX)
    }

    /// Runs the first `steps` steps (see [`Executor::run_prefix`]).
    fn run_timed(
        &mut self,
        input_nchw: &[f32],
        times: Option<&mut Vec<f64>>,
        steps: usize,
    ) -> Result<()> {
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
        let arena = ArenaPtr(self.arena.as_mut_ptr() as *mut u8);
        let plane = o.height * o.width;
        // A replicated input runs the first conv over one channel (`Plan::mono`).
        let mono = plan
            .mono
            .as_ref()
            .filter(|_| replicated(input_nchw, o.batch, o.in_channels, plane));
        let r = mono.map_or(plan.input, |m| m.step.inputs[0]);
        match r.elem {
            Elem::F32 if mono.is_some() => {
                // SAFETY: the 1-channel region lies inside the input region (planned),
                // f32-aligned; nothing else holds a reference into the arena here.
                let dst = unsafe { arena.slice_mut::<f32>(r.offset, r.view.min_len()) };
                for (img, d) in input_nchw
                    .chunks_exact(o.in_channels * plane)
                    .zip(dst.chunks_exact_mut(plane))
                {
                    d.copy_from_slice(&img[..plane]);
                }
            }
            Elem::U8 => {
                let q = plan.input_q.expect("u8 input has quantisation parameters");
                // SAFETY: as below, u8 needs no alignment.
                let dst = unsafe { arena.slice_mut::<u8>(r.offset, r.view.min_len()) };
                let c = o.in_channels;
                let v = r.view;
                for b in 0..o.batch {
                    for p in 0..plane {
                        let px = &mut dst[(b * plane + p) * v.stride..][..v.c];
                        for (ch, d) in px.iter_mut().enumerate() {
                            let src = if c == 1 { 0 } else { ch };
                            *d = quantize(input_nchw[(b * c + src) * plane + p], q);
                        }
                    }
                }
            }
            Elem::F16 => {
                // SAFETY: as below, f16-aligned.
                let dst = unsafe { arena.slice_mut::<f16>(r.offset, r.view.min_len()) };
                nchw_f32_to_nhwc_f16(
                    plan.half,
                    input_nchw,
                    o.batch,
                    o.in_channels,
                    o.height,
                    o.width,
                    dst,
                );
            }
            _ => {
                // SAFETY: the input region is inside the arena (planned), f32-aligned,
                // and nothing else holds a reference into the arena here (`&mut self`).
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
            }
        }
        self.run_steps_inner(steps, mono.is_some(), times);
        Ok(())
    }

    /// Runs the plan's first `steps` steps (clipped to the plan) on what the arena
    /// holds, without loading an input: the batched tail of a micro-batched engine runs
    /// this way once its input region is filled (see [`Executor::load_image_from`]).
    /// Step wall times are added into `times` when given (grown to the step count;
    /// entry `i` is step `i`).
    pub(crate) fn run_steps(&mut self, steps: usize, mut times: Option<&mut Vec<f64>>) {
        if let Some(t) = times.as_deref_mut() {
            t.resize(self.plan.steps.len(), 0.0);
        }
        self.run_steps_inner(steps, false, times);
    }

    /// The step loop of a run: the first `steps` steps, the first convolution's
    /// 1-channel form in place of its step when `mono` (the loaded input is
    /// replicated).
    fn run_steps_inner(&mut self, steps: usize, mono: bool, mut times: Option<&mut Vec<f64>>) {
        let plan = Arc::clone(&self.plan);
        let o = plan.options;
        let arena = ArenaPtr(self.arena.as_mut_ptr() as *mut u8);
        let mono = plan.mono.as_ref().filter(|_| mono);
        let threads = self.threads;
        let (isa, half, qpath) = (o.isa, plan.half, plan.qpath);
        let tasks = &self.tasks;
        let mono_tasks = &self.mono_tasks;
        let par = Par {
            threads,
            pool: self.pool.as_ref(),
            ws: Workspaces(self.workspaces.as_mut_ptr(), self.workspaces.len()),
        };
        let mut run_all = || {
            for (i, step) in plan.steps.iter().enumerate().take(steps) {
                let t0 = times.as_ref().map(|_| std::time::Instant::now());
                // SAFETY: `build_plan` checked that every step's output span is inside
                // the arena and disjoint from its input spans; steps run one after
                // another, so during a step nothing else touches these regions; the
                // arena outlives this loop (it is `self.arena`, borrowed mutably), and so
                // do the workspaces (`self.workspaces`, one per thread of `par`).
                let (step, tasks) = match mono {
                    Some(m) if m.index == i => (&m.step, mono_tasks),
                    _ => (step, &tasks[i]),
                };
                // SAFETY: as above; the 1-channel step is planned like the step it
                // replaces (same output, reading a part of the input region).
                unsafe { run_step(step, tasks, arena, par, isa, half, qpath) };
                if let (Some(t), Some(t0)) = (times.as_deref_mut(), t0) {
                    t[i] += t0.elapsed().as_secs_f64();
                }
            }
        };
        match &self.pool {
            Some(pool) => pool.session(run_all),
            None => run_all(),
        }
    }

    /// Copies tensor `src` of image 0 of `from`'s arena (a region of `from`'s plan, one
    /// image) into image slot `slot` of this executor's input region: how a
    /// micro-batched engine hands one image's activations at the cut to its batched
    /// tail. The regions must agree in size, channels and element type.
    pub(crate) fn load_image_from(
        &mut self,
        from: &Executor,
        src: Region,
        slot: usize,
    ) -> Result<()> {
        let dst = self.plan.input;
        let (s, d) = (src.view, dst.view);
        if (s.h, s.w, s.c, src.elem) != (d.h, d.w, d.c, dst.elem) || slot >= d.n {
            return Err(Error::input(format!(
                "batched tail: cannot load a {}x{}x{} {:?} tensor into image {slot} of a {}x{}x{}x{} {:?} input",
                s.h, s.w, s.c, src.elem, d.n, d.h, d.w, d.c, dst.elem
            )));
        }
        let (es, plane) = (src.elem.size(), s.h * s.w);
        let bytes: &[u8] = bytemuck::cast_slice(&from.arena);
        let out: &mut [u8] = bytemuck::cast_slice_mut(&mut self.arena);
        let px = s.c * es;
        for p in 0..plane {
            let a = src.offset + p * s.stride * es;
            let b = dst.offset + (slot * plane + p) * d.stride * es;
            let (Some(from), Some(to)) = (bytes.get(a..a + px), out.get_mut(b..b + px)) else {
                return Err(Error::input(
                    "batched tail: a region lies outside its arena",
                ));
            };
            to.copy_from_slice(from);
        }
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
    /// `keep_all`; u8 tensors of an int8 plan come back dequantised.
    pub fn read_tensor(&self, t: crate::ir::TensorId) -> Option<Vec<f32>> {
        let r = self.plan.tensors.iter().find(|(id, _)| *id == t)?.1;
        if r.elem != Elem::U8 {
            return Some(self.gather(r));
        }
        let q = *self.plan.tensor_q.get(t)?;
        let codes = self.read_tensor_u8(t)?;
        Some(codes.into_iter().map(|b| dequantize(b, q)).collect())
    }

    /// Tensor `t`'s uint8 codes (dense NHWC) after a run of an int8 plan built with
    /// `keep_all`; `None` unless `t` is stored as uint8.
    pub fn read_tensor_u8(&self, t: crate::ir::TensorId) -> Option<Vec<u8>> {
        let r = self.plan.tensors.iter().find(|(id, _)| *id == t)?.1;
        if r.elem != Elem::U8 {
            return None;
        }
        let v = r.view;
        let bytes: &[u8] = bytemuck::cast_slice(&self.arena);
        let mut out = Vec::with_capacity(v.pixels() * v.c);
        for p in 0..v.pixels() {
            let s = r.offset + p * v.stride;
            out.extend_from_slice(&bytes[s..s + v.c]);
        }
        Some(out)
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
        self.gather_into(r, out);
        Ok(())
    }

    /// A region's values as dense f32 (converted from its element type).
    fn gather(&self, r: Region) -> Vec<f32> {
        let mut out = vec![0.0; r.view.pixels() * r.view.c];
        self.gather_into(r, &mut out);
        out
    }

    /// Writes a region's values as dense f32 into `out` (`pixels * c` values): no
    /// allocation, so [`Executor::read_into`] keeps inference allocation-free. `r` is a
    /// region of this executor's plan.
    pub(crate) fn gather_into(&self, r: Region, out: &mut [f32]) {
        let v = r.view;
        let bytes: &[u8] = bytemuck::cast_slice(&self.arena);
        for (p, dst) in out
            .chunks_exact_mut(v.c.max(1))
            .take(v.pixels())
            .enumerate()
        {
            let s = r.offset + p * v.stride * r.elem.size();
            let px = &bytes[s..s + v.c * r.elem.size()];
            match r.elem {
                Elem::F32 => dst
                    .iter_mut()
                    .zip(px.chunks_exact(4))
                    .for_each(|(d, b)| *d = f32::from_le_bytes([b[0], b[1], b[2], b[3]])),
                Elem::F16 => dst
                    .iter_mut()
                    .zip(px.chunks_exact(2))
                    .for_each(|(d, b)| *d = half::f16::from_le_bytes([b[0], b[1]]).to_f32()),
                Elem::U8 => unreachable!("quantised outputs are dequantised by their own step"),
            }
        }
    }
}

/// A zeroed arena of `lines` cache lines, or an error when the allocator refuses it: a
/// model with huge channel counts must not abort the process (`vec!` would, via
/// `handle_alloc_error`). Zeroed pages come from the OS lazily, as with `vec!`.
fn zeroed_arena(lines: usize) -> Result<Vec<Line>> {
    if lines == 0 {
        return Ok(Vec::new());
    }
    let refuse = || {
        Error::input(format!(
            "cannot allocate the {} MiB activation arena: the model is too wide for this input size",
            (lines as u128 * 64) >> 20
        ))
    };
    let layout = std::alloc::Layout::array::<Line>(lines).map_err(|_| refuse())?;
    // SAFETY: `layout` has a non-zero size (lines > 0).
    let p = unsafe { std::alloc::alloc_zeroed(layout) }.cast::<Line>();
    if p.is_null() {
        return Err(refuse());
    }
    // SAFETY: `p` was allocated by the global allocator with the layout of
    // `[Line; lines]` (what `Vec<Line>` with capacity `lines` uses), and all-zero bytes
    // are valid `Line`s.
    Ok(unsafe { Vec::from_raw_parts(p, lines, lines) })
}

/// Whether every image of an NCHW batch (`n` images of `c` planes of `plane` values,
/// a length the caller has checked) holds the same plane in each channel, bit for
/// bit. Planes are compared in blocks so a non-replicated input is told apart within
/// its first differing block.
pub(crate) fn replicated(x: &[f32], n: usize, c: usize, plane: usize) -> bool {
    const BLOCK: usize = 1024;
    debug_assert_eq!(x.len(), n * c * plane);
    c > 1
        && x.chunks_exact(c * plane).all(|img| {
            let first: &[u32] = bytemuck::cast_slice(&img[..plane]);
            (1..c).all(|ch| {
                let other: &[u32] = bytemuck::cast_slice(&img[ch * plane..(ch + 1) * plane]);
                first
                    .chunks(BLOCK)
                    .zip(other.chunks(BLOCK))
                    .all(|(a, b)| a == b)
            })
        })
}

/// Step `s`'s tasks on `threads` threads (the executor's `tasks`): computed once, when
/// the executor is built. Steps whose arm in [`run_step`] splits its work as
/// it runs ([`par_pixels`]) or runs whole get none.
fn step_tasks(s: &Step, isa: Isa, threads: usize) -> Vec<Task> {
    let ov = s.output.view;
    let pixels = |tasks: Vec<Range<usize>>| tasks.into_iter().map(|r| (r, 0..0)).collect();
    match &*s.kernel {
        Kernel::Conv {
            w: ConvW::F32(w), ..
        } => {
            let p = w.packed.first();
            let (k, panels, nr) = (
                p.map_or(0, |p| p.k),
                p.map_or(0, |p| p.panels()),
                p.map_or(1, |p| p.nr),
            );
            gemm_tasks(ov.pixels(), k, panels, nr, tile_rows(isa, nr), threads)
        }
        Kernel::Conv {
            w: ConvW::F16(w), ..
        } if w.groups == 1 => {
            let align = conv2d_igemm_f16_col_align(w);
            let k = w.packed.first().map_or(0, |p| p.k);
            // Pixel ranges in whole 32-row AMX blocks, or the f32 tiles' row count.
            let mr = if w.path == HalfPath::AmxBf16x3 {
                32
            } else {
                PackedBF16::mr_for(w.path)
            };
            gemm_tasks(ov.pixels(), k, w.ocg.div_ceil(align), align, mr, threads)
        }
        Kernel::Pointwise {
            w: GemmW::F32(w), ..
        }
        | Kernel::PointwiseInterleave {
            w: GemmW::F32(w), ..
        } => gemm_tasks(
            ov.pixels(),
            w.k,
            w.panels(),
            w.nr,
            tile_rows(isa, w.nr),
            threads,
        ),
        Kernel::QConv { .. }
        | Kernel::Conv { .. }
        | Kernel::Pointwise { .. }
        | Kernel::PointwiseInterleave { .. }
        | Kernel::Stem { .. } => pixels(chunks(ov.pixels(), threads, 8)),
        // One contiguous range a thread: a depthwise step is short (4-150 us at 2
        // threads), and a thread's consecutive rows share the input rows of their
        // windows; per-step profile at 2 threads, the steps' sum:
        // ShuffleNetV2 228-238 -> 190 us, MobileNetV3 1212-1242 -> 1010-1048 us
        // against 4 chunks a thread.
        Kernel::Depthwise { .. } => pixels(chunks_per_thread(ov.pixels(), threads, 1, 8)),
        Kernel::Winograd { .. } => pixels(winograd_parts(ov.n * ov.h, threads)),
        Kernel::ExpandDw { .. } => pixels(row_parts(ov.n * ov.h, threads)),
        _ => Vec::new(),
    }
}

/// The most pixels (rows) any of `tasks` covers.
fn max_rows(tasks: &[Task]) -> usize {
    tasks.iter().map(|(r, _)| r.len()).max().unwrap_or(0)
}

/// The scratch one thread needs for step `s` run as `tasks`: `(pointer slots, f32
/// values)`.
fn scratch_len(s: &Step, tasks: &[Task], plan: &Plan) -> (usize, usize) {
    let iv = s.inputs[0].view;
    match &*s.kernel {
        Kernel::Conv {
            w: ConvW::F32(w), ..
        } => conv2d_igemm_f32_scratch_len(plan.options.isa, w, iv),
        Kernel::Conv {
            w: ConvW::F16(w), ..
        } => (0, conv2d_igemm_f16_scratch_len(w)),
        Kernel::Pointwise {
            w: GemmW::F16(w), ..
        }
        | Kernel::PointwiseInterleave {
            w: GemmW::F16(w), ..
        } => (0, gemm_f16_scratch_len(w.path, w.k)),
        Kernel::Stem { w, .. } if s.output.elem == Elem::F16 => {
            (0, conv_stem_f16_scratch_len(w, iv))
        }
        // Row pointers, and the AMX path's gathered rows (bytes, in f32 units).
        Kernel::QConv {
            w: QConvW::Dense(w),
            ..
        } => (
            qconv2d_igemm_scratch_len(w),
            qconv2d_igemm_byte_scratch_len(plan.qpath, w, max_rows(tasks)).div_ceil(4),
        ),
        Kernel::QConv {
            w: QConvW::Pointwise(w),
            ..
        } => (
            0,
            qgemm_u8s8_scratch_len(plan.qpath, w, max_rows(tasks)).div_ceil(4),
        ),
        Kernel::Winograd { w, .. } => (0, winograd_scratch_len(w, iv, max_rows(tasks))),
        // One band of expanded rows (f16: and the GEMM's scratch).
        Kernel::ExpandDw {
            w: ExpandDwW::F32(w),
            ..
        } => (0, w.scratch_len()),
        Kernel::ExpandDw {
            w: ExpandDwW::F16(w),
            ..
        } => (0, w.scratch_len()),
        // The per-channel sums (as i32) of one image.
        Kernel::QGap { .. } | Kernel::QGapF32 { .. } => (0, iv.c),
        // The per-image, per-channel multipliers.
        Kernel::QScale { .. } => (0, s.inputs[1].view.n * s.inputs[1].view.c),
        _ => (0, 0),
    }
}

/// [`chunks_per_thread`] with four chunks a thread.
fn chunks(total: usize, threads: usize, grain: usize) -> Vec<Range<usize>> {
    chunks_per_thread(total, threads, 4, grain)
}

/// Splits `0..total` into at most `threads * per_thread` chunks of at least
/// [`MIN_PIXELS_PER_TASK`] units, each a multiple of `grain` (a Winograd tile's rows,
/// a microkernel's rows).
fn chunks_per_thread(
    total: usize,
    threads: usize,
    per_thread: usize,
    grain: usize,
) -> Vec<Range<usize>> {
    if threads <= 1 || total < 2 * MIN_PIXELS_PER_TASK.min(2 * grain) {
        return std::iter::once(0..total).collect();
    }
    let min = if grain > 1 && grain < 8 {
        grain
    } else {
        MIN_PIXELS_PER_TASK
    };
    let n = (threads * per_thread).min(total / min).max(1);
    let per = total.div_ceil(n).div_ceil(grain) * grain;
    (0..total)
        .step_by(per)
        .map(|s| s..(s + per).min(total))
        .collect()
}

/// Output-row ranges of a Winograd step: at most one per thread (each owns one scratch
/// slice), split on tile boundaries.
fn winograd_parts(rows: usize, threads: usize) -> Vec<Range<usize>> {
    let per = rows.div_ceil(threads.max(1)).div_ceil(WINOGRAD_TILE) * WINOGRAD_TILE;
    (0..rows)
        .step_by(per.max(1))
        .map(|s| s..(s + per).min(rows))
        .collect()
}

/// Output-row ranges of a fused expand + depthwise step: one per thread, since each
/// range recomputes the expanded rows its first band shares with the range before.
fn row_parts(rows: usize, threads: usize) -> Vec<Range<usize>> {
    let per = rows.div_ceil(threads.max(1)).max(1);
    (0..rows)
        .step_by(per)
        .map(|s| s..(s + per).min(rows))
        .collect()
}

/// Tasks of a GEMM-like step (`pixels` output rows times `panels` column panels of
/// `nr` channels): pixel ranges, one a thread, or, on layers with few pixels, pixel
/// ranges (multiples of the tile height `mr`) crossed with panel ranges. Every task
/// re-reads the weights of its panels and the inputs of its pixels: each extra pixel
/// range re-reads B (`k x n`), each extra panel range A (`m x k`). Pixel ranges also
/// keep a thread on the pixels its neighbouring steps (depthwise, elementwise) give
/// it, which stay in its core's L2; so the split is by pixels while `pixels *`
/// [`PIXEL_SPLIT_RATIO`] is at least the output channels, by panels below that (the
/// late, small layers and the head).
fn gemm_tasks(
    pixels: usize,
    k: usize,
    panels: usize,
    nr: usize,
    mr: usize,
    threads: usize,
) -> Vec<(Range<usize>, Range<usize>)> {
    let whole = 0..panels;
    if pixels * k * panels * nr < MIN_PARALLEL_MACS {
        return vec![(0..pixels, whole)];
    }
    if threads <= 1 || pixels * PIXEL_SPLIT_RATIO >= panels * nr || panels < 2 {
        // One pixel range a thread, as for depthwise steps: alternated 4 rounds at 2
        // threads, batch 1, against four a thread, ShuffleNetV2 2.636-2.648 ->
        // 2.557-2.562 ms, MobileNetV3 and ResNet18 within the noise (4.096-4.110 ->
        // 4.080-4.129, 17.03 -> 16.56 ms).
        return chunks_per_thread(pixels, threads, 1, 8)
            .into_iter()
            .map(|p| (p, whole.clone()))
            .collect();
    }
    let want = threads * 2;
    let nc = panels.min(want);
    let row_tiles = pixels.div_ceil(mr.max(1));
    let pc = want.div_ceil(nc).min(row_tiles).max(1);
    let per_p = row_tiles.div_ceil(pc) * mr.max(1);
    let per_n = panels.div_ceil(nc);
    let mut tasks = Vec::with_capacity(pc * nc);
    for p0 in (0..pixels).step_by(per_p.max(1)) {
        for n0 in (0..panels).step_by(per_n) {
            tasks.push((p0..(p0 + per_p).min(pixels), n0..(n0 + per_n).min(panels)));
        }
    }
    tasks
}

/// How many times fewer pixels than output channels a GEMM step may have and still be
/// split by pixels (see [`gemm_tasks`]). Alternated at 2 threads, batch 1, against 1
/// (split by pixels only while pixels >= channels): MobileNetV3 4.24-4.35 -> 4.05-4.25
/// ms (its 16 x 16 layers, 256 pixels to 480-672 channels), ResNet18 17.30 -> 16.84
/// ms, ShuffleNetV2 even; 16 was 2.4% slower on ShuffleNetV2.
const PIXEL_SPLIT_RATIO: usize = 4;

/// Multiply-accumulates below which a GEMM-like step runs as one task: the small 1-pixel
/// convolutions of MobileNetV3's SE blocks (the smallest, 72 -> 24 channels, is 1728
/// MACs) are not worth handing to another thread. At 64 Ki the two 480 <-> 120 SE
/// convolutions of `features.11` (57 600 MACs, 230 KB of weights each) ran on one
/// thread; splitting them measured 2.191 -> 2.033 ms (min) and 2.137 -> 2.122 ms over
/// two sittings of 12 and 14 alternated rounds (MobileNetV3, batch 1, 2 threads): a
/// small gain at most. The blocks below them (<= 3 840 MACs) stay on one thread.
const MIN_PARALLEL_MACS: usize = 32 * 1024;

/// Output elements below which an elementwise step runs on one thread.
const MIN_PARALLEL_ELEMS: usize = 16 * 1024;

/// Runs `f` over `threads` disjoint pixel ranges covering `0..pixels` (`c` values
/// each; a caller may pass rows of pixels as the units), or once over all of them when the step is too small to split; never with
/// an empty range.
fn par_pixels(par: Par, pixels: usize, c: usize, f: impl Fn(Range<usize>) + Sync) {
    let threads = par.threads;
    if pixels == 0 {
        return;
    }
    if threads <= 1 || pixels * c < MIN_PARALLEL_ELEMS || pixels < 2 {
        f(0..pixels);
        return;
    }
    let per = pixels.div_ceil(threads);
    let range = |i: usize| i * per..((i + 1) * per).min(pixels);
    match par.pool {
        // Task `i` is computed where it runs: no task list per step.
        Some(pool) => pool.run(pixels.div_ceil(per), &|i| f(range(i))),
        None => (0..pixels.div_ceil(per)).for_each(|i| f(range(i))),
    }
}

/// [`par_pixels`] for a per-image operation: `f(image, range)` with every range inside
/// one image of `hw` pixels (a task's range is cut at image boundaries).
fn par_image_pixels(
    par: Par,
    pixels: usize,
    hw: usize,
    c: usize,
    f: impl Fn(usize, Range<usize>) + Sync,
) {
    par_pixels(par, pixels, c, |r| {
        let mut p = r.start;
        while p < r.end {
            let b = p / hw.max(1);
            let q = p..r.end.min((b + 1) * hw);
            p = q.end;
            f(b, q);
        }
    })
}

/// The unit in which a reduction over pixels is split by channels: 16 channels, one
/// 64-byte line of f32 (half a line of f16), so that on line-aligned pixels two tasks
/// never read the same f32 line.
const CHANNEL_QUANTUM: usize = 16;

/// Runs `f(image, channels)` over the images of `v` and disjoint channel ranges
/// covering each: a task an image, each image's channels cut into up to `threads`
/// ranges when the tensor is large enough to split ([`MIN_PARALLEL_ELEMS`]). For
/// reductions over pixels (global average pooling): split by pixels they would need
/// partial sums, and another summation order than one thread's. MobileNetV3's SE
/// pools read 0.2-0.7 MB each.
fn par_image_channels(par: Par, v: Nhwc, f: impl Fn(usize, Range<usize>) + Sync) {
    let (n, c) = (v.n, v.c);
    if n == 0 || c == 0 {
        return;
    }
    let parts = if par.threads > 1 && v.min_len() >= MIN_PARALLEL_ELEMS {
        par.threads.min(c.div_ceil(CHANNEL_QUANTUM))
    } else {
        1
    };
    let per = c.div_ceil(parts).div_ceil(CHANNEL_QUANTUM) * CHANNEL_QUANTUM;
    let chunks = c.div_ceil(per);
    let task = |i: usize| {
        let (b, j) = (i / chunks, i % chunks);
        f(b, j * per..((j + 1) * per).min(c))
    };
    match par.pool {
        Some(pool) if n * chunks > 1 => pool.run(n * chunks, &task),
        _ => (0..n * chunks).for_each(task),
    }
}

/// A reduction over each image's pixels (global average pooling) of `x` (view `xv`)
/// into `out`'s rows, split by channels ([`par_image_channels`]): `pool(x, view, o)`
/// reduces one image's channel range into the cell `o` of its output row.
///
/// # Safety
/// `out`'s span is inside the arena and written by this step alone.
unsafe fn pool_by_channels<T: bytemuck::Pod + Sync>(
    par: Par,
    arena: ArenaPtr,
    out: Region,
    x: &[T],
    xv: Nhwc,
    pool: impl Fn(&[T], Nhwc, &mut [T]) + Sync,
) {
    let ov = out.view;
    par_image_channels(par, xv, |b, ch| {
        let (xs, xsv) = image_channels(x, xv, b, &ch);
        let at = out.offset + std::mem::size_of::<T>() * (b * ov.stride + ch.start);
        // SAFETY: tasks own disjoint (image, channel range) cells of the output rows,
        // which lie inside the step's output span (the caller's contract).
        let o = unsafe { arena.slice_mut::<T>(at, ch.len()) };
        pool(xs, xsv, o)
    })
}

/// Channels `ch` of image `b` of a tensor (`x` with view `v`) as a slice from the first
/// of them and a one-image view of `ch.len()` channels with `v`'s pixel stride.
fn image_channels<'a, T>(x: &'a [T], v: Nhwc, b: usize, ch: &Range<usize>) -> (&'a [T], Nhwc) {
    let hw = v.h * v.w;
    let view = Nhwc {
        n: 1,
        c: ch.len(),
        ..v
    };
    (&x[b * hw * v.stride + ch.start..], view)
}

/// Pixels `r` of a tensor (`x` with view `v`) as a slice from the first of them and a
/// `1 x 1 x len` view.
fn sub<'a, T>(x: &'a [T], v: Nhwc, r: &Range<usize>) -> (&'a [T], Nhwc) {
    (&x[r.start * v.stride..], sub_view(v, r))
}

/// The `1 x 1 x len` view of pixels `r` of `v`.
fn sub_view(v: Nhwc, r: &Range<usize>) -> Nhwc {
    Nhwc {
        n: 1,
        h: 1,
        w: r.len(),
        c: v.c,
        stride: v.stride,
    }
}

/// The threads a step may use: their count, the pool behind them (`None` for one),
/// and their workspaces (one per thread).
#[derive(Clone, Copy)]
struct Par<'a> {
    threads: usize,
    pool: Option<&'a SpinPool>,
    ws: Workspaces,
}

/// Runs a step's `tasks` on the pool (inline when there is only one), each with the
/// workspace of the thread running it.
fn run_tasks(par: Par, tasks: &[Task], run: impl Fn(&Task, &mut Workspace) + Sync) {
    let ws = par.ws;
    // SAFETY (both calls): the pool runs a thread's tasks one after another and names
    // each thread by its own index below its thread count, which is the number of
    // workspaces (`Executor::new`); the caller's thread is 0, and with no pool every
    // task runs on it.
    match par.pool {
        Some(pool) if tasks.len() > 1 => {
            pool.run_on(tasks.len(), &|i, t| run(&tasks[i], unsafe { ws.get(t) }))
        }
        _ => tasks.iter().for_each(|t| run(t, unsafe { ws.get(0) })),
    }
}

/// Runs an f32 GEMM-like step (a pointwise or implicit-GEMM convolution) as its
/// (pixel range x panel range) `tasks` (from [`gemm_tasks`]): `kernel(pixels, panels,
/// epilogue, out, out_len, workspace)` per task, with `out` the raw start of the task's
/// first output pixel and the epilogue's residual sliced to the same pixels.
///
/// # Safety
/// As [`run_step`] for `step`; `kernel` writes only the given panels' channels of
/// the given pixels through `out` (tasks then write disjoint values).
#[allow(clippy::too_many_arguments)]
unsafe fn gemm_like_f32(
    par: Par,
    arena: ArenaPtr,
    step: &Step,
    tasks: &[Task],
    bias: &Option<Vec<f32>>,
    act: Activation,
    kernel: impl Fn(Range<usize>, Range<usize>, &Epilogue, *mut f32, usize, &mut Workspace) + Sync,
) {
    let out = step.output;
    let residual = step.inputs.get(1).copied();
    run_tasks(par, tasks, |(px, pn), ws| {
        if px.is_empty() {
            return;
        }
        let (px, pn) = (px.clone(), pn.clone());
        let npix = px.len();
        let (o, o_len) = arena.pixels_raw::<f32>(out, px.start, npix);
        // SAFETY: the residual is a sub-span of an input span, only read (caller).
        let res = unsafe { arena.pixels::<f32>(residual, px.start, npix) };
        let ep = Epilogue {
            bias: bias.as_deref(),
            act,
            residual: res,
        };
        kernel(px, pn, &ep, o, o_len, ws);
    });
}

/// Runs one step.
///
/// # Safety
/// The step's output span is inside the arena behind `arena` and disjoint from every
/// input span, no other code accesses those spans while this runs, `tasks` are the
/// step's (from [`step_tasks`] for `par.threads`), and `par.ws` holds one workspace per
/// thread of `par`, each sized by [`scratch_len`] for this step, used by nothing else.
#[allow(clippy::too_many_arguments)]
unsafe fn run_step(
    step: &Step,
    tasks: &[Task],
    arena: ArenaPtr,
    par: Par,
    isa: Isa,
    half: HalfPath,
    qpath: QPath,
) {
    let out = step.output;
    let ov = out.view;
    let iv = |i: usize| step.inputs[i].view;
    // SAFETY (all `slice` calls below): input spans are inside the arena, aligned for
    // their element type (planned), and only read during this step; the output span is
    // written by this step alone.
    let input = |i: usize| unsafe {
        arena.slice::<f32>(step.inputs[i].offset, step.inputs[i].view.min_len())
    };
    let input16 = |i: usize| unsafe {
        arena.slice::<f16>(step.inputs[i].offset, step.inputs[i].view.min_len())
    };
    let whole_out = || unsafe { arena.slice_mut::<f32>(out.offset, ov.min_len()) };
    let f16 = out.elem == Elem::F16;
    let u8 = out.elem == Elem::U8;
    let input8 = |i: usize| unsafe {
        arena.slice::<u8>(step.inputs[i].offset, step.inputs[i].view.min_len())
    };
    let whole_out8 = || unsafe { arena.slice_mut::<u8>(out.offset, ov.min_len()) };
    match &*step.kernel {
        Kernel::QConv { w, rq } => {
            let x = input8(0);
            let x_v = iv(0);
            let residual = step.inputs.get(1).copied();
            let run = |(range, _): &Task, ws: &mut Workspace| {
                if range.is_empty() {
                    return;
                }
                let (range, npix) = (range.clone(), range.len());
                // SAFETY: chunks are disjoint pixel ranges of the output span.
                let o = unsafe { arena.pixels_mut::<u8>(out, range.start, npix) };
                // SAFETY: the residual is a sub-span of an input span, only read.
                let res = unsafe { arena.pixels::<u8>(residual, range.start, npix) };
                let (ptrs, vals) = ws.parts();
                let bytes: &mut [u8] = bytemuck::cast_slice_mut(vals);
                match w {
                    QConvW::Dense(w) => {
                        qconv2d_igemm_u8s8(qpath, x, x_v, w, rq, o, ov, range, res, ptrs, bytes)
                    }
                    QConvW::Depthwise(w) => qdwconv_u8s8(qpath, x, x_v, w, rq, o, ov, range),
                    QConvW::Pointwise(w) => qgemm_u8s8(
                        qpath,
                        npix,
                        &x[range.start * x_v.stride..],
                        x_v.stride,
                        w,
                        rq,
                        o,
                        ov.stride,
                        res,
                        bytes,
                    ),
                }
            };
            run_tasks(par, tasks, run);
        }
        Kernel::QAdd(p) => par_pixels(par, ov.pixels(), ov.c, |r| {
            let ((a, av), (b, bv)) = (sub(input8(0), iv(0), &r), sub(input8(1), iv(1), &r));
            // SAFETY: tasks own disjoint pixel ranges of the output span.
            let o = unsafe { arena.pixels_mut::<u8>(out, r.start, r.len()) };
            qadd_u8(qpath, a, av, b, bv, p, o, sub_view(ov, &r))
        }),
        Kernel::QGap {
            in_zp,
            mult,
            out_zp,
        } => {
            // SAFETY: this step runs whole on the caller's thread (0).
            let ws = unsafe { par.ws.get(0) };
            let sums = bytemuck::cast_slice_mut(&mut ws.vals[..]);
            let (o, q) = (whole_out8(), (*out_zp, 0, 255));
            qglobal_avgpool_u8(input8(0), iv(0), *in_zp, *mult, q, o, ov.stride, sums)
        }
        Kernel::QGapF32 { in_zp, scale } => {
            // SAFETY: this step runs whole on the caller's thread (0).
            let ws = unsafe { par.ws.get(0) };
            let sums = bytemuck::cast_slice_mut(&mut ws.vals[..]);
            let o = whole_out();
            qglobal_avgpool_u8_f32(input8(0), iv(0), *in_zp, *scale, o, ov.stride, sums)
        }
        Kernel::QScale {
            x_zp,
            s_zp,
            k,
            out_zp,
        } => {
            let (s, sv) = (input8(1), iv(1));
            let c = sv.c;
            // SAFETY: the multipliers are computed on the caller's thread (0) and only
            // read by the tasks below, which use no workspace.
            let mult = &mut unsafe { par.ws.get(0) }.vals[..sv.n * c];
            for b in 0..sv.n {
                for ch in 0..c {
                    mult[b * c + ch] = *k * (s[b * sv.stride + ch] as i32 - *s_zp as i32) as f32;
                }
            }
            let mult = &*mult;
            let (x, xv) = (input8(0), iv(0));
            // Each image has its own multipliers.
            par_image_pixels(par, ov.pixels(), xv.h * xv.w, ov.c, |b, q| {
                let (xs, xsv) = sub(x, xv, &q);
                // SAFETY: tasks own disjoint pixel ranges of the output span.
                let o = unsafe { arena.pixels_mut::<u8>(out, q.start, q.len()) };
                let (m, oq) = (&mult[b * c..], (*out_zp, 0, 255));
                qscale_channels_u8(qpath, xs, xsv, *x_zp, m, c, oq, o, sub_view(ov, &q))
            })
        }
        Kernel::Quantize(q) => {
            let (src, v, dst) = (input(0), iv(0), whole_out8());
            for p in 0..v.pixels() {
                for (d, &x) in dst[p * ov.stride..p * ov.stride + v.c]
                    .iter_mut()
                    .zip(&src[p * v.stride..p * v.stride + v.c])
                {
                    *d = quantize(x, *q);
                }
            }
        }
        Kernel::Dequantize(q) => {
            let (src, v, dst) = (input8(0), iv(0), whole_out());
            for p in 0..v.pixels() {
                for (d, &x) in dst[p * ov.stride..p * ov.stride + v.c]
                    .iter_mut()
                    .zip(&src[p * v.stride..p * v.stride + v.c])
                {
                    *d = dequantize(x, *q);
                }
            }
        }
        Kernel::MaxPool(geom) if u8 => par_pixels(par, ov.n * ov.h, ov.w * ov.c, |rows| {
            // SAFETY: tasks own disjoint bands of output rows.
            let o = unsafe { arena.pixels_mut::<u8>(out, rows.start * ov.w, rows.len() * ov.w) };
            qmaxpool_u8_rows(qpath, input8(0), iv(0), *geom, o, ov, rows)
        }),
        Kernel::CopyChannels(ch0) if u8 => par_pixels(par, ov.pixels(), iv(0).c, |r| {
            let (x, xv) = sub(input8(0), iv(0), &r);
            // SAFETY: tasks own disjoint pixel ranges of the output span.
            let o = unsafe { arena.pixels_mut::<u8>(out, r.start, r.len()) };
            copy_channels_u8(x, xv, o, sub_view(ov, &r), *ch0)
        }),
        Kernel::Shuffle(groups) if u8 => par_pixels(par, ov.pixels(), ov.c, |r| {
            let (x, xv) = sub(input8(0), iv(0), &r);
            // SAFETY: as above.
            let o = unsafe { arena.pixels_mut::<u8>(out, r.start, r.len()) };
            channel_shuffle_u8(x, xv, *groups, o, sub_view(ov, &r))
        }),
        Kernel::Interleave if u8 => par_pixels(par, ov.pixels(), ov.c, |r| {
            let ((a, av), (b, bv)) = (sub(input8(0), iv(0), &r), sub(input8(1), iv(1), &r));
            // SAFETY: as above.
            let o = unsafe { arena.pixels_mut::<u8>(out, r.start, r.len()) };
            interleave2(a, av, b, bv, o, sub_view(ov, &r))
        }),
        Kernel::Conv {
            w: ConvW::F32(w),
            bias,
            act,
        } => {
            let (x, x_v) = (input(0), iv(0));
            let kernel = |px, pn, ep: &Epilogue, o, o_len, ws: &mut Workspace| {
                let (p, r) = ws.parts();
                // SAFETY: `o` is this task's share of the output (see gemm_like_f32).
                unsafe { conv2d_igemm_f32_panels(isa, x, x_v, w, ep, o, o_len, ov, px, pn, p, r) }
            };
            // SAFETY: the caller's contract for this step (forwarded).
            unsafe { gemm_like_f32(par, arena, step, tasks, bias, *act, kernel) };
        }
        Kernel::Pointwise {
            w: GemmW::F32(w),
            bias,
            act,
        } => {
            let (x, x_v) = (input(0), iv(0));
            let kernel = |px: Range<usize>, pn, ep: &Epilogue, o, o_len, _: &mut Workspace| {
                let a = &x[px.start * x_v.stride..];
                let n = px.len();
                // SAFETY: `o` is this task's share of the output (see gemm_like_f32).
                unsafe { gemm_f32_panels(isa, n, a, x_v.stride, w, ep, o, o_len, ov.stride, pn) }
            };
            // SAFETY: the caller's contract for this step (forwarded).
            unsafe { gemm_like_f32(par, arena, step, tasks, bias, *act, kernel) };
        }
        Kernel::PointwiseInterleave {
            w: GemmW::F16(w),
            bias,
            act,
        } => {
            let (x, x_v, a) = (input16(0), iv(0), step.inputs[1]);
            run_tasks(par, tasks, |(px, _), ws| {
                if px.is_empty() {
                    return;
                }
                let npix = px.len();
                let a_len = (npix - 1) * a.view.stride + a.view.c;
                // SAFETY: tasks own disjoint pixel ranges, so these are disjoint
                // sub-spans of the output span; `a` is a sub-span of the second input's
                // span, only read.
                let (o, xa) = unsafe {
                    (
                        arena.pixels_mut::<f16>(out, px.start, npix),
                        arena.slice::<f16>(a.skip_pixels(px.start), a_len),
                    )
                };
                let ep = EpilogueF16::new(bias.as_deref(), *act);
                gemm_f16_interleave(
                    w.path,
                    npix,
                    &x[px.start * x_v.stride..],
                    x_v.stride,
                    w,
                    &ep,
                    xa,
                    a.view.stride,
                    o,
                    ov.stride,
                    &mut ws.vals,
                )
            });
        }
        Kernel::PointwiseInterleave {
            w: GemmW::F32(w),
            bias,
            act,
        } => {
            let (x, x_v, a) = (input(0), iv(0), step.inputs[1]);
            run_tasks(par, tasks, |(px, pn), _| {
                if px.is_empty() {
                    return;
                }
                let npix = px.len();
                let (o, o_len) = arena.pixels_raw::<f32>(out, px.start, npix);
                let a_len = (npix - 1) * a.view.stride + a.view.c;
                // SAFETY: a sub-span of the second input's span, only read.
                let xa = unsafe { arena.slice::<f32>(a.skip_pixels(px.start), a_len) };
                let ep = Epilogue::new(bias.as_deref(), *act);
                let xp = &x[px.start * x_v.stride..];
                // SAFETY: tasks cover disjoint (pixel range, panel range) pairs, so this
                // task alone writes the channel pairs of its panels in its pixels of `o`
                // (`o_len` values of the output span).
                unsafe {
                    gemm_f32_interleave_panels(
                        isa,
                        npix,
                        xp,
                        x_v.stride,
                        w,
                        &ep,
                        xa,
                        a.view.stride,
                        o,
                        o_len,
                        ov.stride,
                        pn.clone(),
                    )
                };
            });
        }
        Kernel::ExpandDw {
            w,
            pw_bias,
            pw_act,
            bias,
            act,
        } => {
            let x_v = iv(0);
            let residual = step.inputs.get(1).copied();
            run_tasks(par, tasks, |(rows, _), ws| {
                if rows.is_empty() {
                    return;
                }
                let (p0, npix) = (rows.start * ov.w, rows.len() * ov.w);
                let (r, scr) = (rows.clone(), &mut ws.vals[..]);
                match w {
                    ExpandDwW::F32(w) => {
                        // SAFETY: tasks own disjoint bands of output rows, so these are
                        // disjoint sub-spans of the output span; the residual is a
                        // sub-span of an input.
                        let (o, res) = unsafe {
                            (
                                arena.pixels_mut::<f32>(out, p0, npix),
                                arena.pixels::<f32>(residual, p0, npix),
                            )
                        };
                        let pw_ep = Epilogue::new(pw_bias.as_deref(), *pw_act);
                        let ep = Epilogue {
                            bias: bias.as_deref(),
                            act: *act,
                            residual: res,
                        };
                        expand_dwconv_f32(isa, input(0), x_v, w, &pw_ep, &ep, o, ov, r, scr);
                    }
                    ExpandDwW::F16(w) => {
                        // SAFETY: as above, f16-aligned spans of f16 tensors.
                        let (o, res) = unsafe {
                            (
                                arena.pixels_mut::<f16>(out, p0, npix),
                                arena.pixels::<f16>(residual, p0, npix),
                            )
                        };
                        let pw_ep = EpilogueF16::new(pw_bias.as_deref(), *pw_act);
                        let ep = EpilogueF16 {
                            bias: bias.as_deref(),
                            act: *act,
                            residual: res,
                        };
                        expand_dwconv_f16(input16(0), x_v, w, &pw_ep, &ep, o, ov, r, scr);
                    }
                }
            });
        }
        Kernel::Conv {
            w: ConvW::F16(w),
            bias,
            act,
        } => {
            // Tasks may split the output channels of the same pixels (see step_tasks),
            // so each writes through a raw pointer to its own channels.
            let (x, x_v) = (input16(0), iv(0));
            let residual = step.inputs.get(1).copied();
            let align = conv2d_igemm_f16_col_align(w);
            run_tasks(par, tasks, |(px, pn), ws| {
                if px.is_empty() {
                    return;
                }
                let npix = px.len();
                let (o, o_len) = arena.pixels_raw::<f16>(out, px.start, npix);
                // SAFETY: the residual is a sub-span of an input span, only read.
                let res = unsafe { arena.pixels::<f16>(residual, px.start, npix) };
                let ep = EpilogueF16 {
                    bias: bias.as_deref(),
                    act: *act,
                    residual: res,
                };
                // Pixel-only tasks (no channel split) carry an empty panel range.
                let cols = if pn.is_empty() {
                    0..w.ocg
                } else {
                    pn.start * align..pn.end * align
                };
                // SAFETY: tasks cover disjoint (pixel range, channel block) pairs, so
                // this task alone touches channels `cols` of its pixels in `o`, which
                // holds `o_len` halves of the output span.
                unsafe {
                    conv2d_igemm_f16_cols(
                        w.path,
                        x,
                        x_v,
                        w,
                        &ep,
                        o,
                        o_len,
                        ov,
                        px.clone(),
                        cols,
                        &mut ws.vals,
                    )
                };
            });
        }
        Kernel::Pointwise { bias, act, .. }
        | Kernel::Depthwise { bias, act, .. }
        | Kernel::Stem { bias, act, .. } => {
            let residual = step.inputs.get(1).copied();
            let run = |(range, _): &Task, ws: &mut Workspace| {
                if range.is_empty() {
                    return;
                }
                let (range, npix) = (range.clone(), range.len());
                let x_v = iv(0);
                let bias = bias.as_deref();
                if f16 {
                    // SAFETY: each chunk's pixels are disjoint, so these output slices
                    // are disjoint sub-spans of the step's output span; the residual is
                    // a sub-span of an input span.
                    let (o, res) = unsafe {
                        (
                            arena.pixels_mut::<f16>(out, range.start, npix),
                            arena.pixels::<f16>(residual, range.start, npix),
                        )
                    };
                    let ep = EpilogueF16 {
                        bias,
                        act: *act,
                        residual: res,
                    };
                    let x = input16(0);
                    match &*step.kernel {
                        Kernel::Depthwise {
                            w: DwW::F16(w, path),
                            ..
                        } => dwconv_f16(*path, x, x_v, w, &ep, o, ov, range),
                        Kernel::Stem { w, .. } => {
                            conv_stem_f16(half, x, x_v, w, &ep, o, ov, range, &mut ws.vals)
                        }
                        Kernel::Pointwise {
                            w: GemmW::F16(w), ..
                        } => gemm_f16(
                            w.path,
                            npix,
                            &x[range.start * x_v.stride..],
                            x_v.stride,
                            w,
                            &ep,
                            o,
                            ov.stride,
                            &mut ws.vals,
                        ),
                        _ => unreachable!("f16 step with f32 weights"),
                    }
                } else {
                    // SAFETY: as above.
                    let (o, res) = unsafe {
                        (
                            arena.pixels_mut::<f32>(out, range.start, npix),
                            arena.pixels::<f32>(residual, range.start, npix),
                        )
                    };
                    let ep = Epilogue {
                        bias,
                        act: *act,
                        residual: res,
                    };
                    let x = input(0);
                    match &*step.kernel {
                        Kernel::Depthwise { w: DwW::F32(w), .. } => {
                            dwconv_f32(isa, x, x_v, w, &ep, o, ov, range)
                        }
                        Kernel::Stem { w, .. } => conv_stem_f32(isa, x, x_v, w, &ep, o, ov, range),
                        _ => unreachable!("f32 dense and pointwise convs have their own arms"),
                    }
                }
            };
            run_tasks(par, tasks, run);
        }
        Kernel::Winograd { w, bias, act } => {
            let residual = step.inputs.get(1).copied();
            run_tasks(par, tasks, |(range, _), ws| {
                if range.is_empty() {
                    return;
                }
                let (range, scr) = (range.clone(), &mut ws.vals[..]);
                let p0 = range.start * ov.w;
                let npix = range.len() * ov.w;
                if f16 {
                    // SAFETY: as below, f16-aligned spans of f16 tensors.
                    let (o, res) = unsafe {
                        (
                            arena.pixels_mut::<f16>(out, p0, npix),
                            arena.pixels::<f16>(residual, p0, npix),
                        )
                    };
                    let ep = EpilogueF16 {
                        bias: bias.as_deref(),
                        act: *act,
                        residual: res,
                    };
                    let x = input16(0);
                    conv2d_winograd_f16(half, x, iv(0), w, &ep, o, ov, range, scr);
                    return;
                }
                let x = input(0);
                // SAFETY: row ranges are disjoint, so these are disjoint sub-spans of
                // the output span; the residual is a sub-span of an input span.
                let (o, res) = unsafe {
                    (
                        arena.pixels_mut::<f32>(out, p0, npix),
                        arena.pixels::<f32>(residual, p0, npix),
                    )
                };
                let ep = Epilogue {
                    bias: bias.as_deref(),
                    act: *act,
                    residual: res,
                };
                conv2d_winograd_f32(isa, x, iv(0), w, &ep, o, ov, range, scr);
            });
        }
        Kernel::MaxPool(geom) if f16 => par_pixels(par, ov.n * ov.h, ov.w * ov.c, |rows| {
            // SAFETY: tasks own disjoint bands of output rows.
            let o = unsafe { arena.pixels_mut::<f16>(out, rows.start * ov.w, rows.len() * ov.w) };
            maxpool_f16_rows(half, input16(0), iv(0), *geom, o, ov, rows)
        }),
        Kernel::MaxPool(geom) => par_pixels(par, ov.n * ov.h, ov.w * ov.c, |rows| {
            // SAFETY: tasks own disjoint bands of output rows.
            let o = unsafe { arena.pixels_mut::<f32>(out, rows.start * ov.w, rows.len() * ov.w) };
            maxpool_f32_rows(isa, input(0), iv(0), *geom, o, ov, rows)
        }),
        Kernel::GlobalAvgPool if f16 => {
            // SAFETY: the step's output span is written by this step alone.
            unsafe {
                pool_by_channels(par, arena, out, input16(0), iv(0), |x, xv, o| {
                    global_avgpool_f16(half, x, xv, o, ov.stride)
                })
            }
        }
        Kernel::GlobalAvgPool => {
            // SAFETY: as for the f16 pool.
            unsafe {
                pool_by_channels(par, arena, out, input(0), iv(0), |x, xv, o| {
                    global_avgpool_f32(isa, x, xv, o, ov.stride)
                })
            }
        }
        Kernel::Add(act) if f16 => par_pixels(par, ov.pixels(), ov.c, |r| {
            let ((a, av), (b, bv)) = (sub(input16(0), iv(0), &r), sub(input16(1), iv(1), &r));
            // SAFETY: tasks own disjoint pixel ranges of the output span.
            let o = unsafe { arena.pixels_mut::<f16>(out, r.start, r.len()) };
            add_f16(half, a, av, b, bv, *act, o, sub_view(ov, &r))
        }),
        Kernel::Add(act) => par_pixels(par, ov.pixels(), ov.c, |r| {
            let ((a, av), (b, bv)) = (sub(input(0), iv(0), &r), sub(input(1), iv(1), &r));
            // SAFETY: tasks own disjoint pixel ranges of the output span.
            let o = unsafe { arena.pixels_mut::<f32>(out, r.start, r.len()) };
            add_f32(isa, a, av, b, bv, *act, o, sub_view(ov, &r))
        }),
        Kernel::CopyChannels(ch0) if f16 => par_pixels(par, ov.pixels(), iv(0).c, |r| {
            let (x, xv) = sub(input16(0), iv(0), &r);
            // SAFETY: as for `Add`.
            let o = unsafe { arena.pixels_mut::<f16>(out, r.start, r.len()) };
            copy_channels_f16(x, xv, o, sub_view(ov, &r), *ch0)
        }),
        Kernel::CopyChannels(ch0) => par_pixels(par, ov.pixels(), iv(0).c, |r| {
            let (x, xv) = sub(input(0), iv(0), &r);
            // SAFETY: as for `Add`.
            let o = unsafe { arena.pixels_mut::<f32>(out, r.start, r.len()) };
            copy_channels_f32(x, xv, o, sub_view(ov, &r), *ch0)
        }),
        Kernel::Shuffle(groups) if f16 => par_pixels(par, ov.pixels(), ov.c, |r| {
            let (x, xv) = sub(input16(0), iv(0), &r);
            // SAFETY: as for `Add`.
            let o = unsafe { arena.pixels_mut::<f16>(out, r.start, r.len()) };
            channel_shuffle_f16(x, xv, *groups, o, sub_view(ov, &r))
        }),
        Kernel::Shuffle(groups) => par_pixels(par, ov.pixels(), ov.c, |r| {
            let (x, xv) = sub(input(0), iv(0), &r);
            // SAFETY: as for `Add`.
            let o = unsafe { arena.pixels_mut::<f32>(out, r.start, r.len()) };
            channel_shuffle_f32(isa, x, xv, *groups, o, sub_view(ov, &r))
        }),
        Kernel::Interleave if f16 => par_pixels(par, ov.pixels(), ov.c, |r| {
            let ((a, av), (b, bv)) = (sub(input16(0), iv(0), &r), sub(input16(1), iv(1), &r));
            // SAFETY: as for `Add`.
            let o = unsafe { arena.pixels_mut::<f16>(out, r.start, r.len()) };
            interleave2(a, av, b, bv, o, sub_view(ov, &r))
        }),
        Kernel::Interleave => par_pixels(par, ov.pixels(), ov.c, |r| {
            let ((a, av), (b, bv)) = (sub(input(0), iv(0), &r), sub(input(1), iv(1), &r));
            // SAFETY: as for `Add`.
            let o = unsafe { arena.pixels_mut::<f32>(out, r.start, r.len()) };
            interleave2(a, av, b, bv, o, sub_view(ov, &r))
        }),
        Kernel::Scale if f16 => {
            // Each image has its own channel scales.
            let (x, xv, s, lds) = (input16(0), iv(0), input16(1), iv(1).stride);
            par_image_pixels(par, ov.pixels(), xv.h * xv.w, ov.c, |b, q| {
                let (xs, xsv) = sub(x, xv, &q);
                // SAFETY: as for `Add`.
                let o = unsafe { arena.pixels_mut::<f16>(out, q.start, q.len()) };
                scale_channels_f16(half, xs, xsv, &s[b * lds..], lds, o, sub_view(ov, &q))
            })
        }
        Kernel::Scale => {
            // Each image has its own channel scales.
            let (x, xv, s, lds) = (input(0), iv(0), input(1), iv(1).stride);
            par_image_pixels(par, ov.pixels(), xv.h * xv.w, ov.c, |b, q| {
                let (xs, xsv) = sub(x, xv, &q);
                // SAFETY: as for `Add`.
                let o = unsafe { arena.pixels_mut::<f32>(out, q.start, q.len()) };
                scale_channels_f32(isa, xs, xsv, &s[b * lds..], lds, o, sub_view(ov, &q))
            })
        }
        Kernel::L2Norm => {
            let dst = whole_out();
            let v = iv(0);
            if step.inputs[0].elem == Elem::F16 {
                let src = input16(0);
                for p in 0..v.pixels() {
                    for (d, s) in dst[p * ov.stride..p * ov.stride + v.c]
                        .iter_mut()
                        .zip(&src[p * v.stride..p * v.stride + v.c])
                    {
                        *d = s.to_f32();
                    }
                }
            } else {
                copy_channels_f32(input(0), v, dst, ov, 0);
            }
            l2_normalize_rows_f32(isa, dst, ov.pixels(), ov.c, ov.stride);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Chunks tile the range in order, each starting on a grain multiple, at most
    /// `per_thread` a thread.
    #[test]
    fn chunks_cover_the_range_once_in_grain_multiples() {
        for &(total, threads, per, grain) in &[
            (4096, 2, 1, 8),
            (4096, 2, 4, 8),
            (256, 2, 1, 8),
            (64, 2, 1, 8),
            (63, 2, 1, 8),
            (1000, 3, 1, 8),
            (1000, 3, 4, 6),
            (17, 4, 4, 1),
            (5, 1, 1, 8),
        ] {
            let cs = chunks_per_thread(total, threads, per, grain);
            assert!(
                cs.len() <= (threads * per).max(1),
                "{total} {threads}x{per}: {cs:?}"
            );
            let mut next = 0;
            for c in &cs {
                assert!(
                    !c.is_empty() && c.start == next && c.start % grain == 0,
                    "{cs:?}"
                );
                next = c.end;
            }
            assert_eq!(next, total, "{total} {threads}x{per}: {cs:?}");
        }
        // One chunk a thread where there is work for each.
        assert_eq!(chunks_per_thread(4096, 2, 1, 8), vec![0..2048, 2048..4096]);
    }

    /// Every (pixel, panel) pair is in exactly one task; pixel cuts fall on tile rows.
    #[test]
    fn gemm_tasks_cover_each_block_once() {
        for &(pixels, panels, nr, mr, threads) in &[
            (1, 32, 32, 14, 2),
            (64, 16, 32, 14, 2),
            (256, 4, 32, 14, 2),
            (4096, 2, 32, 14, 4),
            (7, 3, 16, 6, 3),
            (100, 1, 32, 14, 2),
            (33, 40, 16, 6, 1),
        ] {
            let tasks = gemm_tasks(pixels, 1024, panels, nr, mr, threads);
            let mut seen = vec![0u32; pixels * panels];
            for (px, pn) in &tasks {
                assert!(px.start % mr == 0 || px.start % 8 == 0, "{px:?}");
                for p in px.clone() {
                    for q in pn.clone() {
                        seen[p * panels + q] += 1;
                    }
                }
            }
            assert!(
                seen.iter().all(|&c| c == 1),
                "{pixels} px, {panels} panels, {threads} threads: {tasks:?}"
            );
            if threads > 1 && pixels * PIXEL_SPLIT_RATIO < panels * nr && panels >= 2 {
                assert!(tasks.len() >= threads, "{tasks:?}");
            }
        }
        // An SE-sized product (1 pixel, 24 -> 72) is not worth a hand-over.
        assert_eq!(gemm_tasks(1, 24, 3, 32, 14, 2).len(), 1);
    }
}
