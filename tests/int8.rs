//! The int8 engine on the tiny fixtures: close to f32, and bit-identical across batch
//! sizes, kernel paths and thread counts (the int8 kernels are bit-exact, so the whole
//! network must be); the quantised file round trip and its typed errors.

mod common;

use edgelpr::bench::bev_like_input;
use edgelpr::quant::{self, CalibOptions, Images};
use edgelpr::{Engine, EngineOptions, Isa, Model, Precision};
use edgelpr_kernels::qpath::QPath;
use edgelpr_weights::{serialize_safetensors, OwnedTensor, WeightErrorKind, WeightFile};
use std::collections::BTreeMap;

type Edit<'a> = dyn Fn(&mut Vec<OwnedTensor>, &mut BTreeMap<String, String>) + 'a;

const ARCHS: [&str; 3] = [
    "tiny_shufflenet_v2",
    "tiny_mobilenet_v3_large",
    "tiny_resnet18",
];

fn path(name: &str) -> std::path::PathBuf {
    common::tiny_dir().join(format!("{name}.safetensors"))
}

fn calibrated(name: &str) -> (Model, quant::QuantModel) {
    calibrated_with(name, false)
}

/// [`calibrated`], with the one-pixel (squeeze-excitation) layers in float or not.
fn calibrated_with(name: &str, float_1px: bool) -> (Model, quant::QuantModel) {
    let m = Model::load(path(name)).unwrap();
    let s = m.input_size();
    let data = bev_like_input(8, s, 7);
    let qm = quant::calibrate(
        &m,
        Images {
            data: &data,
            n: 8,
            c: 3,
            h: s,
            w: s,
        },
        // Plain PTQ: these checks are about the int8 engine, and the calibration images
        // (synthetic BEV-like RGB) are not distributed like the test images (grey
        // noise), which is where bias correction, fitted to the calibration set's
        // means, does harm (tiny MobileNetV3 min cosine 0.91 -> 0.82; equalisation
        // alone: tiny ShuffleNetV2 0.994 -> 0.989). Its effect on real data is in
        // tests/int8_trained.rs and BENCHMARKS.md. The squeeze-excitation layers kept
        // in float (the default) move the tiny MobileNetV3's cosines on these grey-noise
        // images both ways (min 0.923 -> 0.878, two of four images up); on real BEV
        // frames they raise its mean (0.849 -> 0.854) and the fixture's (BENCHMARKS.md);
        // the bound is for the default (off), both are checked for bit-exactness.
        &CalibOptions {
            threads: 1,
            equalize: false,
            bias_correct: false,
            float_1px,
            ..CalibOptions::default()
        },
        &mut |_, _| {},
    )
    .unwrap();
    (m, qm)
}

fn embed(
    m: &Model,
    p: Precision,
    batch: usize,
    threads: usize,
    isa: Option<Isa>,
    x: &[f32],
) -> Vec<f32> {
    let s = m.input_size();
    let mut e = Engine::new(
        m,
        EngineOptions {
            batch,
            threads,
            isa,
            precision: p,
            in_channels: 1,
            ..EngineOptions::new(s)
        },
    )
    .unwrap();
    let per = s * s;
    let mut out = Vec::new();
    for c in x.chunks(batch * per) {
        out.extend(e.embed(c).unwrap().l2);
    }
    out
}

fn gray(n: usize, s: usize, seed: u64) -> Vec<f32> {
    let v = bev_like_input(n, s, seed);
    (0..n)
        .flat_map(|b| v[b * 3 * s * s..b * 3 * s * s + s * s].to_vec())
        .collect()
}

fn cosines(a: &[f32], b: &[f32], d: usize) -> Vec<f32> {
    a.chunks(d)
        .zip(b.chunks(d))
        .map(|(x, y)| x.iter().zip(y).map(|(p, q)| p * q).sum())
        .collect()
}

