//! The library API a robot links, end to end on the tiny fixtures (always) and on the
//! shared real data and trained weights (when present; required under `CI=true`).

mod common;
use common::shared;

use edgelpr::bev::{project, BevConfig};
use edgelpr::image::{resize_bilinear, to_nchw, GrayImage, InputNorm};
use edgelpr::pipeline::bevplace_config;
use edgelpr::pointcloud::{PointCloud, PointFormat};
use edgelpr::{Engine, EngineOptions, ErrorKind, Model, Pipeline, PipelineOptions, Precision};
use std::path::PathBuf;

fn tiny() -> Model {
    let p = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/tiny_shufflenet_v2.safetensors");
    Model::load(p).unwrap_or_else(|e| panic!("{e}"))
}

fn image(w: usize, h: usize, seed: usize) -> GrayImage {
    GrayImage {
        w,
        h,
        data: (0..w * h)
            .map(|i| ((i * 31 + seed * 17) % 97) as f32 / 97.0)
            .collect(),
    }
}

fn dist(a: &[f32], b: &[f32]) -> f32 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y) * (x - y))
        .sum::<f32>()
        .sqrt()
}

#[test]
fn embed_image_is_resize_normalise_embed() {
    let model = tiny();
    let norm = InputNorm {
        scale: 1.0 / 255.0,
        mean: 0.1,
        std: 0.5,
    };
    let img = image(90, 70, 1);
    for channels in [1, 3] {
        let mut e = Engine::new(
            &model,
            EngineOptions {
                in_channels: channels,
                ..EngineOptions::new(64)
            },
        )
        .unwrap();
        let got = e.embed_image(&img, &norm).unwrap();
        let input = to_nchw(&[resize_bilinear(&img, 64, 64)], channels, &norm).unwrap();
        let want = e.embed(&input).unwrap();
        assert_eq!(got, want, "{channels} channels");
    }
    // 1 and 3 channels agree (the first convolution is summed over channels).
    let mut e1 = Engine::new(
        &model,
        EngineOptions {
            in_channels: 1,
            ..EngineOptions::new(64)
        },
    )
    .unwrap();
    let mut e3 = Engine::new(&model, EngineOptions::new(64)).unwrap();
    let d1 = e1.embed_image(&img, &norm).unwrap().l2;
    let d3 = e3.embed_image(&img, &norm).unwrap().l2;
    assert!(dist(&d1, &d3) < 1e-4, "{}", dist(&d1, &d3));
}

#[test]
fn batch_of_images_matches_one_by_one() {
    let model = tiny();
    let norm = InputNorm::default();
    let imgs = [image(64, 64, 1), image(32, 48, 2), image(100, 100, 3)];
    let mut batch = Engine::new(
        &model,
        EngineOptions {
            batch: 3,
            in_channels: 1,
            threads: 2,
            ..EngineOptions::new(64)
        },
    )
    .unwrap();
    let all = batch.embed_images(&imgs, &norm).unwrap();
    assert_eq!((all.n, all.d), (3, 32));
    let mut one = Engine::new(
        &model,
        EngineOptions {
            in_channels: 1,
            ..EngineOptions::new(64)
        },
    )
    .unwrap();
    for (i, img) in imgs.iter().enumerate() {
        let d = one.embed_image(img, &norm).unwrap().l2;
        assert!(dist(&d, &all.l2[i * 32..(i + 1) * 32]) < 1e-5);
    }
    let e = batch.embed_images(&imgs[..2], &norm).unwrap_err();
    assert_eq!(e.kind, ErrorKind::InvalidInput);
    assert!(e.message.contains("batch 3"), "{}", e.message);
    let bad = GrayImage {
        w: 4,
        h: 4,
        data: vec![0.0; 3],
    };
    assert!(one.embed_image(&bad, &norm).is_err());
}

