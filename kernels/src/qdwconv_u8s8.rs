//! Int8 depthwise convolution (groups == channels): any kernel size (3x3 and 5x5 in the
//! target networks), stride, padding and dilation, any channel count, per-channel
//! requantisation.
//!
//! Layout: u8 NHWC views. Weights are packed at plan time ([`QDwWeights`]) as
//! `[tap][channel]` **i16** (sign-extended once, so the inner loop does no widening of
//! weights), zero-padded to a multiple of 64 channels, as is the i32 bias.
//!
//! Arithmetic: unlike the GEMM there is no zero-point folding; each input is widened to
//! i16 and `a_zp` subtracted, so `x - a_zp` is in `-255..=255` and the product with an
//! s8 weight fits i16 exactly (`|255 * -128| = 32640`): `vpmullw` is exact, and products
//! are sign-extended and summed in i32. Padding taps are skipped, which is the same as
//! reading the zero point. The tap list of a pixel is computed once, outside the channel
//! loop, so the channel loop has no branch.
//!
//! Vectorised over channels, blocks of 64 (AVX-512BW: 4 zmm i32 accumulators; AVX2: two
//! halves of 32 with 4 ymm each), tail channels by masked loads/stores (AVX-512) or a
//! bounce buffer (AVX2). The epilogue is the shared requantisation (`requant`).
//! `AvxVnni` runs the AVX2 code and `Avx512Vnni` the AVX-512BW code (no VNNI needed).

// AVX-512 intrinsics and the `avx512*` / `avxvnni` target features are stable since
// Rust 1.89, above the workspace's declared rust-version (1.80): this module needs
// 1.89. Kernel entry points take shapes, strides and parameters explicitly, hence the
// long argument lists.
#![allow(clippy::incompatible_msrv, clippy::too_many_arguments)]

use crate::qpath::QPath;
use crate::requant::QRequant;
#[cfg(target_arch = "x86_64")]
use crate::requant::{Rq256, Rq512};
use crate::{ConvGeom, Isa, Nhwc};
#[cfg(target_arch = "x86_64")]
use std::arch::x86_64::*;
use std::ops::Range;

/// Channels per block.
const CB: usize = 64;

/// Depthwise weights packed as `[tap][channel]` i16, with i32 bias.
#[derive(Clone, Debug)]
pub struct QDwWeights {
    /// Window geometry.
    pub geom: ConvGeom,
    /// Channels.
    pub c: usize,
    /// Input zero point.
    pub a_zp: u8,
    cp: usize,
    w16: Vec<i16>,
    bias: Vec<i32>,
}

impl QDwWeights {
    /// Packs PyTorch s8 weights `[c][1][kh][kw]` with i32 bias (`c` values).
    pub fn from_oihw(w: &[i8], c: usize, geom: ConvGeom, bias: &[i32], a_zp: u8) -> QDwWeights {
        let taps = geom.kh * geom.kw;
        assert_eq!(w.len(), c * taps, "qdw: weight length");
        assert_eq!(bias.len(), c, "qdw: bias length");
        let cp = c.div_ceil(CB).max(1) * CB;
        let mut w16 = vec![0i16; taps * cp];
        for ch in 0..c {
            for t in 0..taps {
                w16[t * cp + ch] = w[ch * taps + t] as i16;
            }
        }
        let mut b = bias.to_vec();
        b.resize(cp, 0);
        QDwWeights {
            geom,
            c,
            a_zp,
            cp,
            w16,
            bias: b,
        }
    }
}

/// What one pixel's channel loop needs.
struct Px<'a> {
    /// (tap, input element offset) of the taps inside the image.
    taps: &'a [(usize, usize)],
    input: &'a [u8],
    w: &'a QDwWeights,
    rq: &'a QRequant,
    out: &'a mut [u8],
}

fn pixel_scalar(px: &mut Px) {
    let (w, c) = (px.w, px.w.c);
    let zp = w.a_zp as i32;
    for ch in 0..c {
        let mut acc = w.bias[ch];
        for &(t, off) in px.taps {
            let x = px.input[off + ch] as i32 - zp;
            acc = acc.wrapping_add(x * w.w16[t * w.cp + ch] as i32);
        }
        px.out[ch] = px.rq.apply(acc, ch);
    }
}

