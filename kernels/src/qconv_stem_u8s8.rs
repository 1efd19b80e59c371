//! Int8 first-layer ("stem") convolution: few input channels (`kw * ic <= 16`, e.g. the
//! 3x3 stride-2 convolution from 1 or 3 channels to 16 or 24), at most 64 output
//! channels, AVX-512 VNNI only; [`qconv2d_igemm_u8s8`](crate::qconv_igemm_u8s8) calls it
//! when it applies and keeps its own path otherwise.
//!
//! The implicit GEMM handles such layers badly: a K segment of 3 bytes per tap and an
//! output panel padded to 64 columns. Here one kernel row of one output pixel is the
//! `kw * ic` contiguous bytes of a dense NHWC input row, read as `ceil(kw * ic / 4)`
//! u8 quads; each quad is broadcast and `vpdpbusd`-ed with 16 output channels x 4 k of
//! weights, so a 3x3 conv from 3 channels costs 9 dot products per pixel and 16
//! channels (27 of 36 k slots used).
//!
//! Layout: weights packed as `[ky][quad][oc block of 16][16][4]` s8, zero past
//! `kw * ic`; the bias folds `-a_zp * sum w` (i32 wrapping), so padding must read the
//! zero point: a kernel row that leaves the image (or would read past the end of the
//! input) is copied into a zero-point-filled buffer first. Bytes read past `kw * ic`
//! meet zero weights. The epilogue is the shared requantisation (`requant`).

// AVX-512 intrinsics and the `avx512*` target features are stable since Rust 1.89,
// above the workspace's declared rust-version (1.80): this module needs 1.89. Kernel
// entry points take shapes, strides and parameters explicitly.
#![allow(clippy::incompatible_msrv, clippy::too_many_arguments)]

use crate::qpath::QPath;
use crate::requant::QRequant;
use crate::{ConvGeom, Nhwc};
use std::ops::Range;

/// Largest `kw * ic` (bytes of one kernel row).
const MAX_ROW: usize = 16;

/// Stem weights packed for the int8 stem kernel (run through
/// [`crate::qconv_igemm_u8s8::qconv2d_igemm_u8s8`], which dispatches to it).
#[derive(Clone, Debug)]
pub struct QStemWeights {
    geom: ConvGeom,
    ic: usize,
    oc: usize,
    /// u8 quads per kernel row.
    quads: usize,
    /// Output-channel blocks of 16.
    nb: usize,
    w: Vec<i8>,
    bias: Vec<i32>,
    a_zp: u8,
}

impl QStemWeights {
    /// Whether the stem kernel handles this layer shape.
    pub fn eligible(geom: ConvGeom, ic: usize, oc: usize) -> bool {
        geom.dw == 1 && ic >= 1 && geom.kw * ic <= MAX_ROW && (1..=64).contains(&oc)
    }

    /// Packs s8 OIHW weights `[oc][ic][kh][kw]` with i32 bias (`oc` values) for inputs
    /// with zero point `a_zp`; the shape must be [`eligible`](Self::eligible).
    pub fn from_oihw(
        w_oihw: &[i8],
        oc: usize,
        ic: usize,
        geom: ConvGeom,
        bias: &[i32],
        a_zp: u8,
    ) -> QStemWeights {
        assert!(Self::eligible(geom, ic, oc), "qstem: shape not eligible");
        let (kh, kw) = (geom.kh, geom.kw);
        assert_eq!(w_oihw.len(), oc * ic * kh * kw, "qstem: weight length");
        assert_eq!(bias.len(), oc, "qstem: bias length");
        let quads = (kw * ic).div_ceil(4);
        let nb = oc.div_ceil(16);
        let mut w = vec![0i8; kh * quads * nb * 64];
        let mut b = vec![0i32; nb * 16];
        for o in 0..oc {
            let mut sum = 0i32;
            for ky in 0..kh {
                for kk in 0..kw * ic {
                    let (kx, ci) = (kk / ic, kk % ic);
                    let v = w_oihw[((o * ic + ci) * kh + ky) * kw + kx];
                    sum += v as i32;
                    let (q, r) = (kk / 4, kk % 4);
                    w[(((ky * quads + q) * nb + o / 16) * 16 + o % 16) * 4 + r] = v;
                }
            }
            b[o] = bias[o].wrapping_sub((a_zp as i32).wrapping_mul(sum));
        }
        QStemWeights {
            geom,
            ic,
            oc,
            quads,
            nb,
            w,
            bias: b,
            a_zp,
        }
    }
}

