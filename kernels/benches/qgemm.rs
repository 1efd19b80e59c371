//! Int8 GEMM / conv throughput per `QPath`, next to the f32 kernels on the same shapes.
//!
//! Shapes are the pointwise layers of the target networks at 256x256 input (ShuffleNetV2
//! branch convs, MobileNetV3 expand/project convs, a late wide layer) plus one dense 3x3
//! conv (64x64 pixels, 64 -> 64 channels). Throughput is reported as elements = 2*m*n*k
//! operations per second, i.e. criterion's "Gelem/s" reads as GOP/s. Single-threaded.
//!
//! Run: `cargo bench -p edgelpr-kernels --bench qgemm`.

use criterion::{black_box, criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use edgelpr_kernels::conv_igemm_f32::{
    conv2d_igemm_f32, conv2d_igemm_f32_scratch_len, ConvWeights,
};
use edgelpr_kernels::conv_ref::test_values;
use edgelpr_kernels::gemm_f32::{gemm_f32, PackedB};
use edgelpr_kernels::qconv_igemm_u8s8::{
    qconv2d_igemm_byte_scratch_len, qconv2d_igemm_scratch_len, qconv2d_igemm_u8s8, QConvWeights,
};
use edgelpr_kernels::qgemm_u8s8::{
    qgemm_u8s8, qgemm_u8s8_scratch_len, test_bytes, test_weights, QPackedB,
};
use edgelpr_kernels::qpath::QPath;
use edgelpr_kernels::requant::QRequant;
use edgelpr_kernels::{ConvGeom, Epilogue, Isa, Nhwc};
use std::time::Duration;

const SHAPES: [(usize, usize, usize); 7] = [
    (4096, 58, 58),
    (1024, 116, 116),
    (256, 232, 232),
    (4096, 24, 72),
    (16384, 16, 64),
    (256, 112, 672),
    (64, 160, 960),
];

fn bench_gemm(c: &mut Criterion) {
    let mut g = c.benchmark_group("gemm");
    g.sample_size(10)
        .warm_up_time(Duration::from_millis(300))
        .measurement_time(Duration::from_millis(1200));
    for &(m, k, n) in &SHAPES {
        let name = format!("m{m}_k{k}_n{n}");
        g.throughput(Throughput::Elements((2 * m * n * k) as u64));
        let a = test_bytes(m * k, 1);
        let w = test_weights(n * k, 2);
        let bias: Vec<i32> = (0..n as i32).map(|j| j * 10 - 300).collect();
        let rq = QRequant::new(&vec![0.0007; n], 128, 0, 255);
        let mut out = vec![0u8; m * n];
        for path in QPath::supported() {
            let packed = QPackedB::from_out_in(&w, n, k, &bias, 128, path);
            let mut scratch = vec![0u8; qgemm_u8s8_scratch_len(path, &packed, m)];
            g.bench_with_input(BenchmarkId::new(path.name(), &name), &(), |bch, _| {
                bch.iter(|| {
                    qgemm_u8s8(
                        path,
                        m,
                        black_box(&a),
                        k,
                        &packed,
                        &rq,
                        &mut out,
                        n,
                        None,
                        &mut scratch,
                    );
                    black_box(&out);
                })
            });
        }
        let isa = Isa::detect();
        let af = test_values(m * k, 3, 1.0);
        let wf = test_values(n * k, 4, 1.0);
        let pf = PackedB::from_out_in(&wf, n, k, isa);
        let mut of = vec![0f32; m * n];
        let ep = Epilogue::none();
        g.bench_with_input(
            BenchmarkId::new(format!("f32_{isa}"), &name),
            &(),
            |bch, _| {
                bch.iter(|| {
                    gemm_f32(isa, m, black_box(&af), k, &pf, &ep, &mut of, n);
                    black_box(&of);
                })
            },
        );
    }
    g.finish();
}

fn bench_conv3x3(c: &mut Criterion) {
    let mut g = c.benchmark_group("conv3x3");
    g.sample_size(10)
        .warm_up_time(Duration::from_millis(300))
        .measurement_time(Duration::from_millis(1500));
    let (h, w, ic, oc) = (64, 64, 64, 64);
    let geom = ConvGeom::square(3, 1, 1);
    let iv = Nhwc::dense(1, h, w, ic);
    let ov = Nhwc::dense(1, h, w, oc);
    let name = format!("{h}x{w}x{ic}to{oc}");
    g.throughput(Throughput::Elements((2 * h * w * ic * oc * 9) as u64));
    let x = test_bytes(iv.min_len(), 5);
    let wt = test_weights(oc * ic * 9, 6);
    let bias = vec![0i32; oc];
    let rq = QRequant::new(&vec![0.0001; oc], 128, 0, 255);
    let mut out = vec![0u8; ov.min_len()];
    for path in QPath::supported() {
        let cw = QConvWeights::from_oihw(&wt, oc, ic, geom, &bias, 128, path);
        let p = &mut vec![std::ptr::null(); qconv2d_igemm_scratch_len(&cw)];
        let bs = &mut vec![0u8; qconv2d_igemm_byte_scratch_len(path, &cw, h * w)];
        g.bench_with_input(BenchmarkId::new(path.name(), &name), &(), |bch, _| {
            bch.iter(|| {
                let px = 0..h * w;
                qconv2d_igemm_u8s8(
                    path,
                    black_box(&x),
                    iv,
                    &cw,
                    &rq,
                    &mut out,
                    ov,
                    px,
                    None,
                    p,
                    bs,
                );
                black_box(&out);
            })
        });
    }
    let isa = Isa::detect();
    let xf = test_values(iv.min_len(), 7, 1.0);
    let wf = test_values(oc * ic * 9, 8, 0.1);
    let cwf = ConvWeights::from_oihw(&wf, oc, ic, 1, geom, isa);
    let mut of = vec![0f32; ov.min_len()];
    let (ptrs_len, rows_len) = conv2d_igemm_f32_scratch_len(isa, &cwf, iv);
    let (mut ptrs, mut rows) = (vec![std::ptr::null(); ptrs_len], vec![0.0; rows_len]);
    let ep = Epilogue::none();
    g.bench_with_input(
        BenchmarkId::new(format!("f32_{isa}"), &name),
        &(),
        |bch, _| {
            bch.iter(|| {
                let (p, r) = (&mut ptrs, &mut rows);
                conv2d_igemm_f32(
                    isa,
                    black_box(&xf),
                    iv,
                    &cwf,
                    &ep,
                    &mut of,
                    ov,
                    0..h * w,
                    p,
                    r,
                );
                black_box(&of);
            })
        },
    );
    g.finish();
}

criterion_group!(benches, bench_gemm, bench_conv3x3);
criterion_main!(benches);
