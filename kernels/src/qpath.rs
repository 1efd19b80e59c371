//! Kernel path selection for the int8 (u8 activation x s8 weight) kernels.
//!
//! [`Isa`] is too coarse for int8: the dot-product instruction that matters
//! (`vpdpbusd`, u8 x s8 -> i32, four products per lane) exists as AVX-512 VNNI (zmm)
//! and as AVX-VNNI (ymm, VEX-encoded, on CPUs that may lack AVX-512). The engine picks a
//! [`QPath`] once, at plan time, with [`QPath::best_for`] (capped by its [`Isa`]) and
//! hands it to every int8 kernel call; kernels never detect features themselves, so
//! tests can run every supported path in one process.

use crate::Isa;
use std::fmt;

/// Whether this CPU has AVX-512 F/BW/VL plus VNNI (zmm `vpdpbusd`).
pub fn has_avx512_vnni() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx512f")
            && std::arch::is_x86_feature_detected!("avx512bw")
            && std::arch::is_x86_feature_detected!("avx512vl")
            && std::arch::is_x86_feature_detected!("avx512vnni")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// Whether this CPU has AVX2 plus AVX-VNNI (VEX ymm `vpdpbusd`).
pub fn has_avx_vnni() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx2")
            && std::arch::is_x86_feature_detected!("avxvnni")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// Which int8 kernel family runs. Every path is bit-exact against the scalar references.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum QPath {
    /// Plain Rust.
    Scalar,
    /// AVX2: u8 and s8 widened to i16, `vpmaddwd` into i32 (exact; see `qgemm_u8s8`).
    Avx2,
    /// AVX2 + AVX-VNNI: ymm `vpdpbusd`.
    AvxVnni,
    /// AVX-512 F/BW/VL + VNNI: zmm `vpdpbusd`.
    Avx512Vnni,
    /// AVX-512 VNNI plus AMX-INT8: the GEMM and dense-convolution kernels run on the
    /// tile unit (`tdpbusd`, see `qgemm_u8s8_amx`); every other int8 kernel runs its
    /// AVX-512 VNNI code.
    Amx,
}

impl QPath {
    /// Every path, in increasing order.
    pub const ALL: [QPath; 5] = [
        QPath::Scalar,
        QPath::Avx2,
        QPath::AvxVnni,
        QPath::Avx512Vnni,
        QPath::Amx,
    ];

    /// Whether this CPU can run `self`.
    pub fn is_supported(self) -> bool {
        match self {
            QPath::Scalar => true,
            QPath::Avx2 => Isa::Avx2.is_supported(),
            QPath::AvxVnni => Isa::Avx2.is_supported() && has_avx_vnni(),
            QPath::Avx512Vnni => Isa::Avx512.is_supported() && has_avx512_vnni(),
            QPath::Amx => QPath::Avx512Vnni.is_supported() && crate::amx::amx_int8_usable(),
        }
    }

    /// The paths this CPU supports, in increasing order (tests run each).
    pub fn supported() -> Vec<QPath> {
        QPath::ALL
            .into_iter()
            .filter(|p| p.is_supported())
            .collect()
    }

    /// The best path allowed by the cap `isa` on this CPU: `Scalar` for a scalar cap;
    /// AVX-VNNI or else AVX2 for an AVX2 cap; for an AVX-512 cap, AMX when the CPU and
    /// OS have it and `EDGELPR_ISA` does not exclude it ([`crate::amx::amx_allowed`]),
    /// else AVX-512 VNNI when the CPU has it, else the best AVX2-class path.
    pub fn best_for(isa: Isa) -> QPath {
        let isa = isa.min(Isa::detect());
        if isa >= Isa::Avx512 && crate::amx::amx_allowed() && QPath::Amx.is_supported() {
            return QPath::Amx;
        }
        if isa >= Isa::Avx512 && QPath::Avx512Vnni.is_supported() {
            return QPath::Avx512Vnni;
        }
        if isa >= Isa::Avx2 {
            if QPath::AvxVnni.is_supported() {
                return QPath::AvxVnni;
            }
            if QPath::Avx2.is_supported() {
                return QPath::Avx2;
            }
        }
        QPath::Scalar
    }

    /// Lower-case name.
    pub fn name(self) -> &'static str {
        match self {
            QPath::Scalar => "scalar",
            QPath::Avx2 => "avx2",
            QPath::AvxVnni => "avxvnni",
            QPath::Avx512Vnni => "avx512vnni",
            QPath::Amx => "amx",
        }
    }

    /// The SIMD width class the non-GEMM int8 kernels (depthwise, eltwise) use on this
    /// path: they need no VNNI, so `AvxVnni` runs the AVX2 code and `Avx512Vnni` the
    /// AVX-512BW code.
    pub(crate) fn vector_class(self) -> Isa {
        match self {
            QPath::Scalar => Isa::Scalar,
            QPath::Avx2 | QPath::AvxVnni => Isa::Avx2,
            QPath::Avx512Vnni | QPath::Amx => Isa::Avx512,
        }
    }

    /// The vector path of the kernels that have no tile code (depthwise, stem,
    /// elementwise, the GEMM's row tiles): `Amx` runs AVX-512 VNNI, others themselves.
    pub(crate) fn vector_path(self) -> QPath {
        match self {
            QPath::Amx => QPath::Avx512Vnni,
            p => p,
        }
    }

    /// Panics (an engine bug) when the CPU cannot run this path: the kernels rely on it
    /// for the soundness of their `target_feature` calls.
    #[inline]
    pub(crate) fn assert_supported(self) {
        assert!(
            self.is_supported(),
            "int8 path {self} not supported by this CPU"
        );
    }
}

impl fmt::Display for QPath {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn qpath_respects_the_isa_cap() {
        assert_eq!(QPath::best_for(Isa::Scalar), QPath::Scalar);
        let a2 = QPath::best_for(Isa::Avx2);
        assert!(a2 <= QPath::AvxVnni && a2.is_supported());
        let a5 = QPath::best_for(Isa::Avx512);
        assert!(a5 >= a2 && a5.is_supported());
        if Isa::Avx512.is_supported() && has_avx512_vnni() {
            let amx = crate::amx::amx_allowed() && QPath::Amx.is_supported();
            assert_eq!(a5, if amx { QPath::Amx } else { QPath::Avx512Vnni });
        }
        if Isa::Avx2.is_supported() && has_avx_vnni() {
            assert_eq!(a2, QPath::AvxVnni);
        }
        assert_eq!(QPath::supported()[0], QPath::Scalar);
    }
}