#[test]
fn int8_is_close_to_f32_and_bit_identical_across_batch_paths_threads() {
    for (name, float_1px) in ARCHS
        .iter()
        .flat_map(|&n| [(n, false), (n, true)])
        .filter(|&(n, f)| !f || n.contains("mobilenet"))
    {
        let (m, qm) = calibrated_with(name, float_1px);
        let m = m.with_quant(qm);
        let (s, d) = (m.input_size(), m.descriptor_dim());
        let x = gray(4, s, 99);
        let f = embed(&m, Precision::F32, 1, 1, None, &x);
        let q1 = embed(&m, Precision::Int8, 1, 1, None, &x);
        let cos = cosines(&f, &q1, d);
        let min = cos.iter().cloned().fold(1.0f32, f32::min);
        let mean = cos.iter().sum::<f32>() / cos.len() as f32;
        println!("{name} (1-pixel layers in float: {float_1px}): int8 vs f32 cosine mean {mean:.4} min {min:.4} ({cos:?})");
        // The tiny random-weight MobileNetV3 is ill-conditioned: its f16-rounded weights
        // alone move the descriptor by 2.3e-2 (tests/parity.rs), and quantising only its
        // activations (every conv in float, min/max ranges from the test images
        // themselves) already gives cosine 0.96 (`diag_tiny_mobilenet`). The trained
        // MobileNetV3 keeps 0.99 (tests/int8_trained.rs). Its per-image cosines move by
        // +-0.03 with any change of rounding (0.88-0.97 over these 4 images), so it is
        // held to a mean and a looser minimum.
        if name.contains("mobilenet") {
            if !float_1px {
                assert!(mean >= 0.90 && min >= 0.85, "{name}: cosine {cos:?}");
            }
        } else {
            assert!(min >= 0.99, "{name}: cosine {min}");
        }
        assert_eq!(
            q1,
            embed(&m, Precision::Int8, 4, 1, None, &x),
            "{name}: batch 4"
        );
        assert_eq!(
            q1,
            embed(&m, Precision::Int8, 2, 2, None, &x),
            "{name}: 2 threads"
        );
        for isa in [Isa::Scalar, Isa::Avx2, Isa::Avx512] {
            if isa.is_supported() {
                println!("{name}: path {}", QPath::best_for(isa));
                // The int8 body is bit-exact on every path; only the f32 head (linear +
                // L2 norm) sums in a path-dependent order: last-ulp differences.
                let other = embed(&m, Precision::Int8, 1, 1, Some(isa), &x);
                let diff = q1
                    .iter()
                    .zip(&other)
                    .map(|(a, b)| (a - b).abs())
                    .fold(0.0f32, f32::max);
                assert!(diff <= 1e-6, "{name}: {isa}: max diff {diff}");
            }
        }
    }
}

#[test]
fn int8_needs_a_quantised_model() {
    let m = Model::load(path("tiny_resnet18")).unwrap();
    let err = Engine::new(
        &m,
        EngineOptions {
            precision: Precision::Int8,
            ..EngineOptions::new(64)
        },
    )
    .err()
    .unwrap();
    assert!(err.message.contains("calibrate"), "{}", err.message);
}

/// The default calibration (equalisation + bias correction) stores every int8 layer's
/// bias: the file is version 2, records both options, and runs bit-identically to the
/// in-memory model; with the stored biases dropped it would not.
#[test]
fn equalised_bias_corrected_file_round_trips() {
    let name = "tiny_mobilenet_v3_large";
    let m = Model::load(path(name)).unwrap();
    let s = m.input_size();
    let data = bev_like_input(4, s, 7);
    let qm = quant::calibrate(
        &m,
        Images {
            data: &data,
            n: 4,
            c: 3,
            h: s,
            w: s,
        },
        &CalibOptions {
            float_1px: true,
            ..CalibOptions::default()
        },
        &mut |_, _| {},
    )
    .unwrap();
    assert!(qm.equalized && qm.bias_corrected);
    // `float_1px` keeps the squeeze-excitation layers (one-pixel convolutions) in
    // float and gives the hardsigmoid gates exact 1/255 steps.
    let mut fc: Vec<String> = qm
        .graph
        .nodes
        .iter()
        .filter(|n| n.name.contains(".fc"))
        .map(|n| n.name.clone())
        .collect();
    let mut kept = qm.keep_float.clone();
    fc.sort();
    kept.sort();
    assert!(!fc.is_empty());
    assert_eq!(kept, fc);
    assert_eq!(quant::qmodel::one_pixel_convs(&qm.graph).len(), fc.len());
    for n in &qm.graph.nodes {
        if let edgelpr::ir::Op::Conv(c) = &n.op {
            if c.act == edgelpr_kernels::Activation::Hardsigmoid {
                assert_eq!(qm.act[n.output], quant::QParams::from_range(0.0, 1.0));
            }
        }
    }
    let src = WeightFile::open(path(name)).unwrap();
    let (t, meta) = quant::quantised_file(&src, &m, &qm);
    assert_eq!(meta["edgelpr_quant_format"], "2");
    assert_eq!(meta["calibration_equalize"], "true");
    assert_eq!(meta["calibration_bias_correct"], "true");
    let load = |t: &[OwnedTensor], meta: &BTreeMap<String, String>| {
        Model::from_weights(
            &WeightFile::from_bytes("q.safetensors", serialize_safetensors(t, meta).unwrap())
                .unwrap(),
            &Default::default(),
        )
    };
    let loaded = load(&t, &meta).unwrap();
    let q = loaded.quant().unwrap();
    assert!(q.equalized && q.bias_corrected);
    assert_eq!(q.keep_float, qm.keep_float);
    let x = gray(2, s, 5);
    let mem = embed(
        &m.clone().with_quant(qm.clone()),
        Precision::Int8,
        2,
        1,
        None,
        &x,
    );
    assert_eq!(mem, embed(&loaded, Precision::Int8, 2, 1, None, &x));
    let mut meta1 = meta.clone();
    meta1.insert("edgelpr_quant_format".into(), "1".into());
    let e = load(&t, &meta1).unwrap_err();
    assert!(e.message.contains(".bias"), "{}", e.message);
    let no_bias: Vec<_> = t
        .iter()
        .filter(|x| !x.name.ends_with(".bias") || !x.name.starts_with("q."))
        .cloned()
        .collect();
    let stale = load(&no_bias, &meta).unwrap();
    assert_ne!(mem, embed(&stale, Precision::Int8, 2, 1, None, &x));
}