#[test]
fn pipeline_scan_is_projection_then_image() {
    let model = tiny();
    let cfg = BevConfig {
        size: 80, // resized to 64 by the pipeline
        range_m: 20.0,
        ..BevConfig::default()
    };
    let mut p = Pipeline::new(
        &model,
        PipelineOptions {
            bev: Some(cfg.clone()),
            threads: 2,
            ..Default::default()
        },
    )
    .unwrap();
    assert_eq!((p.dim(), p.input_size()), (32, (64, 64)));
    let mut scan = PointCloud::default();
    for k in 0..5000 {
        let a = k as f32 * 0.00125;
        scan.push(12.0 * a.cos(), 8.0 * a.sin(), 0.5, (k % 10) as f32 / 10.0);
    }
    let via_scan = p.embed_scan(&scan).unwrap();
    let via_image = p.embed_image(&project(&scan, &cfg).into_gray()).unwrap();
    assert_eq!(via_scan, via_image);
    assert!((via_scan.iter().map(|v| v * v).sum::<f32>() - 1.0).abs() < 1e-4);
    // Default projection: BEVPlace at the input size.
    let p = Pipeline::new(&model, PipelineOptions::default()).unwrap();
    assert_eq!(p.bev_config(), &bevplace_config(64));
}

#[test]
fn errors_are_one_type_with_a_kind() {
    let model = tiny();
    let e = Model::load("/nonexistent/model.safetensors").unwrap_err();
    assert_eq!(e.kind, ErrorKind::InvalidFile);
    // f16 runs; int8 needs a calibrated model, which this one is not.
    let f16 = PipelineOptions {
        precision: Precision::F16,
        ..Default::default()
    };
    assert!(Pipeline::new(&model, f16).is_ok());
    let int8 = PipelineOptions {
        precision: Precision::Int8,
        ..Default::default()
    };
    let e = Pipeline::new(&model, int8)
        .err()
        .expect("an f32 model has no int8 plan");
    assert_eq!(e.kind, ErrorKind::InvalidInput, "{}", e.message);
    assert!(e.message.contains("quantised model"), "{}", e.message);
    let e = Pipeline::new(
        &model,
        PipelineOptions {
            bev: Some(BevConfig {
                size: 0,
                ..BevConfig::default()
            }),
            ..Default::default()
        },
    )
    .err()
    .unwrap();
    assert_eq!(e.kind, ErrorKind::InvalidInput);
    // Reader errors convert into edgelpr::Error, keeping the file name.
    let mut p = Pipeline::new(&model, PipelineOptions::default()).unwrap();
    let e = p
        .embed_scan_file("/nonexistent/000000.bin", PointFormat::Kitti)
        .unwrap_err();
    assert_eq!(e.kind, ErrorKind::InvalidFile);
    assert!(
        e.message.contains("/nonexistent/000000.bin"),
        "{}",
        e.message
    );
    let e: edgelpr::Error = PointFormat::Kitti.read(&[0u8; 15]).unwrap_err().into();
    assert_eq!(e.kind, ErrorKind::InvalidFile);
}

/// The trained model on real scans: two consecutive KITTI scans are the same place,
/// the NCLT scan (another city, another LiDAR) is not.
#[test]
fn trained_model_on_real_scans() {
    let t = "trained_model_on_real_scans";
    let (Some(data), Some(trained)) = (
        shared("EDGELPR_DATA", "data", t),
        shared("EDGELPR_TRAINED", "trained", t),
    ) else {
        return;
    };
    let model = Model::load(trained.join("shufflenet_v2_kitti00.safetensors")).unwrap();
    let mut p = Pipeline::new(
        &model,
        PipelineOptions {
            threads: 2,
            ..Default::default()
        },
    )
    .unwrap();
    let a = p
        .embed_scan_file(data.join("scans/kitti/000094.bin"), PointFormat::Kitti)
        .unwrap();
    let b = p
        .embed_scan_file(data.join("scans/kitti/000095.bin"), PointFormat::Kitti)
        .unwrap();
    let c = p
        .embed_scan_file(
            data.join("scans/nclt/1326652795280148.bin"),
            PointFormat::Nclt,
        )
        .unwrap();
    let (ab, ac) = (dist(&a, &b), dist(&a, &c));
    println!("{t}: KITTI 94-95 {ab:.4}, KITTI-NCLT {ac:.4}");
    assert!(ab < ac, "consecutive scans {ab} vs other place {ac}");
}
