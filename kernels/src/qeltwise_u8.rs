//! Int8 element-wise kernels over u8 NHWC views: quantised residual add (where it is
//! not fused into the convolution before it), squeeze-excitation channel scaling, and
//! the u8 data movement (concat copy, channel shuffle) that needs no arithmetic.
//!
//! Arithmetic follows `requant`: every value is `y` computed in f32 by the exact same
//! IEEE operations in the same order on every path (integer subtract, `i32 -> f32`,
//! multiply, add; never a fused multiply-add), then clamped to `[qmin - zp, qmax - zp]`,
//! rounded half to even and offset by the output zero point. Vector loops run over the
//! contiguous channels of a pixel (a whole tensor when all views are dense); AVX-512
//! tails use masked loads/stores, AVX2 tails fall back to the scalar definition, which
//! is bit-identical by construction. `AvxVnni` runs the AVX2 code, `Avx512Vnni` the
//! AVX-512 code.

// AVX-512 intrinsics and the `avx512*` / `avxvnni` target features are stable since
// Rust 1.89, above the workspace's declared rust-version (1.80): this module needs
// 1.89. Kernel entry points take shapes, strides and parameters explicitly, hence the
// long argument lists.
#![allow(clippy::incompatible_msrv, clippy::too_many_arguments)]

use crate::qpath::QPath;
use crate::requant::{clamp_bounds, quantize_scaled_ref};
#[cfg(target_arch = "x86_64")]
use crate::requant::{Rq256, Rq512};
use crate::{Isa, Nhwc};
#[cfg(target_arch = "x86_64")]
use std::arch::x86_64::*;

/// Parameters of [`qadd_u8`]: `out = quant((a - a_zp) * a_mult + (b - b_zp) * b_mult)`
/// with `a_mult = a_scale / out_scale`, `b_mult = b_scale / out_scale`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct QAddParams {
    /// First input's zero point.
    pub a_zp: u8,
    /// First input's scale over the output scale.
    pub a_mult: f32,
    /// Second input's zero point.
    pub b_zp: u8,
    /// Second input's scale over the output scale.
    pub b_mult: f32,
    /// Output zero point.
    pub out_zp: u8,
    /// Smallest output value (`out_zp` for a fused ReLU).
    pub qmin: u8,
    /// Largest output value.
    pub qmax: u8,
}

impl QAddParams {
    /// From the three tensors' scales and zero points; `relu` clamps at `out_zp`.
    pub fn from_scales(
        (a_scale, a_zp): (f32, u8),
        (b_scale, b_zp): (f32, u8),
        (out_scale, out_zp): (f32, u8),
        relu: bool,
    ) -> QAddParams {
        let a_mult = (a_scale as f64 / out_scale as f64) as f32;
        let b_mult = (b_scale as f64 / out_scale as f64) as f32;
        assert!(a_mult.is_finite() && b_mult.is_finite(), "qadd: scales");
        QAddParams {
            a_zp,
            a_mult,
            b_zp,
            b_mult,
            out_zp,
            qmin: if relu { out_zp } else { 0 },
            qmax: 255,
        }
    }
}

/// The definition of one quantised add.
#[inline]
pub fn qadd_u8_ref(a: u8, b: u8, p: &QAddParams) -> u8 {
    let (lo, hi, zp) = clamp_bounds(p.out_zp, p.qmin, p.qmax);
    let ya = (a as i32 - p.a_zp as i32) as f32 * p.a_mult;
    let yb = (b as i32 - p.b_zp as i32) as f32 * p.b_mult;
    quantize_scaled_ref(ya + yb, lo, hi, zp)
}

fn qadd_row_scalar(a: &[u8], b: &[u8], out: &mut [u8], p: &QAddParams) {
    for ((o, &x), &y) in out.iter_mut().zip(a).zip(b) {
        *o = qadd_u8_ref(x, y, p);
    }
}

