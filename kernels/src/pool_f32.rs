//! Max pooling and global average pooling over NHWC views.
//!
//! Max pool follows PyTorch (`nn.MaxPool2d`, `ceil_mode=False`): padded positions never
//! win (they count as -inf), and a NaN in the window propagates. Global average pool
//! sums each channel over all pixels of an image, in pixel order, and divides once.
//!
//! Both are vectorised over channels (16 lanes AVX-512, 8 AVX2, 4 portable) with masked
//! tails, and both give bit-identical results to their scalar references
//! ([`maxpool_f32_ref`], [`global_avgpool_f32_ref`]): max is exact, and the average
//! keeps one accumulator per channel summed in pixel order.
//!
//! Max pool tiling: per output row, the window rows inside the image are found once;
//! output pixels whose window columns are all inside the image run a branch-free
//! window (3x3 unrolled, its three row maxima independent, then combined) and only the
//! border pixels check each tap. Ties keep the first tap in (row, column) order (so
//! +0 / -0 come out as in the reference) and the last NaN wins; that selection
//! composes over consecutive groups of taps, so the row-wise split gives the same bits.

use crate::simd::{lde, ste, Vf};
use crate::ukernel_f32::TileElem;
use crate::{ConvGeom, Isa, Nhwc};

/// `out = maxpool(input)`; `out` is `[n, oh, ow, c]`.
pub fn maxpool_f32(
    isa: Isa,
    input: &[f32],
    in_view: Nhwc,
    geom: ConvGeom,
    out: &mut [f32],
    out_view: Nhwc,
) {
    maxpool_f32_rows(
        isa,
        input,
        in_view,
        geom,
        out,
        out_view,
        0..out_view.n * out_view.h,
    )
}

/// [`maxpool_f32`] for output rows `rows` only (flattened over `n * oh`): `out` starts
/// at the first pixel of row `rows.start`, so threads can each pool a band of rows.
pub fn maxpool_f32_rows(
    isa: Isa,
    input: &[f32],
    in_view: Nhwc,
    geom: ConvGeom,
    out: &mut [f32],
    out_view: Nhwc,
    rows: std::ops::Range<usize>,
) {
    if !check_rows(
        in_view,
        geom,
        input.len(),
        out_view,
        out.len(),
        &rows,
        ["maxpool input", "maxpool output"],
    ) {
        return;
    }
    // SAFETY: the input view and the band of output rows were checked against the
    // slices above.
    unsafe {
        maxpool_entry(
            isa,
            input.as_ptr(),
            in_view,
            geom,
            out.as_mut_ptr(),
            out_view,
            rows,
        )
    }
}

/// Checks a row-band max pool call (shared by the f32, f16 and u8 entries): the
/// output view is `geom`'s output shape of the input view, `rows` (flattened over
/// `n * oh`) lie inside it, the input slice of `in_len` values covers its view and the
/// output slice of `out_len` values covers the band's pixels. Returns false when there
/// is nothing to compute (no channels or no rows). Panics otherwise, naming the
/// slice (`names`: the input's and the output's, static so the check never allocates).
pub(crate) fn check_rows(
    in_view: Nhwc,
    geom: ConvGeom,
    in_len: usize,
    out_view: Nhwc,
    out_len: usize,
    rows: &std::ops::Range<usize>,
    names: [&str; 2],
) -> bool {
    let (oh, ow) = geom.output_size(in_view.h, in_view.w).expect("window fits");
    assert_eq!(
        (out_view.n, out_view.h, out_view.w, out_view.c),
        (in_view.n, oh, ow, in_view.c)
    );
    assert!(
        rows.end <= out_view.n * oh,
        "{}: rows beyond the output",
        names[1]
    );
    in_view.check(in_len, names[0]);
    if in_view.c == 0 || rows.is_empty() {
        return false;
    }
    let band = Nhwc {
        n: 1,
        h: 1,
        w: rows.len() * ow,
        c: out_view.c,
        stride: out_view.stride,
    };
    band.check(out_len, names[1]);
    true
}

