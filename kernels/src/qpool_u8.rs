//! Int8 pooling over u8 NHWC views: max pooling (exact: the max of quantised values is
//! the quantised max, input and output share scale and zero point) and global average
//! pooling (i32 sums, requantised to the output's scale, or scaled to f32 for a float
//! reader).
//!
//! Max pool follows PyTorch (`ceil_mode=False`): padded positions never win.
//! [`qmaxpool_u8`] is the plain reference; [`qmaxpool_u8_rows`] computes a band of output
//! rows (so threads can split a layer) and on AVX-512 paths takes each pixel's channels
//! 64 at a time in one masked `vpmaxub` per tap (ShuffleNetV2's 24-channel pool was
//! dominated by the reference's per-tap loop overhead). The global-pool loop runs over a
//! pixel's contiguous channels, so the compiler vectorises it (widening adds) on the
//! baseline target.

// Kernel entry points take shapes, strides and parameters explicitly.
#![allow(clippy::too_many_arguments)]

use crate::qpath::QPath;
use crate::requant::requantize_ref;
use crate::{ConvGeom, Nhwc};
use std::ops::Range;

/// Output rows `rows` (flattened over `n * oh`) of `maxpool(input)` on u8; `out` starts
/// at the first pixel of row `rows.start` (pixel stride `out_view.stride`).
pub fn qmaxpool_u8_rows(
    path: QPath,
    input: &[u8],
    in_view: Nhwc,
    geom: ConvGeom,
    out: &mut [u8],
    out_view: Nhwc,
    rows: Range<usize>,
) {
    path.assert_supported();
    if !crate::pool_f32::check_rows(
        in_view,
        geom,
        input.len(),
        out_view,
        out.len(),
        &rows,
        ["qmaxpool input", "qmaxpool output"],
    ) {
        return;
    }
    let (oh, ow, c) = (out_view.h, out_view.w, in_view.c);
    #[cfg(target_arch = "x86_64")]
    if path.vector_class() == crate::Isa::Avx512 {
        // SAFETY: the path (so AVX-512 BW) is supported; the input view and the band
        // of output rows were checked against the slices above.
        unsafe {
            rows_avx512(
                input.as_ptr(),
                in_view,
                geom,
                out.as_mut_ptr(),
                out_view,
                rows,
            )
        };
        return;
    }
    for row in rows.clone() {
        for ox in 0..ow {
            let o = ((row - rows.start) * ow + ox) * out_view.stride;
            pixel_ref(
                input,
                in_view,
                geom,
                row / oh,
                row % oh,
                ox,
                &mut out[o..o + c],
            );
        }
    }
}

/// One output pixel `(b, oy, ox)` of the plain max pool into `dst` (`c` values).
fn pixel_ref(input: &[u8], iv: Nhwc, g: ConvGeom, b: usize, oy: usize, ox: usize, dst: &mut [u8]) {
    // 0 is the smallest u8, so it never beats a real value (a window that is all
    // padding, which PyTorch forbids, yields 0).
    dst.fill(0);
    for ky in 0..g.kh {
        let iy = (oy * g.sh + ky * g.dh) as isize - g.ph as isize;
        if iy < 0 || iy as usize >= iv.h {
            continue;
        }
        for kx in 0..g.kw {
            let ix = (ox * g.sw + kx * g.dw) as isize - g.pw as isize;
            if ix < 0 || ix as usize >= iv.w {
                continue;
            }
            let at = ((b * iv.h + iy as usize) * iv.w + ix as usize) * iv.stride;
            for (d, &x) in dst.iter_mut().zip(&input[at..at + iv.c]) {
                *d = (*d).max(x);
            }
        }
    }
}