/// Computes output pixels `pixels` (as [`qconv2d_igemm_u8s8`](crate::qconv_igemm_u8s8))
/// and returns true, or returns false without touching `out` when the kernel does not
/// apply (path other than AVX-512 VNNI, an input view that is not dense, or a fused
/// residual). The views and slices must have been checked by the caller.
pub(crate) fn qconv_stem_u8s8(
    path: QPath,
    input: &[u8],
    in_view: Nhwc,
    w: &QStemWeights,
    rq: &QRequant,
    out: &mut [u8],
    out_view: Nhwc,
    pixels: Range<usize>,
) -> bool {
    if path.vector_path() != QPath::Avx512Vnni
        || in_view.stride != in_view.c
        || in_view.c != w.ic
        || rq.residual().is_some()
    {
        return false;
    }
    let (oh, ow) = w
        .geom
        .output_size(in_view.h, in_view.w)
        .expect("qstem window fits");
    assert!(pixels.end <= out_view.pixels() && out_view.c == w.oc);
    in_view.check(input.len(), "qstem input");
    if pixels.is_empty() {
        return true;
    }
    assert!(out.len() >= (pixels.len() - 1) * out_view.stride + w.oc);
    #[cfg(target_arch = "x86_64")]
    {
        // SAFETY: the path is supported (the caller asserted it), so AVX-512 F/BW/VL +
        // VNNI are; views and slices were checked just above.
        unsafe {
            match w.nb {
                1 => stem_avx512::<1>(input, in_view, w, rq, out, out_view, (oh, ow), pixels),
                2 => stem_avx512::<2>(input, in_view, w, rq, out, out_view, (oh, ow), pixels),
                3 => stem_avx512::<3>(input, in_view, w, rq, out, out_view, (oh, ow), pixels),
                _ => stem_avx512::<4>(input, in_view, w, rq, out, out_view, (oh, ow), pixels),
            }
        }
        true
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        let _ = (oh, ow, rq, out);
        false
    }
}

