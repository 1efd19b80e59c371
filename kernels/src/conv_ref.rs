//! Scalar reference convolution: the definition every optimised conv is tested against.
//!
//! Layout: input and output NHWC ([`Nhwc`] views), weights in PyTorch's own OIHW order
//! (`[out_ch][in_ch / groups][kh][kw]`), so the reference shares no packing code with
//! the kernels it checks. Any kernel size, stride, padding, dilation and group count.
//! Slow on purpose: seven plain loops, accumulation in f64-free f32 order.

use crate::{ConvGeom, Epilogue, Nhwc};

/// `out = epilogue(conv(input, weights))`.
///
/// `out` must be `[n, oh, ow, oc]` with `oh, ow` from [`ConvGeom::output_size`];
/// `input.c` and `oc` must be multiples of `groups`.
pub fn conv2d_ref(
    input: &[f32],
    in_view: Nhwc,
    weights_oihw: &[f32],
    oc: usize,
    groups: usize,
    geom: ConvGeom,
    ep: &Epilogue,
    out: &mut [f32],
    out_view: Nhwc,
) {
    let (oh, ow) = geom
        .output_size(in_view.h, in_view.w)
        .expect("conv window fits");
    assert_eq!(
        (out_view.n, out_view.h, out_view.w, out_view.c),
        (in_view.n, oh, ow, oc)
    );
    assert!(groups > 0 && in_view.c.is_multiple_of(groups) && oc.is_multiple_of(groups));
    in_view.check(input.len(), "conv2d_ref input");
    out_view.check(out.len(), "conv2d_ref output");
    let icg = in_view.c / groups;
    let ocg = oc / groups;
    assert_eq!(weights_oihw.len(), oc * icg * geom.kh * geom.kw);
    let mut acc = vec![0.0f32; oc];
    for b in 0..in_view.n {
        for oy in 0..oh {
            for ox in 0..ow {
                for (o, a) in acc.iter_mut().enumerate() {
                    let g = o / ocg;
                    let mut s = 0.0f32;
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
                                let x = input[pix * in_view.stride + g * icg + i];
                                let w = weights_oihw[((o * icg + i) * geom.kh + ky) * geom.kw + kx];
                                s += x * w;
                            }
                        }
                    }
                    *a = s;
                }
                let p = (b * oh + oy) * ow + ox;
                ep.apply_row(&mut acc, p, 0);
                out[p * out_view.stride..p * out_view.stride + oc].copy_from_slice(&acc);
            }
        }
    }
}

/// Deterministic pseudo-random values for tests and benchmarks (xorshift32), uniform
/// in `[-scale, scale)`.
pub fn test_values(len: usize, seed: u32, scale: f32) -> Vec<f32> {
    let mut s = seed.wrapping_mul(2_654_435_761).max(1);
    (0..len)
        .map(|_| {
            s ^= s << 13;
            s ^= s >> 17;
            s ^= s << 5;
            ((s >> 8) as f32 / (1u32 << 24) as f32 * 2.0 - 1.0) * scale
        })
        .collect()
}

/// Largest `|a - b| / max(1, |b|)` over two slices: the error measure kernel tests use.
pub fn max_rel_err(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs() / y.abs().max(1.0))
        .fold(0.0, f32::max)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Activation;

    /// A hand-computed 1-channel 3x3 case, padding 1.
    #[test]
    fn hand_computed() {
        let input: Vec<f32> = (1..=9).map(|v| v as f32).collect(); // 3x3 image
        let w = vec![0.0, 0.0, 0.0, 0.0, 1.0, 1.0, 0.0, 0.0, 0.0]; // centre + right
        let mut out = vec![0.0; 9];
        conv2d_ref(
            &input,
            Nhwc::dense(1, 3, 3, 1),
            &w,
            1,
            1,
            ConvGeom::square(3, 1, 1),
            &Epilogue::new(Some(&[-10.0]), Activation::Relu),
            &mut out,
            Nhwc::dense(1, 3, 3, 1),
        );
        // x + right neighbour - 10, clamped at 0: row 3 = [7+8, 8+9, 9] - 10.
        assert_eq!(out, vec![0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 5.0, 7.0, 0.0]);
    }
}