/// # Safety
/// AVX-512F/BW/VL present.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw,avx512vl")]
unsafe fn qadd_row_avx512(a: &[u8], b: &[u8], out: &mut [u8], p: &QAddParams) {
    let n = out.len().min(a.len()).min(b.len());
    let (lo, hi, zp) = clamp_bounds(p.out_zp, p.qmin, p.qmax);
    let rq = Rq512::new(lo, hi, zp);
    let (za, zb) = (
        _mm512_set1_epi32(p.a_zp as i32),
        _mm512_set1_epi32(p.b_zp as i32),
    );
    let (ma, mb) = (_mm512_set1_ps(p.a_mult), _mm512_set1_ps(p.b_mult));
    let mut i = 0;
    while i < n {
        let k = (n - i).min(16);
        let mask: __mmask16 = if k == 16 { 0xffff } else { (1u16 << k) - 1 };
        // SAFETY: the masked loads and store touch elements `i..i + k < n` only.
        unsafe {
            let xa = _mm512_cvtepu8_epi32(_mm_maskz_loadu_epi8(mask, a.as_ptr().add(i).cast()));
            let xb = _mm512_cvtepu8_epi32(_mm_maskz_loadu_epi8(mask, b.as_ptr().add(i).cast()));
            let ya = _mm512_mul_ps(_mm512_cvtepi32_ps(_mm512_sub_epi32(xa, za)), ma);
            let yb = _mm512_mul_ps(_mm512_cvtepi32_ps(_mm512_sub_epi32(xb, zb)), mb);
            let v = rq.quantize(_mm512_add_ps(ya, yb));
            _mm_mask_storeu_epi8(out.as_mut_ptr().add(i).cast(), mask, v);
        }
        i += 16;
    }
}

/// # Safety
/// AVX2 present.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn qadd_row_avx2(a: &[u8], b: &[u8], out: &mut [u8], p: &QAddParams) {
    let n = out.len().min(a.len()).min(b.len());
    let (lo, hi, zp) = clamp_bounds(p.out_zp, p.qmin, p.qmax);
    let rq = Rq256::new(lo, hi, zp);
    let (za, zb) = (
        _mm256_set1_epi32(p.a_zp as i32),
        _mm256_set1_epi32(p.b_zp as i32),
    );
    let (ma, mb) = (_mm256_set1_ps(p.a_mult), _mm256_set1_ps(p.b_mult));
    let mut i = 0;
    while i + 8 <= n {
        // SAFETY: elements `i..i + 8 <= n` of each slice.
        unsafe {
            let xa = _mm256_cvtepu8_epi32(_mm_loadl_epi64(a.as_ptr().add(i).cast()));
            let xb = _mm256_cvtepu8_epi32(_mm_loadl_epi64(b.as_ptr().add(i).cast()));
            let ya = _mm256_mul_ps(_mm256_cvtepi32_ps(_mm256_sub_epi32(xa, za)), ma);
            let yb = _mm256_mul_ps(_mm256_cvtepi32_ps(_mm256_sub_epi32(xb, zb)), mb);
            let v = rq.quantize(_mm256_add_ps(ya, yb));
            _mm_storel_epi64(out.as_mut_ptr().add(i).cast(), v);
        }
        i += 8;
    }
    qadd_row_scalar(&a[i..n], &b[i..n], &mut out[i..n], p);
}

fn qadd_row(path: QPath, a: &[u8], b: &[u8], out: &mut [u8], p: &QAddParams) {
    match path.vector_class() {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: callers checked that the path is supported.
        Isa::Avx512 => unsafe { qadd_row_avx512(a, b, out, p) },
        #[cfg(target_arch = "x86_64")]
        // SAFETY: as above.
        Isa::Avx2 => unsafe { qadd_row_avx2(a, b, out, p) },
        _ => qadd_row_scalar(a, b, out, p),
    }
}

