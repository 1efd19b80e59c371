//! f16 element-wise and data-movement kernels over NHWC views: residual add (+ act),
//! channel copy (concat), channel shuffle and squeeze-excitation scaling.
//!
//! Pure data movement (copy, shuffle) moves halves without converting. Arithmetic
//! kernels compute in f32 and narrow once, so each output is rounded exactly once,
//! bit-identically on every path: the residual add widens a block of up to [`BLK`]
//! channels with the path's vector conversion into a stack block; the SE scale runs
//! in registers on the SIMD paths (16 channels per zmm, 8 per ymm: widening load,
//! `vmulps`, narrowing store, masked only in the channel tail), the block code on the
//! portable one.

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
    path.assert_supported();
    #[cfg(target_arch = "x86_64")]
    if path != HalfPath::Scalar {
        for b in 0..xv.n {
            for p in b * hw..(b + 1) * hw {
                let (xp, op) = (&x[p * xv.stride..][..c], &mut out[p * ov.stride..][..c]);
                let sp = &scale[b * lds..][..c];
                // SAFETY: the three slices hold `c` halves each (sliced above); the
                // path's features were asserted supported.
                unsafe {
                    if path == HalfPath::F16c {
                        x86::scale_row_f16c(xp.as_ptr(), sp.as_ptr(), op.as_mut_ptr(), c)
                    } else {
                        x86::scale_row_avx512(xp.as_ptr(), sp.as_ptr(), op.as_mut_ptr(), c)
                    }
                }
            }
        }
        return;
    }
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

#[cfg(target_arch = "x86_64")]
mod x86 {
    use crate::convert_f16::x86::{ld_h16, ld_h8, st_h16, st_h8, ROUND};
    use half::f16;
    use std::arch::x86_64::*;

    /// `o[i] = f16(x[i] * s[i])` for `i < c`, 16 lanes per step.
    ///
    /// # Safety
    /// `x`, `s` readable and `o` writable for `c` halves; AVX-512F/BW/VL available.
    #[target_feature(enable = "avx512f,avx512bw,avx512vl")]
    pub unsafe fn scale_row_avx512(x: *const f16, s: *const f16, o: *mut f16, c: usize) {
        let mut i = 0;
        // SAFETY: lanes `i..i + 16` (then the `c - i` tail lanes) are inside all three
        // ranges (caller).
        unsafe {
            while i + 16 <= c {
                let xv = _mm512_cvtph_ps(_mm256_loadu_si256(x.add(i) as *const __m256i));
                let sv = _mm512_cvtph_ps(_mm256_loadu_si256(s.add(i) as *const __m256i));
                let h = _mm512_cvtps_ph::<ROUND>(_mm512_mul_ps(xv, sv));
                _mm256_storeu_si256(o.add(i) as *mut __m256i, h);
                i += 16;
            }
            if i < c {
                let l = c - i;
                st_h16(
                    o.add(i),
                    _mm512_mul_ps(ld_h16(x.add(i), l), ld_h16(s.add(i), l)),
                    l,
                );
            }
        }
    }

    /// `o[i] = f16(x[i] * s[i])` for `i < c`, 8 lanes per step.
    ///
    /// # Safety
    /// `x`, `s` readable and `o` writable for `c` halves; AVX2/FMA/F16C available.
    #[target_feature(enable = "avx2,fma,f16c")]
    pub unsafe fn scale_row_f16c(x: *const f16, s: *const f16, o: *mut f16, c: usize) {
        let mut i = 0;
        // SAFETY: as for `scale_row_avx512`.
        unsafe {
            while i + 8 <= c {
                let v = _mm256_mul_ps(ld_h8(x.add(i), 8), ld_h8(s.add(i), 8));
                st_h8(o.add(i), v, 8);
                i += 8;
            }
            if i < c {
                let l = c - i;
                st_h8(
                    o.add(i),
                    _mm256_mul_ps(ld_h8(x.add(i), l), ld_h8(s.add(i), l)),
                    l,
                );
            }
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