/// Max pooling of `E` tensors (f32, or f16 for [`crate::pool_f16`]: the maximum of
/// widened halves narrows back exactly) with the kernel compiled for `isa`.
///
/// # Safety
/// `isa` is supported by this CPU; `inp` is valid for the view `iv`, `out` for output
/// rows `rows` of `ov` (from the first pixel of row `rows.start`), and `ov` is `g`'s
/// output shape of `iv`.
pub(crate) unsafe fn maxpool_entry<E: TileElem>(
    isa: Isa,
    inp: *const E,
    iv: Nhwc,
    g: ConvGeom,
    out: *mut E,
    ov: Nhwc,
    rows: std::ops::Range<usize>,
) {
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f,avx512bw,avx512dq,avx512vl,avx2,fma,f16c")]
    unsafe fn avx512<E: TileElem>(
        inp: *const E,
        iv: Nhwc,
        g: ConvGeom,
        out: *mut E,
        ov: Nhwc,
        rows: std::ops::Range<usize>,
    ) {
        // SAFETY: forwarded contract.
        unsafe { maxpool_impl::<crate::simd::V512, E>(inp, iv, g, out, ov, rows) }
    }
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma,f16c")]
    unsafe fn avx2<E: TileElem>(
        inp: *const E,
        iv: Nhwc,
        g: ConvGeom,
        out: *mut E,
        ov: Nhwc,
        rows: std::ops::Range<usize>,
    ) {
        // SAFETY: forwarded contract.
        unsafe { maxpool_impl::<crate::simd::V256, E>(inp, iv, g, out, ov, rows) }
    }
    // SAFETY: forwarded contract; `isa` selects the features the callee enables.
    unsafe {
        match isa {
            #[cfg(target_arch = "x86_64")]
            Isa::Avx512 => avx512(inp, iv, g, out, ov, rows),
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2 => avx2(inp, iv, g, out, ov, rows),
            _ => maxpool_impl::<crate::simd::Portable, E>(inp, iv, g, out, ov, rows),
        }
    }
}

#[inline(always)]
unsafe fn maxpool_impl<V: Vf, E: TileElem>(
    inp: *const E,
    iv: Nhwc,
    g: ConvGeom,
    out: *mut E,
    ov: Nhwc,
    rows: std::ops::Range<usize>,
) {
    let c = iv.c;
    let full = c / V::W * V::W;
    let m = V::mask(c - full);
    // Output columns whose window columns all lie inside the image: `ox_lo..ox_hi`.
    let span = (g.kw - 1) * g.dw;
    let ox_lo = g.pw.div_ceil(g.sw).min(ov.w);
    let ox_hi = if iv.w + g.pw > span {
        ((iv.w + g.pw - span - 1) / g.sw + 1).clamp(ox_lo, ov.w)
    } else {
        ox_lo
    };
    for row in rows.clone() {
        let (b, oy) = (row / ov.h, row % ov.h);
        // Window rows and columns inside the image, as (first tap, taps).
        let iy0 = (oy * g.sh) as isize - g.ph as isize;
        let o_row = out.add((row - rows.start) * ov.w * ov.stride);
        // The window rows inside the image: `ky0..ky1`.
        let ky0 = if iy0 < 0 {
            ((-iy0) as usize).div_ceil(g.dh)
        } else {
            0
        };
        let ky1 = (0..g.kh)
            .rev()
            .find(|&ky| iy0 + ((ky * g.dh) as isize) < iv.h as isize)
            .map_or(0, |k| k + 1);
        // Border pixels, each tap checked. (A loop, not a closure: a closure does not
        // inherit the entry's target features, so its intrinsics were calls.)
        if ky0 >= ky1 {
            // No window row inside the image (padding taller than the image).
            for ox in 0..ov.w {
                border_pixel::<V, E>(inp, iv, g, b, iy0, ox, o_row.add(ox * ov.stride), m);
            }
            continue;
        }
        for ox in 0..ox_lo {
            border_pixel::<V, E>(inp, iv, g, b, iy0, ox, o_row.add(ox * ov.stride), m);
        }
        let first_row = inp
            .add(((b * iv.h) as isize + iy0 + (ky0 * g.dh) as isize) as usize * iv.w * iv.stride);
        let win = Win {
            rows: ky1 - ky0,
            ystep: g.dh * iv.w * iv.stride,
            xstep: g.dw * iv.stride,
            kw: g.kw,
        };
        for ox in ox_lo..ox_hi {
            let x = first_row.add((ox * g.sw - g.pw) * iv.stride);
            let o = o_row.add(ox * ov.stride);
            let mut c0 = 0;
            if g.kw == 3 {
                while c0 < full {
                    let v = interior::<V, E, false, 3>(x.add(c0), win, m);
                    ste::<V, E, false>(v, o.add(c0), m);
                    c0 += V::W;
                }
                if c0 < c {
                    let v = interior::<V, E, true, 3>(x.add(c0), win, m);
                    ste::<V, E, true>(v, o.add(c0), m);
                }
            } else {
                while c0 < full {
                    let v = interior::<V, E, false, 0>(x.add(c0), win, m);
                    ste::<V, E, false>(v, o.add(c0), m);
                    c0 += V::W;
                }
                if c0 < c {
                    let v = interior::<V, E, true, 0>(x.add(c0), win, m);
                    ste::<V, E, true>(v, o.add(c0), m);
                }
            }
        }
        for ox in ox_hi..ov.w {
            border_pixel::<V, E>(inp, iv, g, b, iy0, ox, o_row.add(ox * ov.stride), m);
        }
    }
}

