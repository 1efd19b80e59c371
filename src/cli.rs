//! Command-line front end: argument parsing (clap) and printing; all work is done by
//! the library.

use clap::{Args, Parser, Subcommand};
use edgelpr::bench::{self, BenchConfig};
use edgelpr::bev::{BevConfig, BevMode};
use edgelpr::dataset::{Dataset, DatasetSpec};
use edgelpr::embedder::ModelEmbedder;
use edgelpr::eval::{
    evaluate, write_pr_curve_csv, write_pr_curve_svg, EvalOptions, Protocol, ProtocolResult,
};
use edgelpr::image::InputNorm;
use edgelpr::pointcloud::PointFormat;
use edgelpr::retrieval::Storage;
use edgelpr::{Engine, EngineOptions, Error, ErrorKind, Isa, Model, Precision, Result};
use edgelpr_weights::{write_safetensors, OwnedTensor, WeightFile};
use std::collections::BTreeMap;
use std::path::PathBuf;

/// EdgeLPR: LiDAR place-recognition CNNs (ShuffleNetV2, MobileNetV3-Large, ResNet) on the CPU.
///
/// Models are safetensors files as PyTorch writes them (`save_file(model.state_dict())`,
/// torchvision key names). The kernel path is chosen at start-up from what the CPU
/// supports; set EDGELPR_ISA=scalar|avx2|avx512|amx to cap it (avx512 keeps the int8 and
/// f16 matrix products off AMX tiles; unset or amx allows them).
#[derive(Parser)]
#[command(name = "edgelpr", version, about, long_about)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Show a model's family, input size, descriptor size, parameter counts and weight memory.
    Inspect(InspectArgs),
    /// Compute descriptors for the `input` tensor of a safetensors file.
    Embed(EmbedArgs),
    /// Measure latency and throughput (built-in random weights when no model is given).
    Bench(BenchArgs),
    /// Project a LiDAR scan to a bird's-eye-view image (PNG).
    Bev(BevArgs),
    /// Place-recognition accuracy on a dataset: Recall@1/5/10/20, MRR, max F1, PR-AUC.
    Eval(EvalArgs),
    /// Calibrate a model for int8 (static post-training quantisation) and write the
    /// quantised model file.
    Calibrate(CalibrateArgs),
    /// Per-layer int8 sensitivity: each convolution quantised alone (all others in f32):
    /// the SQNR of its output and the descriptor cosine to f32; and the whole int8
    /// model's cosine with only that layer in float. Sorted by the latter, most helpful
    /// first (what --auto-keep K keeps).
    QuantReport(QuantReportArgs),
}

/// On-the-fly int8 calibration for `embed`, `bench` and `eval`.
#[derive(Args)]
struct CalibFlags {
    /// With --precision int8: calibrate on these images first (a directory of PNGs or
    /// a safetensors file with an `input` tensor, as for `calibrate`) instead of
    /// needing a quantised model file; replaces a quantised file's own tables.
    #[arg(long)]
    calib: Option<PathBuf>,
    /// Calibration images to use (with --calib).
    #[arg(long, default_value_t = 64, requires = "calib")]
    calib_samples: usize,
    /// Activation range method (with --calib): mse, minmax, percentile[:P], kl.
    #[arg(long, default_value = "mse", requires = "calib")]
    calib_method: String,
    /// Keep K layers in float: the K whose move to float helps the descriptor most
    /// (`quant-report`'s first K rows on up to 16 of the calibration images); with
    /// --calib, or a built-in bench model.
    #[arg(long, default_value_t = 0)]
    auto_keep: usize,
}

#[derive(Args)]
struct QuantReportArgs {
    /// Weight file (.safetensors); a quantised file is recalibrated.
    #[arg(long)]
    model: PathBuf,
    /// Calibration images: a directory of PNGs or a safetensors file with an `input`
    /// tensor [N, C, H, W].
    #[arg(long)]
    images: PathBuf,
    /// Calibration images to use.
    #[arg(long, default_value_t = 64)]
    samples: usize,
    /// Activation range method: mse, minmax, percentile[:P], kl.
    #[arg(long, default_value = "mse")]
    method: String,
    /// Images the layers are measured on (default: the calibration images).
    #[arg(long)]
    eval_images: Option<PathBuf>,
    /// Evaluation images to use (evenly spaced); each costs one run per layer.
    #[arg(long, default_value_t = 16)]
    eval_samples: usize,
    /// Print only the N worst layers.
    #[arg(long)]
    top: Option<usize>,
    /// Print one JSON object (keys: samples, quantised_layers, full_cosine,
    /// floor_cosine, layers: [{name, kind, macs, sqnr_db, cosine, min_cosine,
    /// keep_float_cosine}]).
    #[arg(long)]
    json: bool,
    /// Worker threads (default: all cores).
    #[arg(long)]
    threads: Option<usize>,
}

