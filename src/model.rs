//! The public entry points: [`Model`] (a loaded, optimised network) and [`Engine`] (a
//! model planned for one batch and input size, with its arena and threads).

use crate::error::{Error, ErrorKind, Result};
use crate::exec::Executor;
use crate::ir::Graph;
use crate::models::{self, Family};
use crate::passes::{self, PassReport};
use crate::plan::{build_plan, build_qplan, Elem, GemmW, Kernel, Plan, PlanOptions, Region};
use crate::quant::QuantModel;
use crate::spin::SpinPool;
use crate::tail::{plan_tail, TAIL_BATCH};
use edgelpr_kernels::eltwise_f32::l2_normalize_rows_f32;
use edgelpr_kernels::gemm_f32::gemm_f32_panels;
use edgelpr_kernels::{Epilogue, Isa, Nhwc};
use edgelpr_weights::quant_format::{QuantTables, PREFIX as QUANT_PREFIX};
use edgelpr_weights::{KeyMap, WeightFile};
use std::collections::BTreeMap;
use std::path::Path;
use std::sync::Arc;

/// How to interpret a weight file.
#[derive(Clone, Debug, Default)]
pub struct LoadOptions {
    /// Force the family instead of reading `__metadata__["arch"]` / the key names.
    pub family: Option<Family>,
    /// Treat tensors the model does not use as an error (default: report them).
    pub strict: bool,
}

/// Parameter counts (BatchNorm running statistics excluded, as PyTorch counts them).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct ParamCounts {
    /// Everything.
    pub total: usize,
    /// All but the projection head.
    pub backbone: usize,
    /// The projection head (`fc.*` / `classifier.*`).
    pub head: usize,
}

/// A loaded network, optimised (BN folded, activations and residual adds fused) and
/// ready to be planned for any batch and input size.
#[derive(Clone, Debug)]
pub struct Model {
    family: Family,
    graph: Graph,
    source: String,
    metadata: BTreeMap<String, String>,
    params: ParamCounts,
    passes: PassReport,
    unused: Vec<String>,
    quant: Option<Arc<QuantModel>>,
}

impl Model {
    /// Loads a safetensors file written by `save_file(model.state_dict())`.
    pub fn load(path: impl AsRef<Path>) -> Result<Model> {
        Model::load_with(path, &LoadOptions::default())
    }

    /// [`Model::load`] with options.
    pub fn load_with(path: impl AsRef<Path>, opts: &LoadOptions) -> Result<Model> {
        let file = WeightFile::open(path.as_ref())?;
        Model::from_weights(&file, opts)
    }

    /// Builds a model from an opened weight file.
    ///
    /// Every float tensor of the file must be finite: a NaN or an infinity anywhere is
    /// an [`ErrorKind::InvalidFile`] error naming the tensor and the element, reported
    /// here rather than as NaN descriptors later.
    pub fn from_weights(file: &WeightFile, opts: &LoadOptions) -> Result<Model> {
        file.check_finite()?;
        let keys = KeyMap::new(file);
        let family = match (opts.family, file.metadata().get("arch")) {
            (Some(f), _) => f,
            (None, Some(arch)) => arch
                .parse()
                .map_err(|e: Error| Error::model(format!("{}: __metadata__ arch: {}", file.name(), e.message)))?,
            (None, None) => Family::detect(&keys).ok_or_else(|| {
                Error::model(format!(
                    "{}: cannot tell the architecture: no __metadata__ arch, and the keys match none of shufflenet_v2 (stage2.*), mobilenet_v3_large (features.*, classifier.*), resnet (layer1.*)",
                    file.name()
                ))
            })?,
        };
        let mut graph = models::build(family, &keys).map_err(|e| {
            if e.message.starts_with(file.name()) {
                e
            } else {
                Error::new(e.kind, format!("{}: {}", file.name(), e.message))
            }
        })?;
        let quantised = QuantTables::is_quantised(file);
        let unused: Vec<String> = keys
            .unused()
            .into_iter()
            .filter(|k| !(quantised && k.starts_with(QUANT_PREFIX)))
            .collect();
        if opts.strict && !unused.is_empty() {
            return Err(Error::new(
                ErrorKind::UnsupportedModel,
                format!(
                    "{}: {} unexpected tensors: {}",
                    file.name(),
                    unused.len(),
                    unused.join(", ")
                ),
            ));
        }
        let params = count_params(&keys, family, &unused);
        let passes = passes::optimize(&mut graph);
        let quant = if quantised {
            let t = QuantTables::read(file)?;
            Some(Arc::new(QuantModel::from_tables(&graph, &t, file.name())?))
        } else {
            None
        };
        Ok(Model {
            quant,
            family,
            graph,
            source: file.name().to_string(),
            metadata: file.metadata().clone(),
            params,
            passes,
            unused,
        })
    }

