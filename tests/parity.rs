//! Parity with PyTorch (float64 goldens): descriptors within 1e-4 relative max-abs and
//! cosine >= 0.99999 per row; for the tiny models every tapped layer too.

mod common;

use common::*;
use edgelpr::{Engine, EngineOptions, Isa, Model};
use edgelpr_kernels::eltwise_f32::nhwc_to_nchw_f32;
use edgelpr_kernels::Nhwc;
use edgelpr_weights::WeightFile;
use std::path::Path;

fn check_fixture(
    dir: &Path,
    model_file: &str,
    golden_file: &str,
    isa: Isa,
    threads: usize,
    taps: bool,
) {
    let model = Model::load(dir.join(model_file)).unwrap_or_else(|e| panic!("{e}"));
    assert!(
        model.unused_tensors().is_empty(),
        "{model_file}: unused {:?}",
        model.unused_tensors()
    );
    let g = WeightFile::open(dir.join(golden_file)).unwrap_or_else(|e| panic!("{e}"));
    let (ishape, input) = golden(&g, "input");
    let (n, c, h, w) = (ishape[0], ishape[1], ishape[2], ishape[3]);
    let opts = EngineOptions {
        batch: n,
        in_channels: c,
        height: h,
        width: w,
        threads,
        isa: Some(isa),
        keep_taps: taps,
        precision: edgelpr::Precision::F32,
    };
    let mut engine = Engine::new(&model, opts).unwrap_or_else(|e| panic!("{e}"));
    let got = engine.embed(&input).unwrap_or_else(|e| panic!("{e}"));
    let (_, want) = golden(&g, "descriptor");
    let (_, want_l2) = golden(&g, "descriptor_l2");
    let err = rel_max_abs(&got.raw, &want);
    let cos = min_row_cosine(&got.raw, &want, got.d);
    let err_l2 = rel_max_abs(&got.l2, &want_l2);
    let fused = engine
        .plan()
        .steps
        .iter()
        .filter(|s| s.kernel.name() == "expand_dw")
        .count();
    println!("{model_file} [{isa}, {threads} threads]: rel max-abs {err:.2e}, min cosine {cos:.8}, l2 rel {err_l2:.2e}, arena {} KiB, {fused} fused expansions", engine.plan().arena_bytes() / 1024);
    assert!(
        err <= 1e-4,
        "{model_file} [{isa}]: descriptor rel max-abs error {err:.3e} > 1e-4"
    );
    assert!(
        cos >= 0.99999,
        "{model_file} [{isa}]: min row cosine {cos} < 0.99999"
    );
    assert!(
        err_l2 <= 1e-4,
        "{model_file} [{isa}]: descriptor_l2 rel error {err_l2:.3e}"
    );
    if model_file.starts_with("mobilenet_v3") && h >= 256 {
        // Its 128 x 128 x 64 expansion (4 MB) is past the fusion threshold: this parity
        // check covers the fused step.
        assert!(fused >= 1, "{model_file} [{isa}]: no fused expansion");
    }
    if !taps {
        return;
    }
    let names: Vec<String> = g
        .names()
        .filter(|k| k.starts_with("act."))
        .map(str::to_string)
        .collect();
    assert!(!names.is_empty());
    for name in names {
        let (shape, want) = golden(&g, &name);
        let tap = &name[4..];
        let (view, nhwc) = engine
            .tap(tap)
            .unwrap_or_else(|| panic!("{model_file}: no tap `{tap}`"));
        assert_eq!(
            (view.c, view.h, view.w),
            (shape[1], shape[2], shape[3]),
            "{model_file} {tap} shape"
        );
        let first = Nhwc { n: 1, ..view };
        let mut nchw = vec![0.0; first.pixels() * first.c];
        nhwc_to_nchw_f32(
            Isa::Scalar,
            &nhwc[..first.pixels() * first.c],
            first,
            &mut nchw,
        );
        let e = rel_max_abs(&nchw, &want);
        assert!(
            e <= 1e-4,
            "{model_file}: tap `{tap}` rel max-abs error {e:.3e}"
        );
    }
}

#[test]
fn tiny_fixtures_match_pytorch_on_every_isa() {
    let dir = tiny_dir();
    let entries: Vec<_> = index_entries(&dir)
        .into_iter()
        .filter(|(f, _)| f.starts_with("tiny_"))
        .collect();
    assert_eq!(entries.len(), 3);
    for isa in Isa::supported() {
        for (m, g) in &entries {
            check_fixture(&dir, m, g, isa, 1, true);
            check_fixture(&dir, m, g, isa, 2, false);
        }
    }
}

#[test]
fn full_size_fixtures_match_pytorch() {
    let Some(dir) = full_dir("full_size_fixtures_match_pytorch") else {
        return;
    };
    let best = Isa::supported().into_iter().max().unwrap_or(Isa::Scalar);
    for (m, g) in index_entries(&dir)
        .into_iter()
        .filter(|(f, _)| !f.starts_with("tiny_"))
    {
        // MobileNetV3's f32 plans fuse its 128 x 128 expansion into the depthwise conv,
        // which only the full-size input reaches: that fixture on every path.
        let isas = if m.starts_with("mobilenet") {
            Isa::supported()
        } else {
            vec![best]
        };
        for isa in isas {
            check_fixture(&dir, &m, &g, isa, 2, true);
        }
    }
}