#[derive(Args)]
struct CalibrateArgs {
    /// Weight file (.safetensors).
    #[arg(long)]
    model: PathBuf,
    /// Calibration images: a directory of PNGs (N evenly spaced ones are used, resized to
    /// the model's input size), or a safetensors file with an `input` tensor [N, C, H, W].
    #[arg(long)]
    images: PathBuf,
    /// Activation range method: mse, minmax, percentile[:P], kl.
    #[arg(long, default_value = "mse")]
    method: String,
    /// Weight scales: mse or maxabs.
    #[arg(long, default_value = "mse")]
    weights: String,
    /// Calibration images to use.
    #[arg(long, default_value_t = 64)]
    samples: usize,
    /// Layers (convolution names) to keep in float, comma-separated.
    #[arg(long, value_delimiter = ',')]
    keep_float: Vec<String>,
    /// Also keep K layers in float: the K whose move to float helps the descriptor most
    /// (`quant-report`'s first K rows on up to 16 of the calibration images).
    #[arg(long, default_value_t = 0)]
    auto_keep: usize,
    /// Output file (default: MODEL with `.int8.safetensors`).
    #[arg(long)]
    output: Option<PathBuf>,
    /// Worker threads (default: all cores).
    #[arg(long)]
    threads: Option<usize>,
    /// Cross-layer equalisation of ReLU / linear conv pairs before calibrating
    /// (`--equalize=false` to skip).
    #[arg(long, default_value_t = true, num_args = 0..=1, default_missing_value = "true", action = clap::ArgAction::Set)]
    equalize: bool,
    /// Empirical bias correction of every int8 convolution on the calibration images
    /// (`--bias-correct=false` to skip).
    #[arg(long, default_value_t = true, num_args = 0..=1, default_missing_value = "true", action = clap::ArgAction::Set)]
    bias_correct: bool,
    /// Keep the convolutions on a one-pixel input (squeeze-excitation layers) in float
    /// (`--float-1px` or `--float-1px=true`).
    #[arg(long = "float-1px", default_value_t = false, num_args = 0..=1, default_missing_value = "true", action = clap::ArgAction::Set)]
    float_1px: bool,
}

#[derive(Args)]
struct BevArgs {
    /// Scan file: KITTI / NCLT velodyne .bin or PCD.
    #[arg(long)]
    input: PathBuf,
    /// Scan format: kitti (f32 x, y, z, reflectance), nclt (velodyne_sync u16 records), pcd.
    #[arg(long)]
    format: String,
    /// Output PNG (8-bit grey).
    #[arg(long)]
    output: PathBuf,
    /// Image side in pixels.
    #[arg(long, default_value_t = 256)]
    size: usize,
    /// Half-width of the covered square, metres (the image spans -range..+range around the sensor).
    #[arg(long, default_value_t = 40.0)]
    range: f32,
    /// Ignore points below this height (metres, z up).
    #[arg(long, allow_hyphen_values = true)]
    z_min: Option<f32>,
    /// Ignore points above this height (metres, z up).
    #[arg(long, allow_hyphen_values = true)]
    z_max: Option<f32>,
    /// Pixel value: intensity (max reflectance per cell) or density (points per cell, capped).
    #[arg(long, default_value = "intensity")]
    mode: String,
    /// Point count at which a density cell saturates.
    #[arg(long, default_value_t = 10.0)]
    density_cap: f32,
}

#[derive(Args)]
struct EvalArgs {
    /// Weight file (.safetensors).
    #[arg(long)]
    model: PathBuf,
    /// Dataset: kitti:DIR (velodyne/*.bin, poses.txt, calib.txt), kitti-bev:DIR (imgs/*.png,
    /// pose.txt), nclt:DIR (velodyne_sync/*.bin, groundtruth_*.csv).
    #[arg(long)]
    dataset: String,
    /// Numeric precision.
    #[arg(long, default_value = "f32")]
    precision: String,
    #[command(flatten)]
    calib: CalibFlags,
    /// split: database = frames [0, N), queries = frames >= N + gap (BEVPlace's KITTI
    /// regime); online: each frame searches all frames older than --exclusion (loop closure).
    #[arg(long, default_value = "split")]
    protocol: String,
    /// Database size N for the split protocol (default: BEVPlace's value for KITTI 00, 02,
    /// 05, 06 when the directory is named so: 3000, 3400, 1000, 600).
    #[arg(long)]
    db_size: Option<usize>,
    /// Frames between database and queries (split protocol).
    #[arg(long, default_value_t = 200)]
    gap: usize,
    /// A database frame within this xy distance (metres) of the query is a true match.
    #[arg(long, default_value_t = 5.0)]
    pos_dist: f64,
    /// Recent frames excluded from the search (online protocol).
    #[arg(long, default_value_t = 100)]
    exclusion: usize,
    /// A second session as queries, the --dataset one as database (inter-sequence regime).
    #[arg(long)]
    query_dataset: Option<String>,
    /// Descriptor storage in the index: f32, f16 or i8.
    #[arg(long, default_value = "f32")]
    storage: String,
    /// Input size (square); default: the model's input_size metadata, else 256.
    #[arg(long)]
    size: Option<usize>,
    /// Worker threads (default: all cores).
    #[arg(long)]
    threads: Option<usize>,
    /// Images per engine run.
    #[arg(long, default_value_t = 32)]
    batch: usize,
    /// Print the report as one JSON object.
    #[arg(long)]
    json: bool,
    /// Write the top-1 precision-recall curve: an SVG plot, or CSV (threshold,
    /// precision, recall) when the file name ends in .csv.
    #[arg(long)]
    pr_curve: Option<PathBuf>,
}

#[derive(Args)]
struct InspectArgs {
    /// Weight file (.safetensors).
    #[arg(long)]
    model: PathBuf,
    /// Print one JSON object instead of a table.
    #[arg(long)]
    json: bool,
}