    /// Random weights of a standard architecture (`shufflenet_v2`, `mobilenet_v3_large`,
    /// `resnet18`, `resnet34`) with a `d`-dimensional head.
    pub fn synthetic(arch: &str, d: usize, seed: u64) -> Result<Model> {
        let a = models::synth::SynthArch::preset(arch)
            .ok_or_else(|| Error::model(format!("unknown architecture `{arch}` (expected shufflenet_v2, mobilenet_v3_large, resnet18 or resnet34)")))?;
        let file = models::synth::weight_file(&a, d, seed)?;
        Model::from_weights(&file, &LoadOptions::default())
    }

    /// This model with a quantisation attached (from [`crate::quant::calibrate`]): it can
    /// then be planned with [`Precision::Int8`].
    pub fn with_quant(mut self, q: QuantModel) -> Model {
        self.quant = Some(Arc::new(q));
        self
    }

    /// The int8 quantisation, when the model was calibrated (a quantised file, or
    /// [`Model::with_quant`]).
    pub fn quant(&self) -> Option<&QuantModel> {
        self.quant.as_deref()
    }

    /// The family.
    pub fn family(&self) -> Family {
        self.family
    }

    /// The optimised graph.
    pub fn graph(&self) -> &Graph {
        &self.graph
    }

    /// Where it was loaded from.
    pub fn source(&self) -> &str {
        &self.source
    }

    /// The file's `__metadata__`.
    pub fn metadata(&self) -> &BTreeMap<String, String> {
        &self.metadata
    }

    /// Parameter counts.
    pub fn params(&self) -> ParamCounts {
        self.params
    }

    /// What the optimisation passes did.
    pub fn pass_report(&self) -> PassReport {
        self.passes
    }

    /// Tensors in the file the network does not use (without wrapper prefix).
    pub fn unused_tensors(&self) -> &[String] {
        &self.unused
    }

    /// Descriptor dimension d.
    pub fn descriptor_dim(&self) -> usize {
        self.graph
            .outputs
            .first()
            .map(|&(_, t)| self.graph.channels(t))
            .unwrap_or(0)
    }

    /// The input size the trainer declared (`__metadata__["input_size"]`), else 256.
    pub fn input_size(&self) -> usize {
        self.metadata
            .get("input_size")
            .and_then(|s| s.trim().parse().ok())
            .filter(|&s| s > 0)
            .unwrap_or(256)
    }

    /// Weight memory in bytes when stored with `bytes_per_param` bytes per parameter.
    pub fn weight_bytes(&self, bytes_per_param: usize) -> usize {
        self.params.total * bytes_per_param
    }
}

/// Parameters of the tensors the builder used, without BN running statistics.
fn count_params(keys: &KeyMap, family: Family, unused: &[String]) -> ParamCounts {
    let mut c = ParamCounts::default();
    let prefix = keys.prefix();
    for t in keys.file().tensors() {
        let key = t.name.strip_prefix(prefix).unwrap_or(t.name);
        if key.starts_with(QUANT_PREFIX)
            || key.ends_with("running_mean")
            || key.ends_with("running_var")
            || key.ends_with("num_batches_tracked")
            || unused.iter().any(|u| u == key)
        {
            continue;
        }
        let n = t.numel();
        c.total += n;
        if key.starts_with(family.head_prefix()) {
            c.head += n;
        } else {
            c.backbone += n;
        }
    }
    c
}

/// Numeric precision of weights and activations.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Default)]
pub enum Precision {
    /// IEEE single precision everywhere.
    #[default]
    F32,
    /// Half-precision weights and activations.
    F16,
    /// Static int8 quantisation (needs a calibrated model).
    Int8,
}

impl Precision {
    /// `f32`, `f16` or `int8`.
    pub fn name(self) -> &'static str {
        match self {
            Precision::F32 => "f32",
            Precision::F16 => "f16",
            Precision::Int8 => "int8",
        }
    }
}

