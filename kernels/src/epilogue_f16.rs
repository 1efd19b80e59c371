//! The fused epilogue of the f16 kernels, `y = f16(act(acc + bias[ch] + residual))`,
//! applied in f32 to f32 accumulators and narrowed once, plus the test helpers the f16
//! kernel tests share.
//!
//! Bias stays f32 (it is folded from BatchNorm at plan time and tiny); the residual is
//! an f16 tensor of the output's shape with its own pixel stride, like every other
//! activation in an f16 plan.

// Kernel signatures mirror the f32 kernels: raw slices, views, strides, a range.
#![allow(clippy::too_many_arguments)]
// The AVX-512 (Rust 1.89) and AVX512-FP16 (1.94) intrinsics are newer than the
// workspace's declared `rust-version` (1.80); this crate needs the toolchain it is
// built with (1.95), and the MSRV bump belongs to the workspace manifest.
#![allow(clippy::incompatible_msrv)]

use crate::isa_f16::HalfPath;
use crate::Activation;
use half::f16;

/// The f16 analogue of [`crate::Epilogue`].
#[derive(Clone, Copy, Debug)]
pub struct EpilogueF16<'a> {
    /// Per-output-channel bias (length >= output channels), or none.
    pub bias: Option<&'a [f32]>,
    /// Activation applied last.
    pub act: Activation,
    /// A tensor of the output's shape added before the activation, with its own pixel
    /// stride; it starts at the same pixel as the kernel's output slice.
    pub residual: Option<(&'a [f16], usize)>,
}

impl<'a> EpilogueF16<'a> {
    /// Bias and activation only.
    pub fn new(bias: Option<&'a [f32]>, act: Activation) -> EpilogueF16<'a> {
        EpilogueF16 {
            bias,
            act,
            residual: None,
        }
    }

    /// Nothing: store the raw accumulator.
    pub fn none() -> EpilogueF16<'static> {
        EpilogueF16 {
            bias: None,
            act: Activation::None,
            residual: None,
        }
    }

    /// Panics unless bias covers `cols` channels and the residual covers `rows` pixels
    /// of `cols` channels: the SIMD stores read both through raw pointers.
    pub fn check(&self, rows: usize, cols: usize) {
        if let Some(b) = self.bias {
            assert!(b.len() >= cols, "epilogue: bias {} < {cols}", b.len());
        }
        if let Some((r, rs)) = self.residual {
            assert!(rs >= cols, "epilogue: residual stride {rs} < {cols}");
            if rows > 0 {
                assert!(
                    r.len() >= (rows - 1) * rs + cols,
                    "epilogue: residual too short"
                );
            }
        }
    }

    /// Scalar epilogue: applies bias, residual (pixel `p`) and activation to `acc`
    /// (output channels `ch0..ch0 + acc.len()`), then narrows into `out`.
    #[inline]
    pub fn apply_row_scalar(&self, acc: &mut [f32], p: usize, ch0: usize, out: &mut [f16]) {
        let len = acc.len();
        if let Some(b) = self.bias {
            for (a, &bv) in acc.iter_mut().zip(&b[ch0..ch0 + len]) {
                *a += bv;
            }
        }
        if let Some((r, rs)) = self.residual {
            let base = p * rs + ch0;
            for (a, rv) in acc.iter_mut().zip(&r[base..base + len]) {
                *a += rv.to_f32();
            }
        }
        self.act.apply_slice(acc);
        for (o, &a) in out[..len].iter_mut().zip(acc.iter()) {
            *o = f16::from_f32(a);
        }
    }
}

