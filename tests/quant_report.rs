//! The int8 sensitivity report and mixed precision on the tiny fixtures: one sorted row
//! per quantised convolution; a layer made sensitive on purpose comes out first, and
//! keeping it in float helps on held-out images more than keeping the last-ranked one;
//! the report's keep-float cosines are what the engine gives; `auto_keep` keeps exactly
//! the report's top K. Then the binary: `quant-report --json`,
//! `embed --precision int8 --calib DIR` on KITTI BEV PNGs (= calibrate, then embed the
//! quantised file), and its errors.

mod common;

use common::*;
use edgelpr::bench::bev_like_input;
use edgelpr::quant::{self, CalibOptions, Images, QuantModel, SensitivityReport};
use edgelpr::{Engine, EngineOptions, Model, Precision};
use edgelpr_weights::WeightFile;
use std::path::PathBuf;
use std::process::Command;

const ARCHS: [&str; 3] = [
    "tiny_shufflenet_v2",
    "tiny_mobilenet_v3_large",
    "tiny_resnet18",
];

fn path(name: &str) -> PathBuf {
    tiny_dir().join(format!("{name}.safetensors"))
}

fn images(data: &[f32], n: usize, s: usize) -> Images<'_> {
    Images {
        data,
        n,
        c: 3,
        h: s,
        w: s,
    }
}

/// Plain PTQ (no equalisation, no bias correction): on the tiny random models with
/// synthetic calibration images bias correction fits the calibration set's means and
/// dominates the error (see `tests/int8.rs`), which would hide what these tests look
/// for, the report's ranking.
fn calibrated(m: &Model, cal: &[f32], auto_keep: usize) -> edgelpr::Result<QuantModel> {
    let s = m.input_size();
    quant::calibrate(
        m,
        images(cal, cal.len() / (3 * s * s), s),
        &CalibOptions {
            threads: 1,
            auto_keep,
            equalize: false,
            bias_correct: false,
            ..CalibOptions::default()
        },
        &mut |_, _| {},
    )
}

fn report(qm: &QuantModel, eval: &[f32], s: usize) -> SensitivityReport {
    quant::sensitivity(
        qm,
        images(eval, eval.len() / (3 * s * s), s),
        1,
        &mut |_, _| {},
    )
    .unwrap_or_else(|e| panic!("{e}"))
}

/// Mean descriptor cosine of `qm` (int8) to f32 on `x`.
fn whole_cosine(m: &Model, qm: &QuantModel, x: &[f32]) -> f64 {
    let s = m.input_size();
    let n = x.len() / (3 * s * s);
    let run = |m: &Model, p| {
        let mut e = Engine::new(
            m,
            EngineOptions {
                batch: n,
                precision: p,
                ..EngineOptions::new(s)
            },
        )
        .unwrap();
        e.embed(x).unwrap()
    };
    let f = run(m, Precision::F32);
    let q = run(&m.clone().with_quant(qm.clone()), Precision::Int8);
    let d = f.d;
    f.l2.chunks(d)
        .zip(q.l2.chunks(d))
        .map(|(a, b)| {
            a.iter()
                .zip(b)
                .map(|(x, y)| *x as f64 * *y as f64)
                .sum::<f64>()
        })
        .sum::<f64>()
        / n as f64
}

#[test]
fn one_sorted_finite_row_per_quantised_convolution() {
    for name in ARCHS {
        let m = Model::load(path(name)).unwrap();
        let s = m.input_size();
        let qm = calibrated(&m, &bev_like_input(8, s, 7), 0).unwrap();
        let eval = bev_like_input(4, s, 99);
        let r = report(&qm, &eval, s);
        assert_eq!(r.samples, 4);
        assert_eq!(r.layers.len(), qm.layers.len(), "{name}");
        let mut names: Vec<&str> = r.layers.iter().map(|l| l.name.as_str()).collect();
        names.sort();
        let want: Vec<&str> = qm.layers.keys().map(String::as_str).collect();
        assert_eq!(names, want, "{name}: every quantised layer exactly once");
        for w in r.layers.windows(2) {
            assert!(
                w[0].keep_float_cosine >= w[1].keep_float_cosine,
                "{name}: not sorted by what keeping the layer in float buys"
            );
        }
        for l in &r.layers {
            assert!(l.sqnr_db.is_finite() && l.sqnr_db > 0.0, "{name} {l:?}");
            assert!((-1.0..=1.0).contains(&l.cosine), "{name} {l:?}");
            assert!((-1.0..=1.0).contains(&l.keep_float_cosine), "{name} {l:?}");
            assert!(l.min_cosine <= l.cosine + 1e-12, "{name} {l:?}");
            assert!(l.macs > 0, "{name} {l:?}");
        }
        for c in [r.full_cosine, r.floor_cosine] {
            assert!((-1.0..=1.0).contains(&c), "{name}: {c}");
        }
        // The whole model costs more than its least sensitive layer alone.
        let best_alone = r.layers.iter().map(|l| l.cosine).fold(f64::MIN, f64::max);
        assert!(r.full_cosine <= best_alone, "{name}: {r:?}");
        let json = r.to_json(Some(3));
        for key in [
            "\"samples\":4",
            "\"full_cosine\"",
            "\"floor_cosine\"",
            "\"sqnr_db\"",
        ] {
            assert!(json.contains(key), "{json}");
        }
        assert_eq!(json.matches("\"name\"").count(), 3, "{json}");
    }
}

