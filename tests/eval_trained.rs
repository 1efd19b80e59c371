//! The whole place-recognition path on real data with the really trained weights:
//! BEV PNGs of KITTI 06 -> engine -> index -> BEVPlace's split protocol must give the
//! Recall@1 PyTorch gets with the same weights (`../shared/trained/README.md`: 0.933).

mod common;
use common::shared;

use edgelpr::dataset::{Dataset, DatasetSpec};
use edgelpr::embedder::ModelEmbedder;
use edgelpr::eval::{evaluate, EvalOptions, Protocol, ProtocolResult};
use edgelpr::image::InputNorm;
use edgelpr::{EngineOptions, Model};

#[test]
fn trained_shufflenet_matches_pytorch_recall_on_kitti06() {
    let t = "trained_shufflenet_matches_pytorch_recall_on_kitti06";
    let (Some(data), Some(trained)) = (
        shared("EDGELPR_DATA", "data", t),
        shared("EDGELPR_TRAINED", "trained", t),
    ) else {
        return;
    };
    let model = Model::load(trained.join("shufflenet_v2_kitti00.safetensors"))
        .unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(model.input_size(), 151);
    let spec: DatasetSpec = format!("kitti-bev:{}", data.join("kitti_bev/06").display())
        .parse()
        .unwrap();
    let ds = Dataset::open(&spec).unwrap_or_else(|e| panic!("{e}"));
    let emb = ModelEmbedder::new(
        &model,
        EngineOptions {
            threads: 2,
            ..EngineOptions::new(151)
        },
    );
    let opts = EvalOptions {
        norm: InputNorm::from_metadata(model.metadata()).unwrap(),
        ..EvalOptions::default()
    };
    let report = evaluate(
        &emb,
        &ds,
        &Protocol::Split {
            db_size: 600,
            gap: 200,
            pos_dist: 5.0,
        },
        &opts,
        &mut |_, _| {},
    )
    .unwrap_or_else(|e| panic!("{e}"));
    let ProtocolResult::Retrieval(r) = report.result else {
        panic!("split gives retrieval metrics")
    };
    let r1 = r.recall_at[0].1;
    println!("KITTI 06, trained ShuffleNetV2, f32: {} queries with a match, R@1 {r1:.4} (PyTorch: 0.933)", r.queries_with_match);
    assert_eq!(r.queries_with_match, 270);
    assert!(
        (r1 - 0.933).abs() <= 0.004,
        "R@1 {r1} differs from PyTorch's 0.933"
    );
}
