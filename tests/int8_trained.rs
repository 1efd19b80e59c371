//! int8 accuracy on real data with the really trained weights: calibrate on 64 evenly
//! spaced KITTI 05 BEV frames, evaluate Recall@1 on KITTI 06 (BEVPlace split protocol)
//! and the mean cosine between int8 and f32 descriptors. PyTorch's int8 collapses on
//! the MobileNetV3 (cosine ~0.2); this must not (`../shared/trained/README.md`).

mod common;
use common::shared;

use edgelpr::dataset::{Dataset, DatasetSpec};
use edgelpr::embedder::ModelEmbedder;
use edgelpr::eval::{evaluate, Embedder, EvalOptions, Protocol, ProtocolResult};
use edgelpr::image::{load_png, InputNorm};
use edgelpr::quant::{self, CalibOptions, Images};
use edgelpr::{EngineOptions, Model, Precision};
use std::path::{Path, PathBuf};

fn pngs(dir: &Path) -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|x| x == "png"))
        .collect();
    v.sort();
    v
}

fn load(files: &[PathBuf], norm: &InputNorm) -> Vec<f32> {
    load_sized(files, norm, 151)
}

/// The images of `files`, resized to `size x size`, normalised.
fn load_sized(files: &[PathBuf], norm: &InputNorm, size: usize) -> Vec<f32> {
    let mut out = Vec::new();
    for f in files {
        let img = load_png(f).unwrap();
        let img = if (img.w, img.h) == (size, size) {
            img
        } else {
            edgelpr::image::resize_bilinear(&img, size, size)
        };
        let mut v = vec![0.0; img.w * img.h];
        norm.apply_into(&img, &mut v);
        out.extend(v);
    }
    out
}

/// The calibration set of every test here: 64 evenly spaced KITTI 05 BEV frames,
/// normalised and resized to `size`.
fn calibration_frames(data: &Path, norm: &InputNorm, size: usize) -> Vec<f32> {
    let cal = pngs(&data.join("kitti_bev/05/imgs"));
    let pick: Vec<PathBuf> = (0..64).map(|i| cal[i * cal.len() / 64].clone()).collect();
    load_sized(&pick, norm, size)
}

fn recall1(
    model: &Model,
    precision: Precision,
    ds: &Dataset,
    db_size: usize,
    norm: InputNorm,
) -> f64 {
    let emb = ModelEmbedder::new(
        model,
        EngineOptions {
            threads: 2,
            precision,
            ..EngineOptions::new(151)
        },
    );
    let opts = EvalOptions {
        norm,
        ..EvalOptions::default()
    };
    let p = Protocol::Split {
        db_size,
        gap: 200,
        pos_dist: 5.0,
    };
    let report = evaluate(&emb, ds, &p, &opts, &mut |_, _| {}).unwrap_or_else(|e| panic!("{e}"));
    let ProtocolResult::Retrieval(r) = report.result else {
        panic!("retrieval")
    };
    r.recall_at[0].1
}

fn run(file: &str, keep_float: &[&str], min_r1: f64, min_cos: f64) {
    let opts = CalibOptions {
        keep_float: keep_float.iter().map(|s| s.to_string()).collect(),
        ..Default::default()
    };
    if let Some(r) = run_opts(file, opts, false) {
        assert!(r.r1_06.1 >= min_r1, "{file}: int8 R@1 {}", r.r1_06.1);
        assert!(r.cos >= min_cos, "{file}: mean cosine {}", r.cos);
    }
}

/// What [`run_opts`] measured: `(f32, int8)` R@1 on 06 and the int8-vs-f32 mean cosine
/// on every 4th frame of 06 (R@1 on 05, when asked, is printed).
struct Measured {
    r1_06: (f64, f64),
    cos: f64,
}

