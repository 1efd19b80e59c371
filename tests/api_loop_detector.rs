//! The streaming loop detector against the batch evaluation code, and on KITTI 06 with
//! the trained weights (when the shared data is present; required under `CI=true`).

mod common;
use common::shared;

use edgelpr::dataset::{Dataset, DatasetSpec};
use edgelpr::eval::online_protocol;
use edgelpr::image::GrayImage;
use edgelpr::retrieval::Storage;
use edgelpr::{LoopDetector, LoopDetectorOptions, Model, Pipeline, PipelineOptions};
use std::path::PathBuf;

#[test]
fn push_bev_equals_embedding_then_push_descriptor() {
    let model = Model::load(
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/tiny_resnet18.safetensors"),
    )
    .unwrap();
    let opts = LoopDetectorOptions {
        exclude_recent: 2,
        max_distance: f32::INFINITY,
        top_k: 3,
        storage: Storage::F16,
    };
    let mut with_model =
        LoopDetector::from_model(&model, PipelineOptions::default(), opts).unwrap();
    let mut bare = LoopDetector::descriptors_only(model.descriptor_dim(), opts).unwrap();
    let mut p = Pipeline::new(&model, PipelineOptions::default()).unwrap();
    for i in 0..12usize {
        let img = GrayImage {
            w: 64,
            h: 64,
            data: (0..4096)
                .map(|k| ((k * (i % 5 + 1)) % 11) as f32 / 11.0)
                .collect(),
        };
        let a = with_model.push_bev(&img).unwrap();
        let b = bare.push_descriptor(&p.embed_image(&img).unwrap()).unwrap();
        assert_eq!(a, b, "frame {i}");
        // Excluded: the 2 most recent frames; at most top_k, nearest first.
        assert_eq!(a.len(), i.saturating_sub(2).min(3), "frame {i}");
        assert!(a.iter().all(|c| c.frame + 2 < i));
        assert!(a.windows(2).all(|w| w[0].distance <= w[1].distance));
        if i >= 7 {
            // Period 5: frames i - 5, i - 10, ... are the same image; ties go to the
            // older frame.
            assert_eq!(a[0].frame, i % 5, "frame {i}");
            assert!(a[0].distance < 1e-3);
        }
    }
    assert_eq!(with_model.len(), 12);
    // Nothing to embed with.
    assert!(bare.push_bev(&GrayImage::zeros(64, 64)).is_err());
    assert_eq!(bare.len(), 12);
}

/// With no threshold the detector's top-1 is the online protocol's; with the default
/// threshold it finds loops on KITTI 06 at high precision.
#[test]
fn kitti06_matches_online_protocol_and_finds_true_loops() {
    let t = "kitti06_matches_online_protocol_and_finds_true_loops";
    let (Some(data), Some(trained)) = (
        shared("EDGELPR_DATA", "data", t),
        shared("EDGELPR_TRAINED", "trained", t),
    ) else {
        return;
    };
    let model = Model::load(trained.join("shufflenet_v2_kitti00.safetensors")).unwrap();
    let ds = Dataset::open(&DatasetSpec::KittiBev(data.join("kitti_bev/06"))).unwrap();
    let mut p = Pipeline::new(
        &model,
        PipelineOptions {
            threads: 2,
            ..Default::default()
        },
    )
    .unwrap();
    let d = p.dim();
    let mut desc = Vec::with_capacity(ds.len() * d);
    for i in 0..ds.len() {
        let img = ds.load_bev(i, p.bev_config(), (151, 151)).unwrap();
        desc.extend(p.embed_image(&img).unwrap());
    }
    let poses = ds.poses_xy();
    let geo = |a: usize, b: usize| {
        let (p, q) = (poses[a], poses[b]);
        ((p.0 - q.0).powi(2) + (p.1 - q.1).powi(2)).sqrt()
    };
    let exclusion = 100;
    let online = online_protocol(&desc, d, poses, exclusion, 5.0, Storage::F32).unwrap();

    let run = |max_distance: f32| {
        let opts = LoopDetectorOptions {
            exclude_recent: exclusion,
            max_distance,
            ..Default::default()
        };
        let mut det = LoopDetector::descriptors_only(d, opts).unwrap();
        let (mut found, mut correct) = (0, 0);
        for (i, row) in desc.chunks_exact(d).enumerate() {
            if let Some(c) = det.push_descriptor(row).unwrap().first() {
                found += 1;
                correct += usize::from(geo(i, c.frame) < 5.0);
            }
        }
        (found, correct)
    };
    let (found, correct) = run(f32::INFINITY);
    assert_eq!(found, online.queries_total);
    let recall = correct as f64 / online.queries_with_match as f64;
    assert!(
        (recall - online.recall_at_1).abs() < 1e-12,
        "{recall} vs {}",
        online.recall_at_1
    );

    let (found, correct) = run(LoopDetectorOptions::default().max_distance);
    let precision = correct as f64 / found as f64;
    println!(
        "{t}: online R@1 {:.3}; default threshold: {found} loops, {correct} true ({:.1}%)",
        online.recall_at_1,
        100.0 * precision
    );
    assert!(found >= 120, "{found} loops");
    assert!(precision >= 0.9, "precision {precision}");
}