impl std::fmt::Display for Precision {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for Precision {
    type Err = Error;
    fn from_str(s: &str) -> Result<Precision> {
        match s.trim().to_ascii_lowercase().as_str() {
            "f32" | "fp32" => Ok(Precision::F32),
            "f16" | "fp16" => Ok(Precision::F16),
            "int8" | "i8" => Ok(Precision::Int8),
            other => Err(Error::input(format!(
                "unknown precision `{other}` (expected f32, f16 or int8)"
            ))),
        }
    }
}

/// How to plan and run a model.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct EngineOptions {
    /// Images per run.
    pub batch: usize,
    /// Input channels (3, or 1 for a BEV image; see [`PlanOptions::in_channels`]).
    pub in_channels: usize,
    /// Input height.
    pub height: usize,
    /// Input width.
    pub width: usize,
    /// Worker threads.
    pub threads: usize,
    /// Kernel path cap (`None`: the best this CPU has, capped by `EDGELPR_ISA`).
    pub isa: Option<Isa>,
    /// Keep intermediate module outputs readable ([`Engine::tap`]).
    pub keep_taps: bool,
    /// Numeric precision.
    pub precision: Precision,
}

impl EngineOptions {
    /// Batch 1, 3 channels, `size x size`, one thread, best ISA.
    pub fn new(size: usize) -> EngineOptions {
        EngineOptions {
            batch: 1,
            in_channels: 3,
            height: size,
            width: size,
            threads: 1,
            isa: None,
            keep_taps: false,
            precision: Precision::F32,
        }
    }
}

/// Descriptors of a batch.
#[derive(Clone, Debug, PartialEq)]
pub struct Descriptors {
    /// Images.
    pub n: usize,
    /// Dimension.
    pub d: usize,
    /// The head's raw output, `n x d`.
    pub raw: Vec<f32>,
    /// The same, L2-normalised.
    pub l2: Vec<f32>,
}

/// A model planned for one batch and input size: packed weights, arena, threads.
pub struct Engine {
    /// One executor per shard; a single one unless the batch is micro-batched.
    shards: Vec<Executor>,
    /// Runs the shards side by side (micro-batched engines on several threads; shard
    /// `i` is task `i`): a spin pool, as inside an executor, which allocates nothing per
    /// run.
    pool: Option<SpinPool>,
    /// Images per [`Engine::run`].
    batch: usize,
    /// Descriptor dimension.
    dim: usize,
    /// Raw and L2-normalised descriptors of the last run, gathered from the shards
    /// (micro-batched engines only; a single executor is read directly).
    raw: Vec<f32>,
    l2: Vec<f32>,
    /// The plan step where a micro-batched engine's batched head starts (see
    /// [`batched_head`]): the shards stop before it, and the head runs once over the
    /// whole batch's pooled features.
    head: Option<usize>,
    /// The pooled features the head reads, `batch x` the head's input channels
    /// (micro-batched engines with a batched head only; empty otherwise).
    pooled: Vec<f32>,
    /// The batched tail (see [`crate::tail`]): where it starts, and one executor per
    /// shard (micro-batched f32 and f16 engines whose shards each get a group of
    /// images; `None` otherwise).
    tail: Option<TailRun>,
}

/// A micro-batched engine's batched tail: each shard runs its images up to step `from`
/// one at a time, hands each image's `src` tensor to its tail executor, and runs the
/// tail's first `steps` steps once over every group of `images`. A shard's last
/// images short of a group run image by image, all steps.
#[derive(Clone, Copy)]
struct TailAt {
    /// The one-image plan's step where the tail starts.
    from: usize,
    /// The tensor the tail starts from, in the one-image plan.
    src: Region,
    /// Tail steps to run: up to the batched head when the engine has one, else all.
    steps: usize,
    /// Images per group.
    images: usize,
    /// The tail plan's pooled features (the batched head's input), when the engine
    /// has a batched head.
    pooled: Option<Region>,
}

/// A batched tail and one executor for it per shard.
struct TailRun {
    /// Where it joins the one-image plan and what it runs.
    at: TailAt,
    /// One tail executor per shard.
    execs: Vec<Executor>,
}