fn run_opts(file: &str, opts: CalibOptions, with_05: bool) -> Option<Measured> {
    let t = "int8_trained";
    let (Some(data), Some(trained)) = (
        shared("EDGELPR_DATA", "data", t),
        shared("EDGELPR_TRAINED", "trained", t),
    ) else {
        return None;
    };
    let model = Model::load(trained.join(file)).unwrap_or_else(|e| panic!("{e}"));
    let norm = InputNorm::from_metadata(model.metadata()).unwrap();
    let x = calibration_frames(&data, &norm, 151);
    let t0 = std::time::Instant::now();
    let qm = quant::calibrate(
        &model,
        Images {
            data: &x,
            n: 64,
            c: 1,
            h: 151,
            w: 151,
        },
        &CalibOptions {
            threads: 2,
            ..opts.clone()
        },
        &mut |_, _| {},
    )
    .unwrap();
    let secs = t0.elapsed().as_secs_f64();
    let kept = qm.keep_float.clone();
    let q = model.clone().with_quant(qm);
    // Mean cosine over every 4th frame of 06.
    let frames: Vec<PathBuf> = pngs(&data.join("kitti_bev/06/imgs"))
        .into_iter()
        .step_by(4)
        .collect();
    let xs = load(&frames, &norm);
    let n = frames.len();
    let ef = ModelEmbedder::new(
        &model,
        EngineOptions {
            threads: 2,
            ..EngineOptions::new(151)
        },
    );
    let eq = ModelEmbedder::new(
        &q,
        EngineOptions {
            threads: 2,
            precision: Precision::Int8,
            ..EngineOptions::new(151)
        },
    );
    let d = model.descriptor_dim();
    let (mut sum, mut worst) = (0.0f64, 1.0f32);
    let per = 151 * 151;
    for c in (0..n).step_by(16) {
        let b = 16.min(n - c);
        let a = ef
            .embed_batch(&xs[c * per..(c + b) * per], b, 151, 151)
            .unwrap();
        let z = eq
            .embed_batch(&xs[c * per..(c + b) * per], b, 151, 151)
            .unwrap();
        for (u, v) in a.chunks(d).zip(z.chunks(d)) {
            let cos: f32 = u.iter().zip(v).map(|(p, q)| p * q).sum();
            sum += cos as f64;
            worst = worst.min(cos);
        }
    }
    let mean_cos = sum / n as f64;
    let r1 = |seq: &str, db: usize| {
        let spec: DatasetSpec = format!("kitti-bev:{}", data.join("kitti_bev").join(seq).display())
            .parse()
            .unwrap();
        let ds = Dataset::open(&spec).unwrap_or_else(|e| panic!("{e}"));
        (
            recall1(&model, Precision::F32, &ds, db, norm),
            recall1(&q, Precision::Int8, &ds, db, norm),
        )
    };
    let r1_06 = r1("06", 600);
    let r1_05 = with_05.then(|| r1("05", 1000));
    println!(
        "{file} ({}, auto-keep {}, in float {kept:?}, equalize {}, bias-correct {}): calibration {secs:.1} s; KITTI 06 R@1 f32 {:.4} int8 {:.4}; 05 R@1 {}; int8 vs f32 cosine mean {mean_cos:.4} min {worst:.4} over {n} frames of 06",
        opts.method,
        opts.auto_keep,
        opts.equalize,
        opts.bias_correct,
        r1_06.0,
        r1_06.1,
        r1_05.map_or("-".to_string(), |(a, b)| format!("f32 {a:.4} int8 {b:.4}")),
    );
    Some(Measured {
        r1_06,
        cos: mean_cos,
    })
}

/// Equalisation and bias correction on and off, every range method, both models,
/// KITTI 05 and 06 (prints only; slow): `cargo test --release --test int8_trained
/// options_table -- --ignored --nocapture`.
#[test]
#[ignore]
fn options_table() {
    let only = std::env::var("TABLE_MODEL").ok();
    for file in [
        "shufflenet_v2_kitti00.safetensors",
        "mobilenet_v3_large_kitti00.safetensors",
    ] {
        if only.as_deref().is_some_and(|m| !file.contains(m)) {
            continue;
        }
        for (equalize, bias_correct) in [(false, false), (true, false), (false, true), (true, true)]
        {
            run_opts(
                file,
                CalibOptions {
                    equalize,
                    bias_correct,
                    ..Default::default()
                },
                true,
            );
        }
    }
}

#[test]
fn trained_shufflenet_int8_on_kitti06() {
    run("shufflenet_v2_kitti00.safetensors", &[], 0.90, 0.95);
}

#[test]
fn trained_mobilenet_v3_int8_on_kitti06() {
    run("mobilenet_v3_large_kitti00.safetensors", &[], 0.80, 0.95);
}