/// Output pixel `ox` of an output row (window top row `iy0`, output at `o`), every
/// tap checked against the image.
///
/// # Safety
/// As [`maxpool_entry`], for one pixel of one output row of image `b`.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
unsafe fn border_pixel<V: Vf, E: TileElem>(
    inp: *const E,
    iv: Nhwc,
    g: ConvGeom,
    b: usize,
    iy0: isize,
    ox: usize,
    o: *mut E,
    m: V::M,
) {
    let (c, full) = (iv.c, iv.c / V::W * V::W);
    let ix0 = (ox * g.sw) as isize - g.pw as isize;
    let mut c0 = 0;
    while c0 < full {
        let v = window::<V, E, false>(inp, iv, g, b, iy0, ix0, c0, m);
        ste::<V, E, false>(v, o.add(c0), m);
        c0 += V::W;
    }
    if c0 < c {
        let v = window::<V, E, true>(inp, iv, g, b, iy0, ix0, c0, m);
        ste::<V, E, true>(v, o.add(c0), m);
    }
}

/// The in-image part of a window whose columns all lie inside the image.
#[derive(Clone, Copy)]
struct Win {
    /// Window rows inside the image (at least 1).
    rows: usize,
    /// Elements between window rows and between window columns.
    ystep: usize,
    xstep: usize,
    /// Window columns (when the kernel is not specialised for them).
    kw: usize,
}

/// The max over the taps of `w` from `x` (the first in-image row's first column,
/// channel `c0`), in the reference's order (rows, then columns); `KW` is the window
/// width when specialised, 0 for `w.kw`. Starting from the first tap instead of -inf
/// gives the same bits: the first tap always wins against -inf, or ties with it.
///
/// # Safety
/// Every tap `x + ky * ystep + kx * xstep` (`ky < rows`, `kx < kw`) is a valid pixel.
#[inline(always)]
unsafe fn interior<V: Vf, E: TileElem, const T: bool, const KW: usize>(
    x: *const E,
    w: Win,
    m: V::M,
) -> V {
    if KW == 3 && w.rows == 3 {
        // Three independent row maxima, then their max: half the dependency chain of
        // the sequential scan and the same result, since the selection (the first
        // maximum in scan order, or the last NaN) composes over consecutive groups.
        let row = |r: *const E| {
            let a = lde::<V, E, T>(r, m);
            let b = lde::<V, E, T>(r.add(w.xstep), m).pool_max(a);
            lde::<V, E, T>(r.add(2 * w.xstep), m).pool_max(b)
        };
        let (r0, r1, r2) = (row(x), row(x.add(w.ystep)), row(x.add(2 * w.ystep)));
        return r2.pool_max(r1.pool_max(r0));
    }
    let kw = if KW > 0 { KW } else { w.kw };
    let mut acc = lde::<V, E, T>(x, m);
    for kx in 1..kw {
        acc = lde::<V, E, T>(x.add(kx * w.xstep), m).pool_max(acc);
    }
    for ky in 1..w.rows {
        let r = x.add(ky * w.ystep);
        for kx in 0..kw {
            acc = lde::<V, E, T>(r.add(kx * w.xstep), m).pool_max(acc);
        }
    }
    acc
}

/// The max over one window of channels `c0..c0 + W`.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
unsafe fn window<V: Vf, E: TileElem, const T: bool>(
    inp: *const E,
    iv: Nhwc,
    g: ConvGeom,
    b: usize,
    iy0: isize,
    ix0: isize,
    c0: usize,
    m: V::M,
) -> V {
    let mut acc = V::splat(f32::NEG_INFINITY);
    for ky in 0..g.kh {
        let iy = iy0 + (ky * g.dh) as isize;
        if iy < 0 || iy as usize >= iv.h {
            continue;
        }
        let row = inp.add((b * iv.h + iy as usize) * iv.w * iv.stride + c0);
        for kx in 0..g.kw {
            let ix = ix0 + (kx * g.dw) as isize;
            if ix < 0 || ix as usize >= iv.w {
                continue;
            }
            acc = lde::<V, E, T>(row.add(ix as usize * iv.stride), m).pool_max(acc);
        }
    }
    acc
}