#[test]
fn a_layer_made_sensitive_ranks_first() {
    for name in ARCHS {
        let m = Model::load(path(name)).unwrap();
        let s = m.input_size();
        let mut qm = calibrated(&m, &bev_like_input(8, s, 7), 0).unwrap();
        let eval = bev_like_input(4, s, 99);
        let before = report(&qm, &eval, s);
        // The least sensitive layer, its weights cut to 2 levels per sign (as if
        // quantised to 2 bits with the same scales).
        let victim = before.layers.last().unwrap().name.clone();
        let l = qm.layers.get_mut(&victim).unwrap();
        for w in &mut l.weight {
            *w = if *w > 20 {
                127
            } else if *w < -20 {
                -127
            } else {
                0
            };
        }
        let after = report(&qm, &eval, s);
        let first = &after.layers[0];
        assert_eq!(first.name, victim, "{name}: {after:?}");
        let min_sqnr = after
            .layers
            .iter()
            .map(|l| l.sqnr_db)
            .fold(f64::INFINITY, f64::min);
        assert_eq!(first.sqnr_db, min_sqnr, "{name}: {after:?}");
        let min_alone = after
            .layers
            .iter()
            .map(|l| l.cosine)
            .fold(f64::INFINITY, f64::min);
        assert_eq!(first.cosine, min_alone, "{name}: {after:?}");
        // On other images too, keeping it in float beats keeping the last-ranked one.
        let held_out = bev_like_input(6, s, 4242);
        let keep = |layer: &str| {
            let mut q = qm.clone();
            q.layers.remove(layer);
            q.keep_float.push(layer.to_string());
            whole_cosine(&m, &q, &held_out)
        };
        let last = &after.layers.last().unwrap().name;
        let (a, b) = (keep(&victim), keep(last));
        assert!(
            a > b,
            "{name}: held out, keep {victim} {a} vs keep {last} {b}"
        );
    }
}

#[test]
fn keep_float_cosines_are_the_engines() {
    for name in ARCHS {
        let m = Model::load(path(name)).unwrap();
        let s = m.input_size();
        let qm = calibrated(&m, &bev_like_input(8, s, 7), 0).unwrap();
        let eval = bev_like_input(6, s, 99);
        let r = report(&qm, &eval, s);
        let keep = |layer: &str, x: &[f32]| {
            let mut q = qm.clone();
            q.layers.remove(layer);
            q.keep_float.push(layer.to_string());
            whole_cosine(&m, &q, x)
        };
        let (first, last) = (&r.layers[0], r.layers.last().unwrap());
        // The report's keep-float cosine is the whole int8 model's, as the engine
        // runs it (batched; int8 is bit-exact across batch sizes, f32 nearly).
        for l in [first, last] {
            let c = keep(&l.name, &eval);
            assert!(
                (c - l.keep_float_cosine).abs() < 1e-5,
                "{name} {}: {c} vs {l:?}",
                l.name
            );
        }
        assert!(
            (whole_cosine(&m, &qm, &eval) - r.full_cosine).abs() < 1e-5,
            "{name}"
        );
    }
}

