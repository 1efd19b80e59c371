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
//! A fused hardswish or hardsigmoid ([`QAct`]) runs in f32 between the scaling and the
//! clamp, on `u = f32(acc) * mult[n]` (the pre-activation in units of the output scale
//! `s`): hardswish `u * min(max(u + 3/s, 0), 6/s) * (s/6)`, hardsigmoid
//! `min(max(u + 3/s, 0), 6/s) * (1/6)`, each operation rounded in this order (no FMA), so
//! the output rounds once, from the exact activation of the scaled accumulator.
//!
//! A fused residual (`out = act(conv(x) + r)`, r a u8 tensor of scale `s_r` and zero
//! point `z_r`) adds `f32(r - z_r) * rmult` (`rmult = s_r / s`) to the scaled
//! accumulator before the activation: `u = f32(acc) * mult[n] + f32(r - z_r) * rmult`,
//! one rounding for the convolution and the add together.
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

/// A nonlinearity fused into the requantisation, evaluated in f32 before rounding.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum QAct {
    /// None (ReLU is the clamp range, not an activation here).
    Identity,
    /// `x * relu6(x + 3) / 6`.
    HardSwish,
    /// `relu6(x + 3) / 6`.
    HardSigmoid,
}

/// A [`QAct`] with its constants in output units: `c3 = 3/s`, `c6 = 6/s`, and the
/// final factor `k` (`s/6` for hardswish, `1/6` for hardsigmoid).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ActK {
    /// Which activation.
    pub act: QAct,
    c3: f32,
    c6: f32,
    k: f32,
}

impl ActK {
    /// No activation.
    pub const IDENTITY: ActK = ActK {
        act: QAct::Identity,
        c3: 0.0,
        c6: 0.0,
        k: 1.0,
    };

    /// `act` for an output of scale `out_scale` (finite, > 0).
    pub fn new(act: QAct, out_scale: f32) -> ActK {
        let s = out_scale as f64;
        let k = match act {
            QAct::Identity => return ActK::IDENTITY,
            QAct::HardSwish => s / 6.0,
            QAct::HardSigmoid => 1.0 / 6.0,
        };
        ActK {
            act,
            c3: (3.0 / s) as f32,
            c6: (6.0 / s) as f32,
            k: k as f32,
        }
    }

    /// The activation of the scaled accumulator `u`: the definition the SIMD paths
    /// match bit for bit.
    #[inline]
    pub fn apply(self, u: f32) -> f32 {
        match self.act {
            QAct::Identity => u,
            QAct::HardSwish => u * (u + self.c3).max(0.0).min(self.c6) * self.k,
            QAct::HardSigmoid => (u + self.c3).max(0.0).min(self.c6) * self.k,
        }
    }
}