/// Where a micro-batched plan's descriptor head starts, when its last two steps are
/// the head as the backbones end: an f32 linear layer on one pooled pixel an image (writing
/// `descriptor`) and its L2 norm (`descriptor_l2`). The engine runs that head once over
/// the batch, a GEMM of `batch` rows that reads the weights once, instead of a
/// one-row GEMM per image that streams them from memory every time (MobileNetV3's
/// 960 x 1000 head: 0.49 ms an image at batch 32, 1 thread). The GEMM computes each
/// row with the same kernel and reduction order whatever the row count, so results
/// stay the batch-1 plan's, bit for bit. `None` for any other tail (f16 heads among
/// them), which then runs per image as before.
fn batched_head(plan: &Plan) -> Option<usize> {
    let n = plan.steps.len();
    let (lin, norm) = (plan.steps.get(n.checked_sub(2)?)?, plan.steps.get(n - 1)?);
    let linear = matches!(
        &*lin.kernel,
        Kernel::Pointwise {
            w: GemmW::F32(_),
            ..
        }
    ) && lin.inputs.len() == 1
        && lin.inputs[0].elem == Elem::F32
        && (lin.inputs[0].view.h, lin.inputs[0].view.w) == (1, 1)
        && lin.output.elem == Elem::F32
        && plan.output("descriptor") == Some(lin.output);
    let l2 = matches!(*norm.kernel, Kernel::L2Norm)
        && norm.inputs == [lin.output]
        && plan.output("descriptor_l2") == Some(norm.output);
    (linear && l2).then_some(n - 2)
}

/// The descriptor rows a batched head writes, shared by the tasks that split its
/// columns.
#[derive(Clone, Copy)]
struct RowsPtr(*mut f32);
// SAFETY: the head's tasks write disjoint column blocks of the rows (`run_head`).
unsafe impl Send for RowsPtr {}
// SAFETY: as above.
unsafe impl Sync for RowsPtr {}

impl RowsPtr {
    /// The pointer (a method, so closures capture the `Sync` wrapper, not the field).
    fn get(self) -> *mut f32 {
        self.0
    }
}

/// Runs the batched head (plan step `s`, see [`batched_head`]) over `rows` pooled
/// feature rows of `k` values: the linear layer into `raw`, its L2 norm into `l2`
/// (`rows x d` each), its column panels split over `pool`'s threads when given. The
/// steps' wall times are added to `times[s]` and `times[s + 1]`.
fn run_head(
    plan: &Plan,
    s: usize,
    pooled: &[f32],
    (rows, k): (usize, usize),
    (raw, l2): (&mut [f32], &mut [f32]),
    pool: Option<&SpinPool>,
    times: Option<&mut Vec<f64>>,
) -> Result<()> {
    let Some(Kernel::Pointwise {
        w: GemmW::F32(w),
        bias,
        act,
    }) = plan.steps.get(s).map(|st| &*st.kernel)
    else {
        return Err(Error::input(
            "batched head: the plan's head step is not a linear layer",
        ));
    };
    let (isa, d) = (plan.options.isa, w.n);
    if pooled.len() != rows * k || raw.len() != rows * d || l2.len() != rows * d || w.k != k {
        return Err(Error::input(
            "batched head: buffer sizes do not match the plan",
        ));
    }
    let ep = Epilogue {
        bias: bias.as_deref(),
        act: *act,
        residual: None,
    };
    let t0 = std::time::Instant::now();
    let (c, c_len, panels) = (RowsPtr(raw.as_mut_ptr()), raw.len(), w.panels());
    let n = pool.map_or(1, SpinPool::threads).min(panels).max(1);
    let per = panels.div_ceil(n);
    let task = |i: usize, _thread: usize| {
        let p = (i * per).min(panels)..((i + 1) * per).min(panels);
        // SAFETY: `c` holds `rows x d` values (checked above) and outlives the tasks;
        // task `i` alone writes the columns of its panels.
        unsafe { gemm_f32_panels(isa, rows, pooled, k, w, &ep, c.get(), c_len, d, p) };
    };
    match pool {
        Some(pool) if n > 1 => pool.run_on(n, &task),
        _ => task(0, 0),
    }
    let t1 = std::time::Instant::now();
    l2.copy_from_slice(raw);
    l2_normalize_rows_f32(isa, l2, rows, d, d);
    if let Some(t) = times {
        if let Some(x) = t.get_mut(s) {
            *x += (t1 - t0).as_secs_f64();
        }
        if let Some(x) = t.get_mut(s + 1) {
            *x += t1.elapsed().as_secs_f64();
        }
    }
    Ok(())
}

/// Runs `run`, handing it `scratch` (cleared) to record its step times in when
/// profiling (`times` given), and adds those into `times` from entry `at` on (`times`
/// grows as needed).
fn timed(
    times: Option<&mut Vec<f64>>,
    scratch: &mut Vec<f64>,
    at: usize,
    run: impl FnOnce(Option<&mut Vec<f64>>) -> Result<()>,
) -> Result<()> {
    let Some(dst) = times else {
        return run(None);
    };
    scratch.clear();
    run(Some(&mut *scratch))?;
    if dst.len() < at + scratch.len() {
        dst.resize(at + scratch.len(), 0.0);
    }
    dst[at..]
        .iter_mut()
        .zip(scratch.iter())
        .for_each(|(a, b)| *a += b);
    Ok(())
}