/// # Safety
/// AVX-512F/BW/VL present; `px.input[off..off + c]` valid for every tap offset, `out`
/// holds `c` bytes.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw,avx512vl")]
unsafe fn pixel_avx512(px: &mut Px) {
    let (w, c) = (px.w, px.w.c);
    let (lo, hi, z) = px.rq.bounds();
    let rq = Rq512::new(lo, hi, z);
    let zp16 = _mm512_set1_epi16(w.a_zp as i16);
    let inp = px.input.as_ptr();
    let mut c0 = 0;
    while c0 < c {
        let n = (c - c0).min(CB);
        let m0: __mmask32 = if n >= 32 { !0 } else { (1u32 << n) - 1 };
        let m1: __mmask32 = if n >= 64 {
            !0
        } else if n > 32 {
            (1u32 << (n - 32)) - 1
        } else {
            0
        };
        let mut acc = [_mm512_setzero_si512(); 4];
        for &(t, off) in px.taps {
            // SAFETY: masked loads touch only the block's `n` valid channels of the
            // pixel; the weights are padded to whole blocks.
            unsafe {
                let src = inp.add(off + c0);
                let wp = w.w16.as_ptr().add(t * w.cp + c0);
                let x0 = _mm512_cvtepu8_epi16(_mm256_maskz_loadu_epi8(m0, src.cast()));
                let x1 =
                    _mm512_cvtepu8_epi16(_mm256_maskz_loadu_epi8(m1, src.wrapping_add(32).cast()));
                let p0 =
                    _mm512_mullo_epi16(_mm512_sub_epi16(x0, zp16), _mm512_loadu_si512(wp.cast()));
                let p1 = _mm512_mullo_epi16(
                    _mm512_sub_epi16(x1, zp16),
                    _mm512_loadu_si512(wp.add(32).cast()),
                );
                acc[0] =
                    _mm512_add_epi32(acc[0], _mm512_cvtepi16_epi32(_mm512_castsi512_si256(p0)));
                acc[1] = _mm512_add_epi32(
                    acc[1],
                    _mm512_cvtepi16_epi32(_mm512_extracti64x4_epi64::<1>(p0)),
                );
                acc[2] =
                    _mm512_add_epi32(acc[2], _mm512_cvtepi16_epi32(_mm512_castsi512_si256(p1)));
                acc[3] = _mm512_add_epi32(
                    acc[3],
                    _mm512_cvtepi16_epi32(_mm512_extracti64x4_epi64::<1>(p1)),
                );
            }
        }
        for (q, a) in acc.iter().enumerate() {
            let ch = c0 + 16 * q;
            if ch >= c {
                break;
            }
            let k = (c - ch).min(16);
            let mask: __mmask16 = if k == 16 { 0xffff } else { (1u16 << k) - 1 };
            // SAFETY: bias and multipliers are padded to whole 64-channel blocks; the
            // masked store writes the `k` valid channels only.
            unsafe {
                let bias = _mm512_loadu_si512(w.bias.as_ptr().add(ch).cast());
                let mult = _mm512_loadu_ps(px.rq.mult_padded().as_ptr().add(ch));
                let v = rq.requant(_mm512_add_epi32(*a, bias), mult);
                _mm_mask_storeu_epi8(px.out.as_mut_ptr().add(ch).cast(), mask, v);
            }
        }
        c0 += CB;
    }
}

