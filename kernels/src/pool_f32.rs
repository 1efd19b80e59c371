//! Max pooling and global average pooling over NHWC views.
//!
//! Max pool follows PyTorch (`nn.MaxPool2d`, `ceil_mode=False`): padded positions never
//! win (they count as -inf). Global average pool sums each channel over all pixels of an
//! image, in pixel order, and divides once.

use crate::{ConvGeom, Nhwc};

/// `out = maxpool(input)`; `out` is `[n, oh, ow, c]`.
pub fn maxpool_f32(input: &[f32], in_view: Nhwc, geom: ConvGeom, out: &mut [f32], out_view: Nhwc) {
    let (oh, ow) = geom.output_size(in_view.h, in_view.w).expect("window fits");
    assert_eq!(
        (out_view.n, out_view.h, out_view.w, out_view.c),
        (in_view.n, oh, ow, in_view.c)
    );
    in_view.check(input.len(), "maxpool input");
    out_view.check(out.len(), "maxpool output");
    let c = in_view.c;
    for b in 0..in_view.n {
        for oy in 0..oh {
            for ox in 0..ow {
                let o = ((b * oh + oy) * ow + ox) * out_view.stride;
                let dst = &mut out[o..o + c];
                dst.fill(f32::NEG_INFINITY);
                for ky in 0..geom.kh {
                    let iy = (oy * geom.sh + ky * geom.dh) as isize - geom.ph as isize;
                    if iy < 0 || iy as usize >= in_view.h {
                        continue;
                    }
                    for kx in 0..geom.kw {
                        let ix = (ox * geom.sw + kx * geom.dw) as isize - geom.pw as isize;
                        if ix < 0 || ix as usize >= in_view.w {
                            continue;
                        }
                        let at = ((b * in_view.h + iy as usize) * in_view.w + ix as usize)
                            * in_view.stride;
                        for (d, &x) in dst.iter_mut().zip(&input[at..at + c]) {
                            // NaN propagates, as in PyTorch.
                            if x > *d || x.is_nan() {
                                *d = x;
                            }
                        }
                    }
                }
            }
        }
    }
}

/// `out[b][ch] = mean over pixels of input[b, :, :, ch]`; `out` is `n x c`, row stride `ldo`.
pub fn global_avgpool_f32(input: &[f32], in_view: Nhwc, out: &mut [f32], ldo: usize) {
    in_view.check(input.len(), "global_avgpool input");
    let c = in_view.c;
    let hw = in_view.h * in_view.w;
    assert!(ldo >= c && out.len() >= in_view.n.saturating_sub(1) * ldo + c);
    let inv = 1.0 / hw as f32;
    for b in 0..in_view.n {
        let dst = &mut out[b * ldo..b * ldo + c];
        dst.fill(0.0);
        for p in 0..hw {
            let at = (b * hw + p) * in_view.stride;
            for (d, &x) in dst.iter_mut().zip(&input[at..at + c]) {
                *d += x;
            }
        }
        dst.iter_mut().for_each(|d| *d *= inv);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::conv_ref::test_values;

    #[test]
    fn maxpool_3x3_s2_matches_naive() {
        for &(h, w, c) in &[(8usize, 8usize, 3usize), (7, 5, 17), (1, 1, 2), (16, 9, 24)] {
            let g = ConvGeom::square(3, 2, 1);
            let (oh, ow) = g.output_size(h, w).unwrap();
            let iv = Nhwc {
                n: 2,
                h,
                w,
                c,
                stride: c + 1,
            };
            let x = test_values(iv.min_len(), (h * w * c) as u32, 1.0);
            let ov = Nhwc::dense(2, oh, ow, c);
            let mut got = vec![0.0; ov.min_len()];
            maxpool_f32(&x, iv, g, &mut got, ov);
            for b in 0..2 {
                for oy in 0..oh {
                    for ox in 0..ow {
                        for ch in 0..c {
                            let mut m = f32::NEG_INFINITY;
                            for y in (oy * 2).saturating_sub(1)..(oy * 2 + 2).min(h) {
                                for xx in (ox * 2).saturating_sub(1)..(ox * 2 + 2).min(w) {
                                    m = m.max(x[((b * h + y) * w + xx) * (c + 1) + ch]);
                                }
                            }
                            assert_eq!(got[((b * oh + oy) * ow + ox) * c + ch], m);
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn avgpool_is_mean() {
        let iv = Nhwc {
            n: 2,
            h: 3,
            w: 2,
            c: 5,
            stride: 7,
        };
        let x = test_values(iv.min_len(), 3, 1.0);
        let mut out = vec![0.0; 2 * 6];
        global_avgpool_f32(&x, iv, &mut out, 6);
        for b in 0..2 {
            for ch in 0..5 {
                let s: f32 = (0..6).map(|p| x[(b * 6 + p) * 7 + ch]).sum();
                assert!((out[b * 6 + ch] - s / 6.0).abs() < 1e-6);
            }
        }
    }
}
