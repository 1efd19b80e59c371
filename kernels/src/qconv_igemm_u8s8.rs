//! Dense KxK int8 convolution (groups = 1; any kernel size, stride, padding, dilation)
//! as an implicit GEMM over filter taps, plus the scalar reference for every int8
//! convolution (dense, grouped, depthwise).
//!
//! Layout: u8 NHWC input/output views ([`Nhwc`], pixel stride >= channels); weights
//! given in PyTorch OIHW order as s8 and packed at plan time ([`QConvWeights`]) into a
//! [`QPackedB`] with one K segment per tap (`seg_k = in_ch`, tap-major), so each tap's A
//! row is simply the input pixel under it. No im2col buffer: for each tile of
//! [`QMR`] output pixels the kernel builds the `taps x QMR` row pointers (the
//! indirection XNNPACK stores, here computed per tile into the caller's scratch, sized
//! by [`qconv2d_igemm_scratch_len`]: the kernel allocates nothing), then runs the GEMM
//! microkernels of `qgemm_u8s8` over every column panel.
//!
//! Padding: a tap that falls outside the image points at a row filled with the input
//! zero point, which contributes `(a_zp - a_zp) * w = 0` once the packed bias has folded
//! `-a_zp * sum w` over all taps: the same result as the reference, which skips it.
//!
//! `out` starts at the first pixel of `pixels` (flattened `n * oh * ow` order), so the
//! engine can hand disjoint pixel ranges to threads.

// AVX-512 intrinsics and the `avx512*` / `avxvnni` target features are stable since
// Rust 1.89, above the workspace's declared rust-version (1.80): this module needs
// 1.89. Kernel entry points take shapes, strides and parameters explicitly, hence the
// long argument lists.
#![allow(clippy::incompatible_msrv, clippy::too_many_arguments)]

use crate::qconv_stem_u8s8::{qconv_stem_u8s8, QStemWeights};
use crate::qgemm_u8s8::{amx_scratch_len, run_row_tile, QPackedB, ResRows, QMR};
use crate::qpath::QPath;
use crate::requant::QRequant;
use crate::{ConvGeom, Nhwc};
use std::ops::Range;

/// Dense int8 convolution weights packed for [`qconv2d_igemm_u8s8`].
#[derive(Clone, Debug)]
pub struct QConvWeights {
    /// Window geometry.
    pub geom: ConvGeom,
    /// Input channels.
    pub ic: usize,
    /// Output channels.
    pub oc: usize,
    /// Packed weights and folded bias (`segs = kh * kw`, `seg_k = ic`).
    pub packed: QPackedB,
    pad_row: Vec<u8>,
    /// The stem kernel's packing, for AVX-512 VNNI and few input channels.
    stem: Option<Box<QStemWeights>>,
    /// For the AMX path when `ic` is not a multiple of 4: one K segment per kernel
    /// row (`seg_k = kw * ic`, the row's pixels being contiguous in a dense input)
    /// instead of one per tap, so a 7x7 conv over 3 channels packs 7 x 21 values into
    /// 7 x 24 bytes instead of 49 x 4 (see `AmxRows`).
    rowpack: Option<Box<QPackedB>>,
}

impl QConvWeights {
    /// Packs s8 OIHW weights `[oc][ic][kh][kw]` with i32 bias (`oc` values, in units of
    /// `a_scale * w_scale[o]`) for inputs with zero point `a_zp`.
    pub fn from_oihw(
        w_oihw: &[i8],
        oc: usize,
        ic: usize,
        geom: ConvGeom,
        bias: &[i32],
        a_zp: u8,
        path: QPath,
    ) -> QConvWeights {
        let taps = geom.kh * geom.kw;
        assert_eq!(w_oihw.len(), oc * ic * taps, "qconv: weight length");
        let packed = QPackedB::pack_with(taps, ic, oc, bias, a_zp, path, |t, i, o| {
            w_oihw[(o * ic + i) * taps + t]
        });
        let rowpack = (path == QPath::Amx && !ic.is_multiple_of(4) && geom.dw == 1).then(|| {
            Box::new(QPackedB::pack_with(
                geom.kh,
                geom.kw * ic,
                oc,
                bias,
                a_zp,
                path,
                |ky, kk, o| w_oihw[(o * ic + kk % ic) * taps + ky * geom.kw + kk / ic],
            ))
        });
        QConvWeights {
            geom,
            ic,
            oc,
            packed,
            rowpack,
            pad_row: vec![a_zp; ic.max(1)],
            stem: (path == QPath::Avx512Vnni && QStemWeights::eligible(geom, ic, oc))
                .then(|| Box::new(QStemWeights::from_oihw(w_oihw, oc, ic, geom, bias, a_zp))),
        }
    }
}