/// The default calibration (equalisation + bias correction) on the trained MobileNetV3:
/// int8-vs-f32 cosine >= 0.999 on KITTI 06 (0.9915 without either; measured 0.9996)
/// and Recall@1 within a point of f32 (measured 0.815 vs 0.822; 0.815 without).
#[test]
fn trained_mobilenet_v3_default_calibration_stays_close_to_f32() {
    let Some(r) = run_opts(
        "mobilenet_v3_large_kitti00.safetensors",
        CalibOptions::default(),
        false,
    ) else {
        return;
    };
    assert!(r.cos >= 0.999, "mean cosine {}", r.cos);
    assert!(
        r.r1_06.1 >= r.r1_06.0 - 0.01,
        "KITTI 06 R@1 int8 {} f32 {}",
        r.r1_06.1,
        r.r1_06.0
    );
}

/// Every range method on both models, without equalisation or bias correction (prints
/// only): `cargo test --release --test
/// int8_trained -- --ignored --nocapture`.
#[test]
#[ignore]
fn method_sweep() {
    for file in [
        "shufflenet_v2_kitti00.safetensors",
        "mobilenet_v3_large_kitti00.safetensors",
    ] {
        for m in ["mse", "minmax", "percentile", "kl"] {
            run_opts(
                file,
                CalibOptions {
                    method: m.parse().unwrap(),
                    equalize: false,
                    bias_correct: false,
                    ..Default::default()
                },
                true,
            );
        }
    }
}

/// Diagnostics of the MobileNetV3's int8 error on KITTI 05 (prints only): mean cosine
/// to f32 with max-abs weight scales on some layers, with the stem's output range
/// scaled, and (with `SENS_ALL=1`) with each single layer kept in float:
/// `cargo test --release --test int8_trained sensitivity -- --ignored --nocapture`.
#[test]
#[ignore]
fn sensitivity() {
    let t = "sensitivity";
    let (Some(data), Some(trained)) = (
        shared("EDGELPR_DATA", "data", t),
        shared("EDGELPR_TRAINED", "trained", t),
    ) else {
        return;
    };
    let model = Model::load(trained.join("mobilenet_v3_large_kitti00.safetensors")).unwrap();
    let norm = InputNorm::from_metadata(model.metadata()).unwrap();
    let x = calibration_frames(&data, &norm, 151);
    let qm = quant::calibrate(
        &model,
        Images {
            data: &x,
            n: 64,
            c: 1,
            h: 151,
            w: 151,
        },
        &CalibOptions {
            threads: 2,
            ..Default::default()
        },
        &mut |_, _| {},
    )
    .unwrap();
    let frames: Vec<PathBuf> = pngs(&data.join("kitti_bev/05/imgs"))
        .into_iter()
        .skip(3)
        .step_by(8)
        .collect();
    let xs = load(&frames, &norm);
    let n = frames.len();
    let ef = ModelEmbedder::new(
        &model,
        EngineOptions {
            threads: 2,
            ..EngineOptions::new(151)
        },
    );
    let reference = ef.embed_batch(&xs, n, 151, 151).unwrap();
    let d = model.descriptor_dim();
    let cos = |q: &quant::QuantModel| -> f64 {
        let m = model.clone().with_quant(q.clone());
        let e = ModelEmbedder::new(
            &m,
            EngineOptions {
                threads: 2,
                precision: Precision::Int8,
                ..EngineOptions::new(151)
            },
        );
        let z = e.embed_batch(&xs, n, 151, 151).unwrap();
        reference
            .chunks(d)
            .zip(z.chunks(d))
            .map(|(u, v)| u.iter().zip(v).map(|(p, q)| (p * q) as f64).sum::<f64>())
            .sum::<f64>()
            / n as f64
    };
    println!("all int8: mean cos {:.4} over {n} frames of 05", cos(&qm));
    let requant = |pred: &dyn Fn(&str, usize) -> bool| {
        let mut q = qm.clone();
        for n in &q.graph.nodes {
            if let edgelpr::ir::Op::Conv(c) = &n.op {
                if q.layers.contains_key(&n.name) && pred(&n.name, c.weight.len() / c.oc) {
                    let l = quant::qmodel::quantise_weights(
                        &c.weight,
                        c.oc,
                        quant::WeightScales::MaxAbs,
                    );
                    q.layers.insert(n.name.clone(), l);
                }
            }
        }
        q
    };
    println!(
        "stem maxabs: mean cos {:.4}",
        cos(&requant(&|n, _| n == "features.0.0"))
    );
    println!(
        "<=32 weights/channel maxabs: mean cos {:.4}",
        cos(&requant(&|_, k| k <= 32))
    );
    println!("all maxabs: mean cos {:.4}", cos(&requant(&|_, _| true)));
    let stem = qm
        .graph
        .nodes
        .iter()
        .find(|n| n.name == "features.0.0")
        .unwrap()
        .output;
    let (lo, hi) = qm.act[stem].range();
    println!("stem output range [{lo:.3}, {hi:.3}] {:?}", qm.act[stem]);
    for f in [0.5, 0.75, 1.5, 2.0, 3.0] {
        let mut q = qm.clone();
        q.act[stem] = quant::QParams::from_range(lo, hi * f);
        println!("stem output hi x{f}: mean cos {:.4}", cos(&q));
    }
    for (i, n) in qm.graph.nodes.iter().enumerate().take(8) {
        let t = n.output;
        println!(
            "node {i} {} {:?} range {:?}",
            n.name,
            n.op.kind(),
            qm.act[t].range()
        );
    }
    if std::env::var_os("SENS_ALL").is_none() {
        return;
    }
    let mut rows = Vec::new();
    for name in qm.layers.keys() {
        let mut q = qm.clone();
        q.layers.remove(name);
        q.keep_float.push(name.clone());
        rows.push((cos(&q), name.clone()));
    }
    rows.sort_by(|a, b| b.0.partial_cmp(&a.0).unwrap());
    for (c, name) in rows.iter().take(12) {
        println!("keep {name:<28} mean cos {c:.4}");
    }
}

