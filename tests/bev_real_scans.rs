//! BEV projection and readers on the real scans of the shared data
//! directory (KITTI HDL-64E and NCLT HDL-32E).

mod common;
use common::shared;

use edgelpr::bev::{project, BevConfig, BevMode};
use edgelpr::pointcloud::{read_kitti_bin_file, read_nclt_bin_file, read_pcd};

#[test]
fn kitti_scan_projects_sensibly() {
    let Some(d) = shared("EDGELPR_DATA", "data", "kitti_scan") else {
        return;
    };
    let pc = read_kitti_bin_file(&d.join("scans/kitti/000094.bin")).unwrap();
    assert!(pc.len() > 100_000, "{}", pc.len());
    assert!(pc.intensity.iter().all(|v| (0.0..=1.0).contains(v)));
    let cfg = BevConfig::default();
    let img = project(&pc, &cfg);
    assert_eq!((img.width, img.height), (256, 256));
    let lit = img.data.iter().filter(|&&v| v > 0.0).count();
    assert!(lit > 5_000, "{lit} lit cells");
    // Dense ring of returns around the sensor at the image centre.
    let dens = project(
        &pc,
        &BevConfig {
            mode: BevMode::Density { cap: 10.0 },
            ..cfg.clone()
        },
    );
    let c = 128;
    let centre: f32 = (c - 8..c + 8)
        .flat_map(|r| (c - 8..c + 8).map(move |k| (r, k)))
        .map(|(r, k)| dens.data[r * 256 + k])
        .sum();
    let corner: f32 = (0..16)
        .flat_map(|r| (0..16).map(move |k| (r, k)))
        .map(|(r, k)| dens.data[r * 256 + k])
        .sum();
    assert!(centre > corner, "centre {centre} corner {corner}");
    // z filter removes points
    let ground = project(
        &pc,
        &BevConfig {
            z_max: Some(-1.0),
            ..cfg
        },
    );
    assert!(ground.data.iter().filter(|&&v| v > 0.0).count() < lit);
    // Speed report (the real number comes from benches/bev.rs): best of 50.
    let mut best = std::time::Duration::MAX;
    for _ in 0..50 {
        let t = std::time::Instant::now();
        std::hint::black_box(project(std::hint::black_box(&pc), &BevConfig::default()));
        best = best.min(t.elapsed());
    }
    println!("project: {} points, best {:?} per scan", pc.len(), best);
}

#[cfg(feature = "png")]
#[test]
fn kitti_bev_png_writes_and_reads_back() {
    let Some(d) = shared("EDGELPR_DATA", "data", "kitti_png") else {
        return;
    };
    let pc = read_kitti_bin_file(&d.join("scans/kitti/000095.bin")).unwrap();
    let img = project(
        &pc,
        &BevConfig {
            size: 151,
            range_m: 30.2,
            mode: BevMode::Density { cap: 10.0 },
            ..Default::default()
        },
    );
    let out = std::env::temp_dir().join(format!("edgelpr-bev-{}.png", std::process::id()));
    img.write_png(&out).unwrap();
    let back = edgelpr::image::load_png(&out).unwrap();
    assert_eq!((back.w, back.h), (151, 151));
    assert_eq!(back.to_u8(), img.to_u8());
    let _ = std::fs::remove_file(&out);
}

#[test]
fn nclt_scan_reads() {
    let Some(d) = shared("EDGELPR_DATA", "data", "nclt_scan") else {
        return;
    };
    let pc = read_nclt_bin_file(&d.join("scans/nclt/1326652795280148.bin")).unwrap();
    assert_eq!(pc.len() + pc.skipped_nonfinite, 23_546);
    // z up after negation: buildings and trees reach well above the sensor,
    // while (on a flat campus) nothing lies far below it.
    let above = pc.z.iter().filter(|&&z| z > 5.0).count();
    let below = pc.z.iter().filter(|&&z| z < -5.0).count();
    assert!(
        above > 1000 && below < pc.len() / 100,
        "{above} above, {below} below"
    );
    let img = project(&pc, &BevConfig::default());
    assert!(img.data.iter().filter(|&&v| v > 0.0).count() > 1000);
}

#[test]
fn kitti_scan_as_pcd_matches_bin() {
    let Some(d) = shared("EDGELPR_DATA", "data", "kitti_pcd") else {
        return;
    };
    let pc = read_kitti_bin_file(&d.join("scans/kitti/000094.bin")).unwrap();
    let n = pc.len();
    let mut b = format!(
        "VERSION 0.7\nFIELDS x y z intensity\nSIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 1\nWIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA binary\n"
    )
    .into_bytes();
    for i in 0..n {
        for v in [pc.x[i], pc.y[i], pc.z[i], pc.intensity[i]] {
            b.extend(v.to_le_bytes());
        }
    }
    let back = read_pcd(&b).unwrap();
    assert_eq!(back, pc);
}