#[test]
fn quantised_file_round_trip_and_malformed_files() {
    for name in ARCHS {
        let (m, qm) = calibrated(name);
        let src = WeightFile::open(path(name)).unwrap();
        let (t, meta) = quant::quantised_file(&src, &m, &qm);
        let bytes = serialize_safetensors(&t, &meta).unwrap();
        let loaded = Model::from_weights(
            &WeightFile::from_bytes("q.safetensors", bytes).unwrap(),
            &Default::default(),
        )
        .unwrap();
        assert!(
            loaded.unused_tensors().is_empty(),
            "{:?}",
            loaded.unused_tensors()
        );
        assert_eq!(loaded.params(), m.params());
        let s = m.input_size();
        let x = gray(2, s, 5);
        let mem = m.clone().with_quant(qm.clone());
        assert_eq!(
            embed(&mem, Precision::Int8, 2, 1, None, &x),
            embed(&loaded, Precision::Int8, 2, 1, None, &x),
            "{name}"
        );

        let first = qm.layers.keys().next().unwrap().clone();
        let load = |edit: &Edit<'_>| {
            let (mut t, mut meta) = (t.clone(), meta.clone());
            edit(&mut t, &mut meta);
            let f = WeightFile::from_bytes(
                "bad.safetensors",
                serialize_safetensors(&t, &meta).unwrap(),
            )
            .unwrap();
            Model::from_weights(&f, &Default::default()).expect_err("must fail")
        };
        let sk = format!("q.{first}.scale");
        let e = load(&|t, _| t.retain(|x| x.name != sk));
        assert!(e.message.contains(&sk), "{}", e.message);
        for v in [0.0f32, -0.5, f32::NAN] {
            let e = load(&|t, _| {
                for x in t.iter_mut().filter(|x| x.name == sk) {
                    let n = x.shape[0];
                    *x = edgelpr_weights::OwnedTensor::from_f32(sk.clone(), vec![n], &vec![v; n]);
                }
            });
            assert!(
                e.message.contains(&sk) && e.message.contains("scale"),
                "{}",
                e.message
            );
        }
        let e = load(&|t, _| {
            for x in t.iter_mut().filter(|x| x.name == sk) {
                *x = edgelpr_weights::OwnedTensor::from_f32(sk.clone(), vec![1], &[1.0]);
            }
        });
        assert!(e.message.contains("shape"), "{}", e.message);
        let e = load(&|t, _| {
            for x in t.iter_mut().filter(|x| x.name == "q.act.scale") {
                let n = x.shape[0] - 1;
                *x = edgelpr_weights::OwnedTensor::from_f32("q.act.scale", vec![n], &vec![1.0; n]);
            }
        });
        assert!(e.message.contains("q.act.scale"), "{}", e.message);
        let e = load(&|_, m| {
            m.insert("edgelpr_quant_format".into(), "9".into());
        });
        assert!(e.message.contains("version"), "{}", e.message);
        let _ = WeightErrorKind::Missing;
    }
}