#[derive(Args)]
struct EmbedArgs {
    /// Weight file (.safetensors).
    #[arg(long)]
    model: PathBuf,
    /// Input file holding a tensor `input`: f32 [N, C, H, W] with C = 3, or 1 for BEV images.
    #[arg(long)]
    input: PathBuf,
    /// Output file: gets `descriptor` (f32 [N, d], the head's raw output) and
    /// `descriptor_l2` (the same, L2-normalised).
    #[arg(long)]
    output: PathBuf,
    /// Worker threads (default: all cores).
    #[arg(long)]
    threads: Option<usize>,
    /// Images per engine run; results do not depend on it.
    #[arg(long, default_value_t = 16)]
    batch: usize,
    /// Numeric precision.
    #[arg(long, default_value = "f32")]
    precision: String,
    #[command(flatten)]
    calib: CalibFlags,
}

#[derive(Args)]
struct BenchArgs {
    /// Weight file to benchmark (default: all three architectures with random weights).
    #[arg(long, conflicts_with = "arch")]
    model: Option<PathBuf>,
    /// Built-in architecture(s), comma-separated: shufflenet_v2, mobilenet_v3_large, resnet18, resnet34.
    #[arg(long, value_delimiter = ',')]
    arch: Vec<String>,
    /// Precision(s), comma-separated: the paper's Table III by default. int8 needs a
    /// calibrated model: the built-in models are calibrated on synthetic BEV-like
    /// images first (or on --calib); a --model that is not quantised is calibrated on
    /// --calib, else skips int8 (with a note).
    #[arg(long, value_delimiter = ',', default_value = "f32,f16,int8")]
    precision: Vec<String>,
    #[command(flatten)]
    calib: CalibFlags,
    /// Batch sizes, comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "1,32")]
    batch: Vec<usize>,
    /// Worker threads (default: all cores).
    #[arg(long)]
    threads: Option<usize>,
    /// Input size (square); default 256, or the model's `input_size` metadata.
    #[arg(long)]
    size: Option<usize>,
    /// Time budget per measurement, in seconds (at least 3 timed runs are made).
    #[arg(long, default_value_t = 2.0)]
    seconds: f64,
    /// Print one JSON line per measurement (keys: model, precision, batch, threads,
    /// latency_ms, throughput_img_s, and more).
    #[arg(long)]
    json: bool,
    /// Also print where the time goes: per kernel kind and the slowest layers.
    #[arg(long)]
    profile: bool,
}

/// Parses the command line and runs it.
pub fn main() -> Result<()> {
    match Cli::parse().command {
        Command::Inspect(a) => inspect(a),
        Command::Embed(a) => embed(a),
        Command::Bench(a) => run_bench(a),
        Command::Bev(a) => bev(a),
        Command::Eval(a) => eval(a),
        Command::Calibrate(a) => calibrate(a),
        Command::QuantReport(a) => quant_report(a),
    }
}

fn default_threads() -> usize {
    std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1)
}

fn check_precision(p: &str) -> Result<Precision> {
    p.parse::<Precision>()
}

/// Calibration images from a PNG directory or an `input` tensor.
fn calibration_images(
    path: &std::path::Path,
    model: &Model,
    samples: usize,
) -> Result<(Vec<f32>, usize, usize, usize, usize)> {
    if path.is_dir() {
        let mut files: Vec<PathBuf> = std::fs::read_dir(path)
            .map_err(|e| Error::new(ErrorKind::Io, format!("{}: {e}", path.display())))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.extension().is_some_and(|x| x.eq_ignore_ascii_case("png")))
            .collect();
        files.sort();
        if files.is_empty() {
            return Err(Error::input(format!("{}: no .png files", path.display())));
        }
        let n = samples.clamp(1, files.len());
        let size = model.input_size();
        let norm = InputNorm::from_metadata(model.metadata()).map_err(Error::model)?;
        let mut data = vec![0.0f32; n * size * size];
        for i in 0..n {
            let f = &files[i * files.len() / n];
            let img = edgelpr::image::load_png(f)
                .map_err(|e| Error::new(ErrorKind::InvalidFile, e.to_string()))?;
            let img = if (img.w, img.h) == (size, size) {
                img
            } else {
                edgelpr::image::resize_bilinear(&img, size, size)
            };
            norm.apply_into(&img, &mut data[i * size * size..(i + 1) * size * size]);
        }
        Ok((data, n, 1, size, size))
    } else {
        let file = WeightFile::open(path)?;
        let t = file.tensor("input")?;
        if t.shape.len() != 4 {
            return Err(Error::input(format!(
                "{}: tensor `input` has shape {:?}; expected [N, C, H, W]",
                file.name(),
                t.shape
            )));
        }
        let (n, c, h, w) = (t.shape[0], t.shape[1], t.shape[2], t.shape[3]);
        let all = t.to_f32_vec()?;
        let take = samples.clamp(1, n.max(1));
        let per = c * h * w;
        let mut data = Vec::with_capacity(take * per);
        for i in 0..take {
            let j = i * n / take;
            data.extend_from_slice(&all[j * per..(j + 1) * per]);
        }
        Ok((data, take, c, h, w))
    }
}