/// [`qmaxpool_u8_rows`] on AVX-512 BW: per output pixel, 64 channels per masked vector,
/// one masked load and `vpmaxub` per tap inside the image.
///
/// # Safety
/// AVX-512 BW; `inp` is valid for the view `iv`, `out` for output rows `rows` of `ov`
/// (from the first pixel of row `rows.start`), `ov` being `g`'s output shape of `iv`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw")]
unsafe fn rows_avx512(
    inp: *const u8,
    iv: Nhwc,
    g: ConvGeom,
    out: *mut u8,
    ov: Nhwc,
    rows: Range<usize>,
) {
    use std::arch::x86_64::*;
    let (oh, ow, c) = (ov.h, ov.w, iv.c);
    for row in rows.clone() {
        let (b, oy) = (row / oh, row % oh);
        let iy0 = (oy * g.sh) as isize - g.ph as isize;
        for ox in 0..ow {
            let ix0 = (ox * g.sw) as isize - g.pw as isize;
            // SAFETY: pixel `ox` of row `row` is inside the output band.
            let o = unsafe { out.add(((row - rows.start) * ow + ox) * ov.stride) };
            let mut c0 = 0;
            while c0 < c {
                let n = (c - c0).min(64);
                let m: __mmask64 = if n == 64 { !0 } else { (1u64 << n) - 1 };
                let mut acc = _mm512_setzero_si512();
                for ky in 0..g.kh {
                    let iy = iy0 + (ky * g.dh) as isize;
                    if iy < 0 || iy as usize >= iv.h {
                        continue;
                    }
                    let rowp = ((b * iv.h + iy as usize) * iv.w) as isize;
                    for kx in 0..g.kw {
                        let ix = ix0 + (kx * g.dw) as isize;
                        if ix < 0 || ix as usize >= iv.w {
                            continue;
                        }
                        let at = (rowp + ix) as usize * iv.stride + c0;
                        // SAFETY: channels `c0..c0 + n` of an input pixel in the view.
                        let x = unsafe { _mm512_maskz_loadu_epi8(m, inp.add(at).cast()) };
                        acc = _mm512_max_epu8(acc, x);
                    }
                }
                // SAFETY: channels `c0..c0 + n` of the output pixel.
                unsafe { _mm512_mask_storeu_epi8(o.add(c0).cast(), m, acc) };
                c0 += 64;
            }
        }
    }
}

/// Reference: `out = maxpool(input)` on u8; `out` is `[n, oh, ow, c]`.
pub fn qmaxpool_u8(input: &[u8], in_view: Nhwc, geom: ConvGeom, out: &mut [u8], out_view: Nhwc) {
    let (oh, ow) = geom.output_size(in_view.h, in_view.w).expect("window fits");
    assert_eq!(
        (out_view.n, out_view.h, out_view.w, out_view.c),
        (in_view.n, oh, ow, in_view.c)
    );
    in_view.check(input.len(), "qmaxpool input");
    out_view.check(out.len(), "qmaxpool output");
    let c = in_view.c;
    for b in 0..in_view.n {
        for oy in 0..oh {
            for ox in 0..ow {
                let o = ((b * oh + oy) * ow + ox) * out_view.stride;
                pixel_ref(input, in_view, geom, b, oy, ox, &mut out[o..o + c]);
            }
        }
    }
}

/// `out[b][ch] = requant(sum over pixels (x - in_zp))` with the per-tensor multiplier
/// `mult = in_scale / (h * w * out_scale)`; `out` is `n x c`, row stride `ldo`.
///
/// Sums are i32 (exact up to 8.4M pixels per image), kept in the caller's scratch
/// `sums` (at least `c` values; contents ignored): the kernel allocates nothing.
/// Rounding is [`requantize_ref`].
pub fn qglobal_avgpool_u8(
    input: &[u8],
    in_view: Nhwc,
    in_zp: u8,
    mult: f32,
    (out_zp, qmin, qmax): (u8, u8, u8),
    out: &mut [u8],
    ldo: usize,
    sums: &mut [i32],
) {
    in_view.check(input.len(), "qglobal_avgpool input");
    let c = in_view.c;
    assert!(ldo >= c && out.len() >= in_view.n.saturating_sub(1) * ldo + c);
    assert!(mult.is_finite() && qmin <= qmax);
    assert!(sums.len() >= c, "qglobal_avgpool scratch too short");
    let sum = &mut sums[..c];
    for b in 0..in_view.n {
        channel_sums(input, in_view, in_zp, b, sum);
        for (o, &s) in out[b * ldo..b * ldo + c].iter_mut().zip(&*sum) {
            *o = requantize_ref(s, mult, out_zp as i32, qmin, qmax);
        }
    }
}