#[test]
fn auto_keep_keeps_exactly_the_reports_top_k() {
    let m = Model::load(path("tiny_mobilenet_v3_large")).unwrap();
    let s = m.input_size();
    // 20 calibration images: the ranking uses 16 of them, evenly spaced.
    let cal = bev_like_input(20, s, 7);
    let plain = calibrated(&m, &cal, 0).unwrap();
    let (sub, n) = quant::report::subsample(&images(&cal, 20, s), quant::qmodel::AUTO_KEEP_IMAGES);
    assert_eq!(n, 16);
    let r = report(&plain, &sub, s);
    for k in [1, 3] {
        let qm = calibrated(&m, &cal, k).unwrap();
        assert_eq!(qm.keep_float.len(), k);
        assert_eq!(qm.keep_float, quant::most_sensitive(&r, k).unwrap());
        assert_eq!(qm.layers.len(), plain.layers.len() - k);
        for l in &qm.keep_float {
            assert!(!qm.layers.contains_key(l), "{l} still quantised");
        }
        // The kept layers run in float: the model still plans and runs in int8.
        assert!(whole_cosine(&m, &qm, &sub[..3 * s * s]).is_finite());
    }
    let too_many = plain.layers.len() + 1;
    let e = calibrated(&m, &cal, too_many).unwrap_err();
    assert!(
        e.message.contains("--auto-keep") && e.message.contains(&plain.layers.len().to_string()),
        "{e}"
    );
}

fn edgelpr() -> Command {
    Command::new(env!("CARGO_BIN_EXE_edgelpr"))
}

/// A fresh directory of `n` KITTI 05 BEV PNGs (151x151), or `None` when the shared
/// data is absent (skipped; a failure under CI=true).
fn png_dir(test: &str, n: usize) -> Option<PathBuf> {
    let data = shared("EDGELPR_DATA", "data", test)?;
    let src = data.join("kitti_bev/05/imgs");
    let mut files: Vec<PathBuf> = std::fs::read_dir(&src)
        .unwrap_or_else(|e| panic!("{}: {e}", src.display()))
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|x| x == "png"))
        .collect();
    files.sort();
    assert!(files.len() >= n, "{}: {} PNGs", src.display(), files.len());
    let dir = std::env::temp_dir().join(format!("edgelpr-{test}-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    for i in 0..n {
        let f = &files[i * files.len() / n];
        std::fs::copy(f, dir.join(f.file_name().unwrap())).unwrap();
    }
    Some(dir)
}

#[test]
fn cli_quant_report_json_has_the_documented_keys() {
    let Some(dir) = png_dir("cli_quant_report", 6) else {
        return;
    };
    let o = edgelpr()
        .args(["quant-report", "--model"])
        .arg(path("tiny_shufflenet_v2"))
        .arg("--images")
        .arg(&dir)
        .args([
            "--eval-samples",
            "3",
            "--threads",
            "1",
            "--top",
            "4",
            "--json",
        ])
        .output()
        .unwrap();
    let _ = std::fs::remove_dir_all(&dir);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let s = String::from_utf8_lossy(&o.stdout);
    assert_eq!(s.trim().lines().count(), 1, "{s}");
    for key in [
        "\"samples\":3",
        "\"quantised_layers\":",
        "\"full_cosine\":",
        "\"floor_cosine\":",
        "\"layers\":[",
        "\"name\":",
        "\"kind\":",
        "\"macs\":",
        "\"sqnr_db\":",
        "\"cosine\":",
        "\"min_cosine\":",
        "\"keep_float_cosine\":",
    ] {
        assert!(s.contains(key), "missing {key} in {s}");
    }
    assert_eq!(s.matches("\"sqnr_db\"").count(), 4, "--top 4: {s}");
}

