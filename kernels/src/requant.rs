//! Requantisation: i32 accumulator -> u8 activation, the one rounding rule of every int8
//! kernel.
//!
//! Scheme (XNNPACK's qc8w "fp32" requantisation): activations are u8 asymmetric per
//! tensor (`real = scale * (q - zero_point)`), weights s8 symmetric per output channel,
//! and for output channel `n` the accumulator `acc = bias[n] + sum (a - a_zp) * w[n]`
//! (i32, wrapping) becomes
//!
//! ```text
//! y = clamp(f32(acc) * mult[n], qmin - out_zp, qmax - out_zp)   // f32, no FMA
//! q = round_half_to_even(y) + out_zp                           // in qmin..=qmax
//! ```
//!
//! with `mult[n] = a_scale * w_scale[n] / out_scale`. [`requantize_ref`] is THE
//! definition; every SIMD path does the same IEEE operations in the same order
//! (`cvtdq2ps`, `mulps`, `maxps`, `minps`, round-to-nearest-even with the rounding mode
//! given in the instruction, not read from MXCSR, then an integer add), so results are
//! bit-identical. `i32 -> f32` conversion rounds to nearest even in Rust and, under the
//! default MXCSR that Rust code never changes, in `cvtdq2ps`. The clamp happens before
//! rounding, so the rounded value is a small integer and the final add cannot leave
//! `qmin..=qmax`; the narrowing to u8 therefore never saturates. A fused ReLU is
//! `qmin = out_zp`.
//!
//! The SIMD helpers here are `#[inline]` building blocks for the kernel files.

// AVX-512 intrinsics and the `avx512*` / `avxvnni` target features are stable since
// Rust 1.89, above the workspace's declared rust-version (1.80): this module needs
// 1.89. Kernel entry points take shapes, strides and parameters explicitly, hence the
// long argument lists.
#![allow(clippy::incompatible_msrv, clippy::too_many_arguments)]

#[cfg(target_arch = "x86_64")]
use std::arch::x86_64::*;

/// Requantises one accumulator: the definition every int8 path matches bit for bit.
///
/// `mult` must be finite; `qmin <= qmax`; `out_zp` in `0..=255`.
#[inline]
pub fn requantize_ref(acc: i32, mult: f32, out_zp: i32, qmin: u8, qmax: u8) -> u8 {
    let lo = (qmin as i32 - out_zp) as f32;
    let hi = (qmax as i32 - out_zp) as f32;
    let y = (acc as f32 * mult).max(lo).min(hi);
    let q = y.round_ties_even() as i32 + out_zp;
    q.clamp(0, 255) as u8
}

/// Output quantisation of a layer: per-output-channel multipliers, the output zero point
/// and the clamp range (a fused ReLU or ReLU6 is a tighter range).
///
/// Built once at plan time. The multipliers are stored zero-padded to a multiple of 64
/// channels so the SIMD epilogues load whole vectors without a tail case.
#[derive(Clone, Debug, PartialEq)]
pub struct QRequant {
    mult: Vec<f32>,
    channels: usize,
    /// Output zero point.
    pub out_zp: u8,
    /// Smallest output value (`out_zp` for a fused ReLU).
    pub qmin: u8,
    /// Largest output value.
    pub qmax: u8,
}

impl QRequant {
    /// From per-channel multipliers `a_scale * w_scale[n] / out_scale`.
    ///
    /// Panics when a multiplier is not finite or `qmin > qmax` (engine bugs).
    pub fn new(mult: &[f32], out_zp: u8, qmin: u8, qmax: u8) -> QRequant {
        assert!(qmin <= qmax, "requant: qmin {qmin} > qmax {qmax}");
        assert!(
            mult.iter().all(|m| m.is_finite()),
            "requant: multipliers must be finite"
        );
        let mut padded = mult.to_vec();
        padded.resize(mult.len().div_ceil(64).max(1) * 64, 0.0);
        QRequant {
            mult: padded,
            channels: mult.len(),
            out_zp,
            qmin,
            qmax,
        }
    }

    /// From scales: `mult[n] = a_scale * w_scales[n] / out_scale` (computed in f64,
    /// rounded once to f32); `relu` clamps at the zero point.
    pub fn from_scales(
        a_scale: f32,
        w_scales: &[f32],
        out_scale: f32,
        out_zp: u8,
        relu: bool,
    ) -> QRequant {
        let m: Vec<f32> = w_scales
            .iter()
            .map(|&ws| (a_scale as f64 * ws as f64 / out_scale as f64) as f32)
            .collect();
        QRequant::new(&m, out_zp, if relu { out_zp } else { 0 }, 255)
    }

