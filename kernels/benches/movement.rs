//! Data movement and pooling on ShuffleNetV2's shapes at a 256 x 256 input, batch 1,
//! single thread: the concat + channel shuffle interleave of each unit (f32 and f16)
//! and the 3x3 s2 max pool after the stem. Throughput in bytes moved (read + written),
//! so criterion's "elem/s" reads as bytes/s.
//!
//!   interleave  32x32  58 + 58 -> 116   (stage 2)
//!   interleave  16x16 116 + 116 -> 232  (stage 3)
//!   interleave   8x8  232 + 232 -> 464  (stage 4)
//!   maxpool    128x128x24 3x3 s2 p1 -> 64x64x24

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use edgelpr_kernels::channels::interleave2;
use edgelpr_kernels::conv_ref::test_values;
use edgelpr_kernels::epilogue_f16::testing::to_f16;
use edgelpr_kernels::isa_f16::HalfPath;
use edgelpr_kernels::pool_f16::maxpool_f16;
use edgelpr_kernels::pool_f32::maxpool_f32;
use edgelpr_kernels::{ConvGeom, Isa, Nhwc};
use half::f16;
use std::hint::black_box;
use std::time::Duration;

fn bench_interleave(cr: &mut Criterion) {
    let mut g = cr.benchmark_group("interleave");
    g.warm_up_time(Duration::from_millis(200))
        .measurement_time(Duration::from_millis(600))
        .sample_size(20);
    for &(hw, c) in &[(32usize, 58usize), (16, 116), (8, 232)] {
        let v = Nhwc::dense(1, hw, hw, c);
        let ov = Nhwc::dense(1, hw, hw, 2 * c);
        let a = test_values(v.min_len(), 1, 1.0);
        let b = test_values(v.min_len(), 2, 1.0);
        let shape = format!("{hw}x{hw}x{c}");
        g.throughput(Throughput::Elements((4 * 4 * v.min_len()) as u64));
        let mut out = vec![0.0f32; ov.min_len()];
        g.bench_with_input(BenchmarkId::new("f32", &shape), &(), |bch, _| {
            bch.iter(|| interleave2(black_box(&a), v, &b, v, &mut out, ov))
        });
        let (a16, b16) = (to_f16(&a), to_f16(&b));
        let mut out16 = vec![f16::ZERO; ov.min_len()];
        g.throughput(Throughput::Elements((4 * 2 * v.min_len()) as u64));
        g.bench_with_input(BenchmarkId::new("f16", &shape), &(), |bch, _| {
            bch.iter(|| interleave2(black_box(&a16), v, &b16, v, &mut out16, ov))
        });
    }
    g.finish();
}

fn bench_maxpool(cr: &mut Criterion) {
    let mut g = cr.benchmark_group("maxpool");
    g.warm_up_time(Duration::from_millis(200))
        .measurement_time(Duration::from_millis(600))
        .sample_size(20);
    let geom = ConvGeom::square(3, 2, 1);
    let iv = Nhwc::dense(1, 128, 128, 24);
    let ov = Nhwc::dense(1, 64, 64, 24);
    let x = test_values(iv.min_len(), 3, 1.0);
    let x16 = to_f16(&x);
    g.throughput(Throughput::Elements(
        (4 * (iv.min_len() + ov.min_len())) as u64,
    ));
    let mut out = vec![0.0f32; ov.min_len()];
    for isa in Isa::supported() {
        g.bench_with_input(
            BenchmarkId::new(format!("f32_{isa}"), "128x128x24"),
            &(),
            |bch, _| bch.iter(|| maxpool_f32(isa, black_box(&x), iv, geom, &mut out, ov)),
        );
    }
    let mut out16 = vec![f16::ZERO; ov.min_len()];
    g.throughput(Throughput::Elements(
        (2 * (iv.min_len() + ov.min_len())) as u64,
    ));
    for path in HalfPath::supported() {
        g.bench_with_input(
            BenchmarkId::new(format!("f16_{path}"), "128x128x24"),
            &(),
            |bch, _| bch.iter(|| maxpool_f16(path, black_box(&x16), iv, geom, &mut out16, ov)),
        );
    }
    g.finish();
}

criterion_group!(benches, bench_interleave, bench_maxpool);
criterion_main!(benches);
