//! GEMM and implicit-GEMM conv throughput on the real layer shapes of the target
//! networks (256x256 input, batch 1), per kernel path, in GFLOP/s (criterion's
//! "elem/s" with one element = one FLOP, `2 * m * n * k` per call).
//!
//! Run: `cargo bench -p edgelpr-kernels --bench gemm [-- FILTER]`; before the groups it
//! prints each path's measured single-core FMA peak (`peak::measure_fma_peak_gflops`),
//! the yardstick for efficiency. Single thread.
//!
//! Pointwise (1x1) layers as GEMM, `m = output pixels, k = in channels, n = out channels`
//! (one representative per stage, as XNNPACK's bench/models tables list them):
//!
//! | name            | net               | layer                       | m      | k   | n    |
//! |-----------------|-------------------|-----------------------------|--------|-----|------|
//! | shv2_s2_pw      | ShuffleNetV2 x1.0 | stage2 branch pw, 64x64     | 4096   | 58  | 58   |
//! | shv2_s3_pw      | ShuffleNetV2 x1.0 | stage3 branch pw, 32x32     | 1024   | 116 | 116  |
//! | shv2_s4_pw      | ShuffleNetV2 x1.0 | stage4 branch pw, 16x16     | 256    | 232 | 232  |
//! | shv2_s5_pw      | ShuffleNetV2 x1.0 | (8x8 branch pw)             | 64     | 464 | 464  |
//! | shv2_conv5      | ShuffleNetV2 x1.0 | conv5, 8x8                  | 64     | 464 | 1024 |
//! | mv3_b1_expand   | MobileNetV3-Large | 128x128, 16 -> 64           | 16384  | 16  | 64   |
//! | mv3_b3_expand   | MobileNetV3-Large | 64x64, 24 -> 72             | 4096   | 24  | 72   |
//! | mv3_b6_expand   | MobileNetV3-Large | 32x32, 40 -> 120            | 1024   | 40  | 120  |
//! | mv3_b7_expand   | MobileNetV3-Large | 16x16, 80 -> 240            | 256    | 80  | 240  |
//! | mv3_b11_expand  | MobileNetV3-Large | 16x16, 112 -> 672           | 256    | 112 | 672  |
//! | mv3_b14_expand  | MobileNetV3-Large | 8x8, 160 -> 960             | 64     | 160 | 960  |
//! | mv3_b14_se_fc1  | MobileNetV3-Large | SE squeeze, 960 -> 240      | 1      | 960 | 240  |
//! | mv3_b14_se_fc2  | MobileNetV3-Large | SE excite, 240 -> 960       | 1      | 240 | 960  |
//! | mv3_head        | MobileNetV3-Large | descriptor head, batch 1    | 1      | 960 | 1000 |
//! | shv2_head       | ShuffleNetV2 x1.0 | descriptor head, batch 1    | 1      | 1024| 1000 |
//! | square512       | -                 | large square GEMM           | 512    | 512 | 512  |
//!
//! KxK convolutions as implicit GEMM (`k = kh * kw * in_ch`), NHWC, pad = k / 2:
//!
//! | name            | net      | layer                         | out    | K    | oc  |
//! |-----------------|----------|-------------------------------|--------|------|-----|
//! | r18_conv1       | ResNet18 | 7x7 s2, 256x256x3 -> 128x128  | 16384  | 147  | 64  |
//! | r18_l1_3x3      | ResNet18 | 3x3 s1, 64x64x64              | 4096   | 576  | 64  |
//! | r18_l2_3x3      | ResNet18 | 3x3 s1, 32x32x128             | 1024   | 1152 | 128 |
//! | r18_l3_3x3      | ResNet18 | 3x3 s1, 16x16x256             | 256    | 2304 | 256 |
//! | r18_l4_3x3      | ResNet18 | 3x3 s1, 8x8x512               | 64     | 4608 | 512 |

