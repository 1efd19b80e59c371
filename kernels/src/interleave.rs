//! Channel interleave of two NHWC views: `out[2j] = a[j]`, `out[2j + 1] = b[j]`.
//!
//! This is ShuffleNet's `channel_shuffle(cat(a, b), groups = 2)` in one pass: the concat
//! buffer is never written. Pure data movement, generic over the element type, so the
//! f32, f16 and uint8 plans share it.

use crate::Nhwc;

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