    /// Number of output channels.
    pub fn channels(&self) -> usize {
        self.channels
    }

    /// The multipliers (`channels()` values).
    pub fn mult(&self) -> &[f32] {
        &self.mult[..self.channels]
    }

    /// The multipliers padded with zeros to a multiple of 64.
    #[inline]
    pub(crate) fn mult_padded(&self) -> &[f32] {
        &self.mult
    }

    /// Requantises `acc` for channel `ch` with [`requantize_ref`].
    #[inline]
    pub fn apply(&self, acc: i32, ch: usize) -> u8 {
        requantize_ref(acc, self.mult[ch], self.out_zp as i32, self.qmin, self.qmax)
    }

    /// `(lo, hi, zp)`: the f32 clamp bounds and the zero point the SIMD epilogues use.
    #[inline]
    pub(crate) fn bounds(&self) -> (f32, f32, i32) {
        clamp_bounds(self.out_zp, self.qmin, self.qmax)
    }
}

/// `(qmin - zp, qmax - zp, zp)` as used by [`requantize_ref`].
#[inline]
pub(crate) fn clamp_bounds(out_zp: u8, qmin: u8, qmax: u8) -> (f32, f32, i32) {
    let zp = out_zp as i32;
    ((qmin as i32 - zp) as f32, (qmax as i32 - zp) as f32, zp)
}

/// [`requantize_ref`] on an already-scaled f32 value (the eltwise kernels compute `y` in
/// f32 themselves): clamp, round half to even, add the zero point.
#[inline]
pub(crate) fn quantize_scaled_ref(y: f32, lo: f32, hi: f32, zp: i32) -> u8 {
    let q = y.max(lo).min(hi).round_ties_even() as i32 + zp;
    q.clamp(0, 255) as u8
}

/// Constants of the AVX-512 epilogue.
#[cfg(target_arch = "x86_64")]
#[derive(Clone, Copy)]
pub(crate) struct Rq512 {
    pub lo: __m512,
    pub hi: __m512,
    pub zp: __m512i,
}

#[cfg(target_arch = "x86_64")]
impl Rq512 {
    #[inline]
    #[target_feature(enable = "avx512f")]
    pub(crate) fn new(lo: f32, hi: f32, zp: i32) -> Rq512 {
        Rq512 {
            lo: _mm512_set1_ps(lo),
            hi: _mm512_set1_ps(hi),
            zp: _mm512_set1_epi32(zp),
        }
    }

    /// Clamps, rounds and offsets 16 scaled values; returns 16 bytes.
    #[inline]
    #[target_feature(enable = "avx512f")]
    pub(crate) fn quantize(self, y: __m512) -> __m128i {
        let y = _mm512_min_ps(_mm512_max_ps(y, self.lo), self.hi);
        let q = _mm512_cvt_roundps_epi32::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(y);
        // In qmin..=qmax after the add, so the truncating narrow is exact.
        _mm512_cvtepi32_epi8(_mm512_add_epi32(q, self.zp))
    }

    /// Requantises 16 accumulators with 16 multipliers; returns 16 bytes.
    #[inline]
    #[target_feature(enable = "avx512f")]
    pub(crate) fn requant(self, acc: __m512i, mult: __m512) -> __m128i {
        self.quantize(_mm512_mul_ps(_mm512_cvtepi32_ps(acc), mult))
    }
}

/// Constants of the AVX2 epilogue.
#[cfg(target_arch = "x86_64")]
#[derive(Clone, Copy)]
pub(crate) struct Rq256 {
    pub lo: __m256,
    pub hi: __m256,
    pub zp: __m256i,
}

#[cfg(target_arch = "x86_64")]
impl Rq256 {
    #[inline]
    #[target_feature(enable = "avx2")]
    pub(crate) fn new(lo: f32, hi: f32, zp: i32) -> Rq256 {
        Rq256 {
            lo: _mm256_set1_ps(lo),
            hi: _mm256_set1_ps(hi),
            zp: _mm256_set1_epi32(zp),
        }
    }

    /// Clamps, rounds and offsets 8 scaled values; returns 8 i32 in `qmin..=qmax`.
    #[inline]
    #[target_feature(enable = "avx2")]
    pub(crate) fn quantize_i32(self, y: __m256) -> __m256i {
        let y = _mm256_min_ps(_mm256_max_ps(y, self.lo), self.hi);
        // Round with the mode in the immediate (not MXCSR); the conversion of an
        // integral value is then exact.
        let y = _mm256_round_ps::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(y);
        _mm256_add_epi32(_mm256_cvtps_epi32(y), self.zp)
    }

