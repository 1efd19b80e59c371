//! Channel data movement over NHWC views, generic over the element type so the f16 and
//! uint8 paths share one implementation (the f32 shuffle has its own SIMD version in
//! `eltwise_f32`):
//!
//! * [`copy_channels`]: a tensor into a channel slice of another (concat),
//! * [`channel_shuffle`]: ShuffleNet's view/transpose/flatten,
//! * [`interleave2`]: `channel_shuffle(cat(a, b), 2)` in one pass, so the concat buffer
//!   is never written: `out[2j] = a[j]`, `out[2j + 1] = b[j]`.

use crate::Nhwc;

/// Copies all channels of `src` into channels `ch0..ch0 + src.c` of `dst` (concat).
pub fn copy_channels<T: Copy>(src: &[T], sv: Nhwc, dst: &mut [T], dv: Nhwc, ch0: usize) {
    assert!(sv.pixels() == dv.pixels() && ch0 + sv.c <= dv.c);
    sv.check(src.len(), "copy src");
    dv.check(dst.len(), "copy dst");
    for p in 0..sv.pixels() {
        dst[p * dv.stride + ch0..p * dv.stride + ch0 + sv.c]
            .copy_from_slice(&src[p * sv.stride..p * sv.stride + sv.c]);
    }
}

/// Channel shuffle: with `c = groups * k`, output channel `j * groups + g` is input
/// channel `g * k + j` (PyTorch's view/transpose/flatten).
pub fn channel_shuffle<T: Copy>(src: &[T], sv: Nhwc, groups: usize, dst: &mut [T], dv: Nhwc) {
    let c = sv.c;
    assert!(groups > 0 && c.is_multiple_of(groups) && dv.c == c && sv.pixels() == dv.pixels());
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

/// Interleaves the channels of `a` and `b` (same shape) into `out` (twice the channels).
pub fn interleave2<T: Copy>(a: &[T], av: Nhwc, b: &[T], bv: Nhwc, out: &mut [T], ov: Nhwc) {
    let c = av.c;
    assert!(bv.c == c && ov.c == 2 * c && av.pixels() == bv.pixels() && av.pixels() == ov.pixels());
    av.check(a.len(), "interleave a");
    bv.check(b.len(), "interleave b");
    ov.check(out.len(), "interleave out");
    for p in 0..av.pixels() {
        let xa = &a[p * av.stride..p * av.stride + c];
        let xb = &b[p * bv.stride..p * bv.stride + c];
        let o = &mut out[p * ov.stride..p * ov.stride + 2 * c];
        for ((pair, &u), &v) in o.chunks_exact_mut(2).zip(xa).zip(xb) {
            pair[0] = u;
            pair[1] = v;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::eltwise_f32::{channel_shuffle_f32, copy_channels_f32};

    #[test]
    fn equals_concat_then_shuffle() {
        for &(c, n, h, w) in &[
            (1usize, 1usize, 1usize, 1usize),
            (3, 2, 3, 5),
            (58, 1, 4, 4),
            (17, 2, 2, 3),
        ] {
            let av = Nhwc {
                n,
                h,
                w,
                c,
                stride: 2 * c + 1,
            };
            let bv = Nhwc {
                n,
                h,
                w,
                c,
                stride: c,
            };
            let a: Vec<f32> = (0..av.min_len()).map(|i| i as f32).collect();
            let b: Vec<f32> = (0..bv.min_len()).map(|i| -(i as f32) - 0.5).collect();
            let cat_v = Nhwc::dense(n, h, w, 2 * c);
            let mut cat = vec![0.0; cat_v.min_len()];
            copy_channels_f32(&a, av, &mut cat, cat_v, 0);
            copy_channels_f32(&b, bv, &mut cat, cat_v, c);
            let mut want = vec![0.0; cat_v.min_len()];
            channel_shuffle_f32(crate::Isa::Scalar, &cat, cat_v, 2, &mut want, cat_v);
            let mut got = vec![0.0; cat_v.min_len()];
            interleave2(&a, av, &b, bv, &mut got, cat_v);
            assert_eq!(got, want);
        }
    }
}