fn calibrate(a: CalibrateArgs) -> Result<()> {
    let method: edgelpr::quant::Method = a.method.parse().map_err(Error::input)?;
    let weights: edgelpr::quant::WeightScales = a.weights.parse()?;
    let src = WeightFile::open(&a.model)?;
    let model = Model::from_weights(&src, &Default::default())?;
    let t0 = std::time::Instant::now();
    let (data, n, c, h, w) = calibration_images(&a.images, &model, a.samples)?;
    eprintln!(
        "edgelpr: calibrating {} on {n} images ({c}x{h}x{w}) with {method}, weights {}",
        a.model.display(),
        weights.name()
    );
    let opts = edgelpr::quant::CalibOptions {
        method,
        weights,
        keep_float: a.keep_float.clone(),
        threads: a.threads.unwrap_or_else(default_threads),
        auto_keep: a.auto_keep,
        equalize: a.equalize,
        bias_correct: a.bias_correct,
        float_1px: a.float_1px,
    };
    let qm = edgelpr::quant::calibrate(
        &model,
        edgelpr::quant::Images {
            data: &data,
            n,
            c,
            h,
            w,
        },
        &opts,
        &mut |done, total| {
            eprint!("\redgelpr: calibration {done}/{total} runs");
            if done == total {
                eprintln!();
            }
        },
    )?;
    let out = a.output.clone().unwrap_or_else(|| {
        let s = a.model.display().to_string();
        PathBuf::from(format!(
            "{}.int8.safetensors",
            s.strip_suffix(".safetensors").unwrap_or(&s)
        ))
    });
    edgelpr::quant::save(&src, &model, &qm, &out)?;
    eprintln!(
        "edgelpr: {} int8 layers, {} kept in float{}{}, written to {} in {:.1} s",
        qm.layers.len(),
        qm.keep_float.len(),
        if qm.keep_float.is_empty() { "" } else { ": " },
        qm.keep_float.join(", "),
        out.display(),
        t0.elapsed().as_secs_f64()
    );
    Ok(())
}

/// `model` calibrated on `--calib` when given (int8 only); `model` unchanged otherwise.
fn calibrate_on_the_fly(model: Model, f: &CalibFlags, int8: bool, threads: usize) -> Result<Model> {
    let Some(path) = &f.calib else {
        if f.auto_keep > 0 {
            return Err(Error::input(
                "--auto-keep needs --calib DIR (or use `edgelpr calibrate --auto-keep K`)",
            ));
        }
        return Ok(model);
    };
    if !int8 {
        return Err(Error::input(format!(
            "--calib {}: calibration is for --precision int8",
            path.display()
        )));
    }
    if !path.exists() {
        return Err(Error::new(
            ErrorKind::Io,
            format!("--calib {}: no such file or directory", path.display()),
        ));
    }
    let method: edgelpr::quant::Method = f.calib_method.parse().map_err(Error::input)?;
    let (data, n, c, h, w) = calibration_images(path, &model, f.calib_samples)?;
    let t0 = std::time::Instant::now();
    let qm = edgelpr::quant::calibrate(
        &model,
        edgelpr::quant::Images {
            data: &data,
            n,
            c,
            h,
            w,
        },
        &edgelpr::quant::CalibOptions {
            method,
            threads,
            auto_keep: f.auto_keep,
            ..Default::default()
        },
        &mut |_, _| {},
    )
    .map_err(|e| Error::new(e.kind, format!("--calib {}: {}", path.display(), e.message)))?;
    eprintln!(
        "edgelpr: calibrated on {n} images of {} with {method} in {:.1} s ({} in float{}{})",
        path.display(),
        t0.elapsed().as_secs_f64(),
        qm.keep_float.len(),
        if qm.keep_float.is_empty() { "" } else { ": " },
        qm.keep_float.join(", ")
    );
    Ok(model.with_quant(qm))
}

fn quant_report(a: QuantReportArgs) -> Result<()> {
    let method: edgelpr::quant::Method = a.method.parse().map_err(Error::input)?;
    let model = Model::load(&a.model)?;
    let threads = a.threads.unwrap_or_else(default_threads);
    let t0 = std::time::Instant::now();
    let (data, n, c, h, w) = calibration_images(&a.images, &model, a.samples)?;
    let cal = edgelpr::quant::Images {
        data: &data,
        n,
        c,
        h,
        w,
    };
    let quiet = a.json;
    let progress = |what: &str, done: usize, total: usize| {
        if !quiet {
            eprint!("\redgelpr: {what} {done}/{total}");
            if done == total {
                eprintln!();
            }
        }
    };
    let qm = edgelpr::quant::calibrate(
        &model,
        cal,
        &edgelpr::quant::CalibOptions {
            method,
            threads,
            ..Default::default()
        },
        &mut |d, t| progress("statistics runs", d, t),
    )?;
    let (eval_data, eval) = match &a.eval_images {
        Some(p) => {
            let (d, n, c, h, w) = calibration_images(p, &model, a.eval_samples)?;
            (d, (n, c, h, w))
        }
        None => {
            let (d, n) = edgelpr::quant::report::subsample(&cal, a.eval_samples);
            (d, (n, c, h, w))
        }
    };
    let (en, ec, eh, ew) = eval;
    let report = edgelpr::quant::sensitivity(
        &qm,
        edgelpr::quant::Images {
            data: &eval_data,
            n: en,
            c: ec,
            h: eh,
            w: ew,
        },
        threads,
        &mut |d, t| progress("variants", d, t),
    )?;
    if a.json {
        println!("{}", report.to_json(a.top));
        return Ok(());
    }
    println!(
        "model      {} ({}, {} quantised convolutions, activations by {method} over {n} images)",
        a.model.display(),
        model.family(),
        report.layers.len()
    );
    println!(
        "cosine     to f32 over {en} images: all int8 {:.5}; no convolution int8 (adds, pooling, SE in int8) {:.5}",
        report.full_cosine, report.floor_cosine
    );
    println!("time       {:.1} s", t0.elapsed().as_secs_f64());
    println!();
    println!(
        "{:>4}  {:<36} {:<13} {:>8} {:>8} {:>9} {:>9} {:>11}",
        "rank", "layer", "kind", "MMAC", "SQNR dB", "cosine", "min cos", "kept float"
    );
    for (i, l) in report
        .layers
        .iter()
        .take(a.top.unwrap_or(usize::MAX))
        .enumerate()
    {
        println!(
            "{:>4}  {:<36} {:<13} {:>8.2} {:>8.2} {:>9.5} {:>9.5} {:>11.5}",
            i + 1,
            l.name,
            l.kind,
            l.macs as f64 / 1e6,
            l.sqnr_db,
            l.cosine,
            l.min_cosine,
            l.keep_float_cosine
        );
    }
    Ok(())
}

