//! BEV projection speed on the real KITTI scan (`scans/kitti/000094.bin`,
//! ~121k points). Data directory: `EDGELPR_DATA`, else `../shared/data`
//! relative to the crate root; the benchmark is skipped when absent.

use criterion::{black_box, Criterion};
use edgelpr::bev::{project, BevConfig, BevMode};
use edgelpr::pointcloud::read_kitti_bin_file;
use std::path::PathBuf;

fn data_dir() -> Option<PathBuf> {
    let p = match std::env::var_os("EDGELPR_DATA") {
        Some(p) => PathBuf::from(p),
        None => PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../shared/data"),
    };
    p.is_dir().then_some(p)
}

fn main() {
    let Some(dir) = data_dir() else {
        eprintln!("skipped: no EDGELPR_DATA / ../shared/data");
        return;
    };
    let pc = read_kitti_bin_file(&dir.join("scans/kitti/000094.bin")).expect("KITTI scan");
    let mut c = Criterion::default().configure_from_args();
    let mut g = c.benchmark_group(format!("bev_project_{}pts", pc.len()));
    for (name, mode) in [
        ("intensity", BevMode::Intensity),
        ("density", BevMode::Density { cap: 10.0 }),
    ] {
        let cfg = BevConfig {
            mode,
            ..BevConfig::default()
        };
        g.bench_function(name, |b| {
            b.iter(|| project(black_box(&pc), black_box(&cfg)))
        });
    }
    g.finish();
    c.final_summary();
}