    /// Clamps, rounds and offsets 8 scaled values; returns them in the low 8 bytes.
    #[inline]
    #[target_feature(enable = "avx2")]
    pub(crate) fn quantize(self, y: __m256) -> __m128i {
        narrow8(self.quantize_i32(y))
    }

    /// Requantises 8 accumulators with 8 multipliers; returns them in the low 8 bytes.
    #[inline]
    #[target_feature(enable = "avx2")]
    pub(crate) fn requant(self, acc: __m256i, mult: __m256) -> __m128i {
        self.quantize(_mm256_mul_ps(_mm256_cvtepi32_ps(acc), mult))
    }
}

/// 8 i32 in `0..=255` -> 8 bytes (low half of the result).
#[cfg(target_arch = "x86_64")]
#[inline]
#[target_feature(enable = "avx2")]
pub(crate) fn narrow8(q: __m256i) -> __m128i {
    let w = _mm_packs_epi32(_mm256_castsi256_si128(q), _mm256_extracti128_si256::<1>(q));
    _mm_packus_epi16(w, w)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reference_rounds_half_to_even_and_clamps() {
        // 2.5 -> 2, 3.5 -> 4, -2.5 -> -2 (then + zp).
        assert_eq!(requantize_ref(5, 0.5, 10, 0, 255), 12);
        assert_eq!(requantize_ref(7, 0.5, 10, 0, 255), 14);
        assert_eq!(requantize_ref(-5, 0.5, 10, 0, 255), 8);
        // Saturation at both ends, and a ReLU clamp at the zero point.
        assert_eq!(requantize_ref(i32::MAX, 1.0, 0, 0, 255), 255);
        assert_eq!(requantize_ref(i32::MIN, 1.0, 255, 0, 255), 0);
        assert_eq!(requantize_ref(-100, 1.0, 128, 128, 255), 128);
        assert_eq!(requantize_ref(100, 1e30, 0, 3, 200), 200);
        assert_eq!(requantize_ref(0, 1.0, 77, 0, 255), 77);
    }

    #[cfg(target_arch = "x86_64")]
    #[test]
    fn simd_epilogues_match_reference() {
        use crate::Isa;
        let accs: Vec<i32> = (-4000..4000)
            .map(|i| i * 37 + (i % 7))
            .chain([i32::MIN, i32::MAX, 0, 1, -1, 1 << 24, (1 << 24) + 1])
            .collect();
        for &(mult, zp, qmin, qmax) in &[
            (0.01f32, 128u8, 0u8, 255u8),
            (0.5, 0, 0, 255),
            (1.0 / 3.0, 255, 0, 255),
            (7.5, 100, 100, 180),
            (1e-6, 3, 0, 255),
        ] {
            let rq = QRequant::new(&[mult; 16], zp, qmin, qmax);
            let (lo, hi, z) = rq.bounds();
            for chunk in accs.chunks(16) {
                let mut a = [0i32; 16];
                a[..chunk.len()].copy_from_slice(chunk);
                let want: Vec<u8> = a.iter().map(|&x| rq.apply(x, 0)).collect();
                if Isa::Avx512.is_supported() {
                    let mut got = [0u8; 16];
                    // SAFETY: AVX-512F is present (checked above); `a` holds 16 i32 and
                    // `got` 16 bytes.
                    unsafe {
                        let r = Rq512::new(lo, hi, z);
                        let v =
                            r.requant(_mm512_loadu_si512(a.as_ptr().cast()), _mm512_set1_ps(mult));
                        _mm_storeu_si128(got.as_mut_ptr().cast(), v);
                    }
                    assert_eq!(&got[..], &want[..]);
                }
                if Isa::Avx2.is_supported() {
                    let mut got = [0u8; 16];
                    // SAFETY: AVX2 is present; each half reads 8 i32 of `a`, writes 8 bytes.
                    unsafe {
                        let r = Rq256::new(lo, hi, z);
                        for h in 0..2 {
                            let v = r.requant(
                                _mm256_loadu_si256(a.as_ptr().add(8 * h).cast()),
                                _mm256_set1_ps(mult),
                            );
                            _mm_storel_epi64(got.as_mut_ptr().add(8 * h).cast(), v);
                        }
                    }
                    assert_eq!(&got[..], &want[..]);
                }
            }
        }
    }
}
