//! f16 kernels against their f32 counterparts on the networks' layer shapes, measured
//! the way BENCHMARKS.md asks on a shared machine: all candidates of a shape run
//! interleaved, round after round, and each keeps its best ~10 ms window; the report
//! is GFLOP/s (2 per multiply-add of the direct convolution) and the f16 / f32 time
//! ratio.
//!
//! `cargo run --release -p edgelpr-kernels --example f16_kernels [rounds]`
//! (`EDGELPR_ISA=avx2` caps both precisions to AVX2 / F16C).

use edgelpr_kernels::conv_igemm_f16::{
    conv2d_igemm_f16, conv2d_igemm_f16_scratch_len, ConvWeightsF16,
};
use edgelpr_kernels::conv_igemm_f32::{
    conv2d_igemm_f32, conv2d_igemm_f32_scratch_len, ConvWeights,
};
use edgelpr_kernels::conv_ref::test_values;
use edgelpr_kernels::conv_winograd_f32::{
    conv2d_winograd_f16, conv2d_winograd_f32, winograd_scratch_len, Variant, WinogradWeights,
};
use edgelpr_kernels::dwconv_f16::{dwconv_f16, DwWeightsF16};
use edgelpr_kernels::dwconv_f32::{dwconv_f32, DwWeights};
use edgelpr_kernels::epilogue_f16::testing::to_f16;
use edgelpr_kernels::epilogue_f16::EpilogueF16;
use edgelpr_kernels::gemm_f16::{gemm_f16, gemm_f16_scratch_len, PackedBF16};
use edgelpr_kernels::gemm_f32::{gemm_f32, PackedB};
use edgelpr_kernels::isa_f16::HalfPath;
use edgelpr_kernels::{Activation, ConvGeom, Epilogue, Isa, Nhwc};
use half::f16;
use std::hint::black_box;
use std::time::Instant;

/// A named candidate: one call of the kernel under test.
type Run<'a> = (String, Box<dyn FnMut() + 'a>);

/// Best seconds per call of each candidate over `rounds` interleaved ~10 ms windows.
fn race(rounds: usize, cands: &mut [Run]) -> Vec<f64> {
    let mut best = vec![f64::INFINITY; cands.len()];
    for (_, f) in cands.iter_mut() {
        f(); // warm caches and lazily built state
    }
    for _ in 0..rounds {
        for (b, (_, f)) in best.iter_mut().zip(cands.iter_mut()) {
            let t0 = Instant::now();
            let mut n = 0u32;
            while t0.elapsed().as_secs_f64() < 0.01 {
                f();
                n += 1;
            }
            *b = b.min(t0.elapsed().as_secs_f64() / n as f64);
        }
    }
    best
}

fn report(shape: &str, flops: f64, rounds: usize, mut cands: Vec<Run>) {
    let best = race(rounds, &mut cands);
    let f32_time = cands
        .iter()
        .zip(&best)
        .find(|((n, _), _)| n.starts_with("f32"))
        .map(|(_, &t)| t);
    for ((name, _), t) in cands.iter().zip(&best) {
        let ratio = f32_time.map_or(String::new(), |f| format!("  {:.2}x f32", t / f));
        println!(
            "{shape:<28} {name:<22} {:>8.1} GFLOP/s  {:>8.1} us{ratio}",
            flops / t * 1e-9,
            t * 1e6
        );
    }
}

/// The f16 paths to measure under the engine's ISA cap (no portable path: far slower).
fn paths(isa: Isa) -> Vec<HalfPath> {
    HalfPath::supported()
        .into_iter()
        .filter(|p| *p != HalfPath::Scalar && p.isa() <= isa)
        .collect()
}