fn mib(bytes: usize) -> f64 {
    bytes as f64 / (1024.0 * 1024.0)
}

fn inspect(a: InspectArgs) -> Result<()> {
    let model = Model::load(&a.model)?;
    let p = model.params();
    let size = model.input_size();
    let macs = model.graph().macs(size, size);
    let engine = Engine::new(&model, EngineOptions::new(size))?;
    let arena = engine.plan().arena_bytes();
    let workspace = engine.workspace_bytes();
    let unshared = engine.plan().unshared_len;
    let unused = model.unused_tensors();
    if a.json {
        println!(
            "{{\"model\":\"{}\",\"family\":\"{}\",\"input_size\":{size},\"descriptor_dim\":{},\"params_total\":{},\"params_backbone\":{},\"params_head\":{},\"weights_f32_bytes\":{},\"weights_f16_bytes\":{},\"weights_int8_bytes\":{},\"macs\":{macs},\"arena_bytes_batch1\":{arena},\"workspace_bytes_batch1\":{workspace},\"activations_unshared_bytes_batch1\":{unshared},\"unused_tensors\":{}}}",
            json_escape(&a.model.display().to_string()),
            model.family(),
            model.descriptor_dim(),
            p.total,
            p.backbone,
            p.head,
            model.weight_bytes(4),
            model.weight_bytes(2),
            model.weight_bytes(1),
            unused.len()
        );
        return Ok(());
    }
    println!("model           {}", a.model.display());
    println!("family          {}", model.family());
    println!("input size      {size}x{size}");
    println!("descriptor dim  {}", model.descriptor_dim());
    println!(
        "parameters      {:.2} M total ({} backbone + {} head)",
        p.total as f64 / 1e6,
        p.backbone,
        p.head
    );
    println!(
        "weight memory   f32 {:.2} MB, f16 {:.2} MB, int8 {:.2} MB",
        mib(model.weight_bytes(4)),
        mib(model.weight_bytes(2)),
        mib(model.weight_bytes(1))
    );
    println!(
        "compute         {:.3} GMAC per image at {size}x{size}",
        macs as f64 / 1e9
    );
    println!(
        "arena           {:.2} MB activations at batch 1 ({:.2} MB without liveness reuse), {:.1} KB kernel scratch",
        mib(arena),
        mib(unshared),
        workspace as f64 / 1024.0
    );
    let r = model.pass_report();
    println!(
        "graph           {} nodes after folding {} BatchNorms, fusing {} activations, {} residual adds and {} concat+shuffle pairs",
        model.graph().nodes.len(),
        r.folded_bn,
        r.fused_act,
        r.fused_add,
        r.fused_shuffle
    );
    if let Some(q) = model.quant() {
        println!(
            "int8            {} quantised layers, {} kept in float ({}), activations by {} over {} images, weight scales {}",
            q.layers.len(),
            q.keep_float.len(),
            q.keep_float.join(", "),
            q.method,
            q.samples,
            q.weight_scales.name()
        );
    }
    if !unused.is_empty() {
        println!("unused tensors  {} ({})", unused.len(), unused.join(", "));
    }
    Ok(())
}