/// Per-channel sums of `x - in_zp` over the pixels of image `b` of `input`.
fn channel_sums(input: &[u8], in_view: Nhwc, in_zp: u8, b: usize, sum: &mut [i32]) {
    let (c, hw) = (in_view.c, in_view.h * in_view.w);
    sum.fill(0);
    for p in 0..hw {
        let at = (b * hw + p) * in_view.stride;
        for (s, &x) in sum.iter_mut().zip(&input[at..at + c]) {
            *s = s.wrapping_add(x as i32);
        }
    }
    let corr = (hw as i32).wrapping_mul(in_zp as i32);
    sum.iter_mut().for_each(|s| *s = s.wrapping_sub(corr));
}

/// Global average pooling of a u8 tensor into f32: `out[b][ch] = scale * sum over
/// pixels (x - in_zp)` with `scale = in_scale / (h * w)`; `out` is `n x c`, row stride
/// `ldo`. For a pooled vector read by float layers (the squeeze of squeeze-excitation,
/// the head), which then never rounds to 8 bits. `sums` is scratch of at least `c`
/// values, as for [`qglobal_avgpool_u8`].
pub fn qglobal_avgpool_u8_f32(
    input: &[u8],
    in_view: Nhwc,
    in_zp: u8,
    scale: f32,
    out: &mut [f32],
    ldo: usize,
    sums: &mut [i32],
) {
    in_view.check(input.len(), "qglobal_avgpool_f32 input");
    let c = in_view.c;
    assert!(ldo >= c && out.len() >= in_view.n.saturating_sub(1) * ldo + c);
    assert!(scale.is_finite());
    assert!(sums.len() >= c, "qglobal_avgpool scratch too short");
    let sum = &mut sums[..c];
    for b in 0..in_view.n {
        channel_sums(input, in_view, in_zp, b, sum);
        for (o, &s) in out[b * ldo..b * ldo + c].iter_mut().zip(&*sum) {
            *o = (scale as f64 * s as f64) as f32;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pool_f32::maxpool_f32;
    use crate::qgemm_u8s8::test_bytes;

    #[test]
    fn qmaxpool_matches_float_maxpool_exactly() {
        for &(h, w, c, k, s, p) in &[
            (7, 9, 5, 3, 2, 1),
            (8, 8, 64, 3, 2, 1),
            (5, 4, 17, 2, 2, 0),
            (3, 3, 1, 3, 1, 1),
            (9, 10, 24, 3, 2, 1),
            (6, 5, 130, 3, 2, 1),
            (4, 7, 63, 5, 1, 2),
        ] {
            let geom = ConvGeom::square(k, s, p);
            let (oh, ow) = geom.output_size(h, w).unwrap();
            let iv = Nhwc {
                n: 2,
                h,
                w,
                c,
                stride: c + 2,
            };
            let ov = Nhwc {
                n: 2,
                h: oh,
                w: ow,
                c,
                stride: c + 1,
            };
            let x = test_bytes(iv.min_len(), c as u32);
            let xf: Vec<f32> = x.iter().map(|&v| v as f32).collect();
            let mut want = vec![0f32; ov.min_len()];
            maxpool_f32(crate::Isa::Scalar, &xf, iv, geom, &mut want, ov);
            let mut got = vec![0u8; ov.min_len()];
            qmaxpool_u8(&x, iv, geom, &mut got, ov);
            for px in 0..ov.pixels() {
                for ch in 0..c {
                    assert_eq!(got[px * ov.stride + ch] as f32, want[px * ov.stride + ch]);
                }
            }
            // The row-band kernel on every path, over uneven bands, equals the reference
            // (and leaves the stride gaps alone).
            let rows = 2 * oh;
            for path in QPath::supported() {
                let mut band = vec![0xA5u8; ov.min_len()];
                let cuts = [0, 1.min(rows), rows / 2, rows];
                for r in cuts.windows(2) {
                    let at = r[0] * ow * ov.stride;
                    qmaxpool_u8_rows(path, &x, iv, geom, &mut band[at..], ov, r[0]..r[1]);
                }
                for px in 0..ov.pixels() {
                    let (gb, wb) = (&band[px * ov.stride..], &got[px * ov.stride..]);
                    assert_eq!(gb[..c], wb[..c], "{path} {h}x{w} c{c} pixel {px}");
                    if px + 1 < ov.pixels() {
                        assert!(gb[c..ov.stride].iter().all(|&v| v == 0xA5), "gap written");
                    }
                }
            }
        }
    }

    #[test]
    fn qglobal_avgpool_is_the_requantised_mean() {
        let (n, h, w, c) = (2, 7, 5, 19);
        let iv = Nhwc {
            n,
            h,
            w,
            c,
            stride: 23,
        };
        let x = test_bytes(iv.min_len(), 3);
        for &zp in &[0u8, 128, 255] {
            let (in_scale, out_scale, out_zp) = (0.1f32, 0.05f32, 60u8);
            let mult = in_scale / ((h * w) as f32 * out_scale);
            let mut out = vec![0u8; (n - 1) * 21 + c];
            // Junk scratch, longer than needed: the kernel must reset its sums.
            let sums = &mut vec![i32::MIN; c + 3];
            qglobal_avgpool_u8(&x, iv, zp, mult, (out_zp, 0, 255), &mut out, 21, sums);
            for b in 0..n {
                for ch in 0..c {
                    let s: i32 = (0..h * w)
                        .map(|p| x[(b * h * w + p) * 23 + ch] as i32 - zp as i32)
                        .sum();
                    assert_eq!(
                        out[b * 21 + ch],
                        requantize_ref(s, mult, out_zp as i32, 0, 255)
                    );
                    let mean = in_scale * s as f32 / (h * w) as f32;
                    let deq = out_scale * (out[b * 21 + ch] as f32 - out_zp as f32);
                    let clipped = mean.clamp(-out_scale * 60.0, out_scale * 195.0);
                    assert!((deq - clipped).abs() <= out_scale * 0.5 + 1e-6);
                }
            }
        }
    }

    #[test]
    fn qglobal_avgpool_f32_is_the_dequantised_mean() {
        for &(n, h, w, c, stride) in &[(2, 7, 5, 19, 23), (1, 1, 1, 3, 3), (3, 16, 16, 72, 72)] {
            let iv = Nhwc { n, h, w, c, stride };
            let x = test_bytes(iv.min_len(), 5);
            for &zp in &[0u8, 128, 255] {
                let in_scale = 0.037f32;
                let ldo = c + 2;
                let mut out = vec![f32::NAN; (n - 1) * ldo + c];
                let scale = in_scale / (h * w) as f32;
                qglobal_avgpool_u8_f32(&x, iv, zp, scale, &mut out, ldo, &mut vec![7; c]);
                for b in 0..n {
                    for ch in 0..c {
                        let mean = (0..h * w)
                            .map(|p| {
                                in_scale as f64
                                    * (x[(b * h * w + p) * stride + ch] as f64 - zp as f64)
                            })
                            .sum::<f64>()
                            / (h * w) as f64;
                        let got = out[b * ldo + ch] as f64;
                        assert!(
                            (got - mean).abs() <= 1e-6 * mean.abs().max(1.0),
                            "{got} vs {mean}"
                        );
                    }
                }
            }
        }
    }
}