/// Pointers the tasks of one micro-batched run share: the shard executors and the
/// engine's raw and L2-normalised descriptor rows. Task `i` alone uses shard `i` and
/// its images' rows (see `Engine::run_timed`).
#[derive(Clone, Copy)]
struct ShardPtrs(*mut Executor, *mut f32, *mut f32, *mut f32, *mut Executor);
// SAFETY: only dereferenced by the tasks of one run, each on its own shard and rows.
unsafe impl Send for ShardPtrs {}
// SAFETY: as above.
unsafe impl Sync for ShardPtrs {}

impl ShardPtrs {
    /// Shard `i`, rows `imgs` (`d` values each) of the raw and L2 descriptors, rows
    /// `imgs` (`k` values each) of the pooled features, and shard `i`'s tail executor
    /// (none when the tail pointer is null).
    ///
    /// # Safety
    /// Shard `i` exists (and tail executor `i`, when the pointer is not null), `imgs`
    /// lies inside the batch the descriptor and pooled vectors hold (the pooled one `k`
    /// values an image, `k` = 0 when it is empty), all of them outlive the borrows, and
    /// nothing else uses shard `i`, its tail executor or those rows while the borrows
    /// live.
    unsafe fn take<'a>(
        self,
        i: usize,
        imgs: std::ops::Range<usize>,
        (d, k): (usize, usize),
    ) -> (
        &'a mut Executor,
        &'a mut [f32],
        &'a mut [f32],
        &'a mut [f32],
        Option<&'a mut Executor>,
    ) {
        let (at, len) = (imgs.start * d, imgs.len() * d);
        // SAFETY: guaranteed by the caller.
        unsafe {
            (
                &mut *self.0.add(i),
                std::slice::from_raw_parts_mut(self.1.add(at), len),
                std::slice::from_raw_parts_mut(self.2.add(at), len),
                std::slice::from_raw_parts_mut(self.3.add(imgs.start * k), imgs.len() * k),
                (!self.4.is_null()).then(|| &mut *self.4.add(i)),
            )
        }
    }
}

/// Whether a batched run goes image by image: networks built of depthwise-separable
/// blocks (ShuffleNetV2, MobileNetV3) are bound by activation traffic, and one image's
/// activations stay in a core's L2 where a batch of them streams from memory at
/// every layer; measured at 256 x 256, 1 thread: 3.8 ms per image at batch 1 against
/// 4.6 (ShuffleNetV2) and 6.3 against 8.7 (MobileNetV3) inside a batch of 32. Dense
/// networks (ResNet) gain from batching (fuller GEMM tiles, Winograd on the late
/// layers) and keep one plan for the whole batch.
fn micro_batched(g: &Graph, opts: &EngineOptions) -> bool {
    opts.batch > 1
        && !opts.keep_taps
        && g.nodes.iter().any(|n| {
            matches!(&n.op, crate::ir::Op::Conv(c) if c.groups == c.ic && c.ic > 1 && c.groups == c.oc)
        })
}

