//! Depthwise convolution over the real layer shapes of the EdgeLPR backbones at a
//! 256 x 256 input, batch 1, on every ISA path this CPU supports.
//!
//! Throughput is reported in FLOP/s (criterion's "elem/s"): `2 * k * k * c * out_pixels`
//! per call. Each epilogue is what the network fuses after the depthwise conv (BN folded
//! into the bias, then the block's activation, if any).
//!
//! Shapes, one a line, as `net: input HxW, channels, kernel, stride, activation`
//! (the layout of XNNPACK's bench/models/*.txt):
//!
//! ShuffleNetV2 x1.0 (3x3 only; BN, no activation after the depthwise conv):
//!   64x64   c=24   3x3 s2  none   stage 2, block 1, branch 1
//!   64x64   c=58   3x3 s2  none   stage 2, block 1, branch 2
//!   32x32   c=58   3x3 s1  none   stage 2, blocks 2-4
//!   32x32   c=116  3x3 s2  none   stage 3, block 1, both branches
//!   16x16   c=116  3x3 s1  none   stage 3, blocks 2-8
//!   16x16   c=232  3x3 s2  none   stage 4, block 1, both branches
//!   8x8     c=232  3x3 s1  none   stage 4, blocks 2-4
//!
//! MobileNetV3-Large:
//!   128x128 c=16   3x3 s1  relu
//!   128x128 c=64   3x3 s2  relu
//!   64x64   c=72   3x3 s1  relu
//!   64x64   c=72   5x5 s2  relu
//!   32x32   c=120  5x5 s1  relu
//!   32x32   c=240  3x3 s2  hardswish
//!   16x16   c=200  3x3 s1  hardswish
//!   16x16   c=184  3x3 s1  hardswish
//!   16x16   c=480  3x3 s1  hardswish
//!   16x16   c=672  3x3 s1  hardswish
//!   16x16   c=672  5x5 s2  hardswish
//!   8x8     c=960  5x5 s1  hardswish

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use edgelpr_kernels::conv_ref::test_values;
use edgelpr_kernels::dwconv_f32::{dwconv_f32, DwWeights};
use edgelpr_kernels::{Activation, ConvGeom, Epilogue, Isa, Nhwc};
use std::hint::black_box;
use std::time::Duration;

/// `(net, input side, channels, kernel, stride, activation)`.
const SHAPES: &[(&str, usize, usize, usize, usize, Activation)] = &[
    ("shufflenetv2", 64, 24, 3, 2, Activation::None),
    ("shufflenetv2", 64, 58, 3, 2, Activation::None),
    ("shufflenetv2", 32, 58, 3, 1, Activation::None),
    ("shufflenetv2", 32, 116, 3, 2, Activation::None),
    ("shufflenetv2", 16, 116, 3, 1, Activation::None),
    ("shufflenetv2", 16, 232, 3, 2, Activation::None),
    ("shufflenetv2", 8, 232, 3, 1, Activation::None),
    ("mobilenetv3l", 128, 16, 3, 1, Activation::Relu),
    ("mobilenetv3l", 128, 64, 3, 2, Activation::Relu),
    ("mobilenetv3l", 64, 72, 3, 1, Activation::Relu),
    ("mobilenetv3l", 64, 72, 5, 2, Activation::Relu),
    ("mobilenetv3l", 32, 120, 5, 1, Activation::Relu),
    ("mobilenetv3l", 32, 240, 3, 2, Activation::Hardswish),
    ("mobilenetv3l", 16, 200, 3, 1, Activation::Hardswish),
    ("mobilenetv3l", 16, 184, 3, 1, Activation::Hardswish),
    ("mobilenetv3l", 16, 480, 3, 1, Activation::Hardswish),
    ("mobilenetv3l", 16, 672, 3, 1, Activation::Hardswish),
    ("mobilenetv3l", 16, 672, 5, 2, Activation::Hardswish),
    ("mobilenetv3l", 8, 960, 5, 1, Activation::Hardswish),
];

fn bench_dwconv(cr: &mut Criterion) {
    let mut group = cr.benchmark_group("dwconv");
    group
        .warm_up_time(Duration::from_millis(300))
        .measurement_time(Duration::from_millis(800))
        .sample_size(20);
    for &(net, hw, c, k, s, act) in SHAPES {
        let geom = ConvGeom::square(k, s, k / 2);
        let (oh, ow) = geom.output_size(hw, hw).unwrap();
        let iv = Nhwc::dense(1, hw, hw, c);
        let ov = Nhwc::dense(1, oh, ow, c);
        let x = test_values(iv.min_len(), 1, 1.0);
        let w = DwWeights::from_oihw(&test_values(c * k * k, 2, 1.0), c, geom);
        let bias = test_values(c, 3, 1.0);
        let ep = Epilogue::new(Some(&bias), act);
        let mut out = vec![0.0f32; ov.min_len()];
        group.throughput(Throughput::Elements((2 * k * k * c * oh * ow) as u64));
        for isa in Isa::supported() {
            let id = format!("{net}/{hw}x{hw}_c{c}_k{k}s{s}");
            group.bench_with_input(BenchmarkId::new(id, isa), &isa, |b, &isa| {
                b.iter(|| {
                    dwconv_f32(
                        isa,
                        black_box(&x),
                        iv,
                        &w,
                        &ep,
                        &mut out,
                        ov,
                        0..ov.pixels(),
                    );
                    black_box(&out);
                })
            });
        }
    }
    group.finish();
}

criterion_group!(benches, bench_dwconv);
criterion_main!(benches);