/// Where the tiny MobileNetV3's int8 error comes from (prints only):
/// `cargo test --release --test int8 diag -- --ignored --nocapture`.
#[test]
#[ignore]
fn diag_tiny_mobilenet() {
    use edgelpr::ir::Op;
    use edgelpr_kernels::Activation;
    let (m, qm) = calibrated("tiny_mobilenet_v3_large");
    let (s, d) = (m.input_size(), m.descriptor_dim());
    let x = gray(4, s, 99);
    let f = embed(&m, Precision::F32, 1, 1, None, &x);
    let variant = |label: &str, pred: &dyn Fn(&str, Activation) -> bool| {
        let mut q = qm.clone();
        for n in &qm.graph.nodes {
            if let Op::Conv(c) = &n.op {
                if pred(&n.name, c.act) {
                    q.layers.remove(&n.name);
                    q.keep_float.push(n.name.clone());
                }
            }
        }
        let mm = m.clone().with_quant(q);
        let z = embed(&mm, Precision::Int8, 1, 1, None, &x);
        println!("{label}: {:?}", cosines(&f, &z, d));
    };
    variant("all int8", &|_, _| false);
    variant("hardswish float", &|_, a| a == Activation::Hardswish);
    variant("hardsigmoid float", &|_, a| a == Activation::Hardsigmoid);
    variant("fc float", &|n, _| n.contains(".fc"));
    variant("all convs float", &|_, _| true);
    variant("stem float", &|n, _| n == "features.0.0");
    for method in ["minmax", "percentile"] {
        let data = bev_like_input(8, s, 7);
        let q2 = quant::calibrate(
            &m,
            Images {
                data: &data,
                n: 8,
                c: 3,
                h: s,
                w: s,
            },
            &CalibOptions {
                threads: 1,
                method: method.parse().unwrap(),
                ..CalibOptions::default()
            },
            &mut |_, _| {},
        )
        .unwrap();
        let mm = m.clone().with_quant(q2);
        println!(
            "{method}: {:?}",
            cosines(&f, &embed(&mm, Precision::Int8, 1, 1, None, &x), d)
        );
    }
    // Calibrated on the test images themselves.
    let xs3: Vec<f32> = x.chunks(s * s).flat_map(|p| [p, p, p].concat()).collect();
    let q3 = quant::calibrate(
        &m,
        Images {
            data: &xs3,
            n: 4,
            c: 3,
            h: s,
            w: s,
        },
        &CalibOptions {
            threads: 1,
            method: "minmax".parse().unwrap(),
            ..CalibOptions::default()
        },
        &mut |_, _| {},
    )
    .unwrap();
    let mut q4 = q3.clone();
    for n in &q3.graph.nodes {
        if matches!(n.op, Op::Conv(_)) {
            q4.layers.remove(&n.name);
            q4.keep_float.push(n.name.clone());
        }
    }
    let mm = m.clone().with_quant(q3);
    println!(
        "self-calibrated minmax: {:?}",
        cosines(&f, &embed(&mm, Precision::Int8, 1, 1, None, &x), d)
    );
    let mm = m.clone().with_quant(q4);
    println!(
        "self-calibrated minmax, convs float: {:?}",
        cosines(&f, &embed(&mm, Precision::Int8, 1, 1, None, &x), d)
    );
}

/// Every residual add of the three networks follows an int8 convolution without
/// activation, so the int8 plan absorbs each into that convolution's requantisation:
/// no quantised add step is left, and as many convolution steps read a residual as the
/// graph has adds.
#[test]
fn int8_plans_fuse_every_residual_add() {
    for name in ARCHS {
        let (m, qm) = calibrated(name);
        let adds = qm
            .graph
            .nodes
            .iter()
            .filter(|n| matches!(n.op, edgelpr::ir::Op::Add(_)))
            .count();
        let m = m.with_quant(qm);
        let e = Engine::new(
            &m,
            EngineOptions {
                precision: Precision::Int8,
                in_channels: 1,
                ..EngineOptions::new(m.input_size())
            },
        )
        .unwrap();
        let steps = &e.plan().steps;
        let qadds = steps.iter().filter(|s| s.kernel.name() == "qadd").count();
        let fused = steps
            .iter()
            .filter(|s| matches!(s.kernel.name(), "qconv_igemm" | "qgemm") && s.inputs.len() == 2)
            .count();
        println!("{name}: {adds} adds in the int8 graph, {fused} fused, {qadds} left");
        assert_eq!((fused, qadds), (adds, 0), "{name}");
        assert!(
            name.contains("shufflenet") || adds >= 8,
            "{name}: {adds} adds"
        );
    }
}
