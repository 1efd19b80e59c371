//! Element-wise and data-movement kernels over NHWC views: residual add, channel copy
//! (concat), channel shuffle, squeeze-excitation scaling, layout conversion and L2
//! normalisation. Each is a single pass; inner loops run over contiguous channels.

use crate::{Activation, Nhwc};

/// `out = act(a + b)`, all three with the same shape and their own pixel strides.
pub fn add_f32(
    a: &[f32],
    av: Nhwc,
    b: &[f32],
    bv: Nhwc,
    act: Activation,
    out: &mut [f32],
    ov: Nhwc,
) {
    let c = av.c;
    assert!(bv.c == c && ov.c == c && av.pixels() == bv.pixels() && av.pixels() == ov.pixels());
    av.check(a.len(), "add a");
    bv.check(b.len(), "add b");
    ov.check(out.len(), "add out");
    for p in 0..av.pixels() {
        let (xa, xb) = (
            &a[p * av.stride..p * av.stride + c],
            &b[p * bv.stride..p * bv.stride + c],
        );
        let o = &mut out[p * ov.stride..p * ov.stride + c];
        for ((o, &x), &y) in o.iter_mut().zip(xa).zip(xb) {
            *o = act.apply(x + y);
        }
    }
}

/// Copies all channels of `src` into channels `ch0..ch0 + src.c` of `dst` (concat).
pub fn copy_channels_f32(src: &[f32], sv: Nhwc, dst: &mut [f32], dv: Nhwc, ch0: usize) {
    assert!(sv.pixels() == dv.pixels() && ch0 + sv.c <= dv.c);
    sv.check(src.len(), "copy src");
    dv.check(dst.len(), "copy dst");
    for p in 0..sv.pixels() {
        dst[p * dv.stride + ch0..p * dv.stride + ch0 + sv.c]
            .copy_from_slice(&src[p * sv.stride..p * sv.stride + sv.c]);
    }
}

/// Channel shuffle (ShuffleNet): with `c = groups * k`, output channel `j * groups + g`
/// is input channel `g * k + j` (PyTorch's view/transpose/flatten).
pub fn channel_shuffle_f32(src: &[f32], sv: Nhwc, groups: usize, dst: &mut [f32], dv: Nhwc) {
    let c = sv.c;
    assert!(groups > 0 && c % groups == 0 && dv.c == c && sv.pixels() == dv.pixels());
    sv.check(src.len(), "shuffle src");
    dv.check(dst.len(), "shuffle dst");
    let k = c / groups;
    for p in 0..sv.pixels() {
        let s = &src[p * sv.stride..p * sv.stride + c];
        let d = &mut dst[p * dv.stride..p * dv.stride + c];
        for g in 0..groups {
            for j in 0..k {
                d[j * groups + g] = s[g * k + j];
            }
        }
    }
}

/// Squeeze-excitation scaling: `out[b, p, ch] = x[b, p, ch] * scale[b * lds + ch]`.
pub fn scale_channels_f32(
    x: &[f32],
    xv: Nhwc,
    scale: &[f32],
    lds: usize,
    out: &mut [f32],
    ov: Nhwc,
) {
    let c = xv.c;
    assert!(ov.c == c && xv.pixels() == ov.pixels() && lds >= c);
    xv.check(x.len(), "scale x");
    ov.check(out.len(), "scale out");
    let hw = xv.h * xv.w;
    for b in 0..xv.n {
        let s = &scale[b * lds..b * lds + c];
        for p in b * hw..(b + 1) * hw {
            let xs = &x[p * xv.stride..p * xv.stride + c];
            let o = &mut out[p * ov.stride..p * ov.stride + c];
            for ((o, &xv), &sv) in o.iter_mut().zip(xs).zip(s) {
                *o = xv * sv;
            }
        }
    }
}