/// `out = qadd(a, b)`: all three views of the same shape, each with its own stride.
pub fn qadd_u8(
    path: QPath,
    a: &[u8],
    av: Nhwc,
    b: &[u8],
    bv: Nhwc,
    p: &QAddParams,
    out: &mut [u8],
    ov: Nhwc,
) {
    path.assert_supported();
    let c = av.c;
    assert!(bv.c == c && ov.c == c && av.pixels() == bv.pixels() && av.pixels() == ov.pixels());
    av.check(a.len(), "qadd a");
    bv.check(b.len(), "qadd b");
    ov.check(out.len(), "qadd out");
    if av.stride == c && bv.stride == c && ov.stride == c {
        let len = av.pixels() * c;
        qadd_row(path, &a[..len], &b[..len], &mut out[..len], p);
        return;
    }
    for px in 0..av.pixels() {
        qadd_row(
            path,
            &a[px * av.stride..px * av.stride + c],
            &b[px * bv.stride..px * bv.stride + c],
            &mut out[px * ov.stride..px * ov.stride + c],
            p,
        );
    }
}

/// `out[i] = quant((x[i] - x_zp) * mult[i])` over a row (`mult` per element).
fn scale_row(
    path: QPath,
    x: &[u8],
    x_zp: u8,
    mult: &[f32],
    bounds: (f32, f32, i32),
    out: &mut [u8],
) {
    let n = out.len().min(x.len()).min(mult.len());
    let (lo, hi, zp) = bounds;
    let mut i = 0;
    #[cfg(target_arch = "x86_64")]
    match path.vector_class() {
        Isa::Avx512 => {
            // SAFETY: the path is supported (checked by the caller), so AVX-512F/BW/VL
            // are; masked accesses stay inside `0..n` of each slice.
            unsafe { scale_row_avx512(x, x_zp, mult, bounds, out, n) };
            i = n;
        }
        Isa::Avx2 => {
            // SAFETY: AVX2 is present; reads and writes `0..n / 8 * 8` of each slice.
            unsafe { scale_row_avx2(x, x_zp, mult, bounds, out, n / 8 * 8) };
            i = n / 8 * 8;
        }
        Isa::Scalar => {}
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = path;
    for j in i..n {
        let y = (x[j] as i32 - x_zp as i32) as f32 * mult[j];
        out[j] = quantize_scaled_ref(y, lo, hi, zp);
    }
}

/// # Safety
/// AVX-512F/BW/VL present; each slice holds at least `n` elements.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw,avx512vl")]
unsafe fn scale_row_avx512(
    x: &[u8],
    x_zp: u8,
    mult: &[f32],
    (lo, hi, zp): (f32, f32, i32),
    out: &mut [u8],
    n: usize,
) {
    let rq = Rq512::new(lo, hi, zp);
    let z = _mm512_set1_epi32(x_zp as i32);
    let mut i = 0;
    while i < n {
        let k = (n - i).min(16);
        let mask: __mmask16 = if k == 16 { 0xffff } else { (1u16 << k) - 1 };
        // SAFETY: masked accesses to elements `i..i + k <= n`.
        unsafe {
            let xi = _mm512_cvtepu8_epi32(_mm_maskz_loadu_epi8(mask, x.as_ptr().add(i).cast()));
            let m = _mm512_maskz_loadu_ps(mask, mult.as_ptr().add(i));
            let v = rq.quantize(_mm512_mul_ps(
                _mm512_cvtepi32_ps(_mm512_sub_epi32(xi, z)),
                m,
            ));
            _mm_mask_storeu_epi8(out.as_mut_ptr().add(i).cast(), mask, v);
        }
        i += 16;
    }
}

/// # Safety
/// AVX2 present; `n` is a multiple of 8 and each slice holds at least `n` elements.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn scale_row_avx2(
    x: &[u8],
    x_zp: u8,
    mult: &[f32],
    (lo, hi, zp): (f32, f32, i32),
    out: &mut [u8],
    n: usize,
) {
    let rq = Rq256::new(lo, hi, zp);
    let z = _mm256_set1_epi32(x_zp as i32);
    let mut i = 0;
    while i < n {
        // SAFETY: elements `i..i + 8 <= n`.
        unsafe {
            let xi = _mm256_cvtepu8_epi32(_mm_loadl_epi64(x.as_ptr().add(i).cast()));
            let m = _mm256_loadu_ps(mult.as_ptr().add(i));
            let v = rq.quantize(_mm256_mul_ps(
                _mm256_cvtepi32_ps(_mm256_sub_epi32(xi, z)),
                m,
            ));
            _mm_storel_epi64(out.as_mut_ptr().add(i).cast(), v);
        }
        i += 8;
    }
}