fn main() {
    let rounds: usize = std::env::args()
        .nth(1)
        .and_then(|a| a.parse().ok())
        .unwrap_or(20);
    let isa = match Isa::selected() {
        Ok(isa) => isa,
        Err(e) => {
            eprintln!("{e}");
            std::process::exit(2);
        }
    };
    println!("ISA cap {isa}; best of {rounds} interleaved 10 ms windows");
    for &(m, k, n) in &[
        (4096usize, 58usize, 58usize),
        (16384, 16, 64),
        (1024, 116, 116),
        (256, 112, 672),
        (64, 160, 960),
        (64, 464, 1024),
    ] {
        let a32 = test_values(m * k, 1, 1.0);
        let a = to_f16(&a32);
        let w = test_values(n * k, 2, (6.0 / k as f32).sqrt());
        let bias = test_values(n, 3, 0.1);
        let mut cands: Vec<Run> = Vec::new();
        for path in paths(isa) {
            let b = PackedBF16::from_out_in(&w, n, k, path);
            let mut out = vec![f16::ZERO; m * n];
            let mut scratch = vec![0.0; gemm_f16_scratch_len(path, k)];
            let (a, bias) = (&a, &bias);
            cands.push((
                format!("f16_{path}"),
                Box::new(move || {
                    let ep = EpilogueF16::new(Some(bias), Activation::Relu);
                    gemm_f16(path, m, black_box(a), k, &b, &ep, &mut out, n, &mut scratch)
                }),
            ));
        }
        let b = PackedB::from_out_in(&w, n, k, isa);
        let mut out = vec![0f32; m * n];
        let (a32, bias) = (&a32, &bias);
        cands.push((
            format!("f32_{isa}"),
            Box::new(move || {
                let ep = Epilogue::new(Some(bias), Activation::Relu);
                gemm_f32(isa, m, black_box(a32), k, &b, &ep, &mut out, n)
            }),
        ));
        let flops = 2.0 * (m * k * n) as f64;
        report(&format!("gemm m{m} k{k} n{n}"), flops, rounds, cands);
    }
    // 3x3 stride-1 convolutions (ResNet18 layers) plus the two stems.
    for &(hw, ic, oc, kk, s) in &[
        (64usize, 64usize, 64usize, 3usize, 1usize),
        (32, 128, 128, 3, 1),
        (16, 256, 256, 3, 1),
        (8, 512, 512, 3, 1),
        (256, 3, 64, 7, 2),
        (256, 3, 16, 3, 2),
    ] {
        let geom = ConvGeom::square(kk, s, kk / 2);
        let iv = Nhwc::dense(1, hw, hw, ic);
        let (oh, ow) = geom.output_size(hw, hw).expect("window fits");
        let ov = Nhwc::dense(1, oh, ow, oc);
        let x32 = test_values(iv.min_len(), 1, 1.0);
        let x = to_f16(&x32);
        let w = test_values(oc * ic * kk * kk, 2, (6.0 / (kk * kk * ic) as f32).sqrt());
        let bias = test_values(oc, 3, 0.1);
        let mut cands: Vec<Run> = Vec::new();
        let wino = kk == 3 && s == 1;
        for path in paths(isa) {
            let cw = ConvWeightsF16::from_oihw(&w, oc, ic, 1, geom, path);
            let mut out = vec![f16::ZERO; ov.min_len()];
            let mut scratch = vec![0.0; conv2d_igemm_f16_scratch_len(&cw)];
            let (x, bias) = (&x, &bias);
            cands.push((
                format!("f16_{path} igemm"),
                Box::new(move || {
                    let ep = EpilogueF16::new(Some(bias), Activation::Relu);
                    conv2d_igemm_f16(
                        path,
                        black_box(x),
                        iv,
                        &cw,
                        &ep,
                        &mut out,
                        ov,
                        0..ov.pixels(),
                        &mut scratch,
                    )
                }),
            ));
            if !wino || path == HalfPath::Avx512Fp16 {
                continue;
            }
            for (variant, half_u) in [
                (Variant::F4x4, true),
                (Variant::F4x4, false),
                (Variant::F2x2, true),
            ] {
                let ww = if half_u {
                    WinogradWeights::from_oihw_variant_f16(&w, oc, ic, variant, path)
                } else {
                    WinogradWeights::from_oihw_variant(&w, oc, ic, variant, path.isa())
                };
                let mut scratch = vec![0f32; winograd_scratch_len(&ww, iv, oh)];
                let mut out = vec![f16::ZERO; ov.min_len()];
                let u = if half_u { "U16" } else { "U32" };
                cands.push((
                    format!("f16_{path} {variant:?} {u}"),
                    Box::new(move || {
                        let ep = EpilogueF16::new(Some(bias), Activation::Relu);
                        conv2d_winograd_f16(
                            path,
                            black_box(x),
                            iv,
                            &ww,
                            &ep,
                            &mut out,
                            ov,
                            0..oh,
                            &mut scratch,
                        )
                    }),
                ));
            }
        }
        let cw = ConvWeights::from_oihw(&w, oc, ic, 1, geom, isa);
        let mut out = vec![0f32; ov.min_len()];
        let (ptrs_len, rows_len) = conv2d_igemm_f32_scratch_len(isa, &cw, iv);
        let (mut ptrs, mut rows) = (vec![std::ptr::null(); ptrs_len], vec![0.0; rows_len]);
        let (x32, bias) = (&x32, &bias);
        cands.push((
            format!("f32_{isa} igemm"),
            Box::new(move || {
                let ep = Epilogue::new(Some(bias), Activation::Relu);
                conv2d_igemm_f32(
                    isa,
                    black_box(x32),
                    iv,
                    &cw,
                    &ep,
                    &mut out,
                    ov,
                    0..ov.pixels(),
                    &mut ptrs,
                    &mut rows,
                )
            }),
        ));
        if wino {
            let ww = WinogradWeights::from_oihw(&w, oc, ic, isa);
            let mut scratch = vec![0f32; winograd_scratch_len(&ww, iv, oh)];
            let mut out = vec![0f32; ov.min_len()];
            cands.push((
                format!("f32_{isa} F4x4"),
                Box::new(move || {
                    let ep = Epilogue::new(Some(bias), Activation::Relu);
                    conv2d_winograd_f32(
                        isa,
                        black_box(x32),
                        iv,
                        &ww,
                        &ep,
                        &mut out,
                        ov,
                        0..oh,
                        &mut scratch,
                    )
                }),
            ));
        }
        let flops = 2.0 * (oh * ow * oc * ic * kk * kk) as f64;
        report(
            &format!("conv {hw}x{hw} {ic}->{oc} k{kk}s{s}"),
            flops,
            rounds,
            cands,
        );
    }
    for &(hw, ch, kk, s) in &[
        (128usize, 16usize, 3usize, 1usize),
        (128, 64, 3, 2),
        (64, 72, 3, 1),
        (32, 120, 5, 1),
        (16, 672, 5, 2),
        (8, 960, 5, 1),
    ] {
        let geom = ConvGeom::square(kk, s, kk / 2);
        let iv = Nhwc::dense(1, hw, hw, ch);
        let (oh, ow) = geom.output_size(hw, hw).expect("window fits");
        let ov = Nhwc::dense(1, oh, ow, ch);
        let x32 = test_values(iv.min_len(), 1, 1.0);
        let x = to_f16(&x32);
        let w = test_values(ch * kk * kk, 2, (6.0 / (kk * kk) as f32).sqrt());
        let bias = test_values(ch, 3, 0.1);
        let mut cands: Vec<Run> = Vec::new();
        for path in paths(isa) {
            let dw = DwWeightsF16::from_oihw(&w, ch, geom);
            let mut out = vec![f16::ZERO; ov.min_len()];
            let (x, bias) = (&x, &bias);
            cands.push((
                format!("f16_{path}"),
                Box::new(move || {
                    let ep = EpilogueF16::new(Some(bias), Activation::Hardswish);
                    dwconv_f16(
                        path,
                        black_box(x),
                        iv,
                        &dw,
                        &ep,
                        &mut out,
                        ov,
                        0..ov.pixels(),
                    )
                }),
            ));
        }
        let dw = DwWeights::from_oihw(&w, ch, geom);
        let mut out = vec![0f32; ov.min_len()];
        let (x32, bias) = (&x32, &bias);
        cands.push((
            format!("f32_{isa}"),
            Box::new(move || {
                let ep = Epilogue::new(Some(bias), Activation::Hardswish);
                dwconv_f32(
                    isa,
                    black_box(x32),
                    iv,
                    &dw,
                    &ep,
                    &mut out,
                    ov,
                    0..ov.pixels(),
                )
            }),
        ));
        let flops = 2.0 * (oh * ow * ch * kk * kk) as f64;
        report(
            &format!("dw {hw}x{hw} c{ch} k{kk}s{s}"),
            flops,
            rounds,
            cands,
        );
    }
}
