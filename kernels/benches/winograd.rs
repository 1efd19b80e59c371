//! Winograd 3x3 convolution vs the implicit-GEMM direct convolution on ResNet18's
//! 3x3 stride-1 layers (256x256 input, batch 1), per ISA.
//!
//! Throughput is in direct-convolution-equivalent FLOPs (`2 * 9 * ic * oc * oh * ow`),
//! so criterion's `elem/s` reads as FLOP/s and the two kernels compare directly.

use criterion::{black_box, criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use edgelpr_kernels::conv_igemm_f32::{
    conv2d_igemm_f32, conv2d_igemm_f32_scratch_len, ConvWeights,
};
use edgelpr_kernels::conv_ref::test_values;
use edgelpr_kernels::conv_winograd_f32::{
    conv2d_winograd_f32, winograd_scratch_len, Variant, WinogradWeights,
};
use edgelpr_kernels::{Activation, ConvGeom, Epilogue, Isa, Nhwc};
use std::time::Duration;

/// (channels, spatial size) of ResNet18's 3x3 stride-1 convolutions at 256x256.
const SHAPES: [(usize, usize); 4] = [(64, 64), (128, 32), (256, 16), (512, 8)];

fn bench(c: &mut Criterion) {
    for &(ch, hw) in &SHAPES {
        let (ic, oc) = (ch, ch);
        let iv = Nhwc::dense(1, hw, hw, ic);
        let ov = Nhwc::dense(1, hw, hw, oc);
        let x = test_values(iv.min_len(), 1, 1.0);
        let wt = test_values(oc * ic * 9, 2, (6.0 / (9.0 * ic as f32)).sqrt());
        let bias = test_values(oc, 3, 0.1);
        let ep = Epilogue::new(Some(&bias), Activation::Relu);
        let mut out = vec![0.0f32; ov.min_len()];
        let flops = 2 * 9 * ic * oc * hw * hw;
        let mut g = c.benchmark_group(format!("conv3x3_{ch}ch_{hw}x{hw}"));
        g.throughput(Throughput::Elements(flops as u64));
        for isa in Isa::supported() {
            for (name, variant) in [
                ("winograd_f4x4", Variant::F4x4),
                ("winograd_f2x2", Variant::F2x2),
            ] {
                let w = WinogradWeights::from_oihw_variant(&wt, oc, ic, variant, isa);
                let mut scratch = vec![0.0f32; winograd_scratch_len(&w, iv, hw)];
                g.bench_function(BenchmarkId::new(name, isa), |b| {
                    b.iter(|| {
                        conv2d_winograd_f32(
                            isa,
                            black_box(&x),
                            iv,
                            &w,
                            &ep,
                            &mut out,
                            ov,
                            0..hw,
                            &mut scratch,
                        )
                    })
                });
            }
            let geom = ConvGeom::square(3, 1, 1);
            let w = ConvWeights::from_oihw(&wt, oc, ic, 1, geom, isa);
            let (ptrs_len, rows_len) = conv2d_igemm_f32_scratch_len(isa, &w, iv);
            let (mut ptrs, mut rows) = (vec![std::ptr::null(); ptrs_len], vec![0.0; rows_len]);
            g.bench_function(BenchmarkId::new("igemm", isa), |b| {
                b.iter(|| {
                    let (p, r) = (&mut ptrs, &mut rows);
                    conv2d_igemm_f32(
                        isa,
                        black_box(&x),
                        iv,
                        &w,
                        &ep,
                        &mut out,
                        ov,
                        0..hw * hw,
                        p,
                        r,
                    )
                })
            });
        }
        g.finish();
    }
}

criterion_group! {
    name = benches;
    config = Criterion::default()
        .sample_size(10)
        .warm_up_time(Duration::from_millis(300))
        .measurement_time(Duration::from_secs(1));
    targets = bench
}
criterion_main!(benches);
