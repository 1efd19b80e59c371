//! Element-wise and data-movement kernels over NHWC views: residual add, channel copy
//! (concat), channel shuffle, squeeze-excitation scaling, layout conversion and L2
//! normalisation. Each is a single pass; inner loops run over contiguous channels.
//!
//! The arithmetic kernels are vectorised over channels (16 lanes AVX-512, 8 AVX2,
//! 4 portable) with masked tails, and run over the whole tensor as one row when every
//! view is dense. Channel shuffle with 2 groups (ShuffleNetV2's) interleaves two
//! registers; layout conversions use 8 x 8 register transposes on x86. Each has a
//! scalar `*_ref` beside it for the tests. Add, shuffle, scale, copies and layout
//! conversions are exact; hardswish / hardsigmoid multiply by 1/6 where the
//! reference divides, and the L2 norm sums squares in a different order.

use crate::simd::{act, simd_entry, Vf};
use crate::{Activation, Isa, Nhwc};

/// `out = act(a + b)`, all three with the same shape and their own pixel strides.
#[allow(clippy::too_many_arguments)]
pub fn add_f32(
    isa: Isa,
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
    let (mut rows, mut len) = (av.pixels(), c);
    let (mut sa, mut sb, mut so) = (av.stride, bv.stride, ov.stride);
    if sa == c && sb == c && so == c {
        // Dense: one long row.
        (rows, len) = (1, rows * c);
        (sa, sb, so) = (len, len, len);
    }
    if rows == 0 || len == 0 {
        return;
    }
    let (pa, pb, po) = (a.as_ptr(), b.as_ptr(), out.as_mut_ptr());
    // SAFETY: every row lies inside its checked view.
    unsafe {
        match act {
            Activation::None => add_entry_none(isa, pa, sa, pb, sb, po, so, rows, len),
            Activation::Relu => add_entry_relu(isa, pa, sa, pb, sb, po, so, rows, len),
            Activation::Hardswish => add_entry_hswish(isa, pa, sa, pb, sb, po, so, rows, len),
            Activation::Hardsigmoid => add_entry_hsig(isa, pa, sa, pb, sb, po, so, rows, len),
        }
    }
}

macro_rules! add_entries {
    ($($entry:ident, $imp:ident, $act:expr;)*) => {$(
        #[inline(always)]
        #[allow(clippy::too_many_arguments)]
        unsafe fn $imp<V: Vf, const P: usize>(
            a: *const f32,
            sa: usize,
            b: *const f32,
            sb: usize,
            o: *mut f32,
            so: usize,
            rows: usize,
            len: usize,
        ) {
            add_rows::<V>(a, sa, b, sb, o, so, rows, len, $act)
        }
        simd_entry! {
            unsafe fn $entry(
                a: *const f32,
                sa: usize,
                b: *const f32,
                sb: usize,
                o: *mut f32,
                so: usize,
                rows: usize,
                len: usize,
            ) => $imp
        }
    )*};
}

// One instantiation per activation: the activation is a constant in each loop.
add_entries! {
    add_entry_none, add_none, Activation::None;
    add_entry_relu, add_relu, Activation::Relu;
    add_entry_hswish, add_hswish, Activation::Hardswish;
    add_entry_hsig, add_hsig, Activation::Hardsigmoid;
}

#[allow(clippy::too_many_arguments)]
#[inline(always)]
unsafe fn add_rows<V: Vf>(
    a: *const f32,
    sa: usize,
    b: *const f32,
    sb: usize,
    o: *mut f32,
    so: usize,
    rows: usize,
    len: usize,
    f: Activation,
) {
    let full = len / V::W * V::W;
    let m = V::mask(len - full);
    for r in 0..rows {
        let (a, b, o) = (a.add(r * sa), b.add(r * sb), o.add(r * so));
        let mut i = 0;
        while i + 2 * V::W <= full {
            let x0 = V::load(a.add(i)).add(V::load(b.add(i)));
            let x1 = V::load(a.add(i + V::W)).add(V::load(b.add(i + V::W)));
            act(x0, f).store(o.add(i));
            act(x1, f).store(o.add(i + V::W));
            i += 2 * V::W;
        }
        if i < full {
            act(V::load(a.add(i)).add(V::load(b.add(i))), f).store(o.add(i));
            i += V::W;
        }
        if i < len {
            let x = V::load_m(a.add(i), m).add(V::load_m(b.add(i), m));
            act(x, f).store_m(o.add(i), m);
        }
    }
}