/// Where the int8 error of a model comes from (prints only): mean cosine to f32 on
/// every 8th frame of KITTI 06 with bias correction on, then with groups of layers kept
/// in float (stem, depthwise, squeeze-excitation, hardswish convolutions, the rest),
/// then each single layer kept in float (the 12 best). `SENS_MODEL` is the weight file
/// (default the trained MobileNetV3), calibrated on 64 frames of KITTI 05 resized to its
/// input: `SENS_MODEL=../shared/fixtures/mobilenet_v3_large.safetensors cargo test
/// --release --test int8_trained group_sensitivity -- --ignored --nocapture`.
#[test]
#[ignore]
fn group_sensitivity() {
    let t = "group_sensitivity";
    let (Some(data), Some(trained)) = (
        shared("EDGELPR_DATA", "data", t),
        shared("EDGELPR_TRAINED", "trained", t),
    ) else {
        return;
    };
    let path = std::env::var_os("SENS_MODEL")
        .map(PathBuf::from)
        .unwrap_or_else(|| trained.join("mobilenet_v3_large_kitti00.safetensors"));
    let model = Model::load(&path).unwrap();
    let s = model.input_size();
    let norm = InputNorm::from_metadata(model.metadata()).unwrap();
    let x = calibration_frames(&data, &norm, s);
    let images = Images {
        data: &x,
        n: 64,
        c: 1,
        h: s,
        w: s,
    };
    let frames: Vec<PathBuf> = pngs(&data.join("kitti_bev/06/imgs"))
        .into_iter()
        .step_by(8)
        .collect();
    let xs = load_sized(&frames, &norm, s);
    let n = frames.len();
    let opts = |p| EngineOptions {
        threads: 2,
        precision: p,
        ..EngineOptions::new(s)
    };
    let reference = ModelEmbedder::new(&model, opts(Precision::F32))
        .embed_batch(&xs, n, s, s)
        .unwrap();
    let d = model.descriptor_dim();
    let cos = |q: &quant::QuantModel| -> f64 {
        let m = model.clone().with_quant(q.clone());
        let z = ModelEmbedder::new(&m, opts(Precision::Int8))
            .embed_batch(&xs, n, s, s)
            .unwrap();
        reference
            .chunks(d)
            .zip(z.chunks(d))
            .map(|(u, v)| u.iter().zip(v).map(|(p, q)| (p * q) as f64).sum::<f64>())
            .sum::<f64>()
            / n as f64
    };
    let cal = |bias_correct| {
        quant::calibrate(
            &model,
            images,
            &CalibOptions {
                threads: 2,
                bias_correct,
                ..Default::default()
            },
            &mut |_, _| {},
        )
        .unwrap()
    };
    let plain = cal(false);
    println!(
        "{}: plain mean cos {:.4} over {n} frames of 06",
        path.display(),
        cos(&plain)
    );
    let qm = cal(true);
    println!("bias-corrected: mean cos {:.4}", cos(&qm));
    let float = |pred: &dyn Fn(&edgelpr::ir::Node, &edgelpr::ir::ConvOp) -> bool| {
        let mut q = qm.clone();
        for node in &qm.graph.nodes {
            if let edgelpr::ir::Op::Conv(c) = &node.op {
                if pred(node, c) {
                    q.layers.remove(&node.name);
                    q.keep_float.push(node.name.clone());
                }
            }
        }
        cos(&q)
    };
    use edgelpr_kernels::Activation;
    let stem = qm
        .graph
        .nodes
        .iter()
        .find(|n| matches!(n.op, edgelpr::ir::Op::Conv(_)))
        .unwrap()
        .name
        .clone();
    println!("  stem float: {:.4}", float(&|n, _| n.name == stem));
    println!(
        "  depthwise float: {:.4}",
        float(&|_, c| c.groups == c.ic && c.ic > 1)
    );
    println!(
        "  SE fc float: {:.4}",
        float(&|n, _| n.name.contains(".fc"))
    );
    println!(
        "  hardswish convs float: {:.4}",
        float(&|_, c| c.act == Activation::Hardswish)
    );
    println!(
        "  linear (project) convs float: {:.4}",
        float(&|_, c| c.act == Activation::None)
    );
    println!(
        "  relu convs float: {:.4}",
        float(&|n, c| c.act == Activation::Relu && !n.name.contains(".fc"))
    );
    let mut rows = Vec::new();
    for name in qm.layers.keys() {
        let mut q = qm.clone();
        q.layers.remove(name);
        q.keep_float.push(name.clone());
        rows.push((cos(&q), name.clone()));
    }
    rows.sort_by(|a, b| b.0.partial_cmp(&a.0).unwrap());
    for (c, name) in rows.iter().take(12) {
        println!("  keep {name:<28} mean cos {c:.4}");
    }
}

