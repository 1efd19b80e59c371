//! f16 element-wise and data-movement kernels over NHWC views: residual add (+ act),
//! channel copy (concat), channel shuffle and squeeze-excitation scaling.
//!
//! Pure data movement (copy, shuffle) moves halves without converting. Arithmetic
//! kernels widen a block of up to [`BLK`] channels with the path's vector conversion,
//! compute in f32 on the stack block and narrow once, so each output is rounded
//! exactly once, bit-identically on every path.

// Kernel signatures mirror the f32 kernels: raw slices, views, strides, a range.
#![allow(clippy::too_many_arguments)]
// The AVX-512 (Rust 1.89) and AVX512-FP16 (1.94) intrinsics are newer than the
// workspace's declared `rust-version` (1.80); this crate needs the toolchain it is
// built with (1.95), and the MSRV bump belongs to the workspace manifest.
#![allow(clippy::incompatible_msrv)]

use crate::convert_f16::{f16_to_f32, f32_to_f16};
use crate::isa_f16::HalfPath;
use crate::{Activation, Nhwc};
use half::f16;

/// Channels widened per block.
pub const BLK: usize = 64;

/// `out = f16(act(a + b))`, all three with the same shape and their own pixel strides.
pub fn add_f16(
    path: HalfPath,
    a: &[f16],
    av: Nhwc,
    b: &[f16],
    bv: Nhwc,
    act: Activation,
    out: &mut [f16],
    ov: Nhwc,
) {
    let c = av.c;
    assert!(bv.c == c && ov.c == c && av.pixels() == bv.pixels() && av.pixels() == ov.pixels());
    av.check(a.len(), "add_f16 a");
    bv.check(b.len(), "add_f16 b");
    ov.check(out.len(), "add_f16 out");
    let (mut xa, mut xb) = ([0f32; BLK], [0f32; BLK]);
    for p in 0..av.pixels() {
        let mut c0 = 0;
        while c0 < c {
            let l = (c - c0).min(BLK);
            let (xa, xb) = (&mut xa[..l], &mut xb[..l]);
            f16_to_f32(path, &a[p * av.stride + c0..][..l], xa);
            f16_to_f32(path, &b[p * bv.stride + c0..][..l], xb);
            for (x, &y) in xa.iter_mut().zip(xb.iter()) {
                *x += y;
            }
            act.apply_slice(xa);
            f32_to_f16(path, xa, &mut out[p * ov.stride + c0..][..l]);
            c0 += l;
        }
    }
}

/// Copies all channels of `src` into channels `ch0..ch0 + src.c` of `dst` (concat).
pub fn copy_channels_f16(src: &[f16], sv: Nhwc, dst: &mut [f16], dv: Nhwc, ch0: usize) {
    crate::channels::copy_channels(src, sv, dst, dv, ch0)
}

/// Channel shuffle (ShuffleNet): see [`crate::channels::channel_shuffle`].
pub fn channel_shuffle_f16(src: &[f16], sv: Nhwc, groups: usize, dst: &mut [f16], dv: Nhwc) {
    crate::channels::channel_shuffle(src, sv, groups, dst, dv)
}

/// Squeeze-excitation scaling: `out[b, p, ch] = f16(x[b, p, ch] * scale[b * lds + ch])`
/// (the scale is the f16 output of the SE branch's hardsigmoid).
pub fn scale_channels_f16(
    path: HalfPath,
    x: &[f16],
    xv: Nhwc,
    scale: &[f16],
    lds: usize,
    out: &mut [f16],
    ov: Nhwc,
) {
    let c = xv.c;
    assert!(ov.c == c && xv.pixels() == ov.pixels() && lds >= c);
    xv.check(x.len(), "scale_f16 x");
    ov.check(out.len(), "scale_f16 out");
    assert!(xv.n == 0 || scale.len() >= (xv.n - 1) * lds + c);
    let hw = xv.h * xv.w;
    let (mut xs, mut ss) = ([0f32; BLK], [0f32; BLK]);
    for b in 0..xv.n {
        let mut c0 = 0;
        while c0 < c {
            let l = (c - c0).min(BLK);
            let ss = &mut ss[..l];
            f16_to_f32(path, &scale[b * lds + c0..][..l], ss);
            for p in b * hw..(b + 1) * hw {
                let xs = &mut xs[..l];
                f16_to_f32(path, &x[p * xv.stride + c0..][..l], xs);
                for (v, &s) in xs.iter_mut().zip(ss.iter()) {
                    *v *= s;
                }
                f32_to_f16(path, xs, &mut out[p * ov.stride + c0..][..l]);
            }
            c0 += l;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::conv_ref::test_values;
    use crate::epilogue_f16::testing::to_f16;

    #[test]
    fn f16_shuffle_and_copy() {
        let src = to_f16(&[0.0, 1.0, 2.0, 10.0, 11.0, 12.0, 0.0]);
        let mut dst = vec![f16::ZERO; 6];
        let v = Nhwc::dense(1, 1, 1, 6);
        channel_shuffle_f16(&src, v, 2, &mut dst, v);
        assert_eq!(dst, to_f16(&[0.0, 10.0, 1.0, 11.0, 2.0, 12.0]));
        let sv = Nhwc {
            n: 1,
            h: 2,
            w: 1,
            c: 2,
            stride: 5,
        };
        let mut cat = vec![f16::ZERO; 8];
        copy_channels_f16(&src, sv, &mut cat, Nhwc::dense(1, 2, 1, 4), 1);
        assert_eq!(cat, to_f16(&[0.0, 0.0, 1.0, 0.0, 0.0, 12.0, 0.0, 0.0]));
    }

    #[test]
    fn f16_add_and_scale_round_once_on_every_path() {
        for &c in &[1usize, 7, 16, 17, 58, 64, 65, 130] {
            let v = Nhwc {
                n: 2,
                h: 2,
                w: 3,
                c,
                stride: c + 3,
            };
            let a = to_f16(&test_values(v.min_len(), c as u32, 4.0));
            let b = to_f16(&test_values(v.min_len(), c as u32 + 1, 4.0));
            let s = to_f16(&test_values(2 * c, c as u32 + 2, 1.0));
            for act in [Activation::None, Activation::Relu, Activation::Hardswish] {
                for path in HalfPath::supported() {
                    let mut o = vec![f16::ZERO; v.min_len()];
                    add_f16(path, &a, v, &b, v, act, &mut o, v);
                    let mut so = vec![f16::ZERO; v.min_len()];
                    scale_channels_f16(path, &a, v, &s, c, &mut so, v);
                    for p in 0..v.pixels() {
                        for ch in 0..c {
                            let i = p * v.stride + ch;
                            let want = act.apply(a[i].to_f32() + b[i].to_f32());
                            assert_eq!(o[i], f16::from_f32(want), "{path} c{c}");
                            let sc = s[(p / 6) * c + ch].to_f32();
                            assert_eq!(so[i], f16::from_f32(a[i].to_f32() * sc), "{path}");
                        }
                    }
                }
            }
        }
    }
}
