//! f16 max pooling and global average pooling over NHWC views.
//!
//! Max pool follows PyTorch (`nn.MaxPool2d`, `ceil_mode=False`; padded positions count
//! as -inf, NaN propagates) and runs the f32 max-pool kernel on widened halves
//! (`crate::pool_f32`); the maximum of halves is exact, so every path agrees bit for
//! bit. Global average pool runs the f32 kernel on widened halves too: each channel
//! accumulates **in f32** over all pixels of an image (in pixel order), is scaled by
//! `1 / hw` once and rounded once: summing 4096 pixels in half would lose ~6 bits.

// Kernel signatures mirror the f32 kernels: raw slices, views, strides, a range.
#![allow(clippy::too_many_arguments)]
// The AVX-512 (Rust 1.89) and AVX512-FP16 (1.94) intrinsics are newer than the
// workspace's declared `rust-version` (1.80); this crate needs the toolchain it is
// built with (1.95), and the MSRV bump belongs to the workspace manifest.
#![allow(clippy::incompatible_msrv)]

use crate::isa_f16::HalfPath;
use crate::{ConvGeom, Nhwc};
use half::f16;

/// `out = maxpool(input)`; `out` is `[n, oh, ow, c]` with its own stride.
pub fn maxpool_f16(
    path: HalfPath,
    input: &[f16],
    in_view: Nhwc,
    geom: ConvGeom,
    out: &mut [f16],
    out_view: Nhwc,
) {
    maxpool_f16_rows(
        path,
        input,
        in_view,
        geom,
        out,
        out_view,
        0..out_view.n * out_view.h,
    )
}

/// [`maxpool_f16`] for output rows `rows` only (flattened over `n * oh`): `out` starts
/// at the first pixel of row `rows.start`, so threads can each pool a band of rows.
pub fn maxpool_f16_rows(
    path: HalfPath,
    input: &[f16],
    in_view: Nhwc,
    geom: ConvGeom,
    out: &mut [f16],
    out_view: Nhwc,
    rows: std::ops::Range<usize>,
) {
    path.assert_supported();
    if !crate::pool_f32::check_rows(
        in_view,
        geom,
        input.len(),
        out_view,
        out.len(),
        &rows,
        ["maxpool_f16 input", "maxpool_f16 output"],
    ) {
        return;
    }
    // SAFETY: the input view and the band of output rows were checked against the
    // slices above; the path (and so the ISA it maps to) was asserted supported.
    unsafe {
        crate::pool_f32::maxpool_entry(
            path.isa(),
            input.as_ptr(),
            in_view,
            geom,
            out.as_mut_ptr(),
            out_view,
            rows,
        )
    }
}

/// `out[b * ldo + ch] = f16(mean over pixels of input[b, :, :, ch])`, summed in f32.
pub fn global_avgpool_f16(
    path: HalfPath,
    input: &[f16],
    in_view: Nhwc,
    out: &mut [f16],
    ldo: usize,
) {
    in_view.check(input.len(), "global_avgpool_f16 input");
    let c = in_view.c;
    assert!(ldo >= c && out.len() >= in_view.n.saturating_sub(1) * ldo + c);
    path.assert_supported();
    if c == 0 || in_view.n == 0 {
        return;
    }
    // SAFETY: the view and the output rows were checked above; the path (and so the
    // ISA it maps to) was asserted supported.
    unsafe {
        crate::pool_f32::avgpool_entry(path.isa(), input.as_ptr(), in_view, out.as_mut_ptr(), ldo)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::conv_ref::test_values;
    use crate::epilogue_f16::testing::to_f16;
    use crate::pool_f32::{global_avgpool_f32, maxpool_f32};

    #[test]
    fn f16_maxpool_matches_f32_exactly() {
        for &(h, w, c) in &[(8usize, 8usize, 3usize), (7, 5, 17), (1, 1, 2), (16, 9, 72)] {
            let g = ConvGeom::square(3, 2, 1);
            let (oh, ow) = g.output_size(h, w).unwrap();
            let iv = Nhwc {
                n: 2,
                h,
                w,
                c,
                stride: c + 1,
            };
            let x = to_f16(&test_values(iv.min_len(), (h * w * c) as u32, 3.0));
            let x32: Vec<f32> = x.iter().map(|v| v.to_f32()).collect();
            let ov = Nhwc::dense(2, oh, ow, c);
            let mut want = vec![0.0; ov.min_len()];
            maxpool_f32(crate::Isa::Scalar, &x32, iv, g, &mut want, ov);
            for path in HalfPath::supported() {
                let mut got = vec![f16::ZERO; ov.min_len()];
                maxpool_f16(path, &x, iv, g, &mut got, ov);
                assert_eq!(got, to_f16(&want), "{path}");
                // Bands of rows (as threads pool them) give the same values.
                let rows = 2 * oh;
                let mut bands = vec![f16::ZERO; ov.min_len()];
                for r0 in (0..rows).step_by(3) {
                    let r = r0..(r0 + 3).min(rows);
                    let o = &mut bands[r0 * ow * ov.stride..r.end * ow * ov.stride];
                    maxpool_f16_rows(path, &x, iv, g, o, ov, r);
                }
                assert_eq!(bands, got, "{path} bands");
            }
        }
    }

    #[test]
    fn f16_avgpool_accumulates_in_f32() {
        // 64x64 pixels of 1 + small offsets: a half accumulator would stall at 2048
        // (ulp 2) long before the 4096-pixel sum; the f32 one gets the mean right.
        let iv = Nhwc {
            n: 2,
            h: 64,
            w: 64,
            c: 70,
            stride: 72,
        };
        let x = to_f16(
            &test_values(iv.min_len(), 5, 0.25)
                .iter()
                .map(|v| v + 1.0)
                .collect::<Vec<_>>(),
        );
        let x32: Vec<f32> = x.iter().map(|v| v.to_f32()).collect();
        let mut want = vec![0.0; 2 * 80];
        global_avgpool_f32(crate::Isa::Scalar, &x32, iv, &mut want, 80);
        for path in HalfPath::supported() {
            let mut got = vec![f16::ZERO; 2 * 80];
            global_avgpool_f16(path, &x, iv, &mut got, 80);
            // The f32 kernel of the same ISA on the widened halves, rounded once.
            let mut same_isa = vec![0.0; 2 * 80];
            global_avgpool_f32(path.isa(), &x32, iv, &mut same_isa, 80);
            for b in 0..2 {
                let at = b * 80..b * 80 + 70;
                assert_eq!(got[at.clone()], to_f16(&same_isa[at]), "{path}");
            }
            for b in 0..2 {
                for ch in 0..70 {
                    let (g, w) = (got[b * 80 + ch].to_f32(), want[b * 80 + ch]);
                    assert!((g - w).abs() <= w.abs() * 4.9e-4, "{path}: {g} vs {w}");
                }
            }
        }
    }
}
