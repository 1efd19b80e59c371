//! Embeds a KITTI BEV sequence in f32 and in every other precision the engine offers,
//! and compares each with f32: mean and worst cosine between the descriptors, the
//! place-recognition Recall@1 (BEVPlace's split protocol), and the time per frame.
//!
//! ```sh
//! cargo run --example compare_precisions --release -- [MODEL] [SEQUENCE_DIR] [INT8_MODEL]
//!     [--method M] [--equalize] [--bias-correct] [--every N] [--no-f16]
//! ```
//!
//! Defaults (run from the repository root): the trained ShuffleNetV2
//! (`$EDGELPR_TRAINED` or `../shared/trained`) and KITTI 06 BEV images
//! (`$EDGELPR_DATA` or `../shared/data`, `kitti_bev/06`, split protocol with database
//! 600, gap 200, 5 m). `INT8_MODEL` is a file from `edgelpr calibrate`; without it the
//! example calibrates `MODEL` itself, on 64 evenly spaced frames of KITTI 05 (when the
//! sequence is 06 and 05 sits beside it; else of the sequence itself), with the range
//! method and the equalisation / bias-correction options given (else the defaults).
//! `--every N` embeds every Nth frame only (the cosines; R@1 needs every frame).
//! A precision the engine cannot run is reported and skipped. Needs the `png` feature
//! (default).

use edgelpr::dataset::{Dataset, DatasetSpec};
use edgelpr::eval::split_protocol;
use edgelpr::image::{to_nchw1, GrayImage, InputNorm};
use edgelpr::quant::{calibrate, CalibOptions, Images};
use edgelpr::retrieval::Storage;
use edgelpr::{Error, Model, Pipeline, PipelineOptions, Precision};
use std::path::PathBuf;
use std::time::Instant;

fn shared(var: &str, sub: &str) -> PathBuf {
    std::env::var_os(var)
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from("../shared").join(sub))
}

/// BEVPlace's database size for the sequences it evaluates, from the directory name.
fn db_size(seq: &std::path::Path, frames: usize) -> usize {
    match seq.file_name().and_then(|n| n.to_str()) {
        Some("00") => 3000,
        Some("02") => 3400,
        Some("05") => 1000,
        Some("06") => 600,
        _ => frames / 2,
    }
}

/// Calibrates `model` for int8 on 64 evenly spaced frames of another sequence (KITTI 05
/// when `seq` is 06 and 05 sits beside it, else `seq` itself), as `edgelpr calibrate`
/// does: resized to the input size, normalised by the model's metadata, MSE ranges.
fn calibrate_on_another_sequence(
    model: &Model,
    seq: &std::path::Path,
    s: usize,
    opts: &CalibOptions,
) -> Result<Model, Error> {
    let sibling = seq.with_file_name("05");
    let calib_seq = if seq.file_name().and_then(|n| n.to_str()) == Some("06") && sibling.exists() {
        sibling
    } else {
        seq.to_path_buf()
    };
    let ds = Dataset::open(&DatasetSpec::KittiBev(calib_seq.clone()))?;
    let n = ds.len().min(64);
    let frames: Vec<GrayImage> = (0..n)
        .map(|i| ds.load_bev(i * ds.len() / n, &Default::default(), (s, s)))
        .collect::<Result<_, _>>()?;
    let norm = InputNorm::from_metadata(model.metadata()).map_err(Error::model)?;
    let data = to_nchw1(&frames, &norm).map_err(Error::input)?;
    let t = Instant::now();
    let q = calibrate(
        model,
        Images {
            data: &data,
            n,
            c: 1,
            h: s,
            w: s,
        },
        &CalibOptions {
            threads: 2,
            ..opts.clone()
        },
        &mut |_, _| {},
    )?;
    println!(
        "int8: calibrated on {n} frames of {} in {:.1} s ({} ranges, equalize {}, bias correction {})",
        calib_seq.display(),
        t.elapsed().as_secs_f64(),
        opts.method,
        opts.equalize,
        opts.bias_correct
    );
    Ok(model.clone().with_quant(q))
}

fn main() {
    if let Err(e) = run() {
        eprintln!("compare_precisions: error: {e}");
        std::process::exit(1);
    }
}

