//! The public entry points: [`Model`] (a loaded, optimised network) and [`Engine`] (a
//! model planned for one batch and input size, with its arena and threads).

use crate::error::{Error, ErrorKind, Result};
use crate::exec::Executor;
use crate::ir::Graph;
use crate::models::{self, Family};
use crate::passes::{self, PassReport};
use crate::plan::{build_plan, build_qplan, Plan, PlanOptions};
use crate::quant::QuantModel;
use edgelpr_kernels::{Isa, Nhwc};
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
    exec: Executor,
}

impl Engine {
    /// Plans `model` for `opts`. The ISA is chosen here, once.
    pub fn new(model: &Model, opts: EngineOptions) -> Result<Engine> {
        let best = Isa::selected().map_err(Error::input)?;
        let isa = opts.isa.map_or(best, |cap| cap.min(best));
        let popts = PlanOptions {
            batch: opts.batch,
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
            build_plan(model.graph(), popts)?
        };
        Ok(Engine {
            exec: Executor::new(Arc::new(plan), opts.threads)?,
        })
    }

    /// The plan (steps, arena size, ISA).
    pub fn plan(&self) -> &Plan {
        self.exec.plan()
    }

    /// Runs on an NCHW input (`batch x in_channels x height x width`).
    pub fn run(&mut self, input_nchw: &[f32]) -> Result<()> {
        self.exec.run(input_nchw)
    }

    /// Runs once, returning each plan step's wall time in seconds (see
    /// [`Executor::run_profiled`]).
    pub fn run_profiled(&mut self, input_nchw: &[f32]) -> Result<Vec<f64>> {
        let mut t = Vec::new();
        self.exec.run_profiled(input_nchw, &mut t)?;
        Ok(t)
    }

    /// Runs and returns the descriptors.
    pub fn embed(&mut self, input_nchw: &[f32]) -> Result<Descriptors> {
        self.run(input_nchw)?;
        let o = self.plan().options;
        let d = self
            .plan()
            .output("descriptor")
            .map(|r| r.view.c)
            .unwrap_or(0);
        let mut raw = vec![0.0; o.batch * d];
        let mut l2 = vec![0.0; o.batch * d];
        self.exec.read_into("descriptor", &mut raw)?;
        self.exec.read_into("descriptor_l2", &mut l2)?;
        Ok(Descriptors {
            n: o.batch,
            d,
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
        self.exec.read_into("descriptor", raw)?;
        self.exec.read_into("descriptor_l2", l2)
    }

    /// A tap (module output) of the last run, as dense NHWC, when planned with
    /// `keep_taps`.
    pub fn tap(&self, name: &str) -> Option<(Nhwc, Vec<f32>)> {
        self.exec.read(name)
    }
}
