//! Int8 depthwise convolution (`qdwconv_u8s8`) over the real depthwise layer shapes of
//! ShuffleNetV2 x1.0 and MobileNetV3-Large at a 256 x 256 input, batch 1, single thread,
//! on every `QPath` this CPU supports, next to the f32 depthwise kernel on the same shape.
//!
//! Throughput is reported in MAC/s (criterion's "elem/s"): `k * k * c * out_pixels` per
//! call, for int8 and f32 alike (so the f32 figure is half its GFLOP/s). The shape list
//! is the one of `benches/dwconv.rs`.
//!
//! Run: `cargo bench -p edgelpr-kernels --bench qdwconv`.

use criterion::{black_box, criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use edgelpr_kernels::conv_ref::test_values;
use edgelpr_kernels::dwconv_f32::{dwconv_f32, DwWeights};
use edgelpr_kernels::qdwconv_u8s8::{qdwconv_u8s8, QDwWeights};
use edgelpr_kernels::qgemm_u8s8::{test_bytes, test_weights};
use edgelpr_kernels::qpath::QPath;
use edgelpr_kernels::requant::QRequant;
use edgelpr_kernels::{Activation, ConvGeom, Epilogue, Isa, Nhwc};
use std::time::Duration;

/// `(net, input side, channels, kernel, stride)`.
const SHAPES: &[(&str, usize, usize, usize, usize)] = &[
    ("shufflenetv2", 64, 24, 3, 2),
    ("shufflenetv2", 64, 58, 3, 2),
    ("shufflenetv2", 32, 58, 3, 1),
    ("shufflenetv2", 32, 116, 3, 2),
    ("shufflenetv2", 16, 116, 3, 1),
    ("shufflenetv2", 16, 232, 3, 2),
    ("shufflenetv2", 8, 232, 3, 1),
    ("mobilenetv3l", 128, 16, 3, 1),
    ("mobilenetv3l", 128, 64, 3, 2),
    ("mobilenetv3l", 64, 72, 3, 1),
    ("mobilenetv3l", 64, 72, 5, 2),
    ("mobilenetv3l", 32, 120, 5, 1),
    ("mobilenetv3l", 32, 240, 3, 2),
    ("mobilenetv3l", 16, 200, 3, 1),
    ("mobilenetv3l", 16, 184, 3, 1),
    ("mobilenetv3l", 16, 480, 3, 1),
    ("mobilenetv3l", 16, 672, 3, 1),
    ("mobilenetv3l", 16, 672, 5, 2),
    ("mobilenetv3l", 8, 960, 5, 1),
];

fn bench_qdwconv(cr: &mut Criterion) {
    let mut group = cr.benchmark_group("qdwconv");
    group
        .warm_up_time(Duration::from_millis(200))
        .measurement_time(Duration::from_millis(600))
        .sample_size(15);
    for &(net, hw, c, k, s) in SHAPES {
        let geom = ConvGeom::square(k, s, k / 2);
        let (oh, ow) = geom.output_size(hw, hw).unwrap();
        let iv = Nhwc::dense(1, hw, hw, c);
        let ov = Nhwc::dense(1, oh, ow, c);
        let name = format!("{net}_{hw}x{hw}_c{c}_k{k}s{s}");
        group.throughput(Throughput::Elements((k * k * c * oh * ow) as u64));
        let x = test_bytes(iv.min_len(), 1);
        let wt = test_weights(c * k * k, 2);
        let bias: Vec<i32> = (0..c as i32).map(|j| j * 10 - 300).collect();
        let rq = QRequant::new(&vec![0.002; c], 100, 100, 255);
        let dw = QDwWeights::from_oihw(&wt, c, geom, &bias, 128);
        let mut out = vec![0u8; ov.min_len()];
        for path in QPath::supported() {
            group.bench_with_input(BenchmarkId::new(path.name(), &name), &(), |b, _| {
                b.iter(|| {
                    qdwconv_u8s8(
                        path,
                        black_box(&x),
                        iv,
                        &dw,
                        &rq,
                        &mut out,
                        ov,
                        0..ov.pixels(),
                    );
                    black_box(&out);
                })
            });
        }
        let isa = Isa::detect();
        let xf = test_values(iv.min_len(), 1, 1.0);
        let wf = DwWeights::from_oihw(&test_values(c * k * k, 2, 1.0), c, geom);
        let bf = test_values(c, 3, 1.0);
        let ep = Epilogue::new(Some(&bf), Activation::Relu);
        let mut of = vec![0f32; ov.min_len()];
        group.bench_with_input(
            BenchmarkId::new(format!("f32_{isa}"), &name),
            &(),
            |b, _| {
                b.iter(|| {
                    dwconv_f32(
                        isa,
                        black_box(&xf),
                        iv,
                        &wf,
                        &ep,
                        &mut of,
                        ov,
                        0..ov.pixels(),
                    );
                    black_box(&of);
                })
            },
        );
    }
    group.finish();
}

criterion_group!(benches, bench_qdwconv);
criterion_main!(benches);