/// # Safety
/// AVX-512 F/BW/VL + VNNI present; `NB == w.nb`; dense input view checked against
/// `input`; `out` holds the range's pixels at `out_view.stride`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512vnni")]
unsafe fn stem_avx512<const NB: usize>(
    input: &[u8],
    iv: Nhwc,
    w: &QStemWeights,
    rq: &QRequant,
    out: &mut [u8],
    ov: Nhwc,
    (oh, ow): (usize, usize),
    pixels: Range<usize>,
) {
    use crate::requant::Rq512;
    use std::arch::x86_64::*;
    let g = w.geom;
    let (ic, kw, quads) = (w.ic, g.kw, w.quads);
    let row_bytes = kw * ic;
    let (lo, hi, z) = rq.bounds();
    let rqv = Rq512::with_act(lo, hi, z, rq.act());
    let mut bias = [_mm512_setzero_si512(); NB];
    let mut mult = [_mm512_setzero_ps(); NB];
    for j in 0..NB {
        // SAFETY: bias holds `nb * 16` values; the multipliers are padded to 64.
        unsafe {
            bias[j] = _mm512_loadu_si512(w.bias.as_ptr().add(16 * j).cast());
            mult[j] = _mm512_loadu_ps(rq.mult_padded().as_ptr().add(16 * j));
        }
    }
    let mut bounce = [w.a_zp; 4 * MAX_ROW];
    let wp = w.w.as_ptr();
    for (i, q) in pixels.enumerate() {
        let (b, rem) = (q / (oh * ow), q % (oh * ow));
        let (oy, ox) = (rem / ow, rem % ow);
        let ix0 = (ox * g.sw) as isize - g.pw as isize;
        let iy0 = (oy * g.sh) as isize - g.ph as isize;
        let mut acc = bias;
        for ky in 0..g.kh {
            let iy = iy0 + (ky * g.dh) as isize;
            let row_ok = iy >= 0 && (iy as usize) < iv.h;
            let off = if row_ok {
                ((b * iv.h + iy as usize) * iv.w) as isize * ic as isize + ix0 * ic as isize
            } else {
                0
            };
            let direct = row_ok
                && ix0 >= 0
                && ix0 as usize + kw <= iv.w
                && off as usize + 4 * quads <= input.len();
            let src = if direct {
                // SAFETY: `off .. off + 4 * quads` is inside `input` (checked).
                unsafe { input.as_ptr().add(off as usize) }
            } else {
                bounce[..row_bytes].fill(w.a_zp);
                if row_ok {
                    for kx in 0..kw {
                        let ix = ix0 + kx as isize;
                        if ix >= 0 && (ix as usize) < iv.w {
                            let at = (off + kx as isize * ic as isize) as usize;
                            bounce[kx * ic..(kx + 1) * ic].copy_from_slice(&input[at..at + ic]);
                        }
                    }
                }
                bounce.as_ptr()
            };
            for qd in 0..quads {
                // SAFETY: `src` has `4 * quads` readable bytes (input or bounce); the
                // weights hold `kh * quads * nb` vectors of 64 bytes.
                unsafe {
                    let a =
                        _mm512_set1_epi32(std::ptr::read_unaligned(src.add(4 * qd).cast::<i32>()));
                    let wq = wp.add((ky * quads + qd) * NB * 64);
                    for (j, aj) in acc.iter_mut().enumerate() {
                        *aj =
                            _mm512_dpbusd_epi32(*aj, a, _mm512_loadu_si512(wq.add(64 * j).cast()));
                    }
                }
            }
        }
        let o = i * ov.stride;
        for (j, aj) in acc.iter().enumerate() {
            let n = (w.oc - 16 * j).min(16);
            let m: __mmask16 = if n == 16 { 0xffff } else { (1u16 << n) - 1 };
            // SAFETY: pixel `i` of the range holds `oc` bytes at `o`; the mask writes the
            // block's `n` valid channels only.
            unsafe {
                let v = rqv.requant(*aj, mult[j]);
                _mm_mask_storeu_epi8(out.as_mut_ptr().add(o + 16 * j).cast(), m, v);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use crate::qconv_igemm_u8s8::{
        qconv2d_igemm_byte_scratch_len, qconv2d_igemm_scratch_len, qconv2d_igemm_u8s8,
        qconv2d_u8s8_ref, QConvWeights,
    };
    use crate::qgemm_u8s8::{test_bytes, test_weights};
    use crate::qpath::QPath;
    use crate::requant::QRequant;
    use crate::{ConvGeom, Nhwc};

    /// Through the dense-conv entry point on every path (the stem kernel on AVX-512
    /// VNNI), against the reference, over stem-like shapes and their edges.
    #[test]
    fn stem_matches_reference_on_every_path() {
        let zps = [0u8, 128, 255, 17];
        let mut case = 0u32;
        // (h, w, ic, oc, k, stride, pad)
        let shapes = [
            (17, 19, 3, 16, 3, 2, 1),
            (16, 16, 1, 16, 3, 2, 1),
            (9, 11, 3, 24, 3, 2, 1),
            (8, 7, 3, 64, 3, 1, 1),
            (7, 9, 4, 33, 3, 2, 0),
            (6, 6, 2, 7, 5, 1, 2),
            (9, 8, 5, 1, 3, 2, 1),
            (7, 10, 2, 48, 7, 2, 3),
            (5, 5, 16, 17, 1, 1, 0),
            (3, 4, 3, 16, 3, 1, 2),
            (1, 1, 3, 16, 3, 1, 1),
        ];
        for &(h, wd, ic, oc, k, s, p) in &shapes {
            for &n in &[1usize, 2] {
                case += 1;
                let geom = ConvGeom::square(k, s, p);
                let (oh, ow) = geom.output_size(h, wd).expect("test shape fits");
                let iv = Nhwc::dense(n, h, wd, ic);
                let ov = Nhwc {
                    n,
                    h: oh,
                    w: ow,
                    c: oc,
                    stride: oc + (case as usize % 3),
                };
                let a_zp = zps[case as usize % 4];
                let x = if case % 5 == 3 {
                    vec![255u8; iv.min_len()]
                } else {
                    test_bytes(iv.min_len(), case)
                };
                let wt = if case % 7 == 2 {
                    vec![-128i8; oc * ic * k * k]
                } else {
                    test_weights(oc * ic * k * k, case + 5)
                };
                let bias: Vec<i32> = (0..oc).map(|o| (o as i32 - 9) * 517).collect();
                let mult: Vec<f32> = (0..oc)
                    .map(|o| 0.004 / (ic * k * k) as f32 * (1.0 + (o % 5) as f32 * 0.2))
                    .collect();
                let ozp = zps[(case as usize + 1) % 4];
                let rq = QRequant::new(
                    &mult,
                    ozp,
                    if case.is_multiple_of(2) { ozp } else { 0 },
                    255,
                )
                .with_act(crate::requant::test_act(case as u64), 0.05);
                let mut want = vec![0x5Au8; ov.min_len()];
                qconv2d_u8s8_ref(
                    &x, iv, a_zp, &wt, oc, 1, geom, &bias, &rq, &mut want, ov, None,
                );
                for path in QPath::supported() {
                    let w = QConvWeights::from_oihw(&wt, oc, ic, geom, &bias, a_zp, path);
                    let mut got = vec![0x5Au8; ov.min_len()];
                    let total = ov.pixels();
                    let mid = (total / 2).max(1).min(total);
                    let (a, b) = got.split_at_mut((mid * ov.stride).min(ov.min_len()));
                    let mut ptrs = vec![std::ptr::null(); qconv2d_igemm_scratch_len(&w)];
                    let mut bs = vec![0xA5; qconv2d_igemm_byte_scratch_len(path, &w, total)];
                    let bs = &mut bs;
                    qconv2d_igemm_u8s8(path, &x, iv, &w, &rq, a, ov, 0..mid, None, &mut ptrs, bs);
                    qconv2d_igemm_u8s8(
                        path,
                        &x,
                        iv,
                        &w,
                        &rq,
                        b,
                        ov,
                        mid..total,
                        None,
                        &mut ptrs,
                        bs,
                    );
                    assert_eq!(
                        got,
                        want,
                        "case {case} {:?} {path}",
                        (h, wd, ic, oc, k, s, p, n)
                    );
                }
            }
        }
    }
}