use criterion::{black_box, criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use edgelpr_kernels::conv_igemm_f32::{
    conv2d_igemm_f32, conv2d_igemm_f32_scratch_len, ConvWeights,
};
use edgelpr_kernels::conv_ref::test_values;
use edgelpr_kernels::gemm_f32::{gemm_f32, PackedB};
use edgelpr_kernels::peak::measure_fma_peak_gflops;
use edgelpr_kernels::{Activation, ConvGeom, Epilogue, Isa, Nhwc};
use std::time::Duration;

/// `(name, m, k, n)`.
const GEMMS: &[(&str, usize, usize, usize)] = &[
    ("shv2_s2_pw", 64 * 64, 58, 58),
    ("shv2_s3_pw", 32 * 32, 116, 116),
    ("shv2_s4_pw", 16 * 16, 232, 232),
    ("shv2_s5_pw", 8 * 8, 464, 464),
    ("shv2_conv5", 8 * 8, 464, 1024),
    ("mv3_b1_expand", 128 * 128, 16, 64),
    ("mv3_b3_expand", 64 * 64, 24, 72),
    ("mv3_b6_expand", 32 * 32, 40, 120),
    ("mv3_b7_expand", 16 * 16, 80, 240),
    ("mv3_b11_expand", 16 * 16, 112, 672),
    ("mv3_b14_expand", 8 * 8, 160, 960),
    ("mv3_b14_se_fc1", 1, 960, 240),
    ("mv3_b14_se_fc2", 1, 240, 960),
    ("mv3_head", 1, 960, 1000),
    ("shv2_head", 1, 1024, 1000),
    ("square512", 512, 512, 512),
];

/// `(name, h, w, ic, oc, kernel, stride)`, pad = kernel / 2.
const CONVS: &[(&str, usize, usize, usize, usize, usize, usize)] = &[
    ("r18_conv1", 256, 256, 3, 64, 7, 2),
    ("r18_l1_3x3", 64, 64, 64, 64, 3, 1),
    ("r18_l2_3x3", 32, 32, 128, 128, 3, 1),
    ("r18_l3_3x3", 16, 16, 256, 256, 3, 1),
    ("r18_l4_3x3", 8, 8, 512, 512, 3, 1),
];

fn config() -> Criterion {
    Criterion::default()
        .sample_size(10)
        .warm_up_time(Duration::from_millis(300))
        .measurement_time(Duration::from_millis(1500))
        .configure_from_args()
}

fn print_peaks() {
    for isa in Isa::supported() {
        let g = measure_fma_peak_gflops(isa, 500);
        println!("fma peak {isa}: {g:.1} GFLOP/s (single core)");
    }
}

fn bench_gemm(c: &mut Criterion) {
    for &(name, m, k, n) in GEMMS {
        let mut group = c.benchmark_group(format!("gemm/{name}"));
        group.throughput(Throughput::Elements((2 * m * n * k) as u64));
        let a = test_values(m * k, 1, 1.0);
        let w = test_values(n * k, 2, 0.1);
        let bias = test_values(n, 3, 0.1);
        let ep = Epilogue::new(Some(&bias), Activation::Relu);
        let mut out = vec![0.0f32; m * n];
        for isa in Isa::supported() {
            let b = PackedB::from_out_in(&w, n, k, isa);
            group.bench_function(BenchmarkId::from_parameter(isa), |bch| {
                bch.iter(|| gemm_f32(isa, m, black_box(&a), k, &b, &ep, &mut out, n))
            });
        }
        group.finish();
    }
}

fn bench_conv(c: &mut Criterion) {
    for &(name, h, w, ic, oc, kk, s) in CONVS {
        let geom = ConvGeom::square(kk, s, kk / 2);
        let (oh, ow) = geom.output_size(h, w).unwrap();
        let iv = Nhwc::dense(1, h, w, ic);
        let ov = Nhwc::dense(1, oh, ow, oc);
        let mut group = c.benchmark_group(format!("conv/{name}"));
        group.throughput(Throughput::Elements(
            (2 * oh * ow * oc * kk * kk * ic) as u64,
        ));
        let x = test_values(iv.min_len(), 1, 1.0);
        let wt = test_values(oc * ic * kk * kk, 2, 0.1);
        let bias = test_values(oc, 3, 0.1);
        let ep = Epilogue::new(Some(&bias), Activation::Relu);
        let mut out = vec![0.0f32; ov.min_len()];
        for isa in Isa::supported() {
            let cw = ConvWeights::from_oihw(&wt, oc, ic, 1, geom, isa);
            let (ptrs_len, rows_len) = conv2d_igemm_f32_scratch_len(isa, &cw, iv);
            let (mut ptrs, mut rows) = (vec![std::ptr::null(); ptrs_len], vec![0.0; rows_len]);
            group.bench_function(BenchmarkId::from_parameter(isa), |bch| {
                bch.iter(|| {
                    conv2d_igemm_f32(
                        isa,
                        black_box(&x),
                        iv,
                        &cw,
                        &ep,
                        &mut out,
                        ov,
                        0..ov.pixels(),
                        &mut ptrs,
                        &mut rows,
                    )
                })
            });
        }
        group.finish();
    }
}

fn peaks(_: &mut Criterion) {
    print_peaks();
}

criterion_group! {
    name = benches;
    config = config();
    targets = peaks, bench_gemm, bench_conv
}
criterion_main!(benches);
