//! One KITTI scan -> BEV image -> place descriptor, with the library's [`Pipeline`].
//!
//! ```sh
//! cargo run --example embed_scan --release -- [MODEL.safetensors] [SCAN.bin]
//! ```
//!
//! Defaults (run from the repository root): `$EDGELPR_TRAINED` or `../shared/trained`
//! `/shufflenet_v2_kitti00.safetensors`, and `$EDGELPR_DATA` or `../shared/data`
//! `/scans/kitti/000094.bin`. The scan is projected with BEVPlace's projection (0.4 m
//! cells, density capped at 10) at the model's input size, as the model was trained.

use edgelpr::pointcloud::PointFormat;
use edgelpr::{Model, Pipeline, PipelineOptions};
use std::path::PathBuf;
use std::time::Instant;

fn shared(var: &str, sub: &str) -> PathBuf {
    std::env::var_os(var)
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from("../shared").join(sub))
}

fn main() {
    if let Err(e) = run() {
        eprintln!("embed_scan: error: {e}");
        std::process::exit(1);
    }
}

fn run() -> Result<(), edgelpr::Error> {
    let mut args = std::env::args_os().skip(1);
    let model_path = args.next().map(PathBuf::from).unwrap_or_else(|| {
        shared("EDGELPR_TRAINED", "trained").join("shufflenet_v2_kitti00.safetensors")
    });
    let scan_path = args
        .next()
        .map(PathBuf::from)
        .unwrap_or_else(|| shared("EDGELPR_DATA", "data").join("scans/kitti/000094.bin"));

    let model = Model::load(&model_path)?;
    let mut pipeline = Pipeline::new(
        &model,
        PipelineOptions {
            threads: 2,
            ..Default::default()
        },
    )?;
    let (h, w) = pipeline.input_size();
    println!(
        "model {}: {} {}x{}, d = {}, kernels {:?}",
        model_path.display(),
        model.family(),
        h,
        w,
        pipeline.dim(),
        pipeline.engine().plan().options.isa
    );

    let scan = PointFormat::Kitti.read_file(&scan_path)?;
    let bev = pipeline.project(&scan);
    let lit = bev.data.iter().filter(|&&v| v > 0.0).count();
    println!(
        "scan {}: {} points -> {}x{} BEV ({} cells occupied, {:.1} m cells)",
        scan_path.display(),
        scan.len(),
        bev.w,
        bev.h,
        lit,
        pipeline.bev_config().cell_m()
    );

    let t = Instant::now();
    let d = pipeline.embed_image(&bev)?;
    let ms = t.elapsed().as_secs_f64() * 1e3;
    let head: Vec<String> = d.iter().take(8).map(|v| format!("{v:+.5}")).collect();
    println!("descriptor[0..8]: {}", head.join(" "));
    println!(
        "|d| = {:.6}, embedded in {ms:.2} ms (first run, includes warm-up)",
        d.iter().map(|v| v * v).sum::<f32>().sqrt()
    );
    Ok(())
}