/// # Safety
/// AVX2 present; `px.input[off..off + c]` valid for every tap offset, `out` holds `c`
/// bytes.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn pixel_avx2(px: &mut Px) {
    let (w, c) = (px.w, px.w.c);
    let (lo, hi, z) = px.rq.bounds();
    let rq = Rq256::new(lo, hi, z);
    let zp16 = _mm256_set1_epi16(w.a_zp as i16);
    let inp = px.input.as_ptr();
    let mut c0 = 0;
    while c0 < c {
        // 32 channels per step: 2 x 16 widened to i16, 4 ymm i32 accumulators.
        let n = (c - c0).min(32);
        let mut acc = [_mm256_setzero_si256(); 4];
        for &(t, off) in px.taps {
            // SAFETY: a full block reads 32 valid bytes; a partial one copies its `n`
            // valid bytes into a bounce buffer first. Weights are padded.
            unsafe {
                let src = inp.add(off + c0);
                let (xa, xb) = if n == 32 {
                    (
                        _mm_loadu_si128(src.cast()),
                        _mm_loadu_si128(src.add(16).cast()),
                    )
                } else {
                    let mut tmp = [0u8; 32];
                    std::ptr::copy_nonoverlapping(src, tmp.as_mut_ptr(), n);
                    (
                        _mm_loadu_si128(tmp.as_ptr().cast()),
                        _mm_loadu_si128(tmp.as_ptr().add(16).cast()),
                    )
                };
                let wp = w.w16.as_ptr().add(t * w.cp + c0);
                let p0 = _mm256_mullo_epi16(
                    _mm256_sub_epi16(_mm256_cvtepu8_epi16(xa), zp16),
                    _mm256_loadu_si256(wp.cast()),
                );
                let p1 = _mm256_mullo_epi16(
                    _mm256_sub_epi16(_mm256_cvtepu8_epi16(xb), zp16),
                    _mm256_loadu_si256(wp.add(16).cast()),
                );
                acc[0] =
                    _mm256_add_epi32(acc[0], _mm256_cvtepi16_epi32(_mm256_castsi256_si128(p0)));
                acc[1] = _mm256_add_epi32(
                    acc[1],
                    _mm256_cvtepi16_epi32(_mm256_extracti128_si256::<1>(p0)),
                );
                acc[2] =
                    _mm256_add_epi32(acc[2], _mm256_cvtepi16_epi32(_mm256_castsi256_si128(p1)));
                acc[3] = _mm256_add_epi32(
                    acc[3],
                    _mm256_cvtepi16_epi32(_mm256_extracti128_si256::<1>(p1)),
                );
            }
        }
        for (q, a) in acc.iter().enumerate() {
            let ch = c0 + 8 * q;
            if ch >= c {
                break;
            }
            let k = (c - ch).min(8);
            // SAFETY: bias and multipliers are padded to whole blocks; the store writes
            // the `k` valid channels only.
            unsafe {
                let bias = _mm256_loadu_si256(w.bias.as_ptr().add(ch).cast());
                let mult = _mm256_loadu_ps(px.rq.mult_padded().as_ptr().add(ch));
                let v = rq.requant(_mm256_add_epi32(*a, bias), mult);
                crate::qgemm_u8s8::store_low_bytes(px.out.as_mut_ptr().add(ch), v, k);
            }
        }
        c0 += 32;
    }
}

