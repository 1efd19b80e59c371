//! Shared helpers for integration tests: where fixtures are, and how to compare.
#![allow(dead_code)]

use edgelpr_weights::WeightFile;
use std::path::PathBuf;

/// The tiny fixtures shipped with the repository.
pub fn tiny_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures")
}

/// The full-size fixtures: `EDGELPR_FIXTURES`, or `None` (the caller prints that it
/// skipped). Under `CI=true` a missing directory is a failure.
pub fn full_dir(test: &str) -> Option<PathBuf> {
    let ci = std::env::var("CI").map(|v| v == "true").unwrap_or(false);
    match std::env::var_os("EDGELPR_FIXTURES") {
        Some(d) if PathBuf::from(&d).join("index.json").exists() => Some(PathBuf::from(d)),
        Some(d) => {
            assert!(
                !ci,
                "{test}: EDGELPR_FIXTURES={d:?} holds no index.json (CI=true)"
            );
            println!("{test}: skipped, EDGELPR_FIXTURES={d:?} has no index.json");
            None
        }
        None => {
            assert!(
                !ci,
                "{test}: EDGELPR_FIXTURES is not set (CI=true requires the full-size fixtures)"
            );
            println!("{test}: skipped (set EDGELPR_FIXTURES to ../shared/fixtures to run it)");
            None
        }
    }
}

/// An f32 tensor of a golden file with its shape.
pub fn golden(file: &WeightFile, name: &str) -> (Vec<usize>, Vec<f32>) {
    let t = file.tensor(name).unwrap_or_else(|e| panic!("{e}"));
    (
        t.shape.to_vec(),
        t.to_f32_vec().unwrap_or_else(|e| panic!("{e}")),
    )
}

/// `max |a - b| / max |b|`.
pub fn rel_max_abs(a: &[f32], b: &[f32]) -> f64 {
    assert_eq!(a.len(), b.len());
    let num = a
        .iter()
        .zip(b)
        .map(|(x, y)| (*x as f64 - *y as f64).abs())
        .fold(0.0, f64::max);
    let den = b.iter().map(|y| (*y as f64).abs()).fold(0.0, f64::max);
    num / den.max(1e-30)
}

/// Cosine similarity of each of the `rows` rows of length `d`; returns the smallest.
pub fn min_row_cosine(a: &[f32], b: &[f32], d: usize) -> f64 {
    a.chunks(d)
        .zip(b.chunks(d))
        .map(|(x, y)| {
            let dot: f64 = x.iter().zip(y).map(|(p, q)| *p as f64 * *q as f64).sum();
            let nx: f64 = x.iter().map(|p| (*p as f64).powi(2)).sum::<f64>().sqrt();
            let ny: f64 = y.iter().map(|q| (*q as f64).powi(2)).sum::<f64>().sqrt();
            dot / (nx * ny).max(1e-30)
        })
        .fold(f64::INFINITY, f64::min)
}

/// The fixture entries of `index.json` as (model file, golden file) names, read with a
/// tiny ad-hoc scan (no JSON dependency): every `"file": "X"` / `"golden": "Y"` pair.
pub fn index_entries(dir: &std::path::Path) -> Vec<(String, String)> {
    let text = std::fs::read_to_string(dir.join("index.json")).expect("index.json");
    let grab = |key: &str| -> Vec<String> {
        text.split(&format!("\"{key}\""))
            .skip(1)
            .filter_map(|s| s.split('"').nth(1).map(str::to_string))
            .collect()
    };
    grab("file").into_iter().zip(grab("golden")).collect()
}

/// A directory of the shared material: `$var`, else `../shared/<sub>` beside the crate.
/// `None` (the caller's test is skipped, and says so) when it is absent; under
/// `CI=true` absence is a failure.
pub fn shared(var: &str, sub: &str, test: &str) -> Option<PathBuf> {
    let dir = std::env::var_os(var).map(PathBuf::from).unwrap_or_else(|| {
        PathBuf::from(env!("CARGO_MANIFEST_DIR"))
            .join("../shared")
            .join(sub)
    });
    if dir.exists() {
        return Some(dir);
    }
    let ci = std::env::var("CI").map(|v| v == "true").unwrap_or(false);
    assert!(
        !ci,
        "{test}: {} not found (set {var}; CI=true requires it)",
        dir.display()
    );
    println!("{test}: skipped ({} not found; set {var})", dir.display());
    None
}

/// A BEV-like NCHW batch (`bench::bev_like_input`) whose third channel is halved, so
/// its channels are not one image replicated: plans with and without the 1-channel
/// first conv (`Plan::mono`, which plans keeping every tensor do not have) then run
/// the same kernels.
pub fn unreplicated_input(batch: usize, size: usize, seed: u64) -> Vec<f32> {
    let mut x = edgelpr::bench::bev_like_input(batch, size, seed);
    let plane = size * size;
    for img in x.chunks_exact_mut(3 * plane) {
        for v in &mut img[2 * plane..] {
            *v *= 0.5;
        }
    }
    x
}
