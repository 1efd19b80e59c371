//! Which f16 kernel path to run, chosen from the engine's [`Isa`] cap.
//!
//! f16 tensors are stored as IEEE half everywhere; what differs is where the math
//! happens. With AVX512-FP16 the GEMM accumulates natively in half (`vfmadd231ph`,
//! 32 lanes per zmm) in bounded chunks (too inexact for the MobileNetV3 bound, so
//! plans do not use it there) and the depthwise convolution runs natively in half
//! (plans use it for layers of 32 channels or more); with AMX-BF16 the GEMMs and implicit-GEMM convolutions split
//! each half exactly into bf16 `hi + lo` and run `hi*hi + hi*lo + lo*hi` on the tile
//! unit with f32 accumulation (`AmxBf16x3`, what plans use there); everywhere else a
//! kernel widens to f32 in registers (`vcvtph2ps`), computes in f32 and narrows once
//! at the store.
//!
//! Like [`Isa`], a [`HalfPath`] is decided once by the engine and handed to the
//! kernels; kernels never detect features on their own. Every public kernel asserts
//! [`HalfPath::is_supported`] before entering `target_feature` code, because running
//! such code on a CPU without the feature is undefined behaviour.

// Kernel signatures mirror the f32 kernels: raw slices, views, strides, a range.
#![allow(clippy::too_many_arguments)]
// The AVX-512 (Rust 1.89) and AVX512-FP16 (1.94) intrinsics are newer than the
// workspace's declared `rust-version` (1.80); this crate needs the toolchain it is
// built with (1.95), and the MSRV bump belongs to the workspace manifest.
#![allow(clippy::incompatible_msrv)]

use crate::amx::{amx_allowed, amx_bf16_usable};
use crate::Isa;
use std::fmt;

/// An f16 kernel path, ordered from least to most capable.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum HalfPath {
    /// Portable Rust: `half` crate conversions, f32 math.
    Scalar,
    /// x86-64 AVX2 + FMA + F16C: `vcvtph2ps` to f32, f32 FMA, one `vcvtps2ph` per store.
    F16c,
    /// x86-64 AVX-512F/BW/VL: 16-lane `vcvtph2ps` to f32, f32 FMA.
    Avx512,
    /// x86-64 AVX512-FP16: native half FMA (`vfmadd231ph`) with chunked f32 sums.
    Avx512Fp16,
    /// x86-64 AMX-BF16 (+ AVX512-BF16): GEMMs and implicit-GEMM convolutions on the
    /// tile unit, each f16 operand split exactly into bf16 `hi + lo` and multiplied as
    /// `hi*hi + hi*lo + lo*hi` in f32 (`tdpbf16ps`, [`crate::gemm_f16_amx`]); every
    /// other kernel runs its `Avx512` code.
    AmxBf16x3,
}

/// Whether this CPU has AVX512-FP16 (with the F/BW/VL subsets its kernels also use).
pub fn has_avx512_fp16() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx512fp16")
            && std::arch::is_x86_feature_detected!("avx512f")
            && std::arch::is_x86_feature_detected!("avx512bw")
            && std::arch::is_x86_feature_detected!("avx512vl")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// Whether this CPU has AVX512-BF16 (`vcvtneps2bf16`, the AMX path's A split).
pub fn has_avx512_bf16() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx512bf16")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

impl HalfPath {
    /// Every path, in increasing order.
    pub const ALL: [HalfPath; 5] = [
        HalfPath::Scalar,
        HalfPath::F16c,
        HalfPath::Avx512,
        HalfPath::Avx512Fp16,
        HalfPath::AmxBf16x3,
    ];

    /// The best f16 path under an ISA cap: `Avx512` becomes `AmxBf16x3` when the CPU
    /// and OS can run AMX-BF16 and [`amx_allowed`] (no `EDGELPR_ISA` cap below
    /// `amx`), else `Avx512Fp16` when the CPU has AVX512-FP16; `Avx2` means F16C
    /// (which [`Isa::detect`] requires for `Avx2`).
    pub fn best_for(isa: Isa) -> HalfPath {
        let p = match isa {
            Isa::Scalar => HalfPath::Scalar,
            Isa::Avx2 => HalfPath::F16c,
            Isa::Avx512 if amx_allowed() && HalfPath::AmxBf16x3.is_supported() => {
                HalfPath::AmxBf16x3
            }
            Isa::Avx512 if has_avx512_fp16() => HalfPath::Avx512Fp16,
            Isa::Avx512 => HalfPath::Avx512,
        };
        if p.is_supported() {
            p
        } else {
            HalfPath::Scalar
        }
    }

    /// The ISA level this path needs.
    pub fn isa(self) -> Isa {
        match self {
            HalfPath::Scalar => Isa::Scalar,
            HalfPath::F16c => Isa::Avx2,
            HalfPath::Avx512 | HalfPath::Avx512Fp16 | HalfPath::AmxBf16x3 => Isa::Avx512,
        }
    }

    /// Whether this CPU can run `self`.
    pub fn is_supported(self) -> bool {
        match self {
            HalfPath::Avx512Fp16 => Isa::Avx512.is_supported() && has_avx512_fp16(),
            HalfPath::AmxBf16x3 => {
                Isa::Avx512.is_supported() && has_avx512_bf16() && amx_bf16_usable()
            }
            p => p.isa().is_supported(),
        }
    }

    /// The paths this CPU supports, in increasing order (tests run each).
    pub fn supported() -> Vec<HalfPath> {
        HalfPath::ALL
            .into_iter()
            .filter(|p| p.is_supported())
            .collect()
    }

    /// Lower-case name (`scalar`, `f16c`, `avx512`, `avx512fp16`, `amxbf16x3`).
    pub fn name(self) -> &'static str {
        match self {
            HalfPath::Scalar => "scalar",
            HalfPath::F16c => "f16c",
            HalfPath::Avx512 => "avx512",
            HalfPath::Avx512Fp16 => "avx512fp16",
            HalfPath::AmxBf16x3 => "amxbf16x3",
        }
    }

    /// Panics (an engine bug) when the CPU cannot run this path: every public f16
    /// kernel calls this before it enters `target_feature` code.
    #[inline]
    pub fn assert_supported(self) {
        assert!(
            self.is_supported(),
            "f16 path {self} is not supported by this CPU"
        );
    }
}

impl fmt::Display for HalfPath {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn f16_best_for_respects_the_cap() {
        assert_eq!(HalfPath::best_for(Isa::Scalar), HalfPath::Scalar);
        for isa in Isa::supported() {
            let p = HalfPath::best_for(isa);
            assert!(p.isa() <= isa, "{p} exceeds cap {isa}");
            assert!(p.is_supported());
        }
        if HalfPath::AmxBf16x3.is_supported() && amx_allowed() {
            assert_eq!(HalfPath::best_for(Isa::Avx512), HalfPath::AmxBf16x3);
        } else if Isa::Avx512.is_supported() && has_avx512_fp16() {
            assert_eq!(HalfPath::best_for(Isa::Avx512), HalfPath::Avx512Fp16);
        }
        assert_eq!(HalfPath::supported()[0], HalfPath::Scalar);
    }
}