/// Row-pointer slots [`qconv2d_igemm_u8s8`] needs as scratch for weights `w`.
pub fn qconv2d_igemm_scratch_len(w: &QConvWeights) -> usize {
    w.geom.kh * w.geom.kw * QMR
}

/// Scratch bytes [`qconv2d_igemm_u8s8`] needs on `path` for ranges of up to `pixels`
/// output pixels (0 but on the AMX path, which gathers its A rows).
pub fn qconv2d_igemm_byte_scratch_len(path: QPath, w: &QConvWeights, pixels: usize) -> usize {
    let rows = w
        .rowpack
        .as_ref()
        .map_or(0, |r| amx_scratch_len(path, r, pixels));
    rows.max(amx_scratch_len(path, &w.packed, pixels))
}

/// Computes output pixels `pixels` of `out = requant(conv(input - a_zp, w) + bias)`.
///
/// `out` starts at the first pixel of the range (element `pixels.start *
/// out_view.stride` of the full output). When `rq` fuses a residual, `res = Some((r,
/// stride))` holds it the same way: the range's first pixel at `r[0]`, pixels `stride`
/// bytes apart (`None` otherwise; panics on a mismatch). `ptrs` is scratch of at least
/// [`qconv2d_igemm_scratch_len`] slots and `bytes` of at least
/// [`qconv2d_igemm_byte_scratch_len`] bytes (contents ignored and overwritten).
pub fn qconv2d_igemm_u8s8(
    path: QPath,
    input: &[u8],
    in_view: Nhwc,
    w: &QConvWeights,
    rq: &QRequant,
    out: &mut [u8],
    out_view: Nhwc,
    pixels: Range<usize>,
    res: Option<(&[u8], usize)>,
    ptrs: &mut [*const u8],
    bytes: &mut [u8],
) {
    path.assert_supported();
    let g = w.geom;
    let (oh, ow) = g
        .output_size(in_view.h, in_view.w)
        .expect("qconv window fits");
    assert_eq!(
        (out_view.n, out_view.h, out_view.w, out_view.c),
        (in_view.n, oh, ow, w.oc),
        "qconv output view"
    );
    assert_eq!(in_view.c, w.ic, "qconv input channels");
    assert_eq!(rq.channels(), w.oc, "qconv requant channels");
    assert!(pixels.end <= out_view.pixels(), "qconv pixel range");
    in_view.check(input.len(), "qconv input");
    assert!(out_view.stride >= out_view.c, "qconv output stride");
    let npix = pixels.len();
    if npix == 0 || w.oc == 0 {
        return;
    }
    assert!(
        out.len() >= (npix - 1) * out_view.stride + out_view.c,
        "qconv output too short"
    );
    let res = ResRows::check(res, rq, npix, w.oc, "qconv");
    if let Some(st) = &w.stem {
        if qconv_stem_u8s8(path, input, in_view, st, rq, out, out_view, pixels.clone()) {
            return;
        }
    }
    #[cfg(target_arch = "x86_64")]
    let rowpack = w.rowpack.as_deref().filter(|_| in_view.stride == w.ic);
    #[cfg(target_arch = "x86_64")]
    if path == QPath::Amx && rowpack.unwrap_or(&w.packed).amx_layout() {
        let rows = AmxRows {
            input: input.as_ptr(),
            iv: in_view,
            g,
            oh,
            ow,
            first: pixels.start,
            pad: w.pad_row.as_ptr(),
            a_zp: w.packed.a_zp,
            kernel_rows: rowpack.is_some(),
        };
        // SAFETY: the path is supported (asserted); `AmxRows` reads pixels of the
        // checked input view or the pad row (`ic` bytes each), whole kernel rows only
        // from a dense view; out rows `0..npix` hold `oc` bytes at the checked stride.
        unsafe {
            crate::qgemm_u8s8_amx::qgemm_amx(
                rowpack.unwrap_or(&w.packed),
                rq,
                npix,
                &rows,
                None,
                out.as_mut_ptr(),
                out_view.stride,
                res,
                bytes,
            )
        };
        return;
    }
    let taps = g.kh * g.kw;
    let pad = w.pad_row.as_ptr();
    assert!(ptrs.len() >= taps * QMR, "qconv scratch too short");
    let ptrs = &mut ptrs[..taps * QMR];
    ptrs.fill(pad);
    let mut i = 0;
    while i < npix {
        let rows = (npix - i).min(QMR);
        for r in 0..QMR {
            let q = pixels.start + i + r.min(rows - 1);
            let (b, rem) = (q / (oh * ow), q % (oh * ow));
            let (oy, ox) = (rem / ow, rem % ow);
            let y0 = (oy * g.sh) as isize - g.ph as isize;
            let x0 = (ox * g.sw) as isize - g.pw as isize;
            for ky in 0..g.kh {
                let iy = y0 + (ky * g.dh) as isize;
                for kx in 0..g.kw {
                    let ix = x0 + (kx * g.dw) as isize;
                    let inside = iy >= 0
                        && ix >= 0
                        && (iy as usize) < in_view.h
                        && (ix as usize) < in_view.w;
                    ptrs[(ky * g.kw + kx) * QMR + r] = if inside {
                        let at = ((b * in_view.h + iy as usize) * in_view.w + ix as usize)
                            * in_view.stride;
                        // In bounds: pixel `at` of a checked view has `ic` channels.
                        input[at..at + w.ic].as_ptr()
                    } else {
                        pad
                    };
                }
            }
        }
        // SAFETY: the path is supported (asserted); every pointer is a pixel of the
        // checked input view or the pad row, each with `ic = seg_k` readable bytes; out
        // rows `i..i + rows` hold `oc` bytes each at the checked stride.
        unsafe {
            run_row_tile(
                path,
                &w.packed,
                rq,
                ptrs,
                rows,
                out.as_mut_ptr().add(i * out_view.stride),
                out_view.stride,
                res.skip_rows(i),
            )
        };
        i += rows;
    }
}