/// f16 plans: per-row cosine to the f32 descriptors >= 0.9995 and within 1e-2 relative
/// (max-abs) of the golden, on every f16 path the CPU has (the ISA cap selects it:
/// scalar -> portable, avx2 -> F16C, avx512 -> the AMX-BF16 split path where usable,
/// else f32-accumulating AVX-512; `EDGELPR_ISA=avx512` keeps the latter on AMX CPUs).
fn check_f16(dir: &Path, model_file: &str, golden_file: &str, isa: Isa, golden_bound: f64) {
    let model = Model::load(dir.join(model_file)).unwrap_or_else(|e| panic!("{e}"));
    let g = WeightFile::open(dir.join(golden_file)).unwrap_or_else(|e| panic!("{e}"));
    let (ishape, input) = golden(&g, "input");
    let (n, c, h, w) = (ishape[0], ishape[1], ishape[2], ishape[3]);
    let run = |precision| {
        let opts = EngineOptions {
            batch: n,
            in_channels: c,
            height: h,
            width: w,
            threads: 2,
            isa: Some(isa),
            keep_taps: false,
            precision,
        };
        let mut e = Engine::new(&model, opts).unwrap_or_else(|e| panic!("{e}"));
        let d = e.embed(&input).unwrap_or_else(|e| panic!("{e}"));
        // Each step's output bytes and element size, and whether a step is fused.
        let outs: Vec<(String, usize, usize)> = e
            .plan()
            .steps
            .iter()
            .map(|s| {
                let o = s.output;
                (
                    s.name.clone(),
                    o.view.min_len() * o.elem.size(),
                    o.elem.size(),
                )
            })
            .collect();
        let fused: Vec<String> = e
            .plan()
            .steps
            .iter()
            .filter(|s| s.kernel.name() == "expand_dw")
            .map(|s| s.name.clone())
            .collect();
        (d, e.plan().arena_bytes(), outs, fused)
    };
    let (f32d, a32, o32, fused32) = run(edgelpr::Precision::F32);
    let (f16d, a16, o16, fused16) = run(edgelpr::Precision::F16);
    let (_, want) = golden(&g, "descriptor");
    let cos = min_row_cosine(&f16d.raw, &f32d.raw, f16d.d);
    let err = rel_max_abs(&f16d.raw, &want);
    println!("{model_file} f16 [{isa}]: min cosine to f32 {cos:.6}, rel max-abs to golden {err:.2e}, arena {} -> {} KiB", a32 / 1024, a16 / 1024);
    assert!(cos >= 0.9995, "{model_file} f16 [{isa}]: cosine {cos}");
    assert!(
        err <= golden_bound,
        "{model_file} f16 [{isa}]: rel error {err:.3e} > {golden_bound:.0e}"
    );
    // Every tensor both plans store takes half the bytes in f16 (the L2-normalised
    // output stays f32).
    for (name, b16, e16) in &o16 {
        if let Some((_, b32, _)) = o32.iter().find(|(n, _, _)| n == name) {
            if *e16 == 2 {
                assert_eq!(b16 * 2, *b32, "{model_file}: `{name}` f16 output not half");
            }
        }
    }
    // Both precisions fuse expansions past 2 MiB into their depthwise conv (no
    // expanded tensor in the arena); f16 tensors take half the bytes, so an f32 plan may
    // fuse a pair the f16 plan keeps (2-4 MiB in f32): then only the per-tensor halving
    // is comparable. With the same pairs fused, the whole arena halves.
    println!("{model_file} fused pairs: f32 {fused32:?}, f16 {fused16:?}");
    assert!(
        fused16.iter().all(|p| fused32.contains(p)),
        "{model_file}: f16 fuses a pair f32 does not"
    );
    if fused16 != fused32 {
        assert!(a16 < a32, "{model_file}: f16 arena {a16} >= f32 {a32}");
    } else {
        assert!(
            a16 * 10 <= a32 * 6,
            "{model_file}: f16 arena {a16} not about half of {a32}"
        );
    }
}

#[test]
fn f16_within_bounds_on_tiny_fixtures_every_path() {
    let dir = tiny_dir();
    for isa in Isa::supported() {
        for (m, g) in index_entries(&dir)
            .into_iter()
            .filter(|(f, _)| f.starts_with("tiny_"))
        {
            // The tiny MobileNetV3 is too ill-conditioned for any f16 storage to reach
            // 1e-2: rounding its file's weights to f16 alone, all else in f32, gives
            // 2.3e-2. Its cosine bound holds; the golden bound is the 1e-2 on
            // the full-size fixtures below.
            check_f16(&dir, &m, &g, isa, 3e-2);
        }
    }
}

#[test]
fn f16_within_bounds_on_full_size_fixtures() {
    let Some(dir) = full_dir("f16_within_bounds_on_full_size_fixtures") else {
        return;
    };
    for isa in Isa::supported().into_iter().filter(|&i| i != Isa::Scalar) {
        for (m, g) in index_entries(&dir)
            .into_iter()
            .filter(|(f, _)| !f.starts_with("tiny_"))
        {
            check_f16(&dir, &m, &g, isa, 1e-2);
        }
    }
}