#[test]
fn cli_embed_int8_with_calib_dir_equals_calibrate_then_embed() {
    let Some(dir) = png_dir("cli_embed_calib", 5) else {
        return;
    };
    let tmp = std::env::temp_dir();
    let pid = std::process::id();
    let qfile = tmp.join(format!("edgelpr-calib-{pid}.int8.safetensors"));
    let (out_a, out_b, out_f) = (
        tmp.join(format!("edgelpr-calib-a-{pid}.safetensors")),
        tmp.join(format!("edgelpr-calib-b-{pid}.safetensors")),
        tmp.join(format!("edgelpr-calib-f-{pid}.safetensors")),
    );
    let model = path("tiny_mobilenet_v3_large");
    // The images to embed: 3 other KITTI frames, resized to the model's 64x64.
    let m = Model::load(&model).unwrap();
    let norm = edgelpr::image::InputNorm::from_metadata(m.metadata()).unwrap();
    let s = m.input_size();
    let data = shared("EDGELPR_DATA", "data", "cli_embed_calib").unwrap();
    let mut x = Vec::new();
    for f in ["000101.png", "000777.png", "001501.png"] {
        let img = edgelpr::image::load_png(&data.join("kitti_bev/05/imgs").join(f)).unwrap();
        let img = edgelpr::image::resize_bilinear(&img, s, s);
        let mut v = vec![0.0; s * s];
        norm.apply_into(&img, &mut v);
        x.extend(v);
    }
    let input = tmp.join(format!("edgelpr-calib-in-{pid}.safetensors"));
    edgelpr_weights::write_safetensors(
        &input,
        &[edgelpr_weights::OwnedTensor::from_f32(
            "input",
            vec![3, 1, s, s],
            &x,
        )],
        &Default::default(),
    )
    .unwrap();
    let ok = |c: &mut Command| {
        let o = c.output().unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    };
    ok(edgelpr()
        .args(["calibrate", "--model"])
        .arg(&model)
        .arg("--images")
        .arg(&dir)
        .args([
            "--samples",
            "4",
            "--auto-keep",
            "2",
            "--threads",
            "1",
            "--output",
        ])
        .arg(&qfile));
    let embed = |m: &PathBuf, out: &PathBuf, extra: &[&str]| {
        let mut c = edgelpr();
        c.args(["embed", "--model"])
            .arg(m)
            .arg("--input")
            .arg(&input)
            .arg("--output")
            .arg(out)
            .args(["--threads", "1"])
            .args(extra);
        c
    };
    ok(&mut embed(&qfile, &out_a, &["--precision", "int8"]));
    let calib = dir.display().to_string();
    ok(&mut embed(
        &model,
        &out_b,
        &[
            "--precision",
            "int8",
            "--calib",
            &calib,
            "--calib-samples",
            "4",
            "--auto-keep",
            "2",
        ],
    ));
    ok(&mut embed(&model, &out_f, &[]));
    let read = |p: &PathBuf| golden(&WeightFile::open(p).unwrap(), "descriptor_l2");
    let ((sa, a), (sb, b), (_, f)) = (read(&out_a), read(&out_b), read(&out_f));
    assert_eq!(sa, sb);
    assert_eq!(
        a, b,
        "on-the-fly calibration differs from the quantised file"
    );
    assert!(a != f, "int8 descriptors identical to f32");
    let cos = min_row_cosine(&a, &f, sa[1]);
    assert!(cos > 0.8, "int8 vs f32 cosine {cos}");
    // The quantised file records the auto-kept layers.
    let q = Model::load(&qfile).unwrap();
    assert_eq!(q.quant().unwrap().keep_float.len(), 2);
    for p in [&qfile, &out_a, &out_b, &out_f, &input] {
        let _ = std::fs::remove_file(p);
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn cli_calibration_errors_are_clear() {
    let model = path("tiny_resnet18");
    let input = tiny_dir().join("tiny_resnet18.golden.safetensors");
    let run = |args: &[&str]| {
        let o = edgelpr()
            .arg(args[0])
            .arg("--model")
            .arg(&model)
            .args(&args[1..])
            .output()
            .unwrap();
        assert!(!o.status.success(), "{args:?}");
        let err = String::from_utf8_lossy(&o.stderr).to_string();
        // Progress lines may come first; the error is the last line.
        let last = err
            .trim_end()
            .lines()
            .last()
            .unwrap_or_default()
            .to_string();
        assert!(
            last.starts_with("edgelpr: error: ") && !err.contains("panicked"),
            "{args:?}: {err}"
        );
        last
    };
    let input = input.display().to_string();
    let embed = ["embed", "--input", &input, "--output", "/tmp/never"];
    let missing = "/nonexistent/calib-dir";
    let e = run(&[&embed[..], &["--precision", "int8", "--calib", missing]].concat());
    assert!(e.contains(missing), "{e}");
    let e = run(&[&embed[..], &["--calib", tiny_dir().to_str().unwrap()]].concat());
    assert!(e.contains("--precision int8"), "{e}");
    let e = run(&[&embed[..], &["--precision", "int8", "--auto-keep", "1"]].concat());
    assert!(e.contains("--auto-keep") && e.contains("--calib"), "{e}");
    // More layers than the model has, named with the count.
    let e = run(&[
        "calibrate",
        "--images",
        &input,
        "--samples",
        "2",
        "--auto-keep",
        "1000",
        "--output",
        "/tmp/never",
    ]);
    assert!(
        e.contains("--auto-keep 1000") && e.contains("convolutions"),
        "{e}"
    );
    let e = run(&["quant-report", "--images", missing]);
    assert!(e.contains(missing), "{e}");
}
