//! Depthwise convolution (groups == channels), any kernel size, stride and padding.
//!
//! Layout: NHWC views; weights packed at plan time as `[kh * kw][c]` (tap-major,
//! channels contiguous) so the inner loop is a channel-vector multiply-add. Padding is
//! decided per tap, outside the channel loop, so the inner loop has no branch.
//! Accumulators live in a caller-free stack block of `CB` channels.

use crate::{ConvGeom, Epilogue, Isa, Nhwc};
use std::ops::Range;

/// Channels per accumulator block.
const CB: usize = 64;

/// Depthwise weights packed as `[tap][channel]`.
#[derive(Clone, Debug)]
pub struct DwWeights {
    /// Window geometry.
    pub geom: ConvGeom,
    /// Channels.
    pub c: usize,
    /// `kh * kw * c` values.
    pub data: Vec<f32>,
}

impl DwWeights {
    /// Packs PyTorch weights `[c][1][kh][kw]`.
    pub fn from_oihw(w: &[f32], c: usize, geom: ConvGeom) -> DwWeights {
        let taps = geom.kh * geom.kw;
        assert_eq!(w.len(), c * taps);
        let mut data = vec![0.0; taps * c];
        for ch in 0..c {
            for t in 0..taps {
                data[t * c + ch] = w[ch * taps + t];
            }
        }
        DwWeights { geom, c, data }
    }
}

/// Computes output pixels `pixels` of `out = epilogue(depthwise_conv(input, w))`; `out`
/// (and the residual) start at the first pixel of the range.
pub fn dwconv_f32(
    isa: Isa,
    input: &[f32],
    in_view: Nhwc,
    w: &DwWeights,
    ep: &Epilogue,
    out: &mut [f32],
    out_view: Nhwc,
    pixels: Range<usize>,
) {
    let _ = isa;
    let g = w.geom;
    let (oh, ow) = g.output_size(in_view.h, in_view.w).expect("window fits");
    assert_eq!(
        (out_view.n, out_view.h, out_view.w, out_view.c),
        (in_view.n, oh, ow, w.c)
    );
    assert_eq!(in_view.c, w.c);
    in_view.check(input.len(), "dwconv input");
    assert!(pixels.end <= out_view.pixels());
    if pixels.is_empty() {
        return;
    }
    assert!(out.len() >= (pixels.len() - 1) * out_view.stride + w.c);
    let c = w.c;
    let mut acc = [0.0f32; CB];
    for (i, q) in pixels.enumerate() {
        let (b, rem) = (q / (oh * ow), q % (oh * ow));
        let (oy, ox) = (rem / ow, rem % ow);
        let mut c0 = 0;
        while c0 < c {
            let cb = (c - c0).min(CB);
            let acc = &mut acc[..cb];
            acc.fill(0.0);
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
                    let at = ((b * in_view.h + iy as usize) * in_view.w + ix as usize)
                        * in_view.stride
                        + c0;
                    let t = ky * g.kw + kx;
                    let xs = &input[at..at + cb];
                    let ws = &w.data[t * c + c0..t * c + c0 + cb];
                    for ((a, &x), &wv) in acc.iter_mut().zip(xs).zip(ws) {
                        *a += x * wv;
                    }
                }
            }
            ep.apply_row(acc, i, c0);
            out[i * out_view.stride + c0..i * out_view.stride + c0 + cb].copy_from_slice(acc);
            c0 += cb;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::conv_ref::{conv2d_ref, max_rel_err, test_values};
    use crate::Activation;

    #[test]
    fn dwconv_matches_reference() {
        let mut case = 0;
        for &(h, w) in &[(1usize, 1usize), (5, 7), (16, 16), (9, 4)] {
            for &c in &[1usize, 3, 8, 17, 64, 72, 130] {
                for &(k, s) in &[(3usize, 1usize), (3, 2), (5, 1), (5, 2)] {
                    case += 1;
                    let geom = ConvGeom::square(k, s, k / 2);
                    let Some((oh, ow)) = geom.output_size(h, w) else {
                        continue;
                    };
                    let iv = Nhwc {
                        n: 2,
                        h,
                        w,
                        c,
                        stride: c + case % 3,
                    };
                    let ov = Nhwc {
                        n: 2,
                        h: oh,
                        w: ow,
                        c,
                        stride: c + case % 2,
                    };
                    let x = test_values(iv.min_len(), case as u32, 1.0);
                    let wt = test_values(c * k * k, case as u32 + 5, 1.0);
                    let bias = test_values(c, case as u32 + 6, 1.0);
                    let ep = Epilogue::new(Some(&bias), Activation::Hardswish);
                    let mut want = vec![0.0; ov.min_len()];
                    conv2d_ref(&x, iv, &wt, c, c, geom, &ep, &mut want, ov);
                    for isa in Isa::supported() {
                        let dw = DwWeights::from_oihw(&wt, c, geom);
                        let mut got = vec![0.0; ov.min_len()];
                        dwconv_f32(isa, &x, iv, &dw, &ep, &mut got, ov, 0..ov.pixels());
                        let e = max_rel_err(&got, &want);
                        assert!(e < 1e-5, "h{h} w{w} c{c} k{k} s{s} {isa}: {e}");
                    }
                }
            }
        }
    }
}