/// Computes output pixels `pixels` of `out = requant(dwconv(input - a_zp, w) + bias)`;
/// `out` starts at the first pixel of the range.
pub fn qdwconv_u8s8(
    path: QPath,
    input: &[u8],
    in_view: Nhwc,
    w: &QDwWeights,
    rq: &QRequant,
    out: &mut [u8],
    out_view: Nhwc,
    pixels: Range<usize>,
) {
    path.assert_supported();
    let g = w.geom;
    let (oh, ow) = g
        .output_size(in_view.h, in_view.w)
        .expect("qdw window fits");
    assert_eq!(
        (out_view.n, out_view.h, out_view.w, out_view.c),
        (in_view.n, oh, ow, w.c),
        "qdw output view"
    );
    assert_eq!(in_view.c, w.c, "qdw channels");
    assert_eq!(rq.channels(), w.c, "qdw requant channels");
    assert!(pixels.end <= out_view.pixels() && out_view.stride >= out_view.c);
    in_view.check(input.len(), "qdw input");
    let npix = pixels.len();
    if npix == 0 || w.c == 0 {
        return;
    }
    assert!(
        out.len() >= (npix - 1) * out_view.stride + w.c,
        "qdw output too short"
    );
    let mut taps: Vec<(usize, usize)> = Vec::with_capacity(g.kh * g.kw);
    let c = w.c;
    for (i, q) in pixels.enumerate() {
        let (b, rem) = (q / (oh * ow), q % (oh * ow));
        let (oy, ox) = (rem / ow, rem % ow);
        taps.clear();
        for ky in 0..g.kh {
            let iy = (oy * g.sh + ky * g.dh) as isize - g.ph as isize;
            if iy < 0 || iy as usize >= in_view.h {
                continue;
            }
            for kx in 0..g.kw {
                let ix = (ox * g.sw + kx * g.dw) as isize - g.pw as isize;
                if ix < 0 || ix as usize >= in_view.w {
                    continue;
                }
                let pix = (b * in_view.h + iy as usize) * in_view.w + ix as usize;
                taps.push((ky * g.kw + kx, pix * in_view.stride));
            }
        }
        let o = i * out_view.stride;
        let mut px = Px {
            taps: &taps,
            input,
            w,
            rq,
            out: &mut out[o..o + c],
        };
        match path.vector_class() {
            #[cfg(target_arch = "x86_64")]
            Isa::Avx512 => {
                // SAFETY: the path is supported (asserted), so AVX-512F/BW/VL are; every
                // tap offset is a pixel of the checked input view with `c` channels, and
                // `out` is a `c`-byte slice.
                unsafe { pixel_avx512(&mut px) }
            }
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2 => {
                // SAFETY: as above, with AVX2.
                unsafe { pixel_avx2(&mut px) }
            }
            _ => pixel_scalar(&mut px),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::qconv_igemm_u8s8::qconv2d_u8s8_ref;
    use crate::qgemm_u8s8::{test_bytes, test_weights};

    #[test]
    fn qdwconv_matches_reference_on_every_path() {
        let zps = [0u8, 128, 255, 9];
        let mut case = 0u32;
        // (h, w, c, k, stride, pad, dil)
        let shapes = [
            (7, 9, 1, 3, 1, 1, 1),
            (7, 9, 15, 3, 2, 1, 1),
            (8, 8, 16, 5, 1, 2, 1),
            (9, 6, 17, 5, 2, 2, 1),
            (5, 5, 31, 3, 1, 1, 1),
            (6, 5, 32, 3, 2, 1, 1),
            (4, 7, 33, 3, 1, 0, 1),
            (5, 4, 63, 5, 2, 2, 1),
            (4, 4, 64, 3, 1, 1, 1),
            (3, 5, 65, 3, 2, 1, 1),
            (6, 6, 100, 3, 1, 2, 2),
            (3, 3, 200, 5, 1, 2, 1),
            (2, 2, 2, 3, 1, 1, 1),
        ];
        for &(h, wd, c, k, s, p, d) in &shapes {
            for &n in &[1usize, 2] {
                case += 1;
                let mut geom = ConvGeom::square(k, s, p);
                geom.dh = d;
                geom.dw = d;
                let (oh, ow) = geom.output_size(h, wd).unwrap();
                let iv = Nhwc {
                    n,
                    h,
                    w: wd,
                    c,
                    stride: c + (case as usize % 4),
                };
                let ov = Nhwc {
                    n,
                    h: oh,
                    w: ow,
                    c,
                    stride: c + (case as usize % 3),
                };
                let a_zp = zps[case as usize % 4];
                let x = if case % 7 == 3 {
                    vec![255u8; iv.min_len()]
                } else {
                    test_bytes(iv.min_len(), case)
                };
                let wt = if case % 5 == 2 {
                    vec![-127i8; c * k * k]
                } else {
                    test_weights(c * k * k, case + 3)
                };
                let bias: Vec<i32> = (0..c).map(|o| (o as i32 - 30) * 331).collect();
                let mult: Vec<f32> = (0..c)
                    .map(|o| 0.5 / (k * k) as f32 / 50.0 * (1.0 + (o % 7) as f32 * 0.1))
                    .collect();
                let ozp = zps[(case as usize + 2) % 4];
                let (lo, hi) = if case.is_multiple_of(2) {
                    (ozp, 255)
                } else {
                    (3, 250)
                };
                let rq = QRequant::new(&mult, ozp.clamp(lo, hi), lo, hi);
                let mut want = vec![0xC3u8; ov.min_len()];
                qconv2d_u8s8_ref(&x, iv, a_zp, &wt, c, c, geom, &bias, &rq, &mut want, ov);
                let dw = QDwWeights::from_oihw(&wt, c, geom, &bias, a_zp);
                for path in QPath::supported() {
                    let mut got = vec![0xC3u8; ov.min_len()];
                    let total = ov.pixels();
                    let mid = (total / 3).max(1).min(total);
                    let (a, b) = got.split_at_mut((mid * ov.stride).min(ov.min_len()));
                    qdwconv_u8s8(path, &x, iv, &dw, &rq, a, ov, 0..mid);
                    qdwconv_u8s8(path, &x, iv, &dw, &rq, b, ov, mid..total);
                    assert_eq!(
                        got,
                        want,
                        "case {case} {:?} {path}",
                        (h, wd, c, k, s, p, d, n)
                    );
                }
            }
        }
    }
}
