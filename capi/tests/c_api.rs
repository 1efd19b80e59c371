//! The C API from C, compiled with the system C compiler against the static library
//! of this source tree: `tests/c/api_smoke.c` (every function, error paths included,
//! `-Wall -Wextra -Werror`), the `examples/c/embed_scan.c` example, and the header
//! through a C++ compiler. Skipped with a message when there is no `cc` (a failure
//! under `CI=true`).
//!
//! `cargo test` builds the crate for its Rust tests but does not promise an up-to-date
//! `libedgelpr_capi.a`: on a fresh target directory there may be none, and after an
//! edit the one there may be stale. So the tests build it first ([`static_lib`]).

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn ci() -> bool {
    std::env::var("CI").as_deref() == Ok("true")
}

/// `libedgelpr_capi.a`, built now (once per test binary) by `cargo build -p
/// edgelpr-capi --lib` with this test binary's target directory, target triple and
/// profile: the binary is `<target-dir>/[<triple>/]<dir>/deps/c_api-HASH`, where
/// `<dir>` is `debug` for the test profile (`cargo test`), `release` for the bench
/// profile (`cargo test --release`), else the profile's own name. With the same
/// profile the crates the tests already compiled are reused: only the archive is made.
fn static_lib() -> &'static Path {
    static LIB: OnceLock<PathBuf> = OnceLock::new();
    LIB.get_or_init(|| {
        let exe = std::env::current_exe().unwrap();
        let out = exe.parent().and_then(Path::parent).unwrap().to_path_buf();
        let profile = match out.file_name().and_then(|n| n.to_str()) {
            Some("debug") => "test",
            Some("release") => "bench",
            Some(other) => other,
            None => panic!("no profile directory above {}", exe.display()),
        };
        let mut target_dir = out.parent().unwrap().to_path_buf();
        let mut triple = None;
        // Cargo marks the target directory's root; below it, a cross build's triple.
        if !target_dir.join("CACHEDIR.TAG").exists() {
            triple = target_dir.file_name().map(|t| t.to_owned());
            target_dir = target_dir.parent().unwrap().to_path_buf();
        }
        let mut cmd = Command::new(env!("CARGO"));
        cmd.args([
            "build",
            "--quiet",
            "--lib",
            "-p",
            "edgelpr-capi",
            "--profile",
            profile,
        ])
        .arg("--manifest-path")
        .arg(repo().join("Cargo.toml"))
        .arg("--target-dir")
        .arg(&target_dir);
        if let Some(t) = &triple {
            cmd.arg("--target").arg(t);
        }
        let o = cmd.output().unwrap();
        assert!(
            o.status.success(),
            "{cmd:?}: {}",
            String::from_utf8_lossy(&o.stderr)
        );
        let lib = out.join("libedgelpr_capi.a");
        assert!(lib.is_file(), "{cmd:?} made no {}", lib.display());
        lib
    })
}

fn compiler(var: &str, default: &str, test: &str) -> Option<String> {
    let cc = std::env::var(var).unwrap_or_else(|_| default.to_string());
    match Command::new(&cc).arg("--version").output() {
        Ok(o) if o.status.success() => Some(cc),
        _ => {
            assert!(!ci(), "{test}: no C compiler `{cc}` (CI=true requires one)");
            println!("{test}: skipped (no `{cc}`; set {var})");
            None
        }
    }
}

/// Compiles `src` into `out` against the static library; panics with the compiler's
/// output on failure.
fn build_c(cc: &str, src: &Path, out: &Path) {
    let lib = static_lib();
    let o = Command::new(cc)
        .args(["-std=c11", "-Wall", "-Wextra", "-Werror", "-O1"])
        .arg(src)
        .arg("-I")
        .arg(repo().join("include"))
        .arg(lib)
        .args(["-lpthread", "-ldl", "-lm", "-o"])
        .arg(out)
        .output()
        .unwrap();
    assert!(
        o.status.success(),
        "{cc} {}: {}{}",
        src.display(),
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
}

fn run(exe: &Path, args: &[&Path]) -> String {
    let o = Command::new(exe).args(args).output().unwrap();
    let stdout = String::from_utf8_lossy(&o.stdout).into_owned();
    assert!(
        o.status.success(),
        "{} failed ({}):\n{stdout}{}",
        exe.display(),
        o.status,
        String::from_utf8_lossy(&o.stderr)
    );
    stdout
}

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("edgelpr-capi-{}-{name}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn tiny_model() -> PathBuf {
    repo().join("tests/fixtures/tiny_shufflenet_v2.safetensors")
}

#[test]
fn c_smoke_test_passes() {
    let Some(cc) = compiler("CC", "cc", "c_smoke_test_passes") else {
        return;
    };
    let dir = tmp("smoke");
    let exe = dir.join("api_smoke");
    build_c(
        &cc,
        &Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/c/api_smoke.c"),
        &exe,
    );
    let out = run(&exe, &[&tiny_model()]);
    assert_eq!(out.trim(), "ok");
}

#[test]
fn c_example_embeds_a_scan() {
    let Some(cc) = compiler("CC", "cc", "c_example_embeds_a_scan") else {
        return;
    };
    let dir = tmp("example");
    let exe = dir.join("embed_scan");
    build_c(&cc, &repo().join("examples/c/embed_scan.c"), &exe);
    // A synthetic KITTI scan: a ring of walls around the sensor.
    let scan = dir.join("scan.bin");
    let mut bytes = Vec::new();
    for k in 0..20_000 {
        let a = k as f32 * 0.000_314;
        let r = 5.0 + 3.0 * (3.0 * a).sin();
        for v in [r * a.cos(), r * a.sin(), (k % 20) as f32 * 0.1, 0.5] {
            bytes.extend_from_slice(&v.to_le_bytes());
        }
    }
    std::fs::write(&scan, bytes).unwrap();
    let out = run(&exe, &[&tiny_model(), &scan]);
    assert!(out.contains("input 64x64, d = 32"), "{out}");
    let line = out
        .lines()
        .find(|l| l.starts_with("descriptor[0..8]:"))
        .unwrap_or_else(|| panic!("no descriptor line in\n{out}"));
    let values: Vec<f32> = line
        .split_whitespace()
        .skip(1)
        .map(|v| v.parse().unwrap())
        .collect();
    assert_eq!(values.len(), 8);
    assert!(values.iter().all(|v| v.is_finite() && v.abs() <= 1.0));
    assert!(values.iter().any(|&v| v != 0.0));

    // A missing file is an error message and a non-zero exit, not a crash.
    let o = Command::new(&exe)
        .arg(tiny_model())
        .arg(dir.join("missing.bin"))
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(1));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("edgelpr_bev_project_file failed (-1)"),
        "{err}"
    );
}

#[test]
fn header_compiles_as_cpp() {
    let Some(cxx) = compiler("CXX", "c++", "header_compiles_as_cpp") else {
        return;
    };
    let dir = tmp("cpp");
    let src = dir.join("h.cpp");
    std::fs::write(
        &src,
        "#include \"edgelpr.h\"\nint main() { EdgelprModel *m = nullptr; return edgelpr_model_load(\"x\", &m) == EDGELPR_OK; }\n",
    )
    .unwrap();
    let o = Command::new(&cxx)
        .args(["-std=c++17", "-Wall", "-Wextra", "-Werror", "-fsyntax-only"])
        .arg("-I")
        .arg(repo().join("include"))
        .arg(&src)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
}