/// Squeeze-excitation multiply: `out[b, p, ch] = quant((x[b, p, ch] - x_zp) *
/// mult[b * ldm + ch])`, where the engine folds the gate into the multiplier
/// (`mult = x_scale * gate[b][ch] / out_scale`).
pub fn qscale_channels_u8(
    path: QPath,
    x: &[u8],
    xv: Nhwc,
    x_zp: u8,
    mult: &[f32],
    ldm: usize,
    (out_zp, qmin, qmax): (u8, u8, u8),
    out: &mut [u8],
    ov: Nhwc,
) {
    path.assert_supported();
    let c = xv.c;
    assert!(ov.c == c && xv.pixels() == ov.pixels() && ldm >= c && qmin <= qmax);
    xv.check(x.len(), "qscale x");
    ov.check(out.len(), "qscale out");
    assert!(
        mult.len() >= xv.n.saturating_sub(1) * ldm + c,
        "qscale mult"
    );
    let bounds = clamp_bounds(out_zp, qmin, qmax);
    let hw = xv.h * xv.w;
    for b in 0..xv.n {
        let m = &mult[b * ldm..b * ldm + c];
        for p in b * hw..(b + 1) * hw {
            scale_row(
                path,
                &x[p * xv.stride..p * xv.stride + c],
                x_zp,
                m,
                bounds,
                &mut out[p * ov.stride..p * ov.stride + c],
            );
        }
    }
}

/// Copies all channels of `src` into channels `ch0..ch0 + src.c` of `dst` (concat).
pub fn copy_channels_u8(src: &[u8], sv: Nhwc, dst: &mut [u8], dv: Nhwc, ch0: usize) {
    crate::channels::copy_channels(src, sv, dst, dv, ch0)
}