fn embed(a: EmbedArgs) -> Result<()> {
    let precision = check_precision(&a.precision)?;
    let threads = a.threads.unwrap_or_else(default_threads);
    let model = calibrate_on_the_fly(
        Model::load(&a.model)?,
        &a.calib,
        precision == Precision::Int8,
        threads,
    )?;
    let file = WeightFile::open(&a.input)?;
    let name = file.name().to_string();
    let t = file.tensor("input")?;
    if t.shape.len() != 4 {
        return Err(Error::input(format!(
            "{name}: tensor `input` has shape {:?}; expected [N, C, H, W]",
            t.shape
        )));
    }
    let (n, c, h, w) = (t.shape[0], t.shape[1], t.shape[2], t.shape[3]);
    let input = t.to_f32_vec()?;
    if let Some(i) = input.iter().position(|v| !v.is_finite()) {
        return Err(Error::input(format!(
            "{name}: tensor `input` holds a non-finite value at index {i}"
        )));
    }
    let d = model.descriptor_dim();
    let batch = a.batch.clamp(1, n.max(1));
    let per = c * h * w;
    let mut raw = vec![0.0f32; n * d];
    let mut l2 = vec![0.0f32; n * d];
    let mut engine: Option<(usize, Engine)> = None;
    for start in (0..n).step_by(batch) {
        let b = batch.min(n - start);
        if engine.as_ref().map(|e| e.0) != Some(b) {
            let opts = EngineOptions {
                batch: b,
                in_channels: c,
                height: h,
                width: w,
                threads,
                isa: None,
                keep_taps: false,
                precision,
            };
            engine = Some((
                b,
                Engine::new(&model, opts)
                    .map_err(|e| Error::new(e.kind, format!("{name}: {}", e.message)))?,
            ));
        }
        let Some((_, eng)) = engine.as_mut() else {
            unreachable!("engine was just built")
        };
        eng.embed_into(
            &input[start * per..(start + b) * per],
            &mut raw[start * d..(start + b) * d],
            &mut l2[start * d..(start + b) * d],
        )?;
    }
    let mut meta = BTreeMap::new();
    meta.insert("model".to_string(), a.model.display().to_string());
    meta.insert("family".to_string(), model.family().to_string());
    meta.insert("precision".to_string(), a.precision.clone());
    let tensors = [
        OwnedTensor::from_f32("descriptor", vec![n, d], &raw),
        OwnedTensor::from_f32("descriptor_l2", vec![n, d], &l2),
    ];
    write_safetensors(&a.output, &tensors, &meta)?;
    eprintln!(
        "edgelpr: {n} descriptors of dimension {d} written to {}",
        a.output.display()
    );
    Ok(())
}

fn run_bench(a: BenchArgs) -> Result<()> {
    for p in &a.precision {
        check_precision(p)?;
    }
    if a.batch.contains(&0) {
        return Err(Error::input("--batch sizes must be at least 1"));
    }
    let threads = a.threads.unwrap_or_else(default_threads);
    let mut models: Vec<(String, Model)> = Vec::new();
    let int8 = a
        .precision
        .iter()
        .any(|p| p.parse::<Precision>().ok() == Some(Precision::Int8));
    if let Some(path) = &a.model {
        let m = calibrate_on_the_fly(Model::load(path)?, &a.calib, int8, threads)?;
        models.push((path.display().to_string(), m));
    } else {
        let archs = if a.arch.is_empty() {
            vec![
                "shufflenet_v2".into(),
                "mobilenet_v3_large".into(),
                "resnet18".into(),
            ]
        } else {
            a.arch.clone()
        };
        for arch in archs {
            let mut m = Model::synthetic(&arch, 1000, 0x5EED)?;
            if a.calib.calib.is_some() {
                m = calibrate_on_the_fly(m, &a.calib, int8, threads)?;
            } else if int8 {
                // Calibrate the random-weight model on synthetic BEV-like images.
                let size = a.size.unwrap_or(256);
                let n = 8;
                let data = bench::bev_like_input(n, size, 0xCA11B);
                let qm = edgelpr::quant::calibrate(
                    &m,
                    edgelpr::quant::Images {
                        data: &data,
                        n,
                        c: 3,
                        h: size,
                        w: size,
                    },
                    &edgelpr::quant::CalibOptions {
                        threads,
                        auto_keep: a.calib.auto_keep,
                        ..Default::default()
                    },
                    &mut |_, _| {},
                )?;
                m = m.with_quant(qm);
            }
            models.push((arch.clone(), m));
        }
    }
    let isa = Isa::selected().map_err(Error::input)?;
    // One core's f32 FMA peak on the selected path (best 10 ms window of 300 ms), so
    // each model's arithmetic rate reads as a fraction of what the machine can do.
    let peak = edgelpr_kernels::peak::measure_fma_peak_gflops(isa, 300);
    let (qpath, half) = (
        edgelpr_kernels::qpath::QPath::best_for(isa),
        edgelpr_kernels::isa_f16::HalfPath::best_for(isa),
    );
    if !a.json {
        println!(
            "EdgeLPR bench: {threads} thread(s), ISA {isa} (int8 path {qpath}, f16 path {half}), {}s per measurement; measured FMA peak {peak:.0} GFLOP/s per core",
            a.seconds
        );
    }
    let mut rows = Vec::new();
    for (label, model) in &models {
        let size = a.size.unwrap_or(if a.model.is_some() {
            model.input_size()
        } else {
            256
        });
        for precision in &a.precision {
            if check_precision(precision)? == Precision::Int8 && model.quant().is_none() {
                eprintln!("edgelpr: {label}: int8 skipped: not a quantised model (make one with `edgelpr calibrate`, or pass --calib DIR)");
                continue;
            }
            for &batch in &a.batch {
                let cfg = BenchConfig {
                    precision: check_precision(precision)?,
                    batch,
                    size,
                    threads,
                    seconds: a.seconds,
                    min_runs: 3,
                };
                let m = bench::measure(model, &cfg)?;
                if a.json {
                    println!(
                        "{{\"model\":\"{}\",\"precision\":\"{precision}\",\"batch\":{batch},\"threads\":{threads},\"latency_ms\":{:.4},\"throughput_img_s\":{:.3},\"size\":{size},\"isa\":\"{isa}\",\"int8_path\":\"{qpath}\",\"f16_path\":\"{half}\",\"runs\":{},\"gmac_per_s\":{:.3},\"arena_bytes\":{},\"workspace_bytes\":{},\"peak_gflops_per_core\":{peak:.1},\"peak_fraction\":{}}}",
                        json_escape(label),
                        m.latency_ms,
                        m.throughput,
                        m.runs,
                        m.gmacs,
                        m.arena_bytes,
                        m.workspace_bytes,
                        peak_fraction(precision, m.gmacs, peak, threads)
                    );
                } else {
                    eprintln!(
                        "  {label} {precision} batch {batch}: {:.2} ms ({} runs)",
                        m.latency_ms, m.runs
                    );
                }
                rows.push((label.clone(), precision.clone(), batch, m));
                if a.profile {
                    print_profile(label, batch, &bench::profile(model, &cfg, 5)?);
                }
            }
        }
    }
    if !a.json {
        println!();
        println!(
            "{:<22} {:>5} {:>6} {:>12} {:>14} {:>9} {:>7} {:>10} {:>10}",
            "model",
            "prec",
            "batch",
            "latency ms",
            "throughput/s",
            "GMAC/s",
            "% peak",
            "arena MB",
            "scratch KB"
        );
        for (label, p, b, m) in &rows {
            println!(
                "{label:<22} {p:>5} {b:>6} {:>12.2} {:>14.1} {:>9.1} {:>7} {:>10.2} {:>10.1}",
                m.latency_ms,
                m.throughput,
                m.gmacs,
                peak_fraction(p, m.gmacs, peak, threads)
                    .parse::<f64>()
                    .map_or("-".to_string(), |f| format!("{:.1}%", 100.0 * f)),
                mib(m.arena_bytes),
                m.workspace_bytes as f64 / 1024.0
            );
        }
    }
    Ok(())
}

