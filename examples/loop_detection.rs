//! The streaming [`LoopDetector`] over a KITTI BEV sequence, frame by frame as a robot
//! would run it, checked against the ground-truth poses.
//!
//! ```sh
//! cargo run --example loop_detection --release -- [MODEL] [SEQUENCE_DIR] [MAX_DISTANCE] [EXCLUDE_RECENT]
//! ```
//!
//! Defaults (run from the repository root): the trained ShuffleNetV2
//! (`$EDGELPR_TRAINED` or `../shared/trained`), KITTI 06 BEV images
//! (`$EDGELPR_DATA` or `../shared/data`, `kitti_bev/06`), and the library's
//! [`LoopDetectorOptions`] defaults: max distance 0.12 (calibrated with this example on
//! KITTI 05, precision 99% there, so 06 is a held-out check) and exclude the 100 most
//! recent frames (10 s at 10 Hz).
//!
//! Prints each loop closure found (frame, matched earlier frame, descriptor distance,
//! distance between the two poses) and whether it is true: the two poses are within
//! 5 m. At the end: loops found, true positives, precision, and the recall over the
//! frames that have a true revisit among the frames the detector may search.
//! Needs the `png` feature (default).

use edgelpr::dataset::{Dataset, DatasetSpec};
use edgelpr::{Error, LoopDetector, LoopDetectorOptions, Model, PipelineOptions};
use std::path::PathBuf;
use std::time::Instant;

const TRUE_LOOP_M: f64 = 5.0;

fn shared(var: &str, sub: &str) -> PathBuf {
    std::env::var_os(var)
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from("../shared").join(sub))
}

fn main() {
    if let Err(e) = run() {
        eprintln!("loop_detection: error: {e}");
        std::process::exit(1);
    }
}

fn run() -> Result<(), Error> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let model_path = args.first().map(PathBuf::from).unwrap_or_else(|| {
        shared("EDGELPR_TRAINED", "trained").join("shufflenet_v2_kitti00.safetensors")
    });
    let seq = args
        .get(1)
        .map(PathBuf::from)
        .unwrap_or_else(|| shared("EDGELPR_DATA", "data").join("kitti_bev/06"));
    let defaults = LoopDetectorOptions::default();
    let max_distance: f32 = match args.get(2) {
        Some(a) => a
            .parse()
            .map_err(|_| Error::input("MAX_DISTANCE must be a number"))?,
        None => defaults.max_distance,
    };
    let exclude_recent: usize = match args.get(3) {
        Some(a) => a
            .parse()
            .map_err(|_| Error::input("EXCLUDE_RECENT must be a whole number"))?,
        None => defaults.exclude_recent,
    };

    let model = Model::load(&model_path)?;
    let ds = Dataset::open(&DatasetSpec::KittiBev(seq.clone()))?;
    let opts = LoopDetectorOptions {
        exclude_recent,
        max_distance,
        top_k: 1,
        ..defaults
    };
    let mut det = LoopDetector::from_model(
        &model,
        PipelineOptions {
            threads: 2,
            ..Default::default()
        },
        opts,
    )?;
    let input = det.pipeline().map(|p| p.input_size()).unwrap_or((0, 0));
    let bev = det
        .pipeline()
        .map(|p| p.bev_config().clone())
        .unwrap_or_default();
    println!(
        "{}: {} frames; model {} (d = {}); exclude the {exclude_recent} most recent frames, max distance {max_distance}",
        seq.display(),
        ds.len(),
        model_path.display(),
        det.dim()
    );

    let poses = ds.poses_xy();
    let geo = |a: usize, b: usize| {
        let (p, q) = (poses[a], poses[b]);
        ((p.0 - q.0).powi(2) + (p.1 - q.1).powi(2)).sqrt()
    };
    let (mut found, mut true_pos, mut revisits, mut revisits_found) = (0, 0, 0, 0);
    let t0 = Instant::now();
    for i in 0..ds.len() {
        let img = ds.load_bev(i, &bev, (input.1, input.0))?;
        let candidates = det.push_bev(&img)?;
        // Ground truth: does frame i revisit a frame the detector may search?
        let searchable = i.saturating_sub(exclude_recent);
        let revisit = (0..searchable).any(|j| geo(i, j) < TRUE_LOOP_M);
        revisits += usize::from(revisit);
        if let Some(c) = candidates.first() {
            let m = geo(i, c.frame);
            let ok = m < TRUE_LOOP_M;
            found += 1;
            true_pos += usize::from(ok);
            revisits_found += usize::from(ok && revisit);
            println!(
                "loop: frame {i:4} -> frame {:4}  distance {:.3}  poses {m:6.1} m apart  {}",
                c.frame,
                c.distance,
                if ok { "true" } else { "FALSE" }
            );
        }
    }
    let secs = t0.elapsed().as_secs_f64();
    let pct = |a: usize, b: usize| {
        if b > 0 {
            100.0 * a as f64 / b as f64
        } else {
            0.0
        }
    };
    println!(
        "{found} loops found, {true_pos} true (poses within {TRUE_LOOP_M} m): precision {:.1}%",
        pct(true_pos, found)
    );
    println!(
        "{revisits} frames revisit a searchable place; {revisits_found} of them found: recall {:.1}%",
        pct(revisits_found, revisits)
    );
    println!(
        "{} frames in {secs:.1} s ({:.1} ms per frame: PNG decode, embed, search)",
        ds.len(),
        1e3 * secs / ds.len().max(1) as f64
    );
    Ok(())
}