/// Output quantisation of a layer: per-output-channel multipliers, the output zero point,
/// the clamp range (a fused ReLU or ReLU6 is a tighter range) and a fused activation.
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
    act: ActK,
    /// Residual zero point and multiplier.
    residual: Option<(u8, f32)>,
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
            act: ActK::IDENTITY,
            residual: None,
        }
    }

    /// The same requantisation with a residual of zero point `zp` and scale `rmult`
    /// times the output's added before the activation (kernels then need the residual
    /// tensor).
    pub fn with_residual(mut self, zp: u8, rmult: f32) -> QRequant {
        assert!(
            rmult.is_finite(),
            "requant: residual multiplier must be finite"
        );
        self.residual = Some((zp, rmult));
        self
    }

    /// The residual's zero point and multiplier, when one is fused.
    #[inline]
    pub fn residual(&self) -> Option<(u8, f32)> {
        self.residual
    }

    /// The same requantisation with `act` fused before the rounding; `out_scale` is the
    /// output's scale (the one the multipliers divide by).
    pub fn with_act(mut self, act: QAct, out_scale: f32) -> QRequant {
        self.act = ActK::new(act, out_scale);
        self
    }

    /// The fused activation and its constants.
    #[inline]
    pub fn act(&self) -> ActK {
        self.act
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

    /// Requantises `acc` for channel `ch`: [`requantize_ref`] with the fused activation
    /// applied to the scaled value before the clamp. Without residual only.
    #[inline]
    pub fn apply(&self, acc: i32, ch: usize) -> u8 {
        debug_assert!(self.residual.is_none(), "requant: residual byte missing");
        self.apply_res(acc, ch, 0)
    }

    /// As [`QRequant::apply`], adding residual byte `r` when a residual is fused (`r`
    /// is ignored otherwise): the definition every SIMD epilogue matches.
    #[inline]
    pub fn apply_res(&self, acc: i32, ch: usize, r: u8) -> u8 {
        self.epi().apply(acc, self.mult[ch], r)
    }

    /// The epilogue constants but the multipliers.
    #[inline]
    pub(crate) fn epi(&self) -> Epi {
        let (lo, hi, zp) = self.bounds();
        Epi {
            lo,
            hi,
            zp,
            act: self.act,
            res: self.residual,
        }
    }

    /// `(lo, hi, zp)`: the f32 clamp bounds and the zero point the SIMD epilogues use.
    #[inline]
    pub(crate) fn bounds(&self) -> (f32, f32, i32) {
        clamp_bounds(self.out_zp, self.qmin, self.qmax)
    }
}

/// A requantisation's constants except the per-channel multipliers: what a kernel's
/// epilogue needs besides the multiplier of each column.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Epi {
    pub lo: f32,
    pub hi: f32,
    pub zp: i32,
    pub act: ActK,
    pub res: Option<(u8, f32)>,
}

impl Epi {
    /// The definition ([`QRequant::apply_res`]) for multiplier `mult`.
    #[inline]
    pub(crate) fn apply(self, acc: i32, mult: f32, r: u8) -> u8 {
        let mut u = acc as f32 * mult;
        if let Some((rzp, rmult)) = self.res {
            u += (r as i32 - rzp as i32) as f32 * rmult;
        }
        quantize_scaled_ref(self.act.apply(u), self.lo, self.hi, self.zp)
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
    act: QAct,
    c3: __m512,
    c6: __m512,
    k: __m512,
    res: bool,
    rzp: __m512i,
    rmult: __m512,
}

#[cfg(target_arch = "x86_64")]
impl Rq512 {
    #[inline]
    #[target_feature(enable = "avx512f")]
    pub(crate) fn new(lo: f32, hi: f32, zp: i32) -> Rq512 {
        Rq512::with_act(lo, hi, zp, ActK::IDENTITY)
    }

    /// With a fused activation (see [`ActK::apply`]).
    #[inline]
    #[target_feature(enable = "avx512f")]
    pub(crate) fn with_act(lo: f32, hi: f32, zp: i32, a: ActK) -> Rq512 {
        Rq512 {
            lo: _mm512_set1_ps(lo),
            hi: _mm512_set1_ps(hi),
            zp: _mm512_set1_epi32(zp),
            act: a.act,
            c3: _mm512_set1_ps(a.c3),
            c6: _mm512_set1_ps(a.c6),
            k: _mm512_set1_ps(a.k),
            res: false,
            rzp: _mm512_setzero_si512(),
            rmult: _mm512_setzero_ps(),
        }
    }

    /// From a kernel's epilogue constants (activation and residual).
    #[inline]
    #[target_feature(enable = "avx512f")]
    pub(crate) fn from_epi(e: Epi) -> Rq512 {
        let mut r = Rq512::with_act(e.lo, e.hi, e.zp, e.act);
        if let Some((zp, m)) = e.res {
            r.res = true;
            r.rzp = _mm512_set1_epi32(zp as i32);
            r.rmult = _mm512_set1_ps(m);
        }
        r
    }

