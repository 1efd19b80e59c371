//! f16 kernels per [`HalfPath`] next to the f32 kernels, on real network shapes.
//! Throughput is reported in elements = FLOPs (2 per multiply-add), so criterion's
//! `Gelem/s` reads as GFLOP/s. Single thread.

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use edgelpr_kernels::conv_igemm_f16::{
    conv2d_igemm_f16, conv2d_igemm_f16_scratch_len, ConvWeightsF16,
};
use edgelpr_kernels::conv_igemm_f32::{
    conv2d_igemm_f32, conv2d_igemm_f32_scratch_len, ConvWeights,
};
use edgelpr_kernels::conv_ref::test_values;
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
use std::time::Duration;

fn f32_isa() -> Isa {
    Isa::detect()
}

fn bench_gemm(c: &mut Criterion) {
    let mut g = c.benchmark_group("pointwise");
    g.sample_size(10)
        .warm_up_time(Duration::from_millis(300))
        .measurement_time(Duration::from_secs(1));
    for &(m, k, n) in &[
        (4096usize, 58usize, 58usize),
        (1024, 116, 116),
        (256, 112, 672),
        (64, 160, 960),
    ] {
        let shape = format!("m{m}_k{k}_n{n}");
        g.throughput(Throughput::Elements((2 * m * k * n) as u64));
        let a32 = test_values(m * k, 1, 1.0);
        let a = to_f16(&a32);
        let w = test_values(n * k, 2, (6.0 / k as f32).sqrt());
        let bias = test_values(n, 3, 0.1);
        for path in HalfPath::supported() {
            let b = PackedBF16::from_out_in(&w, n, k, path);
            let ep = EpilogueF16::new(Some(&bias), Activation::Relu);
            let mut out = vec![f16::ZERO; m * n];
            let scr = &mut vec![0.0; gemm_f16_scratch_len(path, k)];
            g.bench_with_input(
                BenchmarkId::new(format!("f16_{path}"), &shape),
                &(),
                |bch, _| {
                    bch.iter(|| gemm_f16(path, m, black_box(&a), k, &b, &ep, &mut out, n, scr))
                },
            );
        }
        let isa = f32_isa();
        let b = PackedB::from_out_in(&w, n, k, isa);
        let ep = Epilogue::new(Some(&bias), Activation::Relu);
        let mut out = vec![0f32; m * n];
        g.bench_with_input(
            BenchmarkId::new(format!("f32_{isa}"), &shape),
            &(),
            |bch, _| bch.iter(|| gemm_f32(isa, m, black_box(&a32), k, &b, &ep, &mut out, n)),
        );
    }
    g.finish();
}

fn bench_conv(c: &mut Criterion) {
    let mut g = c.benchmark_group("conv3x3");
    g.sample_size(10)
        .warm_up_time(Duration::from_millis(300))
        .measurement_time(Duration::from_secs(2));
    for &(hw, ch) in &[(64usize, 64usize), (16, 256)] {
        let shape = format!("{hw}x{hw}x{ch}");
        let geom = ConvGeom::square(3, 1, 1);
        let v = Nhwc::dense(1, hw, hw, ch);
        g.throughput(Throughput::Elements((2 * hw * hw * ch * ch * 9) as u64));
        let x32 = test_values(v.min_len(), 1, 1.0);
        let x = to_f16(&x32);
        let w = test_values(ch * ch * 9, 2, (6.0 / (9 * ch) as f32).sqrt());
        let bias = test_values(ch, 3, 0.1);
        for path in HalfPath::supported() {
            if path == HalfPath::Scalar {
                continue; // ~100x slower; covered by the pointwise group
            }
            let cw = ConvWeightsF16::from_oihw(&w, ch, ch, 1, geom, path);
            let ep = EpilogueF16::new(Some(&bias), Activation::Relu);
            let mut out = vec![f16::ZERO; v.min_len()];
            let mut scratch = vec![0.0; conv2d_igemm_f16_scratch_len(&cw)];
            g.bench_with_input(
                BenchmarkId::new(format!("f16_{path}"), &shape),
                &(),
                |bch, _| {
                    bch.iter(|| {
                        conv2d_igemm_f16(
                            path,
                            black_box(&x),
                            v,
                            &cw,
                            &ep,
                            &mut out,
                            v,
                            0..v.pixels(),
                            &mut scratch,
                        )
                    })
                },
            );
        }
        let isa = f32_isa();
        let cw = ConvWeights::from_oihw(&w, ch, ch, 1, geom, isa);
        let ep = Epilogue::new(Some(&bias), Activation::Relu);
        let mut out = vec![0f32; v.min_len()];
        let (ptrs_len, rows_len) = conv2d_igemm_f32_scratch_len(isa, &cw, v);
        let (mut ptrs, mut rows) = (vec![std::ptr::null(); ptrs_len], vec![0.0; rows_len]);
        g.bench_with_input(
            BenchmarkId::new(format!("f32_{isa}"), &shape),
            &(),
            |bch, _| {
                bch.iter(|| {
                    conv2d_igemm_f32(
                        isa,
                        black_box(&x32),
                        v,
                        &cw,
                        &ep,
                        &mut out,
                        v,
                        0..v.pixels(),
                        &mut ptrs,
                        &mut rows,
                    )
                })
            },
        );
    }
    g.finish();
}

fn bench_dw(c: &mut Criterion) {
    let mut g = c.benchmark_group("depthwise");
    g.sample_size(10)
        .warm_up_time(Duration::from_millis(300))
        .measurement_time(Duration::from_secs(1));
    for &(hw, ch, k) in &[(64usize, 72usize, 3usize), (32, 120, 5)] {
        let shape = format!("{hw}x{hw}x{ch}_k{k}");
        let geom = ConvGeom::square(k, 1, k / 2);
        let v = Nhwc::dense(1, hw, hw, ch);
        g.throughput(Throughput::Elements((2 * hw * hw * ch * k * k) as u64));
        let x32 = test_values(v.min_len(), 1, 1.0);
        let x = to_f16(&x32);
        let w = test_values(ch * k * k, 2, (6.0 / (k * k) as f32).sqrt());
        let bias = test_values(ch, 3, 0.1);
        for path in HalfPath::supported() {
            let dw = DwWeightsF16::from_oihw(&w, ch, geom);
            let ep = EpilogueF16::new(Some(&bias), Activation::Hardswish);
            let mut out = vec![f16::ZERO; v.min_len()];
            g.bench_with_input(
                BenchmarkId::new(format!("f16_{path}"), &shape),
                &(),
                |bch, _| {
                    bch.iter(|| {
                        dwconv_f16(path, black_box(&x), v, &dw, &ep, &mut out, v, 0..v.pixels())
                    })
                },
            );
        }
        let isa = f32_isa();
        let dw = DwWeights::from_oihw(&w, ch, geom);
        let ep = Epilogue::new(Some(&bias), Activation::Hardswish);
        let mut out = vec![0f32; v.min_len()];
        g.bench_with_input(
            BenchmarkId::new(format!("f32_{isa}"), &shape),
            &(),
            |bch, _| {
                bch.iter(|| {
                    dwconv_f32(
                        isa,
                        black_box(&x32),
                        v,
                        &dw,
                        &ep,
                        &mut out,
                        v,
                        0..v.pixels(),
                    )
                })
            },
        );
    }
    g.finish();
}

criterion_group!(benches, bench_gemm, bench_conv, bench_dw);
criterion_main!(benches);