/// Stores one row of `cols` f32 accumulators at `dst` through the epilogue, vectorised
/// for `path`. `bias` points at the row's first channel's bias, `res` at its first
/// residual element (both already offset by the caller).
///
/// # Safety
/// `acc`, `bias` (if any), `res` (if any) readable and `dst` writable for `cols`
/// elements; the CPU supports `path`.
#[inline]
pub(crate) unsafe fn store_row(
    path: HalfPath,
    acc: *const f32,
    cols: usize,
    bias: Option<*const f32>,
    res: Option<*const f16>,
    act: Activation,
    dst: *mut f16,
) {
    match path {
        HalfPath::Scalar => {
            for j in 0..cols {
                // SAFETY: `j < cols`, all four ranges valid for `cols` (caller).
                unsafe {
                    let mut v = *acc.add(j);
                    if let Some(b) = bias {
                        v += *b.add(j);
                    }
                    if let Some(r) = res {
                        v += (*r.add(j)).to_f32();
                    }
                    *dst.add(j) = f16::from_f32(act.apply(v));
                }
            }
        }
        #[cfg(target_arch = "x86_64")]
        // SAFETY: forwarded caller contract; F16C path supported (caller).
        HalfPath::F16c => unsafe { x86::store_row_f16c(acc, cols, bias, res, act, dst) },
        #[cfg(target_arch = "x86_64")]
        // SAFETY: forwarded caller contract; AVX-512 supported (caller).
        HalfPath::Avx512 | HalfPath::Avx512Fp16 | HalfPath::AmxBf16x3 => unsafe {
            x86::store_row_avx512(acc, cols, bias, res, act, dst)
        },
        #[cfg(not(target_arch = "x86_64"))]
        _ => unreachable!(),
    }
}

#[cfg(target_arch = "x86_64")]
pub(crate) mod x86 {
    use crate::convert_f16::x86::*;
    use crate::Activation;
    use half::f16;
    use std::arch::x86_64::*;

    /// The activation `A` (0 none, 1 ReLU, 2 hardswish, 3 hardsigmoid) on 16 f32
    /// lanes, in [`Activation::apply`]'s order except that it multiplies by 1/6 where
    /// `apply` divides by 6 (as the f32 kernels do: at most an ulp apart in f32, before
    /// the rounding to half; a `vdivps` per vector cost as much as the rest of the
    /// epilogue).
    #[target_feature(enable = "avx512f,avx512bw,avx512vl")]
    #[inline]
    fn act16<const A: u8>(v: __m512) -> __m512 {
        let zero = _mm512_setzero_ps();
        let three = _mm512_set1_ps(3.0);
        let six = _mm512_set1_ps(6.0);
        match A {
            1 => _mm512_max_ps(v, zero),
            2 => {
                let t = _mm512_min_ps(_mm512_max_ps(_mm512_add_ps(v, three), zero), six);
                _mm512_div_ps(_mm512_mul_ps(v, t), six)
            }
            3 => {
                let t = _mm512_min_ps(_mm512_max_ps(_mm512_add_ps(v, three), zero), six);
                _mm512_div_ps(t, six)
            }
            _ => v,
        }
    }

    /// The activation on 8 f32 lanes.
    #[target_feature(enable = "avx2,fma,f16c")]
    #[inline]
    pub fn act8(v: __m256, act: Activation) -> __m256 {
        let zero = _mm256_setzero_ps();
        let three = _mm256_set1_ps(3.0);
        let six = _mm256_set1_ps(6.0);
        match act {
            Activation::None => v,
            Activation::Relu => _mm256_max_ps(v, zero),
            Activation::Hardswish => {
                let t = _mm256_min_ps(_mm256_max_ps(_mm256_add_ps(v, three), zero), six);
                _mm256_div_ps(_mm256_mul_ps(v, t), six)
            }
            Activation::Hardsigmoid => {
                let t = _mm256_min_ps(_mm256_max_ps(_mm256_add_ps(v, three), zero), six);
                _mm256_div_ps(t, six)
            }
        }
    }

    /// See [`super::store_row`].
    ///
    /// # Safety
    /// As [`super::store_row`], AVX-512F/BW/VL available.
    #[target_feature(enable = "avx512f,avx512bw,avx512vl")]
    pub unsafe fn store_row_avx512(
        acc: *const f32,
        cols: usize,
        bias: Option<*const f32>,
        res: Option<*const f16>,
        act: Activation,
        dst: *mut f16,
    ) {
        // SAFETY: forwarded caller contract.
        unsafe {
            match act {
                Activation::None => row16::<0>(acc, cols, bias, res, dst),
                Activation::Relu => row16::<1>(acc, cols, bias, res, dst),
                Activation::Hardswish => row16::<2>(acc, cols, bias, res, dst),
                Activation::Hardsigmoid => row16::<3>(acc, cols, bias, res, dst),
            }
        }
    }

