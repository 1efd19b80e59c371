//! Fused expand (1x1) + depthwise convolution (`expand_dw_f32`) against the two unfused
//! kernels it replaces (`gemm_f32` into a whole expanded tensor, then `dwconv_f32`),
//! on MobileNetV3-Large's expand + depthwise pairs at a 256 x 256 input, batch 1, on
//! every ISA path this CPU supports. Single thread.
//!
//! Throughput in FLOP/s (criterion's "elem/s"): `2 * (cin * ce * in_pixels + k * k *
//! ce * out_pixels)` per call. Epilogues as in the network (BN folded into the biases,
//! then each conv's activation).
//!
//! Shapes, one a line, as `input HxW, cin -> ce, depthwise kernel, stride, activation`:
//!
//!   128x128  16 -> 64   3x3 s2  relu       (block 2: the only pair plans fuse at 256)
//!   64x64    24 -> 72   3x3 s1  relu       (block 3)
//!   64x64    24 -> 72   5x5 s2  relu       (block 4)
//!   32x32    40 -> 120  5x5 s1  relu       (blocks 5, 6)
//!   16x16   112 -> 672  3x3 s1  hardswish  (block 12)

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use edgelpr_kernels::conv_ref::test_values;
use edgelpr_kernels::dwconv_f32::{dwconv_f32, DwWeights};
use edgelpr_kernels::expand_dw_f32::{expand_dwconv_f32, ExpandDwWeights};
use edgelpr_kernels::gemm_f32::{gemm_f32, PackedB};
use edgelpr_kernels::{Activation, ConvGeom, Epilogue, Isa, Nhwc};
use std::hint::black_box;
use std::time::Duration;

/// `(input side, cin, ce, kernel, stride, activation)`.
const SHAPES: &[(usize, usize, usize, usize, usize, Activation)] = &[
    (128, 16, 64, 3, 2, Activation::Relu),
    (64, 24, 72, 3, 1, Activation::Relu),
    (64, 24, 72, 5, 2, Activation::Relu),
    (32, 40, 120, 5, 1, Activation::Relu),
    (16, 112, 672, 3, 1, Activation::Hardswish),
];

fn bench_expand_dw(cr: &mut Criterion) {
    let mut group = cr.benchmark_group("expand_dw");
    group
        .warm_up_time(Duration::from_millis(300))
        .measurement_time(Duration::from_millis(800))
        .sample_size(20);
    for &(hw, cin, ce, k, s, act) in SHAPES {
        let geom = ConvGeom::square(k, s, k / 2);
        let (oh, ow) = geom.output_size(hw, hw).unwrap();
        let xv = Nhwc::dense(1, hw, hw, cin);
        let ev = Nhwc::dense(1, hw, hw, ce);
        let ov = Nhwc::dense(1, oh, ow, ce);
        let x = test_values(xv.min_len(), 1, 1.0);
        let b = test_values(cin * ce, 2, 0.5);
        let dw = DwWeights::from_oihw(&test_values(ce * k * k, 3, 1.0), ce, geom);
        let (pw_bias, dw_bias) = (test_values(ce, 4, 0.5), test_values(ce, 5, 0.5));
        let pw_ep = Epilogue::new(Some(&pw_bias), act);
        let dw_ep = Epilogue::new(Some(&dw_bias), act);
        let mut e = vec![0.0f32; ev.min_len()];
        let mut out = vec![0.0f32; ov.min_len()];
        let flops = 2 * (cin * ce * hw * hw + k * k * ce * oh * ow);
        group.throughput(Throughput::Elements(flops as u64));
        for isa in Isa::supported() {
            let pw = PackedB::pack_with(cin, ce, PackedB::nr_for(isa), |kk, j| b[kk * ce + j]);
            let fused = ExpandDwWeights::new(pw.clone(), dw.clone(), hw);
            let mut scratch = vec![0.0f32; fused.scratch_len()];
            let id = format!("{hw}x{hw}_{cin}to{ce}_k{k}s{s}");
            group.bench_with_input(
                BenchmarkId::new(format!("{id}/unfused"), isa),
                &isa,
                |bn, &isa| {
                    bn.iter(|| {
                        gemm_f32(
                            isa,
                            xv.pixels(),
                            black_box(&x),
                            cin,
                            &pw,
                            &pw_ep,
                            &mut e,
                            ce,
                        );
                        dwconv_f32(isa, &e, ev, &dw, &dw_ep, &mut out, ov, 0..ov.pixels());
                        black_box(&out);
                    })
                },
            );
            group.bench_with_input(
                BenchmarkId::new(format!("{id}/fused"), isa),
                &isa,
                |bn, &isa| {
                    bn.iter(|| {
                        let (ep, rows) = (&dw_ep, 0..oh);
                        expand_dwconv_f32(
                            isa,
                            black_box(&x),
                            xv,
                            &fused,
                            &pw_ep,
                            ep,
                            &mut out,
                            ov,
                            rows,
                            &mut scratch,
                        );
                        black_box(&out);
                    })
                },
            );
        }
    }
    group.finish();
}

criterion_group!(benches, bench_expand_dw);
criterion_main!(benches);