/// Scalar reference for [`maxpool_f32`].
pub fn maxpool_f32_ref(
    input: &[f32],
    in_view: Nhwc,
    geom: ConvGeom,
    out: &mut [f32],
    out_view: Nhwc,
) {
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
pub fn global_avgpool_f32(isa: Isa, input: &[f32], in_view: Nhwc, out: &mut [f32], ldo: usize) {
    in_view.check(input.len(), "global_avgpool input");
    let c = in_view.c;
    assert!(ldo >= c && out.len() >= in_view.n.saturating_sub(1) * ldo + c);
    if c == 0 || in_view.n == 0 {
        return;
    }
    // SAFETY: the view and the output rows were checked above.
    unsafe { avgpool_entry(isa, input.as_ptr(), in_view, out.as_mut_ptr(), ldo) }
}

/// Global average pooling of `E` tensors (f32, or f16 for [`crate::pool_f16`]: sums
/// and the mean in f32, one rounding at the store) with the kernel compiled for `isa`.
///
/// # Safety
/// `isa` is supported by this CPU; `inp` is valid for the view `iv`, `out` for `iv.n`
/// rows of `iv.c` values `ldo` apart.
pub(crate) unsafe fn avgpool_entry<E: TileElem>(
    isa: Isa,
    inp: *const E,
    iv: Nhwc,
    out: *mut E,
    ldo: usize,
) {
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f,avx512bw,avx512dq,avx512vl,avx2,fma,f16c")]
    unsafe fn avx512<E: TileElem>(inp: *const E, iv: Nhwc, out: *mut E, ldo: usize) {
        // SAFETY: forwarded contract.
        unsafe { avgpool_impl::<crate::simd::V512, E>(inp, iv, out, ldo) }
    }
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma,f16c")]
    unsafe fn avx2<E: TileElem>(inp: *const E, iv: Nhwc, out: *mut E, ldo: usize) {
        // SAFETY: forwarded contract.
        unsafe { avgpool_impl::<crate::simd::V256, E>(inp, iv, out, ldo) }
    }
    // SAFETY: forwarded contract; `isa` selects the features the callee enables.
    unsafe {
        match isa {
            #[cfg(target_arch = "x86_64")]
            Isa::Avx512 => avx512(inp, iv, out, ldo),
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2 => avx2(inp, iv, out, ldo),
            _ => avgpool_impl::<crate::simd::Portable, E>(inp, iv, out, ldo),
        }
    }
}

#[inline(always)]
unsafe fn avgpool_impl<V: Vf, E: TileElem>(inp: *const E, iv: Nhwc, out: *mut E, ldo: usize) {
    let c = iv.c;
    let hw = iv.h * iv.w;
    let inv = V::splat(1.0 / hw as f32);
    let full = c / V::W * V::W;
    let m = V::mask(c - full);
    for b in 0..iv.n {
        let src = inp.add(b * hw * iv.stride);
        let dst = out.add(b * ldo);
        let mut c0 = 0;
        // Four vectors of channels at a time: four independent add chains per pixel.
        while c0 + 4 * V::W <= full {
            let acc = col_sums::<V, E, 4, false>(src.add(c0), iv.stride, hw, m);
            for (j, a) in acc.iter().enumerate() {
                ste::<V, E, false>(a.mul(inv), dst.add(c0 + j * V::W), m);
            }
            c0 += 4 * V::W;
        }
        while c0 < full {
            let [a] = col_sums::<V, E, 1, false>(src.add(c0), iv.stride, hw, m);
            ste::<V, E, false>(a.mul(inv), dst.add(c0), m);
            c0 += V::W;
        }
        if c0 < c {
            let [a] = col_sums::<V, E, 1, true>(src.add(c0), iv.stride, hw, m);
            ste::<V, E, true>(a.mul(inv), dst.add(c0), m);
        }
    }
}

/// Per-lane sums over `hw` pixels (pixel stride `stride`) of `N` consecutive vectors.
#[inline(always)]
unsafe fn col_sums<V: Vf, E: TileElem, const N: usize, const T: bool>(
    p: *const E,
    stride: usize,
    hw: usize,
    m: V::M,
) -> [V; N] {
    let mut acc = [V::zero(); N];
    for px in 0..hw {
        let row = p.add(px * stride);
        for (j, a) in acc.iter_mut().enumerate() {
            *a = a.add(lde::<V, E, T>(row.add(j * V::W), m));
        }
    }
    acc
}

/// Scalar reference for [`global_avgpool_f32`].
pub fn global_avgpool_f32_ref(input: &[f32], in_view: Nhwc, out: &mut [f32], ldo: usize) {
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

    const CHANS: [usize; 12] = [1, 3, 7, 8, 15, 16, 17, 24, 58, 72, 120, 130];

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
            for isa in Isa::supported() {
                let mut got = vec![0.0; ov.min_len()];
                maxpool_f32(isa, &x, iv, g, &mut got, ov);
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
    }

    /// Every path equals the reference bit for bit, over many shapes, strided views
    /// (channels beyond the view must be left alone) and NaNs.
    #[test]
    fn maxpool_paths_equal_reference() {
        let geoms = [
            ConvGeom::square(3, 2, 1),
            ConvGeom::square(3, 1, 1),
            ConvGeom::square(2, 2, 0),
            ConvGeom::square(5, 2, 2),
        ];
        let mut seed = 0;
        for g in geoms {
            for &(h, w) in &[(1usize, 1usize), (2, 3), (5, 7), (16, 16), (33, 7), (6, 41)] {
                for &c in &CHANS {
                    seed += 1;
                    let Some((oh, ow)) = g.output_size(h, w) else {
                        continue;
                    };
                    let iv = Nhwc {
                        n: 2,
                        h,
                        w,
                        c,
                        stride: c + seed % 3,
                    };
                    let ov = Nhwc {
                        n: 2,
                        h: oh,
                        w: ow,
                        c,
                        stride: c + seed % 2 * 5,
                    };
                    let mut x = test_values(iv.min_len(), seed as u32, 1.0);
                    if seed % 4 == 0 {
                        x[seed % iv.min_len()] = f32::NAN;
                    }
                    if seed % 3 == 1 {
                        // Ties of +0 and -0 (equal, different bits): the first tap in
                        // (row, column) order must win, as in the reference.
                        for (i, v) in x.iter_mut().enumerate() {
                            if i % 3 != 2 {
                                *v = if (i / 3) % 2 == 0 { 0.0 } else { -0.0 };
                            }
                        }
                    }
                    let mut want = vec![9.0; ov.min_len() + 20];
                    maxpool_f32_ref(&x, iv, g, &mut want, ov);
                    for isa in Isa::supported() {
                        let mut got = vec![9.0; ov.min_len() + 20];
                        maxpool_f32(isa, &x, iv, g, &mut got, ov);
                        let same = got
                            .iter()
                            .zip(&want)
                            .all(|(a, b)| a.to_bits() == b.to_bits());
                        assert!(same, "{isa} h{h} w{w} c{c} {g:?}");
                        // Bands of rows (crossing the image boundary) give the same bits.
                        let rows = 2 * oh;
                        let mut banded = vec![9.0; ov.min_len() + 20];
                        for r in [0..rows / 3, rows / 3..rows / 3 + 1, rows / 3 + 1..rows] {
                            let at = r.start * ow * ov.stride;
                            maxpool_f32_rows(isa, &x, iv, g, &mut banded[at..], ov, r);
                        }
                        let same = banded
                            .iter()
                            .zip(&want)
                            .all(|(a, b)| a.to_bits() == b.to_bits());
                        assert!(same, "{isa} h{h} w{w} c{c} {g:?}: row bands");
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
        for isa in Isa::supported() {
            let mut out = vec![0.0; 2 * 6];
            global_avgpool_f32(isa, &x, iv, &mut out, 6);
            for b in 0..2 {
                for ch in 0..5 {
                    let s: f32 = (0..6).map(|p| x[(b * 6 + p) * 7 + ch]).sum();
                    assert!((out[b * 6 + ch] - s / 6.0).abs() < 1e-6);
                }
            }
        }
    }

    #[test]
    fn avgpool_paths_match_reference() {
        let mut seed = 100usize;
        for &(h, w) in &[(1usize, 1usize), (2, 3), (7, 7), (8, 8), (16, 33)] {
            for &c in CHANS.iter().chain(&[960usize, 1280]) {
                seed += 1;
                let iv = Nhwc {
                    n: 2,
                    h,
                    w,
                    c,
                    stride: c + seed % 3,
                };
                let ldo = c + seed % 2 * 3;
                let x = test_values(iv.min_len(), seed as u32, 1.0);
                let mut want = vec![5.0; ldo + c + 8];
                global_avgpool_f32_ref(&x, iv, &mut want, ldo);
                for isa in Isa::supported() {
                    let mut got = vec![5.0; ldo + c + 8];
                    global_avgpool_f32(isa, &x, iv, &mut got, ldo);
                    let e = crate::conv_ref::max_rel_err(&got, &want);
                    assert!(e < 1e-5, "{isa} h{h} w{w} c{c}: {e}");
                }
            }
        }
    }
}