fn bev(a: BevArgs) -> Result<()> {
    let format: PointFormat = a.format.parse().map_err(Error::input)?;
    let mode = match a.mode.as_str() {
        "intensity" => BevMode::Intensity,
        "density" => BevMode::Density { cap: a.density_cap },
        other => {
            return Err(Error::input(format!(
                "unknown --mode `{other}` (expected intensity or density)"
            )))
        }
    };
    let cfg = BevConfig {
        size: a.size,
        range_m: a.range,
        z_min: a.z_min,
        z_max: a.z_max,
        mode,
    };
    cfg.validate().map_err(Error::input)?;
    let cloud = format
        .read_file(&a.input)
        .map_err(|e| Error::new(ErrorKind::InvalidFile, e.to_string()))?;
    let t = std::time::Instant::now();
    let img = edgelpr::bev::project(&cloud, &cfg);
    let took = t.elapsed();
    img.write_png(&a.output)
        .map_err(|e| Error::new(ErrorKind::Io, e.to_string()))?;
    let lit = img.data.iter().filter(|v| **v > 0.0).count();
    eprintln!(
        "edgelpr: {} points ({} non-finite skipped) -> {}x{} BEV, {lit} cells lit, projected in {:.3} ms, written to {}",
        cloud.len(),
        cloud.skipped_nonfinite,
        img.width,
        img.height,
        took.as_secs_f64() * 1e3,
        a.output.display()
    );
    Ok(())
}

/// BEVPlace's database size for the KITTI sequences it evaluates, from a directory name.
fn bevplace_db_size(spec: &str) -> Option<usize> {
    let name = spec.trim_end_matches('/').rsplit(['/', ':']).next()?;
    match name {
        "00" => Some(3000),
        "02" => Some(3400),
        "05" => Some(1000),
        "06" => Some(600),
        _ => None,
    }
}