impl Engine {
    /// Plans `model` for `opts`. The ISA is chosen here, once.
    ///
    /// A batch of a depthwise-separable network is run one image at a time, by
    /// `min(threads, batch)` single-threaded executors side by side, each over its share
    /// of the batch (see [`Engine::shards`]); results are the batch-1 plan's, bit for
    /// bit.
    pub fn new(model: &Model, opts: EngineOptions) -> Result<Engine> {
        let best = Isa::selected().map_err(Error::input)?;
        let isa = opts.isa.map_or(best, |cap| cap.min(best));
        let graph = match (opts.precision, model.quant()) {
            (Precision::Int8, Some(q)) => &q.graph,
            _ => model.graph(),
        };
        let micro = micro_batched(graph, &opts);
        let popts = PlanOptions {
            batch: if micro { 1 } else { opts.batch },
            in_channels: opts.in_channels,
            height: opts.height,
            width: opts.width,
            isa,
            keep_taps: opts.keep_taps,
            keep_all: false,
            precision: opts.precision,
            winograd: true,
        };
        let plan = if opts.precision == Precision::Int8 {
            let q = model.quant().ok_or_else(|| {
                Error::input(format!(
                    "{}: precision int8 needs a quantised model: run `edgelpr calibrate --model {} --images DIR` and use the .int8.safetensors file it writes",
                    model.source(),
                    model.source()
                ))
            })?;
            if opts.keep_taps {
                return Err(Error::input("taps are not available in int8 plans"));
            }
            build_qplan(q, popts)?
        } else {
            build_plan(graph, popts)?
        };
        let dim = plan.output("descriptor").map_or(0, |r| r.view.c);
        let plan = Arc::new(plan);
        let threads = opts.threads.max(1);
        let (shards, pool) = if micro {
            let n = threads.min(opts.batch);
            let shards = (0..n)
                .map(|_| Executor::new(Arc::clone(&plan), 1))
                .collect::<Result<Vec<_>>>()?;
            let pool = if n > 1 {
                Some(
                    SpinPool::new(n)
                        .map_err(|e| Error::input(format!("cannot start {n} threads: {e}")))?,
                )
            } else {
                None
            };
            (shards, pool)
        } else {
            (vec![Executor::new(plan, threads)?], None)
        };
        let out = if micro { opts.batch * dim } else { 0 };
        let head = if micro {
            batched_head(shards[0].plan())
        } else {
            None
        };
        let head_k = head.map_or(0, |s| shards[0].plan().steps[s].inputs[0].view.c);
        // Groups of at most the largest shard's share (a shard with fewer images runs
        // them one at a time); int8 plans are lowered from the quantised model, not
        // cut from its graph, and keep every step per image.
        let share = opts.batch.div_ceil(shards.len());
        let tail = if micro && opts.precision != Precision::Int8 && share >= 2 {
            plan_tail(graph, shards[0].plan(), share.min(TAIL_BATCH))
        } else {
            None
        };
        // The tail runs up to its own batched head where the engine has one (the
        // same step), else to its end.
        let tail = tail.and_then(|t| match (head, batched_head(&t.plan)) {
            (Some(s), Some(ts)) if t.from + ts == s => Some((t, ts)),
            (None, None) => {
                let n = t.plan.steps.len();
                Some((t, n))
            }
            _ => None,
        });
        let tail = match tail {
            Some((t, steps)) => Some(TailRun {
                at: TailAt {
                    from: t.from,
                    src: t.src,
                    steps,
                    images: t.images(),
                    pooled: head.map(|_| t.plan.steps[steps].inputs[0]),
                },
                execs: (0..shards.len())
                    .map(|_| t.executor())
                    .collect::<Result<Vec<_>>>()?,
            }),
            None => None,
        };
        Ok(Engine {
            shards,
            pool,
            batch: opts.batch,
            dim,
            raw: vec![0.0; out],
            l2: vec![0.0; out],
            head,
            pooled: vec![0.0; opts.batch * head_k],
            tail,
        })
    }

    /// The plan of one executor run: the whole batch's, or one image's when the batch
    /// is micro-batched (steps, arena size, ISA).
    pub fn plan(&self) -> &Plan {
        self.shards[0].plan()
    }

    /// Images per run.
    pub fn batch(&self) -> usize {
        self.batch
    }

    /// Executors the batch is spread over (1 unless micro-batched; each owns an arena).
    pub fn shards(&self) -> usize {
        self.shards.len()
    }

    /// The plan step from which a micro-batched engine runs its steps once over the
    /// whole batch instead of per image (the descriptor head: its linear layer and L2
    /// norm), if it does.
    pub fn batched_from(&self) -> Option<usize> {
        self.head
    }

    /// Multiply-accumulates per run (the whole batch).
    pub fn macs(&self) -> u64 {
        let p = self.plan();
        p.macs() * (self.batch / p.options.batch.max(1)) as u64
    }

    /// The plan step from which a micro-batched engine runs the rest of the network
    /// once over each group of its images, on a plan for the group (MobileNetV3's last
    /// stage, whose weights outweigh its activations), and the group size, if it does.
    /// Results are the same, bit for bit, as image by image.
    pub fn batched_tail(&self) -> Option<(usize, usize)> {
        self.tail.as_ref().map(|t| (t.at.from, t.at.images))
    }

    /// All executors: the shards, then their batched tails.
    fn executors(&self) -> impl Iterator<Item = &Executor> {
        self.shards
            .iter()
            .chain(self.tail.iter().flat_map(|t| &t.execs))
    }

    /// Activation memory of all executors (batched tails included), bytes.
    pub fn arena_bytes(&self) -> usize {
        self.executors().map(|e| e.plan().arena_bytes()).sum()
    }