/// Converts an NCHW tensor to NHWC (`out` dense `[n, h, w, c]`).
pub fn nchw_to_nhwc_f32(src: &[f32], n: usize, c: usize, h: usize, w: usize, out: &mut [f32]) {
    let hw = h * w;
    assert!(src.len() >= n * c * hw && out.len() >= n * c * hw);
    for b in 0..n {
        for ch in 0..c {
            let plane = &src[(b * c + ch) * hw..(b * c + ch + 1) * hw];
            for (p, &v) in plane.iter().enumerate() {
                out[(b * hw + p) * c + ch] = v;
            }
        }
    }
}

/// Converts a dense NHWC view to NCHW.
pub fn nhwc_to_nchw_f32(src: &[f32], v: Nhwc, out: &mut [f32]) {
    v.check(src.len(), "nhwc_to_nchw src");
    let hw = v.h * v.w;
    assert!(out.len() >= v.n * v.c * hw);
    for b in 0..v.n {
        for p in 0..hw {
            for ch in 0..v.c {
                out[(b * v.c + ch) * hw + p] = src[(b * hw + p) * v.stride + ch];
            }
        }
    }
}

/// L2-normalises each of the `rows` rows of length `d` (row stride `ld`) in place, like
/// `torch.nn.functional.normalize(eps=1e-12)`.
pub fn l2_normalize_rows_f32(x: &mut [f32], rows: usize, d: usize, ld: usize) {
    assert!(ld >= d && x.len() >= rows.saturating_sub(1) * ld + d || rows == 0);
    for r in 0..rows {
        let row = &mut x[r * ld..r * ld + d];
        let norm = row.iter().map(|v| v * v).sum::<f32>().sqrt().max(1e-12);
        row.iter_mut().for_each(|v| *v /= norm);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::conv_ref::test_values;

    #[test]
    fn shuffle_matches_torch_definition() {
        // c = 6, groups 2: [a0 a1 a2 b0 b1 b2] -> [a0 b0 a1 b1 a2 b2]
        let src = [0.0, 1.0, 2.0, 10.0, 11.0, 12.0];
        let mut dst = [0.0; 6];
        channel_shuffle_f32(
            &src,
            Nhwc::dense(1, 1, 1, 6),
            2,
            &mut dst,
            Nhwc::dense(1, 1, 1, 6),
        );
        assert_eq!(dst, [0.0, 10.0, 1.0, 11.0, 2.0, 12.0]);
    }

    #[test]
    fn layout_round_trip() {
        let (n, c, h, w) = (2, 3, 4, 5);
        let x = test_values(n * c * h * w, 1, 1.0);
        let mut nhwc = vec![0.0; x.len()];
        nchw_to_nhwc_f32(&x, n, c, h, w, &mut nhwc);
        assert_eq!(nhwc[c], x[1]); // pixel 1, channel 0
        let mut back = vec![0.0; x.len()];
        nhwc_to_nchw_f32(&nhwc, Nhwc::dense(n, h, w, c), &mut back);
        assert_eq!(back, x);
    }

    #[test]
    fn add_scale_norm() {
        let v = Nhwc::dense(2, 1, 2, 3);
        let a = test_values(12, 1, 1.0);
        let b = test_values(12, 2, 1.0);
        let mut o = vec![0.0; 12];
        add_f32(&a, v, &b, v, Activation::Relu, &mut o, v);
        for i in 0..12 {
            assert_eq!(o[i], (a[i] + b[i]).max(0.0));
        }
        let s = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0];
        scale_channels_f32(&a, v, &s, 3, &mut o, v);
        assert_eq!(o[7], a[7] * s[3 + 1]);
        let mut r = vec![3.0, 4.0, 9.0, 0.0, 0.0, 9.0];
        l2_normalize_rows_f32(&mut r, 2, 2, 3);
        assert_eq!(&r[..2], &[0.6, 0.8]);
        assert_eq!(&r[3..5], &[0.0, 0.0]);
    }
}