/// The A rows of the AMX path: output pixel `first + row`'s taps, tap-major, each the
/// input pixel under it or the zero-point pad row. With `kernel_rows` a segment is a
/// whole kernel row (`kw` pixels of a dense input, taps outside the image filled with
/// the zero point); otherwise one tap.
#[cfg(target_arch = "x86_64")]
struct AmxRows {
    input: *const u8,
    iv: Nhwc,
    g: ConvGeom,
    oh: usize,
    ow: usize,
    first: usize,
    pad: *const u8,
    a_zp: u8,
    kernel_rows: bool,
}

#[cfg(target_arch = "x86_64")]
impl crate::qgemm_u8s8_amx::ARows for AmxRows {
    #[target_feature(enable = "avx512f,avx512bw")]
    unsafe fn gather(&self, row: usize, dst: *mut u8, seg_k: usize, seg_b: usize) {
        use crate::qgemm_u8s8_amx::{copy_bytes, put_seg, zero_bytes};
        let (g, iv) = (self.g, self.iv);
        let q = self.first + row;
        let (b, rem) = (q / (self.oh * self.ow), q % (self.oh * self.ow));
        let (oy, ox) = (rem / self.ow, rem % self.ow);
        let y0 = (oy * g.sh) as isize - g.ph as isize;
        let x0 = (ox * g.sw) as isize - g.pw as isize;
        let row_in = x0 >= 0 && x0 as usize + g.kw <= iv.w;
        if self.kernel_rows {
            let ic = iv.c;
            for ky in 0..g.kh {
                let iy = y0 + (ky * g.dh) as isize;
                // SAFETY: segment `ky` is `seg_b` bytes inside `dst`; sources are whole
                // dense kernel rows or single pixels inside the checked view.
                unsafe {
                    let d = dst.add(ky * seg_b);
                    if iy < 0 || iy as usize >= iv.h {
                        std::ptr::write_bytes(d, self.a_zp, seg_k);
                    } else {
                        let at = |ix: usize| ((b * iv.h + iy as usize) * iv.w + ix) * ic;
                        if row_in {
                            put_seg(self.input.add(at(x0 as usize)), d, seg_k, seg_b);
                            continue;
                        } else {
                            for kx in 0..g.kw {
                                let ix = x0 + kx as isize;
                                if ix >= 0 && (ix as usize) < iv.w {
                                    copy_bytes(self.input.add(at(ix as usize)), d.add(kx * ic), ic);
                                } else {
                                    std::ptr::write_bytes(d.add(kx * ic), self.a_zp, ic);
                                }
                            }
                        }
                    }
                    zero_bytes(d.add(seg_k), seg_b - seg_k);
                }
            }
            return;
        }
        // A kernel row wholly inside the image, over dense pixels and whole k-groups, is
        // one contiguous run in the input and in `dst`.
        let runs = g.dw == 1 && iv.stride == seg_k && seg_b == seg_k;
        for ky in 0..g.kh {
            let iy = y0 + (ky * g.dh) as isize;
            let y_in = iy >= 0 && (iy as usize) < iv.h;
            let at = |ix: usize| ((b * iv.h + iy as usize) * iv.w + ix) * iv.stride;
            // SAFETY: the taps written are `ky * kw..(ky + 1) * kw`, inside `dst`'s
            // `taps * seg_b` bytes; every source is a pixel of the checked view (`iy`,
            // `ix` inside the image) or the pad row, each with `seg_k` bytes.
            unsafe {
                let d = dst.add(ky * g.kw * seg_b);
                if y_in && runs && row_in {
                    copy_bytes(self.input.add(at(x0 as usize)), d, g.kw * seg_k);
                    continue;
                }
                for kx in 0..g.kw {
                    let ix = x0 + (kx * g.dw) as isize;
                    let src = if y_in && ix >= 0 && (ix as usize) < iv.w {
                        self.input.add(at(ix as usize))
                    } else {
                        self.pad
                    };
                    put_seg(src, d.add(kx * seg_b), seg_k, seg_b);
                }
            }
        }
    }
}

