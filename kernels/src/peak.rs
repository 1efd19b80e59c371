//! The single-core f32 FMA peak of a kernel path, measured: the yardstick for GEMM
//! efficiency in `benches/gemm.rs`.
//!
//! A tight loop of independent fused multiply-adds on as many accumulator registers as
//! hide the FMA latency on every port (16 zmm / 12 ymm), no loads or stores. The result
//! counts 2 FLOPs per lane per FMA.

use crate::Isa;
use std::hint::black_box;
use std::time::{Duration, Instant};

/// FMAs per accumulator per inner call (~50 us: amortises the clock reads).
const STEPS: usize = 1 << 12;

/// Measures the peak single-thread f32 GFLOP/s of `isa`'s vector FMA for about
/// `millis` milliseconds (on the calling thread).
///
/// The time is cut into windows of about 10 ms and the best window counts: on a shared
/// or virtualised machine a neighbour (or an SMT sibling using the same FMA ports) only
/// ever lowers a window's rate, so the best one is the closest to the core's peak.
///
/// Panics when the CPU does not support `isa`.
pub fn measure_fma_peak_gflops(isa: Isa, millis: u64) -> f64 {
    assert!(isa.is_supported(), "{isa} is not supported by this CPU");
    let budget = Duration::from_millis(millis.max(1));
    let window = budget.min(Duration::from_millis(10));
    // One untimed call to reach the steady clock and wake the wide units.
    black_box(run(isa));
    let start = Instant::now();
    let mut best = 0.0f64;
    while start.elapsed() < budget {
        let w0 = Instant::now();
        let mut flops = 0u64;
        while w0.elapsed() < window {
            flops += run(isa);
        }
        best = best.max(flops as f64 / w0.elapsed().as_secs_f64() / 1e9);
    }
    best
}

/// One timed block; returns the FLOPs it did.
fn run(isa: Isa) -> u64 {
    match isa {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: the caller checked that the CPU supports `isa`.
        Isa::Avx512 => unsafe { x86::fma512(STEPS) },
        #[cfg(target_arch = "x86_64")]
        // SAFETY: as above.
        Isa::Avx2 => unsafe { x86::fma256(STEPS) },
        _ => portable(STEPS),
    }
}

/// `wide::f32x8` multiply-adds (fused where the target has FMA, else mul + add).
fn portable(steps: usize) -> u64 {
    use wide::f32x8;
    const ACC: usize = 8;
    let mut acc = [f32x8::splat(0.0); ACC];
    for (i, a) in acc.iter_mut().enumerate() {
        *a = f32x8::splat(black_box(i as f32 * 1e-3));
    }
    let x = f32x8::splat(black_box(0.999_9));
    let y = f32x8::splat(black_box(1e-7));
    for _ in 0..steps {
        for a in acc.iter_mut() {
            *a = a.mul_add(x, y);
        }
    }
    black_box(acc);
    (steps * ACC * 8 * 2) as u64
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use std::arch::x86_64::*;
    use std::hint::black_box;

    /// 16 independent zmm FMA chains.
    #[target_feature(enable = "avx512f,fma")]
    pub fn fma512(steps: usize) -> u64 {
        const ACC: usize = 16;
        let mut acc = [_mm512_setzero_ps(); ACC];
        for (i, a) in acc.iter_mut().enumerate() {
            *a = _mm512_set1_ps(black_box(i as f32 * 1e-3));
        }
        let x = _mm512_set1_ps(black_box(0.999_9));
        let y = _mm512_set1_ps(black_box(1e-7));
        for _ in 0..steps {
            for a in acc.iter_mut() {
                *a = _mm512_fmadd_ps(*a, x, y);
            }
        }
        black_box(acc);
        (steps * ACC * 16 * 2) as u64
    }

    /// 12 independent ymm FMA chains.
    #[target_feature(enable = "avx2,fma")]
    pub fn fma256(steps: usize) -> u64 {
        const ACC: usize = 12;
        let mut acc = [_mm256_setzero_ps(); ACC];
        for (i, a) in acc.iter_mut().enumerate() {
            *a = _mm256_set1_ps(black_box(i as f32 * 1e-3));
        }
        let x = _mm256_set1_ps(black_box(0.999_9));
        let y = _mm256_set1_ps(black_box(1e-7));
        for _ in 0..steps {
            for a in acc.iter_mut() {
                *a = _mm256_fmadd_ps(*a, x, y);
            }
        }
        black_box(acc);
        (steps * ACC * 8 * 2) as u64
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn peak_is_positive_on_every_path() {
        for isa in Isa::supported() {
            let g = measure_fma_peak_gflops(isa, 5);
            assert!(g.is_finite() && g > 0.1, "{isa}: {g}");
        }
    }
}