    /// [`ActK::apply`] on 16 lanes, the same operations in the same order.
    #[inline]
    #[target_feature(enable = "avx512f")]
    pub(crate) fn act(self, u: __m512) -> __m512 {
        let gate = || {
            let t = _mm512_max_ps(_mm512_add_ps(u, self.c3), _mm512_setzero_ps());
            _mm512_min_ps(t, self.c6)
        };
        match self.act {
            QAct::Identity => u,
            QAct::HardSwish => _mm512_mul_ps(_mm512_mul_ps(u, gate()), self.k),
            QAct::HardSigmoid => _mm512_mul_ps(gate(), self.k),
        }
    }

    /// Clamps, rounds and offsets 16 scaled values; returns 16 bytes.
    #[inline]
    #[target_feature(enable = "avx512f")]
    pub(crate) fn quantize(self, y: __m512) -> __m128i {
        // In qmin..=qmax after the add, so the truncating narrow is exact.
        _mm512_cvtepi32_epi8(self.quantize_i32(y))
    }

    /// Clamps, rounds and offsets 16 scaled values; returns 16 i32 in `qmin..=qmax`.
    #[inline]
    #[target_feature(enable = "avx512f")]
    pub(crate) fn quantize_i32(self, y: __m512) -> __m512i {
        let y = _mm512_min_ps(_mm512_max_ps(y, self.lo), self.hi);
        let q = _mm512_cvt_roundps_epi32::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(y);
        _mm512_add_epi32(q, self.zp)
    }

    /// Requantises 16 accumulators with 16 multipliers (and the fused activation);
    /// returns 16 bytes.
    #[inline]
    #[target_feature(enable = "avx512f")]
    pub(crate) fn requant(self, acc: __m512i, mult: __m512) -> __m128i {
        self.quantize(self.act(_mm512_mul_ps(_mm512_cvtepi32_ps(acc), mult)))
    }

    /// [`Rq512::requant`] with the fused residual, whose bytes for the `mask` lanes are
    /// read at `r` when one is fused (`r` is not touched otherwise).
    ///
    /// # Safety
    /// With a residual, the masked lanes of `r` are readable.
    #[inline]
    #[target_feature(enable = "avx512f,avx512bw,avx512vl")]
    pub(crate) unsafe fn requant_res(
        self,
        acc: __m512i,
        mult: __m512,
        r: *const u8,
        mask: __mmask16,
    ) -> __m128i {
        let mut u = _mm512_mul_ps(_mm512_cvtepi32_ps(acc), mult);
        if self.res {
            // SAFETY: caller.
            let b = unsafe { _mm_maskz_loadu_epi8(mask, r.cast()) };
            let d = _mm512_sub_epi32(_mm512_cvtepu8_epi32(b), self.rzp);
            u = _mm512_add_ps(u, _mm512_mul_ps(_mm512_cvtepi32_ps(d), self.rmult));
        }
        self.quantize(self.act(u))
    }
}

/// Constants of the AVX2 epilogue.
#[cfg(target_arch = "x86_64")]
#[derive(Clone, Copy)]
pub(crate) struct Rq256 {
    pub lo: __m256,
    pub hi: __m256,
    pub zp: __m256i,
    act: QAct,
    c3: __m256,
    c6: __m256,
    k: __m256,
    res: bool,
    rzp: __m256i,
    rmult: __m256,
}

#[cfg(target_arch = "x86_64")]
impl Rq256 {
    #[inline]
    #[target_feature(enable = "avx2")]
    pub(crate) fn new(lo: f32, hi: f32, zp: i32) -> Rq256 {
        Rq256::with_act(lo, hi, zp, ActK::IDENTITY)
    }