/// Scalar reference int8 convolution from the definition (any groups, so it also
/// defines depthwise): `out[p, o] = requant(bias[o] + sum (x - a_zp) * w)` over the
/// taps inside the image (padding is the zero point, i.e. contributes nothing), with
/// s8 OIHW weights `[oc][ic / groups][kh][kw]` and i32 wrapping accumulation; a
/// residual `res` (same pixels as the output, its own view) when `rq` fuses one.
#[allow(clippy::too_many_arguments)]
pub fn qconv2d_u8s8_ref(
    input: &[u8],
    in_view: Nhwc,
    a_zp: u8,
    w_oihw: &[i8],
    oc: usize,
    groups: usize,
    geom: ConvGeom,
    bias: &[i32],
    rq: &QRequant,
    out: &mut [u8],
    out_view: Nhwc,
    res: Option<(&[u8], Nhwc)>,
) {
    let (oh, ow) = geom.output_size(in_view.h, in_view.w).expect("window fits");
    assert_eq!(
        (out_view.n, out_view.h, out_view.w, out_view.c),
        (in_view.n, oh, ow, oc)
    );
    assert!(groups > 0 && in_view.c.is_multiple_of(groups) && oc.is_multiple_of(groups));
    in_view.check(input.len(), "qconv ref input");
    out_view.check(out.len(), "qconv ref output");
    let (icg, ocg) = (in_view.c / groups, oc / groups);
    let taps = geom.kh * geom.kw;
    assert_eq!(w_oihw.len(), oc * icg * taps);
    for b in 0..in_view.n {
        for oy in 0..oh {
            for ox in 0..ow {
                let p = (b * oh + oy) * ow + ox;
                for o in 0..oc {
                    let gi = o / ocg;
                    let mut acc = bias[o];
                    for i in 0..icg {
                        for ky in 0..geom.kh {
                            let iy = (oy * geom.sh + ky * geom.dh) as isize - geom.ph as isize;
                            if iy < 0 || iy >= in_view.h as isize {
                                continue;
                            }
                            for kx in 0..geom.kw {
                                let ix = (ox * geom.sw + kx * geom.dw) as isize - geom.pw as isize;
                                if ix < 0 || ix >= in_view.w as isize {
                                    continue;
                                }
                                let pix = (b * in_view.h + iy as usize) * in_view.w + ix as usize;
                                let x =
                                    input[pix * in_view.stride + gi * icg + i] as i32 - a_zp as i32;
                                let wv = w_oihw[((o * icg + i) * geom.kh + ky) * geom.kw + kx];
                                acc = acc.wrapping_add(x * wv as i32);
                            }
                        }
                    }
                    let r = res.map_or(0, |(r, rv)| r[p * rv.stride + o]);
                    out[p * out_view.stride + o] = rq.apply_res(acc, o, r);
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::qgemm_u8s8::{test_bytes, test_weights};

    #[test]
    fn qconv_igemm_matches_reference_on_every_path() {
        // (h, w, ic, oc, k, stride, pad, dil)
        let shapes = [
            (5, 7, 3, 8, 3, 2, 1, 1),
            (9, 9, 3, 24, 3, 2, 1, 1),
            (8, 6, 4, 9, 7, 2, 3, 1),
            (6, 6, 16, 16, 3, 1, 1, 1),
            (7, 5, 13, 17, 3, 1, 1, 2),
            (4, 4, 6, 10, 1, 2, 0, 1),
            (10, 3, 5, 65, 5, 1, 2, 1),
            (1, 1, 5, 3, 3, 1, 1, 1),
            (3, 3, 2, 5, 3, 1, 0, 1),
            (11, 9, 33, 100, 3, 1, 1, 1),
            (8, 8, 64, 64, 3, 1, 1, 1),
            (6, 7, 1, 31, 3, 2, 0, 1),
            // A ResNet-like 7x7 stem over 3 channels (kernel-row packing on AMX), more
            // than one 32-row block; a vertical-only dilation (`dil` 3: dh 2, dw 1).
            (20, 18, 3, 64, 7, 2, 3, 1),
            (13, 11, 3, 20, 5, 1, 2, 1),
            (9, 8, 3, 10, 3, 1, 2, 3),
        ];
        let zps = [0u8, 128, 255, 17];
        let mut case = 0u32;
        for &(h, wd, ic, oc, k, s, p, dil) in &shapes {
            for &(n, dense) in &[(1usize, false), (2, false), (2, true)] {
                case += 1;
                let mut geom = ConvGeom::square(k, s, p);
                (geom.dh, geom.dw) = if dil == 3 { (2, 1) } else { (dil, dil) };
                let (oh, ow) = geom.output_size(h, wd).unwrap();
                let iv = Nhwc {
                    n,
                    h,
                    w: wd,
                    c: ic,
                    stride: if dense { ic } else { ic + (case as usize % 3) },
                };
                let ov = Nhwc {
                    n,
                    h: oh,
                    w: ow,
                    c: oc,
                    stride: oc + (case as usize % 2) * 3,
                };
                let a_zp = zps[case as usize % 4];
                let x = test_bytes(iv.min_len(), case);
                let wt = test_weights(oc * ic * k * k, case + 7);
                let bias: Vec<i32> = (0..oc).map(|o| (o as i32 - 5) * 977).collect();
                let mult: Vec<f32> = (0..oc)
                    .map(|o| 0.4 / (ic * k * k) as f32 / 60.0 * (1.0 + o as f32 * 0.03))
                    .collect();
                let ozp = zps[(case as usize + 1) % 4];
                let (lo, hi) = if case.is_multiple_of(3) {
                    (ozp, 255)
                } else {
                    (0, 255)
                };
                let mut rq = QRequant::new(&mult, ozp, lo, hi)
                    .with_act(crate::requant::test_act(case as u64), 0.05);
                // A fused residual on every other case, with its own pixel stride.
                let rv = Nhwc {
                    stride: oc + (case as usize % 3),
                    ..ov
                };
                let rdata = test_bytes(rv.min_len(), case + 99);
                if case.is_multiple_of(2) {
                    rq = rq.with_residual(100 + (case % 3) as u8 * 20, 0.25);
                }
                let res = rq.residual().map(|_| (&rdata[..], rv));
                let mut want = vec![0x5Au8; ov.min_len()];
                qconv2d_u8s8_ref(
                    &x, iv, a_zp, &wt, oc, 1, geom, &bias, &rq, &mut want, ov, res,
                );
                // The output must not be constant (the multipliers keep it in range).
                assert!(want.iter().any(|&v| v != want[0]) || ov.pixels() * oc < 4);
                for path in QPath::supported() {
                    let cw = QConvWeights::from_oihw(&wt, oc, ic, geom, &bias, a_zp, path);
                    let mut got = vec![0x5Au8; ov.min_len()];
                    let total = ov.pixels();
                    let mid = total / 2 + 1;
                    let mid = mid.min(total);
                    let (lo_half, hi_half) = got.split_at_mut((mid * ov.stride).min(ov.min_len()));
                    let p = &mut scratch_for(&cw);
                    let bs = &mut bytes_for(path, &cw, total);
                    let r0 = res.map(|(r, v)| (r, v.stride));
                    let r1 = res.map(|(r, v)| (&r[(mid * v.stride).min(r.len())..], v.stride));
                    let (x, cw, rq) = (&x, &cw, &rq);
                    qconv2d_igemm_u8s8(path, x, iv, cw, rq, lo_half, ov, 0..mid, r0, p, bs);
                    qconv2d_igemm_u8s8(path, x, iv, cw, rq, hi_half, ov, mid..total, r1, p, bs);
                    assert_eq!(
                        got,
                        want,
                        "case {case} {:?} path {path}",
                        (h, wd, ic, oc, k, s, p, dil, n, dense)
                    );
                }
            }
        }
    }

    /// Padding with the zero point must be exact even with the extreme zero points and
    /// saturating weights (the pad row contributes a_zp * w before the correction).
    #[test]
    fn qconv_padding_with_extreme_zero_points() {
        for &a_zp in &[0u8, 255, 128] {
            for &(xv, wv) in &[(0u8, 127i8), (255, -127), (255, 127), (0, -127)] {
                let (h, wd, ic, oc) = (5, 4, 7, 19);
                let geom = ConvGeom::square(3, 1, 2);
                let (oh, ow) = geom.output_size(h, wd).unwrap();
                let iv = Nhwc::dense(1, h, wd, ic);
                let ov = Nhwc::dense(1, oh, ow, oc);
                let x = vec![xv; iv.min_len()];
                let wt = vec![wv; oc * ic * 9];
                let bias = vec![0i32; oc];
                let rq = QRequant::new(&vec![1.0 / 2000.0; oc], 128, 0, 255);
                let mut want = vec![0u8; ov.min_len()];
                qconv2d_u8s8_ref(
                    &x, iv, a_zp, &wt, oc, 1, geom, &bias, &rq, &mut want, ov, None,
                );
                for path in QPath::supported() {
                    let cw = QConvWeights::from_oihw(&wt, oc, ic, geom, &bias, a_zp, path);
                    let mut got = vec![0u8; ov.min_len()];
                    let p = &mut scratch_for(&cw);
                    let bs = &mut bytes_for(path, &cw, ov.pixels());
                    let px = 0..ov.pixels();
                    qconv2d_igemm_u8s8(path, &x, iv, &cw, &rq, &mut got, ov, px, None, p, bs);
                    assert_eq!(got, want, "a_zp {a_zp} x {xv} w {wv} path {path}");
                }
            }
        }
    }

    /// Scratch of the size the kernel asks for (null slots: it must not read them).
    pub(crate) fn scratch_for(w: &QConvWeights) -> Vec<*const u8> {
        vec![std::ptr::null(); qconv2d_igemm_scratch_len(w)]
    }

    /// Byte scratch of the size the kernel asks for, filled with junk it must not rely on.
    pub(crate) fn bytes_for(path: QPath, w: &QConvWeights, pixels: usize) -> Vec<u8> {
        vec![0xA5; qconv2d_igemm_byte_scratch_len(path, w, pixels)]
    }

    /// Scratch too short for the weights is refused, not overrun.
    #[test]
    #[should_panic(expected = "qconv scratch too short")]
    fn short_scratch_is_refused() {
        let geom = ConvGeom::square(3, 1, 1);
        let (iv, ov) = (Nhwc::dense(1, 4, 4, 2), Nhwc::dense(1, 4, 4, 3));
        let (wt, bias) = (vec![1i8; 54], vec![0i32; 3]);
        let cw = QConvWeights::from_oihw(&wt, 3, 2, geom, &bias, 0, QPath::Scalar);
        let rq = QRequant::new(&[0.01; 3], 0, 0, 255);
        let mut p = scratch_for(&cw);
        p.pop();
        let (x, mut out) = (vec![1u8; iv.min_len()], vec![0u8; ov.min_len()]);
        qconv2d_igemm_u8s8(
            QPath::Scalar,
            &x,
            iv,
            &cw,
            &rq,
            &mut out,
            ov,
            0..16,
            None,
            &mut p,
            &mut [],
        );
    }
}