/// Scalar reference for [`add_f32`].
pub fn add_f32_ref(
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
///
/// A `memcpy` per pixel (one for the whole tensor when both views are dense and
/// `ch0 == 0`): already at memory speed, so it takes no ISA.
pub fn copy_channels_f32(src: &[f32], sv: Nhwc, dst: &mut [f32], dv: Nhwc, ch0: usize) {
    assert!(sv.pixels() == dv.pixels() && ch0 + sv.c <= dv.c);
    sv.check(src.len(), "copy src");
    dv.check(dst.len(), "copy dst");
    if ch0 == 0 && sv.stride == sv.c && dv.stride == sv.c {
        let n = sv.min_len();
        dst[..n].copy_from_slice(&src[..n]);
        return;
    }
    for p in 0..sv.pixels() {
        dst[p * dv.stride + ch0..p * dv.stride + ch0 + sv.c]
            .copy_from_slice(&src[p * sv.stride..p * sv.stride + sv.c]);
    }
}

/// Channel shuffle (ShuffleNet): with `c = groups * k`, output channel `j * groups + g`
/// is input channel `g * k + j` (PyTorch's view/transpose/flatten).
///
/// Two groups (ShuffleNetV2) interleave register pairs; other group counts are scalar.
pub fn channel_shuffle_f32(
    isa: Isa,
    src: &[f32],
    sv: Nhwc,
    groups: usize,
    dst: &mut [f32],
    dv: Nhwc,
) {
    let c = sv.c;
    assert!(groups > 0 && c.is_multiple_of(groups) && dv.c == c && sv.pixels() == dv.pixels());
    sv.check(src.len(), "shuffle src");
    dv.check(dst.len(), "shuffle dst");
    if groups != 2 || c == 0 {
        return channel_shuffle_f32_ref(src, sv, groups, dst, dv);
    }
    // SAFETY: pixel rows lie inside the checked views.
    unsafe { shuffle2_entry(isa, src.as_ptr(), sv, dst.as_mut_ptr(), dv) }
}

simd_entry! {
    unsafe fn shuffle2_entry(s: *const f32, sv: Nhwc, d: *mut f32, dv: Nhwc) => shuffle2_impl
}

#[inline(always)]
unsafe fn shuffle2_impl<V: Vf, const P: usize>(s: *const f32, sv: Nhwc, d: *mut f32, dv: Nhwc) {
    let k = sv.c / 2;
    let full = k / V::W * V::W;
    for p in 0..sv.pixels() {
        let (s, d) = (s.add(p * sv.stride), d.add(p * dv.stride));
        let mut j = 0;
        while j < full {
            let (lo, hi) = V::load(s.add(j)).zip(V::load(s.add(k + j)));
            lo.store(d.add(2 * j));
            hi.store(d.add(2 * j + V::W));
            j += V::W;
        }
        while j < k {
            *d.add(2 * j) = *s.add(j);
            *d.add(2 * j + 1) = *s.add(k + j);
            j += 1;
        }
    }
}

/// Scalar reference for [`channel_shuffle_f32`].
pub fn channel_shuffle_f32_ref(src: &[f32], sv: Nhwc, groups: usize, dst: &mut [f32], dv: Nhwc) {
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

/// Squeeze-excitation scaling: `out[b, p, ch] = x[b, p, ch] * scale[b * lds + ch]`.
pub fn scale_channels_f32(
    isa: Isa,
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
    if xv.n == 0 || c == 0 {
        return;
    }
    assert!(scale.len() >= (xv.n - 1) * lds + c, "scale too short");
    // SAFETY: the views and the scale rows were checked above.
    unsafe {
        scale_entry(
            isa,
            x.as_ptr(),
            xv,
            scale.as_ptr(),
            lds,
            out.as_mut_ptr(),
            ov,
        )
    }
}

simd_entry! {
    unsafe fn scale_entry(
        x: *const f32,
        xv: Nhwc,
        s: *const f32,
        lds: usize,
        o: *mut f32,
        ov: Nhwc,
    ) => scale_impl
}

#[inline(always)]
unsafe fn scale_impl<V: Vf, const P: usize>(
    x: *const f32,
    xv: Nhwc,
    s: *const f32,
    lds: usize,
    o: *mut f32,
    ov: Nhwc,
) {
    let c = xv.c;
    let hw = xv.h * xv.w;
    let full = c / V::W * V::W;
    let m = V::mask(c - full);
    for b in 0..xv.n {
        let s = s.add(b * lds);
        for p in b * hw..(b + 1) * hw {
            let (x, o) = (x.add(p * xv.stride), o.add(p * ov.stride));
            let mut i = 0;
            while i < full {
                V::load(x.add(i)).mul(V::load(s.add(i))).store(o.add(i));
                i += V::W;
            }
            if i < c {
                V::load_m(x.add(i), m)
                    .mul(V::load_m(s.add(i), m))
                    .store_m(o.add(i), m);
            }
        }
    }
}

/// Scalar reference for [`scale_channels_f32`].
pub fn scale_channels_f32_ref(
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

/// `dst[j * ldd + i] = src[i * lds + j]` for `i < rows`, `j < cols`: 8 x 8 register
/// transposes on x86 (AVX2 and AVX-512 paths), cache-blocked scalar otherwise.
///
/// # Safety
/// Both matrices must lie inside their slices.
unsafe fn transpose(
    isa: Isa,
    src: *const f32,
    lds: usize,
    dst: *mut f32,
    ldd: usize,
    rows: usize,
    cols: usize,
) {
    #[cfg(target_arch = "x86_64")]
    if isa >= Isa::Avx2 {
        debug_assert!(isa.is_supported());
        return transpose_avx2(src, lds, dst, ldd, rows, cols);
    }
    let _ = isa;
    transpose_scalar(src, lds, dst, ldd, 0, rows, 0, cols);
}

#[allow(clippy::too_many_arguments)]
#[inline(always)]
unsafe fn transpose_scalar(
    src: *const f32,
    lds: usize,
    dst: *mut f32,
    ldd: usize,
    r0: usize,
    r1: usize,
    c0: usize,
    c1: usize,
) {
    const B: usize = 16;
    let mut i0 = r0;
    while i0 < r1 {
        let mut j0 = c0;
        while j0 < c1 {
            for i in i0..(i0 + B).min(r1) {
                for j in j0..(j0 + B).min(c1) {
                    *dst.add(j * ldd + i) = *src.add(i * lds + j);
                }
            }
            j0 += B;
        }
        i0 += B;
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn transpose_avx2(
    src: *const f32,
    lds: usize,
    dst: *mut f32,
    ldd: usize,
    rows: usize,
    cols: usize,
) {
    let (r8, c8) = (rows / 8 * 8, cols / 8 * 8);
    for i in (0..r8).step_by(8) {
        for j in (0..c8).step_by(8) {
            crate::simd::transpose8x8(src.add(i * lds + j), lds, dst.add(j * ldd + i), ldd);
        }
    }
    // The right strip (all rows, last cols % 8 columns) and the bottom strip.
    transpose_scalar(src, lds, dst, ldd, 0, rows, c8, cols);
    transpose_scalar(src, lds, dst, ldd, r8, rows, 0, c8);
}

/// Converts an NCHW tensor to NHWC (`out` dense `[n, h, w, c]`).
pub fn nchw_to_nhwc_f32(
    isa: Isa,
    src: &[f32],
    n: usize,
    c: usize,
    h: usize,
    w: usize,
    out: &mut [f32],
) {
    let hw = h * w;
    assert!(src.len() >= n * c * hw && out.len() >= n * c * hw);
    if c == 1 {
        out[..n * hw].copy_from_slice(&src[..n * hw]);
        return;
    }
    if (2..=4).contains(&c) {
        // A 3 x hw "transpose" is an interleave of c planes, which LLVM vectorises
        // with shuffles: 256 x 256 x 3 in 31 us, against 70 us for the blocked scalar
        // transpose and 95 us through the 8 x 8 path (whose rows fall back to scalar).
        for (img, dst) in src[..n * c * hw]
            .chunks_exact(c * hw)
            .zip(out[..n * c * hw].chunks_exact_mut(c * hw))
        {
            interleave_planes(c, |ch| &img[ch * hw..(ch + 1) * hw], dst);
        }
        return;
    }
    for b in 0..n {
        // SAFETY: image b is `c x hw` in `src` and `hw x c` in `out`, both in bounds.
        unsafe {
            transpose(
                isa,
                src.as_ptr().add(b * c * hw),
                hw,
                out.as_mut_ptr().add(b * c * hw),
                c,
                c,
                hw,
            )
        }
    }
}

/// `out[p * c + ch] = plane(ch)[p]` for every `p` of the `c` (2 to 4, equally long)
/// planes: channel planes interleaved into pixels, with `c` a constant in the loop.
pub(crate) fn interleave_planes<'a>(c: usize, plane: impl Fn(usize) -> &'a [f32], out: &mut [f32]) {
    fn body<const C: usize>(planes: [&[f32]; C], out: &mut [f32]) {
        let n = planes[0].len();
        for (p, px) in out[..n * C].chunks_exact_mut(C).enumerate() {
            for (ch, v) in px.iter_mut().enumerate() {
                *v = planes[ch][p];
            }
        }
    }
    match c {
        2 => body::<2>(std::array::from_fn(plane), out),
        3 => body::<3>(std::array::from_fn(plane), out),
        4 => body::<4>(std::array::from_fn(plane), out),
        _ => panic!("interleave_planes: {c} planes (2 to 4 supported)"),
    }
}

/// Scalar reference for [`nchw_to_nhwc_f32`].
pub fn nchw_to_nhwc_f32_ref(src: &[f32], n: usize, c: usize, h: usize, w: usize, out: &mut [f32]) {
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

/// Converts an NHWC view (any pixel stride) to dense NCHW.
pub fn nhwc_to_nchw_f32(isa: Isa, src: &[f32], v: Nhwc, out: &mut [f32]) {
    v.check(src.len(), "nhwc_to_nchw src");
    let hw = v.h * v.w;
    assert!(out.len() >= v.n * v.c * hw);
    if v.c == 0 {
        return;
    }
    for b in 0..v.n {
        // SAFETY: image b is `hw x c` (row stride `stride`) in `src`, `c x hw` in `out`;
        // the transpose reads only channels `0..c` of each pixel.
        unsafe {
            transpose(
                isa,
                src.as_ptr().add(b * hw * v.stride),
                v.stride,
                out.as_mut_ptr().add(b * v.c * hw),
                hw,
                hw,
                v.c,
            );
        }
    }
}

/// Scalar reference for [`nhwc_to_nchw_f32`].
pub fn nhwc_to_nchw_f32_ref(src: &[f32], v: Nhwc, out: &mut [f32]) {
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
pub fn l2_normalize_rows_f32(isa: Isa, x: &mut [f32], rows: usize, d: usize, ld: usize) {
    assert!(ld >= d && x.len() >= rows.saturating_sub(1) * ld + d || rows == 0);
    if rows == 0 || d == 0 {
        return;
    }
    // SAFETY: every row lies inside `x` (checked above).
    unsafe { l2_entry(isa, x.as_mut_ptr(), rows, d, ld) }
}

simd_entry! {
    unsafe fn l2_entry(x: *mut f32, rows: usize, d: usize, ld: usize) => l2_impl
}

#[inline(always)]
unsafe fn l2_impl<V: Vf, const P: usize>(x: *mut f32, rows: usize, d: usize, ld: usize) {
    let full = d / V::W * V::W;
    let m = V::mask(d - full);
    for r in 0..rows {
        let row = x.add(r * ld);
        let (mut s0, mut s1) = (V::zero(), V::zero());
        let mut i = 0;
        while i + 2 * V::W <= full {
            let (a, b) = (V::load(row.add(i)), V::load(row.add(i + V::W)));
            s0 = a.fma(a, s0);
            s1 = b.fma(b, s1);
            i += 2 * V::W;
        }
        if i < full {
            let a = V::load(row.add(i));
            s0 = a.fma(a, s0);
            i += V::W;
        }
        if i < d {
            let a = V::load_m(row.add(i), m);
            s1 = a.fma(a, s1);
        }
        let norm = V::splat(s0.add(s1).hsum().sqrt().max(1e-12));
        // Divide (not multiply by 1 / norm), as the reference does.
        let mut i = 0;
        while i < full {
            V::load(row.add(i)).div(norm).store(row.add(i));
            i += V::W;
        }
        if i < d {
            V::load_m(row.add(i), m).div(norm).store_m(row.add(i), m);
        }
    }
}

/// Scalar reference for [`l2_normalize_rows_f32`].
pub fn l2_normalize_rows_f32_ref(x: &mut [f32], rows: usize, d: usize, ld: usize) {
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
    use crate::conv_ref::{max_rel_err, test_values};

    const CHANS: [usize; 13] = [1, 2, 3, 7, 8, 15, 16, 17, 24, 58, 72, 120, 130];
    const ACTS: [Activation; 4] = Activation::ALL;
    const GUARD: f32 = -3.25;

    fn bits_eq(a: &[f32], b: &[f32]) -> bool {
        a.len() == b.len() && a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits())
    }

    fn view(n: usize, h: usize, w: usize, c: usize, extra: usize) -> Nhwc {
        Nhwc {
            n,
            h,
            w,
            c,
            stride: c + extra,
        }
    }

    #[test]
    fn shuffle_matches_torch_definition() {
        // c = 6, groups 2: [a0 a1 a2 b0 b1 b2] -> [a0 b0 a1 b1 a2 b2]
        let src = [0.0, 1.0, 2.0, 10.0, 11.0, 12.0];
        for isa in Isa::supported() {
            let mut dst = [0.0; 6];
            channel_shuffle_f32(
                isa,
                &src,
                Nhwc::dense(1, 1, 1, 6),
                2,
                &mut dst,
                Nhwc::dense(1, 1, 1, 6),
            );
            assert_eq!(dst, [0.0, 10.0, 1.0, 11.0, 2.0, 12.0]);
        }
    }

    #[test]
    fn shuffle_paths_equal_reference() {
        for &(h, w) in &[(1usize, 1usize), (3, 5), (16, 16)] {
            for &k in &[1usize, 4, 7, 8, 16, 29, 58, 116, 232] {
                for groups in [2usize, 3] {
                    let c = k * groups;
                    for (ex_s, ex_d) in [(0, 0), (3, 0), (0, 5), (c, c)] {
                        let sv = view(2, h, w, c, ex_s);
                        let dv = view(2, h, w, c, ex_d);
                        let src = test_values(sv.min_len(), (c + h) as u32, 1.0);
                        let mut want = vec![GUARD; dv.min_len() + 16];
                        channel_shuffle_f32_ref(&src, sv, groups, &mut want, dv);
                        for isa in Isa::supported() {
                            let mut got = vec![GUARD; dv.min_len() + 16];
                            channel_shuffle_f32(isa, &src, sv, groups, &mut got, dv);
                            assert!(bits_eq(&got, &want), "{isa} c{c} g{groups}");
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn add_paths_match_reference() {
        let mut seed = 0u32;
        for &(h, w) in &[(1usize, 1usize), (2, 3), (7, 5), (16, 16)] {
            for &c in &CHANS {
                for (ea, eb, eo) in [(0, 0, 0), (1, 0, 2), (0, 5, 0), (c, c, c)] {
                    for act in ACTS {
                        seed += 1;
                        let (av, bv, ov) = (
                            view(2, h, w, c, ea),
                            view(2, h, w, c, eb),
                            view(2, h, w, c, eo),
                        );
                        let a = test_values(av.min_len(), seed, 4.0);
                        let b = test_values(bv.min_len(), seed + 1, 4.0);
                        let mut want = vec![GUARD; ov.min_len() + 20];
                        add_f32_ref(&a, av, &b, bv, act, &mut want, ov);
                        for isa in Isa::supported() {
                            let mut got = vec![GUARD; ov.min_len() + 20];
                            add_f32(isa, &a, av, &b, bv, act, &mut got, ov);
                            if matches!(act, Activation::None | Activation::Relu) {
                                assert!(bits_eq(&got, &want), "{isa} c{c} {act:?}");
                            } else {
                                let e = max_rel_err(&got, &want);
                                assert!(e < 1e-6, "{isa} c{c} {act:?}: {e}");
                            }
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn scale_paths_equal_reference() {
        let mut seed = 500u32;
        for &(h, w) in &[(1usize, 1usize), (3, 7), (16, 16)] {
            for &c in CHANS.iter().chain(&[480usize, 672, 960]) {
                for (ex, eo, el) in [(0, 0, 0), (2, 0, 3), (0, 4, 0)] {
                    seed += 1;
                    let (xv, ov) = (view(2, h, w, c, ex), view(2, h, w, c, eo));
                    let lds = c + el;
                    let x = test_values(xv.min_len(), seed, 2.0);
                    let s = test_values(lds + c, seed + 1, 1.0);
                    let mut want = vec![GUARD; ov.min_len() + 20];
                    scale_channels_f32_ref(&x, xv, &s, lds, &mut want, ov);
                    for isa in Isa::supported() {
                        let mut got = vec![GUARD; ov.min_len() + 20];
                        scale_channels_f32(isa, &x, xv, &s, lds, &mut got, ov);
                        assert!(bits_eq(&got, &want), "{isa} c{c}");
                    }
                }
            }
        }
    }

    #[test]
    fn copy_channels_into_slice() {
        for &c in &CHANS {
            for (es, ch0, extra) in [(0usize, 0usize, 0usize), (0, 0, 5), (3, 2, 7), (1, 5, 5)] {
                let sv = view(2, 3, 5, c, es);
                let dc = ch0 + c + extra;
                let dv = Nhwc::dense(2, 3, 5, dc);
                let src = test_values(sv.min_len(), c as u32, 1.0);
                let mut dst = vec![GUARD; dv.min_len()];
                copy_channels_f32(&src, sv, &mut dst, dv, ch0);
                for p in 0..sv.pixels() {
                    for ch in 0..dc {
                        let want = if (ch0..ch0 + c).contains(&ch) {
                            src[p * sv.stride + ch - ch0]
                        } else {
                            GUARD
                        };
                        assert_eq!(dst[p * dc + ch].to_bits(), want.to_bits());
                    }
                }
            }
        }
    }

    #[test]
    fn layout_round_trip() {
        let (n, c, h, w) = (2, 3, 4, 5);
        let x = test_values(n * c * h * w, 1, 1.0);
        for isa in Isa::supported() {
            let mut nhwc = vec![0.0; x.len()];
            nchw_to_nhwc_f32(isa, &x, n, c, h, w, &mut nhwc);
            assert_eq!(nhwc[c], x[1]); // pixel 1, channel 0
            let mut back = vec![0.0; x.len()];
            nhwc_to_nchw_f32(isa, &nhwc, Nhwc::dense(n, h, w, c), &mut back);
            assert_eq!(back, x);
        }
    }

    #[test]
    fn layout_paths_equal_reference() {
        for &(h, w) in &[(1usize, 1usize), (1, 9), (3, 5), (8, 8), (16, 33), (64, 64)] {
            // 2-4 channels take the interleave path, the rest the transposes.
            for &c in CHANS.iter().chain(&[4usize]) {
                let n = 2;
                let len = n * c * h * w;
                let x = test_values(len, (c * h + w) as u32, 1.0);
                let mut want = vec![GUARD; len + 9];
                nchw_to_nhwc_f32_ref(&x, n, c, h, w, &mut want);
                for extra in [0usize, 3] {
                    let v = view(n, h, w, c, extra);
                    let src = test_values(v.min_len(), (c + h * w) as u32, 1.0);
                    let mut want2 = vec![GUARD; len + 9];
                    nhwc_to_nchw_f32_ref(&src, v, &mut want2);
                    for isa in Isa::supported() {
                        let mut got = vec![GUARD; len + 9];
                        nchw_to_nhwc_f32(isa, &x, n, c, h, w, &mut got);
                        assert!(bits_eq(&got, &want), "nchw->nhwc {isa} c{c} {h}x{w}");
                        let mut got2 = vec![GUARD; len + 9];
                        nhwc_to_nchw_f32(isa, &src, v, &mut got2);
                        assert!(
                            bits_eq(&got2, &want2),
                            "nhwc->nchw {isa} c{c} {h}x{w} +{extra}"
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn l2_norm_paths_match_reference() {
        for &d in &[1usize, 3, 8, 15, 16, 17, 64, 130, 256, 1000] {
            for rows in [1usize, 2, 5] {
                let ld = d + d % 3;
                let x0 = test_values(rows * ld, d as u32, 3.0);
                let mut want = x0.clone();
                l2_normalize_rows_f32_ref(&mut want, rows, d, ld);
                for isa in Isa::supported() {
                    let mut got = x0.clone();
                    l2_normalize_rows_f32(isa, &mut got, rows, d, ld);
                    let e = max_rel_err(&got, &want);
                    assert!(e < 1e-5, "{isa} d{d} rows{rows}: {e}");
                }
            }
        }
        // Zero rows stay zero (eps), as in torch.
        for isa in Isa::supported() {
            let mut r = vec![3.0, 4.0, 9.0, 0.0, 0.0, 9.0];
            l2_normalize_rows_f32(isa, &mut r, 2, 2, 3);
            assert_eq!(&r[..2], &[0.6, 0.8]);
            assert_eq!(&r[3..5], &[0.0, 0.0]);
        }
    }
}