    /// With a fused activation (see [`ActK::apply`]).
    #[inline]
    #[target_feature(enable = "avx2")]
    pub(crate) fn with_act(lo: f32, hi: f32, zp: i32, a: ActK) -> Rq256 {
        Rq256 {
            lo: _mm256_set1_ps(lo),
            hi: _mm256_set1_ps(hi),
            zp: _mm256_set1_epi32(zp),
            act: a.act,
            c3: _mm256_set1_ps(a.c3),
            c6: _mm256_set1_ps(a.c6),
            k: _mm256_set1_ps(a.k),
            res: false,
            rzp: _mm256_setzero_si256(),
            rmult: _mm256_setzero_ps(),
        }
    }

    /// From a kernel's epilogue constants (activation and residual).
    #[inline]
    #[target_feature(enable = "avx2")]
    pub(crate) fn from_epi(e: Epi) -> Rq256 {
        let mut r = Rq256::with_act(e.lo, e.hi, e.zp, e.act);
        if let Some((zp, m)) = e.res {
            r.res = true;
            r.rzp = _mm256_set1_epi32(zp as i32);
            r.rmult = _mm256_set1_ps(m);
        }
        r
    }

    /// [`ActK::apply`] on 8 lanes, the same operations in the same order.
    #[inline]
    #[target_feature(enable = "avx2")]
    pub(crate) fn act(self, u: __m256) -> __m256 {
        let gate = || {
            let t = _mm256_max_ps(_mm256_add_ps(u, self.c3), _mm256_setzero_ps());
            _mm256_min_ps(t, self.c6)
        };
        match self.act {
            QAct::Identity => u,
            QAct::HardSwish => _mm256_mul_ps(_mm256_mul_ps(u, gate()), self.k),
            QAct::HardSigmoid => _mm256_mul_ps(gate(), self.k),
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

    /// Requantises 8 accumulators with 8 multipliers, the fused activation and the
    /// fused residual, whose first `n` (<= 8) bytes are read at `r` when one is fused
    /// (`r` is not touched otherwise); returns them in the low 8 bytes.
    ///
    /// # Safety
    /// With a residual, `n` bytes at `r` are readable.
    #[inline]
    #[target_feature(enable = "avx2")]
    pub(crate) unsafe fn requant_res(
        self,
        acc: __m256i,
        mult: __m256,
        r: *const u8,
        n: usize,
    ) -> __m128i {
        let mut u = _mm256_mul_ps(_mm256_cvtepi32_ps(acc), mult);
        if self.res {
            let mut buf = [0u8; 8];
            // SAFETY: caller (`n <= 8` bytes at `r`).
            unsafe { std::ptr::copy_nonoverlapping(r, buf.as_mut_ptr(), n.min(8)) };
            // SAFETY: `buf` holds 8 bytes.
            let b = unsafe { _mm_loadl_epi64(buf.as_ptr().cast()) };
            let d = _mm256_sub_epi32(_mm256_cvtepu8_epi32(b), self.rzp);
            u = _mm256_add_ps(u, _mm256_mul_ps(_mm256_cvtepi32_ps(d), self.rmult));
        }
        self.quantize(self.act(u))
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

/// Test helper: cycles through the fused activations by case number.
#[cfg(test)]
pub(crate) fn test_act(case: u64) -> QAct {
    [QAct::Identity, QAct::HardSwish, QAct::HardSigmoid][(case % 3) as usize]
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
        let resid: Vec<u8> = (0..accs.len() + 16).map(|i| (i * 89 % 256) as u8).collect();
        for &(mult, zp, qmin, qmax) in &[
            (0.01f32, 128u8, 0u8, 255u8),
            (0.5, 0, 0, 255),
            (1.0 / 3.0, 255, 0, 255),
            (7.5, 100, 100, 180),
            (1e-6, 3, 0, 255),
        ] {
            for (case, &s) in [0.05f32, 0.05, 0.05, 1e-3, 1e-3, 0.7].iter().enumerate() {
                let mut rq =
                    QRequant::new(&[mult; 16], zp, qmin, qmax).with_act(test_act(case as u64), s);
                if case % 2 == 1 {
                    rq = rq.with_residual(37 * case as u8, 0.3 + case as f32);
                }
                for (ci, chunk) in accs.chunks(16).enumerate() {
                    let mut a = [0i32; 16];
                    a[..chunk.len()].copy_from_slice(chunk);
                    let r = &resid[ci..ci + 16];
                    let n = 16 - ci % 9;
                    let want: Vec<u8> = (0..16).map(|i| rq.apply_res(a[i], 0, r[i])).collect();
                    if Isa::Avx512.is_supported() {
                        let mut got = [0u8; 16];
                        // SAFETY: AVX-512F/BW/VL are present (checked above); `a` holds 16
                        // i32, `r` 16 bytes (`n` read) and `got` 16 bytes.
                        unsafe {
                            let q = Rq512::from_epi(rq.epi());
                            let v = q.requant_res(
                                _mm512_loadu_si512(a.as_ptr().cast()),
                                _mm512_set1_ps(mult),
                                r.as_ptr(),
                                ((1u32 << n) - 1) as u16,
                            );
                            _mm_storeu_si128(got.as_mut_ptr().cast(), v);
                        }
                        assert_eq!(&got[..n], &want[..n]);
                        if rq.residual().is_none() {
                            let mut all = [0u8; 16];
                            // SAFETY: as above, no residual read.
                            unsafe {
                                let q = Rq512::from_epi(rq.epi());
                                let v = q.requant(
                                    _mm512_loadu_si512(a.as_ptr().cast()),
                                    _mm512_set1_ps(mult),
                                );
                                _mm_storeu_si128(all.as_mut_ptr().cast(), v);
                            }
                            assert_eq!(&all[..], &want[..]);
                        }
                    }
                    if Isa::Avx2.is_supported() {
                        let mut got = [0u8; 16];
                        // SAFETY: AVX2 is present; each half reads 8 i32 of `a` and up to 8
                        // bytes of `r`, writes 8 bytes.
                        unsafe {
                            let q = Rq256::from_epi(rq.epi());
                            for h in 0..2 {
                                let v = q.requant_res(
                                    _mm256_loadu_si256(a.as_ptr().add(8 * h).cast()),
                                    _mm256_set1_ps(mult),
                                    r.as_ptr().add(8 * h),
                                    (n - 8 * h).min(8),
                                );
                                _mm_storel_epi64(got.as_mut_ptr().add(8 * h).cast(), v);
                            }
                        }
                        assert_eq!(&got[..n], &want[..n]);
                    }
                }
            }
        }
    }

    #[test]
    fn fused_activations_follow_their_definitions() {
        // Output scale 0.05, zero point 8 (hardswish's -0.375 is code 0.5 -> 0).
        let s = 0.05f32;
        let rq = QRequant::new(&[1.0], 8, 0, 255).with_act(QAct::HardSwish, s);
        for acc in -200..200 {
            let x = acc as f32 * s;
            let want = x * (x + 3.0).clamp(0.0, 6.0) / 6.0;
            let got = s * (rq.apply(acc, 0) as f32 - 8.0);
            assert!(
                (got - want.max(-8.0 * s)).abs() <= s / 2.0 + 1e-6,
                "{acc}: {got} vs {want}"
            );
        }
        let rq = QRequant::new(&[1.0], 0, 0, 255).with_act(QAct::HardSigmoid, 1.0 / 255.0);
        assert_eq!(rq.apply(-10_000, 0), 0);
        assert_eq!(rq.apply(10_000, 0), 255);
        // x = 0 gives 1/2 (127.5 codes, a tie up to f32 rounding of 3/s).
        assert!((127..=128).contains(&rq.apply(0, 0)));
        // x = 1.5: 0.75, code 191.25 -> 191.
        assert_eq!(rq.apply(383, 0), 191);
    }
}