    /// Kernel scratch of all executors' threads, bytes (allocated with the engine,
    /// besides the arenas; see [`Executor::workspace_bytes`]).
    pub fn workspace_bytes(&self) -> usize {
        self.executors().map(Executor::workspace_bytes).sum()
    }

    /// Runs on an NCHW input (`batch x in_channels x height x width`).
    pub fn run(&mut self, input_nchw: &[f32]) -> Result<()> {
        self.run_timed(input_nchw, None)
    }

    fn run_timed(&mut self, input_nchw: &[f32], times: Option<&mut Vec<f64>>) -> Result<()> {
        if self.raw.is_empty() {
            return match times {
                Some(t) => self.shards[0].run_profiled(input_nchw, t),
                None => self.shards[0].run(input_nchw),
            };
        }
        let o = self.plan().options;
        let img = o.in_channels * o.height * o.width;
        if input_nchw.len() != self.batch * img {
            return Err(Error::input(format!(
                "input has {} values; the engine expects {} x {} x {} x {} = {}",
                input_nchw.len(),
                self.batch,
                o.in_channels,
                o.height,
                o.width,
                self.batch * img
            )));
        }
        let (d, per) = (self.dim, self.batch.div_ceil(self.shards.len()));
        // The head's input channels (0 without a batched head).
        let (head, k) = (self.head, self.pooled.len() / self.batch.max(1));
        let tail = self.tail.as_ref().map(|t| t.at);
        // One shard's share: its images in order, and after each its descriptors, or
        // its pooled features when the head runs batched. With a batched tail, whole
        // groups of images run up to the tail one at a time, then the tail once over
        // the group; the images short of a group run alone.
        let shard = |ex: &mut Executor,
                     mut tex: Option<&mut Executor>,
                     x: &[f32],
                     raw: &mut [f32],
                     l2: &mut [f32],
                     pooled: &mut [f32],
                     mut times: Option<&mut Vec<f64>>|
         -> Result<()> {
            let mut step_times = Vec::new();
            let n = x.len() / img.max(1);
            let mut grouped = 0;
            if let (Some(at), Some(tex)) = (tail, tex.as_deref_mut()) {
                grouped = n / at.images * at.images;
                for g0 in (0..grouped).step_by(at.images) {
                    for slot in 0..at.images {
                        let xi = &x[(g0 + slot) * img..(g0 + slot + 1) * img];
                        timed(times.as_deref_mut(), &mut step_times, 0, |st| {
                            ex.run_prefix(xi, at.from, st)
                        })?;
                        tex.load_image_from(ex, at.src, slot)?;
                    }
                    timed(times.as_deref_mut(), &mut step_times, at.from, |st| {
                        tex.run_steps(at.steps, st);
                        Ok(())
                    })?;
                    let rows = g0..g0 + at.images;
                    match at.pooled {
                        Some(r) => tex.gather_into(r, &mut pooled[rows.start * k..rows.end * k]),
                        None => {
                            tex.read_into("descriptor", &mut raw[rows.start * d..rows.end * d])?;
                            tex.read_into("descriptor_l2", &mut l2[rows.start * d..rows.end * d])?;
                        }
                    }
                }
            }
            let steps = head.unwrap_or(usize::MAX);
            for i in grouped..n {
                let xi = &x[i * img..(i + 1) * img];
                timed(times.as_deref_mut(), &mut step_times, 0, |st| {
                    ex.run_prefix(xi, steps, st)
                })?;
                match head {
                    Some(s) => {
                        let r = ex.plan().steps[s].inputs[0];
                        ex.gather_into(r, &mut pooled[i * k..(i + 1) * k]);
                    }
                    None => {
                        ex.read_into("descriptor", &mut raw[i * d..(i + 1) * d])?;
                        ex.read_into("descriptor_l2", &mut l2[i * d..(i + 1) * d])?;
                    }
                }
            }
            Ok(())
        };
        let mut times = times;
        if let Some(t) = times.as_deref_mut() {
            t.clear();
        }
        let Some(pool) = &self.pool else {
            // One shard (one thread): every image in turn, on the caller's thread.
            shard(
                &mut self.shards[0],
                self.tail.as_mut().and_then(|t| t.execs.first_mut()),
                input_nchw,
                &mut self.raw,
                &mut self.l2,
                &mut self.pooled,
                times.as_deref_mut(),
            )?;
            return match head {
                Some(s) => run_head(
                    self.shards[0].plan(),
                    s,
                    &self.pooled,
                    (self.batch, k),
                    (&mut self.raw, &mut self.l2),
                    None,
                    times,
                ),
                None => Ok(()),
            };
        };
        // The first shard records the step times, if asked; the first error wins.
        let times = std::sync::Mutex::new(times);
        let failed: std::sync::Mutex<Option<Error>> = std::sync::Mutex::new(None);
        let n = self.shards.len();
        let ptrs = ShardPtrs(
            self.shards.as_mut_ptr(),
            self.raw.as_mut_ptr(),
            self.l2.as_mut_ptr(),
            self.pooled.as_mut_ptr(),
            self.tail
                .as_mut()
                .map_or(std::ptr::null_mut(), |t| t.execs.as_mut_ptr()),
        );
        let work = |i: usize, _thread: usize| {
            let imgs = (i * per).min(self.batch)..((i + 1) * per).min(self.batch);
            // SAFETY: the pool runs each task index `i < n` once, and the shards' image
            // ranges are disjoint and inside the batch, so shard `i` and these rows are
            // this task's alone while it runs.
            let (ex, raw, l2, pooled, tex) = unsafe { ptrs.take(i, imgs.clone(), (d, k)) };
            let x = &input_nchw[imgs.start * img..imgs.end * img];
            let r = if i == 0 {
                match times.lock() {
                    Ok(mut t) => shard(ex, tex, x, raw, l2, pooled, t.as_deref_mut()),
                    Err(_) => Err(Error::input("profiling lock poisoned")),
                }
            } else {
                shard(ex, tex, x, raw, l2, pooled, None)
            };
            if let (Err(e), Ok(mut f)) = (r, failed.lock()) {
                f.get_or_insert(e);
            }
        };
        pool.session(|| {
            pool.run_on(n, &work);
            let (Some(s), Ok(None)) = (head, failed.lock().as_deref()) else {
                return;
            };
            let r = match times.lock() {
                Ok(mut t) => run_head(
                    self.shards[0].plan(),
                    s,
                    &self.pooled,
                    (self.batch, k),
                    (&mut self.raw, &mut self.l2),
                    Some(pool),
                    t.as_deref_mut(),
                ),
                Err(_) => Err(Error::input("profiling lock poisoned")),
            };
            if let (Err(e), Ok(mut f)) = (r, failed.lock()) {
                f.get_or_insert(e);
            }
        });
        match failed.into_inner() {
            Ok(None) => Ok(()),
            Ok(Some(e)) => Err(e),
            Err(_) => Err(Error::input("shard error lock poisoned")),
        }
    }

