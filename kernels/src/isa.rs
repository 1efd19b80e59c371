//! Instruction-set selection: detected once, capped by `EDGELPR_ISA`.
//!
//! The engine asks for [`Isa::selected`] when it builds a plan and hands the result to
//! the kernels; kernels never detect anything themselves, so one process can run every
//! path (tests do) and a plan's choice is fixed for its lifetime.

use std::fmt;
use std::str::FromStr;

/// A kernel path, ordered from least to most capable.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Isa {
    /// Plain Rust, no explicit SIMD: the reference-speed path that runs anywhere.
    Scalar,
    /// x86-64 AVX2 + FMA (+ F16C).
    Avx2,
    /// x86-64 AVX-512 F/BW/DQ/VL.
    Avx512,
}

/// The environment variable that caps the kernel path.
pub const ISA_ENV: &str = "EDGELPR_ISA";

impl Isa {
    /// Every path, in increasing order.
    pub const ALL: [Isa; 3] = [Isa::Scalar, Isa::Avx2, Isa::Avx512];

    /// The best path this CPU supports.
    pub fn detect() -> Isa {
        #[cfg(target_arch = "x86_64")]
        {
            if std::arch::is_x86_feature_detected!("avx512f")
                && std::arch::is_x86_feature_detected!("avx512bw")
                && std::arch::is_x86_feature_detected!("avx512dq")
                && std::arch::is_x86_feature_detected!("avx512vl")
                && std::arch::is_x86_feature_detected!("fma")
            {
                return Isa::Avx512;
            }
            if std::arch::is_x86_feature_detected!("avx2")
                && std::arch::is_x86_feature_detected!("fma")
                && std::arch::is_x86_feature_detected!("f16c")
            {
                return Isa::Avx2;
            }
        }
        Isa::Scalar
    }

    /// Whether this CPU can run `self`.
    pub fn is_supported(self) -> bool {
        self <= Isa::detect()
    }

    /// The paths this CPU supports, in increasing order (tests run each).
    pub fn supported() -> Vec<Isa> {
        Isa::ALL.into_iter().filter(|i| i.is_supported()).collect()
    }

    /// The detected path, capped by `EDGELPR_ISA` when it is set.
    ///
    /// Returns an error message for an unknown value instead of silently ignoring it.
    pub fn selected() -> Result<Isa, String> {
        let best = Isa::detect();
        match std::env::var(ISA_ENV) {
            Ok(v) if !v.trim().is_empty() => {
                let cap: Isa = v.parse()?;
                Ok(cap.min(best))
            }
            _ => Ok(best),
        }
    }

    /// Lower-case name (`scalar`, `avx2`, `avx512`).
    pub fn name(self) -> &'static str {
        match self {
            Isa::Scalar => "scalar",
            Isa::Avx2 => "avx2",
            Isa::Avx512 => "avx512",
        }
    }
}

impl fmt::Display for Isa {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Isa {
    type Err = String;
    fn from_str(s: &str) -> Result<Isa, String> {
        match s.trim().to_ascii_lowercase().as_str() {
            "scalar" | "portable" => Ok(Isa::Scalar),
            "avx2" => Ok(Isa::Avx2),
            // AMX is AVX-512 plus matrix tiles; the vector kernels run their AVX-512
            // code (see `crate::amx::amx_allowed`).
            "avx512" | "amx" => Ok(Isa::Avx512),
            other => Err(format!(
                "unknown ISA `{other}` (expected scalar, avx2, avx512 or amx)"
            )),
        }
    }
}

/// Whether the CPU is AMD's (CPUID vendor string `AuthenticAMD`; false off x86-64).
///
/// A cost-model input, not a feature test: AMD's AVX-512 cores (Zen 4) execute a
/// 512-bit FMA as two 256-bit halves, so their FMA rate per core is half an Intel
/// server core's at the same cache sizes, which moves the point where saving
/// multiplies beats streaming more weights (see
/// [`crate::conv_winograd_f32::winograd_pays`]).
pub fn cpu_is_amd() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        // CPUID leaf 0 exists on every x86-64 CPU; the vendor string is EBX, EDX, ECX.
        let r = std::arch::x86_64::__cpuid(0);
        [r.ebx, r.edx, r.ecx] == [b"Auth", b"enti", b"cAMD"].map(|v| u32::from_le_bytes(*v))
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// L2 cache bytes of one core, as CPUID leaf `0x8000_0006` reports it (Intel and AMD
/// both fill ECX bits 31..16 with the size in KiB); 1 MiB when the leaf is missing,
/// reports 0, or off x86-64. Read once per process.
///
/// A tuning input only: GEMM panel blocking ([`crate::gemm_f32`]) sizes its blocks from
/// it, which changes the order tiles run in but never a result.
pub fn l2_bytes_per_core() -> usize {
    static L2: std::sync::OnceLock<usize> = std::sync::OnceLock::new();
    *L2.get_or_init(|| {
        const FALLBACK: usize = 1 << 20;
        #[cfg(target_arch = "x86_64")]
        {
            // CPUID leaf 0x8000_0000 exists on every x86-64 CPU and gives the highest
            // extended leaf.
            let max = std::arch::x86_64::__cpuid(0x8000_0000).eax;
            if max >= 0x8000_0006 {
                let kib = (std::arch::x86_64::__cpuid(0x8000_0006).ecx >> 16) as usize;
                if kib > 0 {
                    return kib << 10;
                }
            }
            FALLBACK
        }
        #[cfg(not(target_arch = "x86_64"))]
        {
            FALLBACK
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn l2_size_is_plausible_and_stable() {
        let l2 = l2_bytes_per_core();
        assert!((64 << 10..=64 << 20).contains(&l2), "L2 of {l2} bytes");
        assert_eq!(l2 % 1024, 0);
        assert_eq!(l2_bytes_per_core(), l2);
    }

    #[test]
    fn parse_and_order() {
        assert_eq!("AVX2".parse::<Isa>(), Ok(Isa::Avx2));
        assert!("sse".parse::<Isa>().is_err());
        assert_eq!("amx".parse::<Isa>(), Ok(Isa::Avx512));
        assert!(Isa::Scalar < Isa::Avx512);
        assert!(Isa::Scalar.is_supported());
        assert_eq!(Isa::supported()[0], Isa::Scalar);
    }
}