fn eval(a: EvalArgs) -> Result<()> {
    let precision = check_precision(&a.precision)?;
    let threads = a.threads.unwrap_or_else(default_threads);
    let model = calibrate_on_the_fly(
        Model::load(&a.model)?,
        &a.calib,
        precision == Precision::Int8,
        threads,
    )?;
    let storage: Storage = a.storage.parse().map_err(Error::input)?;
    let spec: DatasetSpec = a.dataset.parse().map_err(Error::input)?;
    let dataset =
        Dataset::open(&spec).map_err(|e| Error::new(ErrorKind::InvalidFile, e.to_string()))?;
    let query = match &a.query_dataset {
        Some(q) => {
            let qs: DatasetSpec = q.parse().map_err(Error::input)?;
            Some(
                Dataset::open(&qs)
                    .map_err(|e| Error::new(ErrorKind::InvalidFile, e.to_string()))?,
            )
        }
        None => None,
    };
    let protocol = match (a.protocol.as_str(), &query) {
        (_, Some(q)) => Protocol::Inter {
            query: q,
            pos_dist: a.pos_dist,
        },
        ("split", None) => {
            let db_size = a
                .db_size
                .or_else(|| bevplace_db_size(&a.dataset))
                .ok_or_else(|| {
                    Error::input(format!(
                        "--db-size is needed for the split protocol on {} ({} frames)",
                        a.dataset,
                        dataset.len()
                    ))
                })?;
            Protocol::Split {
                db_size,
                gap: a.gap,
                pos_dist: a.pos_dist,
            }
        }
        ("online", None) => Protocol::Online {
            exclusion: a.exclusion,
            pos_dist: a.pos_dist,
        },
        (other, None) => {
            return Err(Error::input(format!(
                "unknown --protocol `{other}` (expected split or online)"
            )))
        }
    };
    let size = a.size.unwrap_or_else(|| model.input_size());
    let norm = InputNorm::from_metadata(model.metadata())
        .map_err(|e| Error::model(format!("{}: {e}", a.model.display())))?;
    let embedder = ModelEmbedder::new(
        &model,
        EngineOptions {
            threads,
            precision,
            ..EngineOptions::new(size)
        },
    );
    let opts = EvalOptions {
        batch_size: a.batch.max(1),
        storage,
        norm,
        ..EvalOptions::default()
    };
    let quiet = a.json;
    let mut progress = |done: usize, total: usize| {
        if !quiet {
            eprint!("\redgelpr: embedded {done}/{total} frames");
            if done == total {
                eprintln!();
            }
        }
    };
    let report = evaluate(&embedder, &dataset, &protocol, &opts, &mut progress)
        .map_err(|e| Error::new(ErrorKind::InvalidFile, e.to_string()))?;
    if let Some(path) = &a.pr_curve {
        let (max_f1, pr_auc) = match &report.result {
            ProtocolResult::Retrieval(r) => (r.max_f1, r.pr_auc),
            ProtocolResult::Online(r) => (r.max_f1, r.pr_auc),
        };
        let title = format!("{} on {} ({})", model.family(), a.dataset, report.protocol);
        let csv = path
            .extension()
            .is_some_and(|e| e.eq_ignore_ascii_case("csv"));
        let written = if csv {
            write_pr_curve_csv(path, report.result.pr_curve())
        } else {
            write_pr_curve_svg(path, report.result.pr_curve(), &title, max_f1, pr_auc)
        };
        written.map_err(|e| Error::new(ErrorKind::Io, format!("{}: {e}", path.display())))?;
    }
    if a.json {
        let settings = match &protocol {
            Protocol::Split {
                db_size,
                gap,
                pos_dist,
            } => format!("\"db_size\":{db_size},\"gap\":{gap},\"pos_dist\":{pos_dist}"),
            Protocol::Online {
                exclusion,
                pos_dist,
            } => format!("\"exclusion\":{exclusion},\"pos_dist\":{pos_dist}"),
            Protocol::Inter { pos_dist, .. } => format!("\"pos_dist\":{pos_dist}"),
        };
        let extra = format!(
            "\"model\":\"{}\",\"precision\":\"{}\",\"input_size\":{size},{settings}",
            json_escape(&a.model.display().to_string()),
            precision
        );
        println!("{}", report.to_json_with(&extra));
        return Ok(());
    }
    println!(
        "model      {} ({}, {}x{}, d={}, {})",
        a.model.display(),
        model.family(),
        size,
        size,
        model.descriptor_dim(),
        a.precision
    );
    println!(
        "dataset    {} ({} frames{})",
        a.dataset,
        dataset.len(),
        query
            .as_ref()
            .map(|q| format!(", queries from {} frames", q.len()))
            .unwrap_or_default()
    );
    println!("protocol   {}", report.protocol);
    println!(
        "speed      {:.1} frames/s embedding (load + BEV + network), search {:.3} s",
        report.frames as f64 / report.embed_seconds.max(1e-9),
        report.search_seconds
    );
    match &report.result {
        ProtocolResult::Retrieval(r) => {
            println!(
                "queries    {} with a true match (of {})",
                r.queries_with_match, r.queries_total
            );
            let recalls: Vec<String> = r
                .recall_at
                .iter()
                .map(|(k, v)| format!("R@{k} {v:.3}"))
                .collect();
            println!("recall     {}", recalls.join("  "));
            println!("MRR        {:.3}", r.mrr);
            println!("max F1     {:.3}   PR-AUC {:.3}", r.max_f1, r.pr_auc);
        }
        ProtocolResult::Online(r) => {
            println!(
                "queries    {} revisits (of {} frames searched)",
                r.queries_with_match, r.queries_total
            );
            println!("recall     R@1 {:.3}", r.recall_at_1);
            println!("max F1     {:.3}   PR-AUC {:.3}", r.max_f1, r.pr_auc);
        }
    }
    Ok(())
}

/// Arithmetic rate as a fraction of the measured f32 FMA peak (2 FLOP per MAC), for
/// float precisions; `null` for int8, whose MACs are not f32 FMAs.
fn peak_fraction(precision: &str, gmacs: f64, peak: f64, threads: usize) -> String {
    if precision == "int8" {
        "null".to_string()
    } else {
        format!("{:.3}", 2.0 * gmacs / (peak * threads as f64))
    }
}

fn print_profile(label: &str, batch: usize, p: &bench::Profile) {
    println!(
        "profile of {label}, batch {batch}: {:.3} ms per run in kernels",
        p.total * 1e3
    );
    println!(
        "  {:<14} {:>9} {:>7} {:>9}",
        "kernel", "ms", "share", "GMAC/s"
    );
    for (k, t, macs) in &p.by_kernel {
        println!(
            "  {k:<14} {:>9.3} {:>6.1}% {:>9.1}",
            t * 1e3,
            100.0 * t / p.total,
            *macs as f64 / t.max(1e-12) / 1e9
        );
    }
    println!("  slowest layers:");
    for (name, k, t, macs) in p.steps.iter().take(12) {
        println!(
            "    {name:<34} {k:<11} {:>8.3} ms {:>8.1} GMAC/s",
            t * 1e3,
            *macs as f64 / t.max(1e-12) / 1e9
        );
    }
}

fn json_escape(s: &str) -> String {
    let mut o = String::with_capacity(s.len());
    for ch in s.chars() {
        match ch {
            '"' => o.push_str("\\\""),
            '\\' => o.push_str("\\\\"),
            c if (c as u32) < 0x20 => o.push_str(&format!("\\u{:04x}", c as u32)),
            c => o.push(c),
        }
    }
    o
}