fn run() -> Result<(), Error> {
    let mut opts = CalibOptions::default();
    let (mut every, mut f16) = (1usize, true);
    let mut args: Vec<PathBuf> = Vec::new();
    let mut it = std::env::args().skip(1);
    while let Some(a) = it.next() {
        match a.as_str() {
            "--equalize" => opts.equalize = true,
            "--no-equalize" => opts.equalize = false,
            "--bias-correct" => opts.bias_correct = true,
            "--no-bias-correct" => opts.bias_correct = false,
            "--no-f16" => f16 = false,
            "--method" => {
                opts.method = it
                    .next()
                    .unwrap_or_default()
                    .parse()
                    .map_err(Error::input)?
            }
            "--every" => {
                every = it
                    .next()
                    .and_then(|v| v.parse().ok())
                    .filter(|&v| v > 0)
                    .ok_or_else(|| Error::input("--every needs a positive count"))?
            }
            _ => args.push(PathBuf::from(a)),
        }
    }
    let model_path = args.first().cloned().unwrap_or_else(|| {
        shared("EDGELPR_TRAINED", "trained").join("shufflenet_v2_kitti00.safetensors")
    });
    let seq = args
        .get(1)
        .cloned()
        .unwrap_or_else(|| shared("EDGELPR_DATA", "data").join("kitti_bev/06"));
    let int8_path = args.get(2).cloned();

    let model = Model::load(&model_path)?;
    let ds = Dataset::open(&DatasetSpec::KittiBev(seq.clone()))?;
    let s = model.input_size();
    let int8_model = match &int8_path {
        Some(p) => Model::load(p)?,
        None => calibrate_on_another_sequence(&model, &seq, s, &opts)?,
    };
    let t = Instant::now();
    let frames: Vec<GrayImage> = (0..ds.len())
        .step_by(every)
        .map(|i| ds.load_bev(i, &Default::default(), (s, s)))
        .collect::<Result<_, _>>()?;
    println!(
        "{}: {} frames (every {every}) loaded in {:.1} s; model {} (d = {})",
        seq.display(),
        frames.len(),
        t.elapsed().as_secs_f64(),
        model_path.display(),
        model.descriptor_dim()
    );
    let db = db_size(&seq, ds.len());
    let d = model.descriptor_dim();

    let mut reference: Option<Vec<f32>> = None;
    for precision in [Precision::F32, Precision::F16, Precision::Int8] {
        if precision == Precision::F16 && !f16 {
            continue;
        }
        let m = if precision == Precision::Int8 {
            &int8_model
        } else {
            &model
        };
        let opts = PipelineOptions {
            threads: 2,
            precision,
            ..Default::default()
        };
        let mut pipeline = match Pipeline::new(m, opts) {
            Ok(p) => p,
            Err(e) => {
                println!("{precision:>4}: skipped: {e}");
                continue;
            }
        };
        let t = Instant::now();
        let mut desc = Vec::with_capacity(frames.len() * d);
        for f in &frames {
            desc.extend(pipeline.embed_image(f)?);
        }
        let ms = 1e3 * t.elapsed().as_secs_f64() / frames.len() as f64;
        let mut line = format!("{precision:>4}: {ms:.2} ms/frame");
        if every == 1 {
            let r = split_protocol(&desc, d, ds.poses_xy(), db, 200, 5.0, Storage::F32)
                .map_err(Error::input)?;
            line += &format!(
                ", R@1 {:.3} ({} queries with a match)",
                r.recall_at[0].1, r.queries_with_match
            );
        }
        match &reference {
            None => reference = Some(desc),
            Some(f32s) => {
                let cos: Vec<f32> = f32s
                    .chunks_exact(d)
                    .zip(desc.chunks_exact(d))
                    .map(|(a, b)| a.iter().zip(b).map(|(x, y)| x * y).sum())
                    .collect();
                let mean = cos.iter().sum::<f32>() / cos.len() as f32;
                let worst = cos.iter().cloned().fold(f32::INFINITY, f32::min);
                line += &format!(", cosine to f32: mean {mean:.4}, worst {worst:.4}");
            }
        }
        println!("{line}");
    }
    Ok(())
}
