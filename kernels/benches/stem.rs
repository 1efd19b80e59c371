//! The first convolution of each backbone at a 256 x 256 input, batch 1: the direct
//! few-channel kernel (`conv_stem_f32`) beside the implicit GEMM it replaces, on every
//! ISA path this CPU supports. Throughput in FLOP/s (criterion's "elem/s"):
//! `2 * k * k * ic * oc * out_pixels` per call.
//!
//! Shapes, one a line, as `net: input HxW, in -> out channels, kernel, stride, activation`:
//!
//!   ShuffleNetV2 x1.0   256x256  3 -> 24  3x3 s2  relu
//!   ShuffleNetV2 x1.0   256x256  1 -> 24  3x3 s2  relu       (BEV image, weights summed)
//!   MobileNetV3-Large   256x256  3 -> 16  3x3 s2  hardswish
//!   MobileNetV3-Large   256x256  1 -> 16  3x3 s2  hardswish  (BEV image, weights summed)
//!   ResNet18            256x256  3 -> 64  7x7 s2  relu
//!   ResNet18            256x256  1 -> 64  7x7 s2  relu       (BEV image, weights summed)

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use edgelpr_kernels::conv_igemm_f32::{
    conv2d_igemm_f32, conv2d_igemm_f32_scratch_len, ConvWeights,
};
use edgelpr_kernels::conv_ref::test_values;
use edgelpr_kernels::conv_stem_f32::{conv_stem_f32, StemWeights};
use edgelpr_kernels::{Activation, ConvGeom, Epilogue, Isa, Nhwc};
use std::hint::black_box;
use std::time::Duration;

/// `(net, input channels, output channels, kernel, activation)`; all stride 2 at 256.
const SHAPES: &[(&str, usize, usize, usize, Activation)] = &[
    ("shufflenetv2", 3, 24, 3, Activation::Relu),
    ("shufflenetv2", 1, 24, 3, Activation::Relu),
    ("mobilenetv3l", 3, 16, 3, Activation::Hardswish),
    ("mobilenetv3l", 1, 16, 3, Activation::Hardswish),
    ("resnet18", 3, 64, 7, Activation::Relu),
    ("resnet18", 1, 64, 7, Activation::Relu),
];

fn bench_stem(cr: &mut Criterion) {
    let mut group = cr.benchmark_group("stem");
    group
        .warm_up_time(Duration::from_millis(300))
        .measurement_time(Duration::from_millis(800))
        .sample_size(20);
    for &(net, ic, oc, k, act) in SHAPES {
        let geom = ConvGeom::square(k, 2, k / 2);
        let (oh, ow) = geom.output_size(256, 256).unwrap();
        let iv = Nhwc::dense(1, 256, 256, ic);
        let ov = Nhwc::dense(1, oh, ow, oc);
        let x = test_values(iv.min_len(), 1, 1.0);
        let wt = test_values(oc * ic * k * k, 2, 1.0);
        let stem = StemWeights::from_oihw(&wt, oc, ic, geom);
        let bias = test_values(oc, 3, 1.0);
        let ep = Epilogue::new(Some(&bias), act);
        let mut out = vec![0.0f32; ov.min_len()];
        group.throughput(Throughput::Elements((2 * k * k * ic * oc * oh * ow) as u64));
        for isa in Isa::supported() {
            let igemm = ConvWeights::from_oihw(&wt, oc, ic, 1, geom, isa);
            let (ptrs_len, rows_len) = conv2d_igemm_f32_scratch_len(isa, &igemm, iv);
            let (mut ptrs, mut rows) = (vec![std::ptr::null(); ptrs_len], vec![0.0; rows_len]);
            let id = format!("{net}/{ic}to{oc}_k{k}s2");
            group.bench_with_input(
                BenchmarkId::new(format!("{id}/direct"), isa),
                &isa,
                |b, &isa| {
                    b.iter(|| {
                        conv_stem_f32(
                            isa,
                            black_box(&x),
                            iv,
                            &stem,
                            &ep,
                            &mut out,
                            ov,
                            0..ov.pixels(),
                        );
                        black_box(&out);
                    })
                },
            );
            group.bench_with_input(
                BenchmarkId::new(format!("{id}/igemm"), isa),
                &isa,
                |b, &isa| {
                    b.iter(|| {
                        conv2d_igemm_f32(
                            isa,
                            black_box(&x),
                            iv,
                            &igemm,
                            &ep,
                            &mut out,
                            ov,
                            0..ov.pixels(),
                            &mut ptrs,
                            &mut rows,
                        );
                        black_box(&out);
                    })
                },
            );
        }
    }
    group.finish();
}

criterion_group!(benches, bench_stem);
criterion_main!(benches);