/// Plain PTQ (no equalisation, no bias correction: those already bring the cosine to
/// 0.9996) with `auto_keep` layers moved to float by the sensitivity ranking.
fn plain_auto_keep(auto_keep: usize) -> CalibOptions {
    CalibOptions {
        auto_keep,
        equalize: false,
        bias_correct: false,
        ..Default::default()
    }
}

/// `--auto-keep 2` on the MobileNetV3 under plain PTQ: the two layers the sensitivity
/// report (on 16 of the 05 calibration frames) ranks first move to float, and the mean
/// cosine to f32 on 06 must rise over all-int8 (R@1, over 270 queries, is too coarse
/// to order them).
#[test]
fn trained_mobilenet_v3_auto_keep_raises_the_cosine_on_kitti06() {
    let file = "mobilenet_v3_large_kitti00.safetensors";
    let Some(all) = run_opts(file, plain_auto_keep(0), false) else {
        return;
    };
    let two = run_opts(file, plain_auto_keep(2), false).expect("data was found above");
    assert!(
        two.cos > all.cos,
        "auto-keep 2: mean cosine {} vs all-int8 {}",
        two.cos,
        all.cos
    );
}

/// R@1 and cosine on 06 for `--auto-keep` 0, 1, 2, 4 on both models under plain PTQ
/// (prints only): `cargo test --release --test int8_trained auto_keep_sweep -- --ignored
/// --nocapture`.
#[test]
#[ignore]
fn auto_keep_sweep() {
    for file in [
        "shufflenet_v2_kitti00.safetensors",
        "mobilenet_v3_large_kitti00.safetensors",
    ] {
        for k in [0, 1, 2, 4] {
            run_opts(file, plain_auto_keep(k), false);
        }
    }
}