    /// Runs once, returning each plan step's wall time in seconds (see
    /// [`Executor::run_profiled`]); for a micro-batched engine, the first shard's times
    /// summed over its images (the shards run side by side).
    pub fn run_profiled(&mut self, input_nchw: &[f32]) -> Result<Vec<f64>> {
        let mut t = Vec::new();
        self.run_timed(input_nchw, Some(&mut t))?;
        Ok(t)
    }

    /// Runs and returns the descriptors.
    pub fn embed(&mut self, input_nchw: &[f32]) -> Result<Descriptors> {
        let mut raw = vec![0.0; self.batch * self.dim];
        let mut l2 = vec![0.0; self.batch * self.dim];
        self.embed_into(input_nchw, &mut raw, &mut l2)?;
        Ok(Descriptors {
            n: self.batch,
            d: self.dim,
            raw,
            l2,
        })
    }

    /// Runs and writes the raw and L2-normalised descriptors into caller buffers
    /// (`batch * d` each): no allocation.
    pub fn embed_into(
        &mut self,
        input_nchw: &[f32],
        raw: &mut [f32],
        l2: &mut [f32],
    ) -> Result<()> {
        self.run(input_nchw)?;
        if self.raw.is_empty() {
            self.shards[0].read_into("descriptor", raw)?;
            return self.shards[0].read_into("descriptor_l2", l2);
        }
        for (name, dst, src) in [
            ("descriptor", raw, &self.raw),
            ("descriptor_l2", l2, &self.l2),
        ] {
            if dst.len() != src.len() {
                return Err(Error::input(format!(
                    "output buffer for `{name}` has {} values, needs {}",
                    dst.len(),
                    src.len()
                )));
            }
            dst.copy_from_slice(src);
        }
        Ok(())
    }

    /// A tap (module output) of the last run, as dense NHWC, when planned with
    /// `keep_taps`.
    pub fn tap(&self, name: &str) -> Option<(Nhwc, Vec<f32>)> {
        self.shards[0].read(name)
    }
}
