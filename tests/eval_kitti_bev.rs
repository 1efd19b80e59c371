//! End to end on the real BEVPlace KITTI images: open `kitti-bev:05` and
//! `kitti-bev:06`, embed every frame with a naive "network" (the image
//! downsampled to 16x16, flattened, L2-normalised), and run the split
//! protocol. The query counts must match the data README (a check of the
//! protocol, not of the embedder); the embedder's Recall@1 is printed.

#![cfg(feature = "png")]

mod common;
use common::shared;

use edgelpr::dataset::{Dataset, DatasetSpec};
use edgelpr::eval::{evaluate, Embedder, EvalOptions, Protocol, ProtocolResult};
use edgelpr::retrieval::Storage;

/// The input image itself, 16x16, as the descriptor.
struct Thumbnail;

impl Embedder for Thumbnail {
    fn dim(&self) -> usize {
        256
    }
    fn input_size(&self) -> (usize, usize) {
        (16, 16)
    }
    fn embed_batch(
        &self,
        images: &[f32],
        n: usize,
        h: usize,
        w: usize,
    ) -> Result<Vec<f32>, String> {
        assert_eq!(images.len(), n * h * w);
        let mut out = images.to_vec();
        for row in out.chunks_exact_mut(h * w) {
            let norm = row.iter().map(|v| v * v).sum::<f32>().sqrt().max(1e-12);
            row.iter_mut().for_each(|v| *v /= norm);
        }
        Ok(out)
    }
}

fn run(seq: &str, db_size: usize, want_total: usize, want_match: usize) {
    let Some(dir) = shared("EDGELPR_DATA", "data", &format!("kitti_bev_{seq}")) else {
        return;
    };
    let spec: DatasetSpec = format!("kitti-bev:{}", dir.join("kitti_bev").join(seq).display())
        .parse()
        .unwrap();
    let ds = Dataset::open(&spec).unwrap();
    let proto = Protocol::Split {
        db_size,
        gap: 200,
        pos_dist: 5.0,
    };
    let mut calls = 0;
    let rep = evaluate(
        &Thumbnail,
        &ds,
        &proto,
        &EvalOptions::default(),
        &mut |done, total| {
            calls += 1;
            assert!(done <= total);
        },
    )
    .unwrap();
    assert!(calls > 0);
    let ProtocolResult::Retrieval(r) = &rep.result else {
        panic!("split gives retrieval metrics")
    };
    assert_eq!(
        (r.queries_total, r.queries_with_match),
        (want_total, want_match)
    );
    let r1 = r.recall(1).unwrap();
    let r20 = r.recall(20).unwrap();
    assert!(r1 > 0.0 && r1 <= r20 && r20 <= 1.0);
    assert!(r.max_f1 > 0.0 && r.pr_auc > 0.0 && r.pr_auc <= r1 + 1e-9);
    println!(
        "kitti_bev/{seq} thumbnail-16x16: {} {}/{} queries with a match, R@1 {:.4} R@5 {:.4} R@10 {:.4} R@20 {:.4} MRR {:.4} maxF1 {:.4} AP {:.4} ({:.1} frames/s)",
        spec,
        r.queries_with_match,
        r.queries_total,
        r1,
        r.recall(5).unwrap(),
        r.recall(10).unwrap(),
        r20,
        r.mrr,
        r.max_f1,
        r.pr_auc,
        rep.frames as f64 / rep.embed_seconds
    );
    // The compressed indexes must give (nearly) the same answer.
    let desc =
        edgelpr::eval::embed_dataset(&Thumbnail, &ds, &EvalOptions::default(), &mut |_, _| {})
            .unwrap();
    for st in [Storage::F16, Storage::I8] {
        let q = edgelpr::eval::split_protocol(&desc, 256, ds.poses_xy(), db_size, 200, 5.0, st)
            .unwrap();
        let q1 = q.recall(1).unwrap();
        println!("kitti_bev/{seq} storage {}: R@1 {q1:.4}", st.name());
        assert_eq!(q.queries_with_match, want_match);
        assert!((q1 - r1).abs() < 0.02, "{st:?}: {q1} vs {r1}");
    }
    assert!(rep.to_json().contains("\"protocol\":\"split\""));
}

#[test]
fn kitti_bev_06_split() {
    run("06", 600, 301, 270);
}

#[test]
fn kitti_bev_05_split() {
    run("05", 1000, 1561, 446);
}

#[test]
fn kitti_bev_06_online() {
    let Some(dir) = shared("EDGELPR_DATA", "data", "kitti_bev_06_online") else {
        return;
    };
    let ds = Dataset::open(&DatasetSpec::KittiBev(dir.join("kitti_bev/06"))).unwrap();
    let proto = Protocol::Online {
        exclusion: 100,
        pos_dist: 5.0,
    };
    let rep = evaluate(
        &Thumbnail,
        &ds,
        &proto,
        &EvalOptions::default(),
        &mut |_, _| {},
    )
    .unwrap();
    let ProtocolResult::Online(r) = &rep.result else {
        panic!("online result")
    };
    assert_eq!(r.queries_total, ds.len() - 101);
    assert!(r.queries_with_match > 0 && r.max_f1 > 0.0);
    println!(
        "kitti_bev/06 online (exclusion 100): {}/{} revisits, R@1 {:.4} maxF1 {:.4} AP {:.4}",
        r.queries_with_match, r.queries_total, r.recall_at_1, r.max_f1, r.pr_auc
    );
}