    /// [`store_row_avx512`] for activation `A` ([`act16`]): whole vectors with plain
    /// loads and stores, the tail masked.
    ///
    /// # Safety
    /// As [`store_row_avx512`].
    #[target_feature(enable = "avx512f,avx512bw,avx512vl")]
    #[inline]
    unsafe fn row16<const A: u8>(
        acc: *const f32,
        cols: usize,
        bias: Option<*const f32>,
        res: Option<*const f16>,
        dst: *mut f16,
    ) {
        let mut j = 0;
        // SAFETY: lanes `j..j + 16` (then the `cols - j` tail lanes) lie inside every
        // range (caller contract).
        unsafe {
            while j + 16 <= cols {
                let mut v = _mm512_loadu_ps(acc.add(j));
                if let Some(b) = bias {
                    v = _mm512_add_ps(v, _mm512_loadu_ps(b.add(j)));
                }
                if let Some(r) = res {
                    let h = _mm256_loadu_si256(r.add(j) as *const __m256i);
                    v = _mm512_add_ps(v, _mm512_cvtph_ps(h));
                }
                let h = _mm512_cvtps_ph::<ROUND>(act16::<A>(v));
                _mm256_storeu_si256(dst.add(j) as *mut __m256i, h);
                j += 16;
            }
            if j < cols {
                let l = cols - j;
                let mut v = ld_f16(acc.add(j), l);
                if let Some(b) = bias {
                    v = _mm512_add_ps(v, ld_f16(b.add(j), l));
                }
                if let Some(r) = res {
                    v = _mm512_add_ps(v, ld_h16(r.add(j), l));
                }
                st_h16(dst.add(j), act16::<A>(v), l);
            }
        }
    }

    /// See [`super::store_row`].
    ///
    /// # Safety
    /// As [`super::store_row`], AVX2/FMA/F16C available.
    #[target_feature(enable = "avx2,fma,f16c")]
    pub unsafe fn store_row_f16c(
        acc: *const f32,
        cols: usize,
        bias: Option<*const f32>,
        res: Option<*const f16>,
        act: Activation,
        dst: *mut f16,
    ) {
        let mut j = 0;
        while j < cols {
            let l = (cols - j).min(8);
            // SAFETY: lanes `j..j + l` lie inside every range (caller contract).
            unsafe {
                let mut v = ld_f8(acc.add(j), l);
                if let Some(b) = bias {
                    v = _mm256_add_ps(v, ld_f8(b.add(j), l));
                }
                if let Some(r) = res {
                    v = _mm256_add_ps(v, ld_h8(r.add(j), l));
                }
                st_h8(dst.add(j), act8(v, act), l);
            }
            j += l;
        }
    }
}

/// Test and benchmark helpers for f16 kernels.
pub mod testing {
    use half::f16;

    /// Rounds every value to f16.
    pub fn to_f16(x: &[f32]) -> Vec<f16> {
        x.iter().map(|&v| f16::from_f32(v)).collect()
    }

    /// The f16 error measure: `max |got - want| / max |want|` (`max |want|` floored at
    /// `1e-6` so an all-zero reference does not divide by zero).
    pub fn rel_err_f16(got: &[f16], want: &[f16]) -> f32 {
        assert_eq!(got.len(), want.len());
        let mut num = 0f32;
        let mut den = 0f32;
        for (g, w) in got.iter().zip(want) {
            let (g, w) = (g.to_f32(), w.to_f32());
            if g.is_nan() != w.is_nan() {
                return f32::INFINITY;
            }
            if !w.is_nan() {
                num = num.max((g - w).abs());
                den = den.max(w.abs());
            }
        }
        num / den.max(1e-6)
    }
}