/// Channel shuffle (ShuffleNet): see [`crate::channels::channel_shuffle`].
pub fn channel_shuffle_u8(src: &[u8], sv: Nhwc, groups: usize, dst: &mut [u8], dv: Nhwc) {
    crate::channels::channel_shuffle(src, sv, groups, dst, dv)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::qgemm_u8s8::test_bytes;

    #[test]
    fn qadd_all_paths_bit_exact() {
        let zps = [0u8, 128, 255, 40];
        let mut case = 0u32;
        for &len in &[
            1usize, 2, 3, 4, 5, 15, 16, 17, 31, 32, 33, 63, 64, 65, 100, 200, 1000,
        ] {
            for &(ma, mb) in &[(1.0f32, 1.0f32), (0.37, 1.9), (0.004, 0.003), (25.0, 0.5)] {
                case += 1;
                let (a, b) = if case.is_multiple_of(9) {
                    (vec![255u8; len], vec![255u8; len])
                } else if case % 9 == 1 {
                    (vec![0u8; len], vec![255u8; len])
                } else {
                    (test_bytes(len, case), test_bytes(len, case + 100))
                };
                let ozp = zps[(case as usize + 1) % 4];
                let p = QAddParams {
                    a_zp: zps[case as usize % 4],
                    a_mult: ma,
                    b_zp: zps[(case as usize / 4) % 4],
                    b_mult: mb,
                    out_zp: ozp,
                    qmin: if case.is_multiple_of(2) { ozp } else { 0 },
                    qmax: if case.is_multiple_of(3) {
                        200.max(ozp)
                    } else {
                        255
                    },
                };
                let want: Vec<u8> = a
                    .iter()
                    .zip(&b)
                    .map(|(&x, &y)| qadd_u8_ref(x, y, &p))
                    .collect();
                // Dense, and as a strided view (4 pixels of len/4 channels) when possible.
                for path in QPath::supported() {
                    let v = Nhwc::dense(1, 1, len, 1);
                    let vflat = Nhwc::dense(1, 1, 1, len);
                    let mut got = vec![0u8; len];
                    qadd_u8(path, &a, vflat, &b, vflat, &p, &mut got, vflat);
                    assert_eq!(got, want, "len {len} case {case} {path}");
                    // Strided: one channel per pixel, output stride 3.
                    let ov = Nhwc { stride: 3, ..v };
                    let mut gs = vec![7u8; ov.min_len()];
                    qadd_u8(path, &a, v, &b, v, &p, &mut gs, ov);
                    let picked: Vec<u8> = gs.iter().step_by(3).copied().collect();
                    assert_eq!(picked, want, "strided len {len} {path}");
                }
            }
        }
    }

    #[test]
    fn qadd_approximates_float_and_relu_clamps() {
        let p = QAddParams::from_scales((0.05, 100), (0.02, 30), (0.06, 70), true);
        for x in 0..=255u8 {
            for y in [0u8, 17, 30, 200, 255] {
                let q = qadd_u8_ref(x, y, &p);
                let real = 0.05 * (x as f32 - 100.0) + 0.02 * (y as f32 - 30.0);
                let want = (real.max(0.0) / 0.06 + 70.0).round().clamp(70.0, 255.0);
                assert!((q as f32 - want).abs() <= 1.0, "{x} {y}: {q} vs {want}");
            }
        }
    }

    #[test]
    fn qscale_channels_all_paths_bit_exact() {
        for &(n, h, w, c) in &[
            (1, 2, 3, 1),
            (2, 3, 2, 17),
            (1, 4, 4, 64),
            (2, 2, 2, 100),
            (1, 1, 5, 7),
        ] {
            let xv = Nhwc {
                n,
                h,
                w,
                c,
                stride: c + 1,
            };
            let ov = Nhwc {
                n,
                h,
                w,
                c,
                stride: c + 2,
            };
            let x = test_bytes(xv.min_len(), c as u32);
            let ldm = c + 3;
            let mult: Vec<f32> = (0..n * ldm)
                .map(|i| 0.01 + (i % 13) as f32 * 0.11)
                .collect();
            for &(zp, ozp, lo, hi) in &[
                (128u8, 128u8, 0u8, 255u8),
                (0, 0, 0, 255),
                (255, 10, 10, 250),
            ] {
                let mut want = vec![1u8; ov.min_len()];
                qscale_channels_u8(
                    QPath::Scalar,
                    &x,
                    xv,
                    zp,
                    &mult,
                    ldm,
                    (ozp, lo, hi),
                    &mut want,
                    ov,
                );
                // Scalar path against the definition.
                for b in 0..n {
                    for p in 0..h * w {
                        for ch in 0..c {
                            let px = b * h * w + p;
                            let acc = x[px * xv.stride + ch] as i32 - zp as i32;
                            let r = crate::requant::requantize_ref(
                                acc,
                                mult[b * ldm + ch],
                                ozp as i32,
                                lo,
                                hi,
                            );
                            assert_eq!(want[px * ov.stride + ch], r);
                        }
                    }
                }
                for path in QPath::supported() {
                    let mut got = vec![1u8; ov.min_len()];
                    qscale_channels_u8(path, &x, xv, zp, &mult, ldm, (ozp, lo, hi), &mut got, ov);
                    assert_eq!(got, want, "{:?} {path}", (n, h, w, c));
                }
            }
        }
    }

    #[test]
    fn shuffle_and_copy_move_bytes() {
        let sv = Nhwc {
            n: 1,
            h: 1,
            w: 2,
            c: 6,
            stride: 7,
        };
        let src: Vec<u8> = (0..14).collect();
        let dv = Nhwc::dense(1, 1, 2, 6);
        let mut d = vec![0u8; 12];
        channel_shuffle_u8(&src, sv, 2, &mut d, dv);
        assert_eq!(&d[..6], &[0, 3, 1, 4, 2, 5]);
        assert_eq!(&d[6..], &[7, 10, 8, 11, 9, 12]);
        let mut cat = vec![0u8; 2 * 9];
        copy_channels_u8(&src, sv, &mut cat, Nhwc::dense(1, 1, 2, 9), 2);
        assert_eq!(&cat[..9], &[0, 0, 0, 1, 2, 3, 4, 5, 0]);
    }
}
