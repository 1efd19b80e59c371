//! Timing a model: warm-up, then repeated runs until a time budget is spent; the
//! median is reported (robust to the noise of shared machines).

use crate::error::Result;
use crate::model::{Engine, EngineOptions, Model};
use std::time::Instant;

/// What to measure.
#[derive(Clone, Copy, Debug)]
pub struct BenchConfig {
    /// Images per run.
    pub batch: usize,
    /// Square input size.
    pub size: usize,
    /// Worker threads.
    pub threads: usize,
    /// Time budget for the timed runs, seconds.
    pub seconds: f64,
    /// Minimum timed runs, whatever the budget.
    pub min_runs: usize,
    /// Numeric precision.
    pub precision: crate::Precision,
}

/// One measurement.
#[derive(Clone, Copy, Debug)]
pub struct Measurement {
    /// Median wall time of one run (one batch), milliseconds.
    pub latency_ms: f64,
    /// Images per second at that median.
    pub throughput: f64,
    /// Timed runs made.
    pub runs: usize,
    /// Multiply-accumulates per second, in billions.
    pub gmacs: f64,
    /// The plan's activation arena.
    pub arena_bytes: usize,
    /// The executors' per-thread kernel scratch ([`Engine::workspace_bytes`]).
    pub workspace_bytes: usize,
}

/// Deterministic BEV-like input: sparse points of random intensity, replicated to 3
/// channels (what `../shared/bench/peers.py` feeds the peers).
pub fn bev_like_input(batch: usize, size: usize, seed: u64) -> Vec<f32> {
    let mut s = seed | 1;
    let mut next = || {
        s ^= s << 13;
        s ^= s >> 7;
        s ^= s << 17;
        (s >> 40) as f32 / (1u64 << 24) as f32
    };
    let plane = size * size;
    let mut v = vec![0.0f32; batch * 3 * plane];
    for b in 0..batch {
        for p in 0..plane {
            let x = if next() < 0.05 { next() } else { 0.0 };
            for c in 0..3 {
                v[(b * 3 + c) * plane + p] = x;
            }
        }
    }
    v
}

/// Measures `model` under `cfg`.
pub fn measure(model: &Model, cfg: &BenchConfig) -> Result<Measurement> {
    let opts = EngineOptions {
        precision: cfg.precision,
        batch: cfg.batch,
        threads: cfg.threads,
        ..EngineOptions::new(cfg.size)
    };
    let mut engine = Engine::new(model, opts)?;
    let input = bev_like_input(cfg.batch, cfg.size, 42);
    engine.run(&input)?;
    let mut times = Vec::new();
    let start = Instant::now();
    while times.len() < cfg.min_runs.max(1)
        || (start.elapsed().as_secs_f64() < cfg.seconds && times.len() < 1000)
    {
        let t = Instant::now();
        engine.run(&input)?;
        times.push(t.elapsed().as_secs_f64());
    }
    times.sort_by(f64::total_cmp);
    let median = times[times.len() / 2];
    let macs = engine.macs() as f64;
    Ok(Measurement {
        latency_ms: median * 1e3,
        throughput: cfg.batch as f64 / median,
        runs: times.len(),
        gmacs: macs / median / 1e9,
        arena_bytes: engine.arena_bytes(),
        workspace_bytes: engine.workspace_bytes(),
    })
}

/// Time spent per kernel kind and in the slowest steps, from profiled runs.
#[derive(Clone, Debug, Default)]
pub struct Profile {
    /// `(kernel, seconds per run, MACs per run)`, slowest first.
    pub by_kernel: Vec<(String, f64, u64)>,
    /// `(step name, kernel, seconds per run, MACs per run)`, slowest first.
    pub steps: Vec<(String, String, f64, u64)>,
    /// Total seconds per run.
    pub total: f64,
}

/// Profiles `model` under `cfg`: per-step wall times, median over `runs` runs.
pub fn profile(model: &Model, cfg: &BenchConfig, runs: usize) -> Result<Profile> {
    let opts = EngineOptions {
        precision: cfg.precision,
        batch: cfg.batch,
        threads: cfg.threads,
        ..EngineOptions::new(cfg.size)
    };
    let mut engine = Engine::new(model, opts)?;
    let input = bev_like_input(cfg.batch, cfg.size, 42);
    engine.run(&input)?;
    let mut all: Vec<Vec<f64>> = Vec::new();
    for _ in 0..runs.max(1) {
        all.push(engine.run_profiled(&input)?);
    }
    let plan = engine.plan();
    // A micro-batched engine's profile is its first shard's: the plan's steps over
    // that shard's images, except the batched head's, which run once over the batch.
    let shard_images =
        (cfg.batch.div_ceil(engine.shards()) / plan.options.batch.max(1)).max(1) as u64;
    let head = engine.batched_from().unwrap_or(usize::MAX);
    // The input is replicated, so where the plan has a 1-channel form of the first
    // conv (`Plan::mono`) that step ran in its place: report its kernel and MACs.
    let plane = cfg.size * cfg.size;
    let mono = plan
        .mono
        .as_ref()
        .filter(|_| crate::exec::replicated(&input, cfg.batch, opts.in_channels, plane));
    let mut p = Profile::default();
    let mut kinds: Vec<(String, f64, u64)> = Vec::new();
    for (i, step) in plan.steps.iter().enumerate() {
        let step = match mono {
            Some(m) if m.index == i => &m.step,
            _ => step,
        };
        let images = if i >= head {
            cfg.batch as u64
        } else {
            shard_images
        };
        let mut ts: Vec<f64> = all.iter().map(|t| t[i]).collect();
        ts.sort_by(f64::total_cmp);
        let t = ts[ts.len() / 2];
        p.total += t;
        let k = step.kernel.name().to_string();
        match kinds.iter_mut().find(|e| e.0 == k) {
            Some(e) => {
                e.1 += t;
                e.2 += step.macs * images;
            }
            None => kinds.push((k.clone(), t, step.macs * images)),
        }
        p.steps.push((step.name.clone(), k, t, step.macs * images));
    }
    kinds.sort_by(|a, b| b.1.total_cmp(&a.1));
    p.steps.sort_by(|a, b| b.2.total_cmp(&a.2));
    p.by_kernel = kinds;
    Ok(p)
}
