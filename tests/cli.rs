//! The `edgelpr` binary end to end: `embed` on a real fixture reproduces the golden
//! descriptors through files; `inspect --json` reports Table I's numbers; errors are
//! one line and a non-zero exit, never a panic.

mod common;

use common::*;
use edgelpr_weights::WeightFile;
use std::process::Command;

fn edgelpr() -> Command {
    Command::new(env!("CARGO_BIN_EXE_edgelpr"))
}

#[test]
fn embed_reproduces_golden_descriptors() {
    let dir = tiny_dir();
    let out = std::env::temp_dir().join(format!("edgelpr-cli-{}.safetensors", std::process::id()));
    for (model, golden_file) in index_entries(&dir)
        .into_iter()
        .filter(|(f, _)| f.starts_with("tiny_"))
    {
        let st = edgelpr()
            .args(["embed", "--model"])
            .arg(dir.join(&model))
            .arg("--input")
            .arg(dir.join(&golden_file))
            .arg("--output")
            .arg(&out)
            .args(["--threads", "2", "--batch", "2"])
            .output()
            .unwrap();
        assert!(
            st.status.success(),
            "{}",
            String::from_utf8_lossy(&st.stderr)
        );
        let got = WeightFile::open(&out).unwrap();
        let want = WeightFile::open(dir.join(&golden_file)).unwrap();
        for name in ["descriptor", "descriptor_l2"] {
            let (gs, g) = golden(&got, name);
            let (ws, w) = golden(&want, name);
            assert_eq!(gs, ws);
            assert!(rel_max_abs(&g, &w) <= 1e-4, "{model} {name}");
        }
    }
    let _ = std::fs::remove_file(&out);
}

#[test]
fn inspect_json_reports_parameter_counts() {
    let o = edgelpr()
        .args(["inspect", "--json", "--model"])
        .arg(tiny_dir().join("tiny_shufflenet_v2.safetensors"))
        .output()
        .unwrap();
    assert!(o.status.success());
    let s = String::from_utf8_lossy(&o.stdout);
    assert!(
        s.contains("\"params_total\":21936") && s.contains("\"family\":\"shufflenet_v2\""),
        "{s}"
    );
    assert!(s.contains("\"activations_unshared_bytes_batch1\":"), "{s}");
}

#[test]
fn errors_are_one_line_and_nonzero() {
    let cases: [&[&str]; 3] = [
        &["inspect", "--model", "/nonexistent.safetensors"],
        &[
            "embed",
            "--model",
            "/nonexistent.safetensors",
            "--input",
            "x",
            "--output",
            "y",
        ],
        &["bench", "--arch", "alexnet", "--batch", "1"],
    ];
    for args in cases {
        let o = edgelpr().args(args).output().unwrap();
        assert!(!o.status.success(), "{args:?}");
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(
            err.starts_with("edgelpr: error: ") && err.trim_end().lines().count() == 1,
            "{args:?}: {err}"
        );
        assert!(!err.contains("panicked"));
    }
    // A model given as the input file: the `input` tensor is missing, named.
    let m = tiny_dir().join("tiny_resnet18.safetensors");
    let o = edgelpr()
        .arg("embed")
        .arg("--model")
        .arg(&m)
        .arg("--input")
        .arg(&m)
        .args(["--output", "/tmp/never"])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("input"), "{err}");
}

#[test]
fn bench_json_has_the_documented_keys() {
    let o = edgelpr()
        .args(["bench", "--model"])
        .arg(tiny_dir().join("tiny_mobilenet_v3_large.safetensors"))
        .args([
            "--batch",
            "1,2",
            "--threads",
            "1",
            "--seconds",
            "0.05",
            "--json",
        ])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let s = String::from_utf8_lossy(&o.stdout);
    // f32 and f16 for each batch; int8 is skipped (this model is not quantised).
    assert_eq!(s.lines().count(), 4, "{s}");
    assert!(s.contains("\"precision\":\"f16\""), "{s}");
    for key in [
        "\"model\"",
        "\"precision\":\"f32\"",
        "\"batch\":2",
        "\"threads\":1",
        "\"latency_ms\"",
        "\"throughput_img_s\"",
    ] {
        assert!(s.contains(key), "missing {key} in {s}");
    }
}

#[test]
fn eval_on_real_sequence_prints_the_documented_json_and_an_svg_curve() {
    let ci = std::env::var("CI").map(|v| v == "true").unwrap_or(false);
    let data = std::env::var_os("EDGELPR_DATA")
        .map(std::path::PathBuf::from)
        .unwrap_or_else(|| {
            std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../shared/data")
        });
    let seq = data.join("kitti_bev/06");
    if !seq.exists() {
        assert!(!ci, "{} missing (CI=true)", seq.display());
        println!(
            "eval CLI test skipped: {} not found (set EDGELPR_DATA)",
            seq.display()
        );
        return;
    }
    let svg = std::env::temp_dir().join(format!("edgelpr-pr-{}.svg", std::process::id()));
    let o = edgelpr()
        .args(["eval", "--json", "--threads", "2", "--model"])
        .arg(tiny_dir().join("tiny_shufflenet_v2.safetensors"))
        .arg("--dataset")
        .arg(format!("kitti-bev:{}", seq.display()))
        .arg("--pr-curve")
        .arg(&svg)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let s = String::from_utf8_lossy(&o.stdout);
    for key in [
        "recall_at_1",
        "recall_at_5",
        "recall_at_10",
        "recall_at_20",
        "mrr",
        "max_f1",
        "pr_auc",
        "\"queries\":270",
        "\"db_size\":600",
        "\"gap\":200",
    ] {
        assert!(s.contains(key), "missing {key} in {s}");
    }
    let plot = std::fs::read_to_string(&svg).unwrap();
    assert!(
        plot.starts_with("<svg") && plot.contains("<polyline"),
        "not an SVG plot"
    );
    let _ = std::fs::remove_file(&svg);
}
