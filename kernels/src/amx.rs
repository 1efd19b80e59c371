//! Intel AMX (Advanced Matrix Extensions): detection, the Linux permission request and
//! tile configuration, shared by the AMX kernel paths.
//!
//! AMX adds eight tile registers `tmm0..tmm7` of up to 16 rows x 64 bytes and matrix
//! instructions on them: `tdpbusd` (u8 x s8 -> i32, a 16 x 64 by 64 x 16 byte product
//! per instruction: 16 384 multiply-adds) and `tdpbf16ps` (bf16 pairs -> f32). A
//! 64-byte palette-1 block loaded with `ldtilecfg` sets each tile's rows and bytes per
//! row. The AMX intrinsics are not stable in this toolchain, so kernels emit the
//! instructions with `asm!` through the macros below (tile numbers are literals).
//!
//! Linux keeps a process's AMX tile data disabled until the process asks for it with
//! `arch_prctl(ARCH_REQ_XCOMP_PERM, XFEATURE_XTILEDATA)` (kernel >= 5.16);
//! [`amx_int8_usable`] and [`amx_bf16_usable`] check CPUID and make that request once.
//! Other operating systems report AMX as unusable.
//!
//! `EDGELPR_ISA=avx512` (or lower) keeps plans off AMX ([`amx_allowed`]); unset or
//! `amx` allows it.
//!
//! Tile state is per thread: a kernel loads its configuration with [`load_config`]
//! before its first tile instruction and calls [`release`] when it is done, so a
//! preempted thread does not carry 8 KB of tile state.

#[cfg(target_arch = "x86_64")]
use std::sync::OnceLock;

/// Whether CPUID reports AMX-TILE plus the given AMX-INT8 / AMX-BF16 bit, with OS
/// support for the tile state (XCR0 bits 17 and 18).
#[cfg(target_arch = "x86_64")]
fn cpuid_has(bit: u32) -> bool {
    use std::arch::x86_64::{__cpuid, __cpuid_count, _xgetbv};
    #[allow(unused_unsafe)]
    // SAFETY: CPUID is available on every x86-64 CPU; leaf 7 is checked against the
    // maximum leaf first.
    let (max_leaf, ecx1) = unsafe {
        let l0 = __cpuid(0);
        (l0.eax, __cpuid(1).ecx)
    };
    if max_leaf < 7 || ecx1 & (1 << 27) == 0 {
        return false; // no leaf 7, or no OSXSAVE (so no XGETBV)
    }
    #[allow(unused_unsafe)]
    // SAFETY: leaf 7 exists (checked above).
    let edx7 = unsafe { __cpuid_count(7, 0).edx };
    if edx7 & (1 << 24) == 0 || edx7 & (1 << bit) == 0 {
        return false;
    }
    /// XCR0 (which state components the OS saves).
    #[target_feature(enable = "xsave")]
    unsafe fn xgetbv0() -> u64 {
        // SAFETY: the caller checked OSXSAVE.
        unsafe { _xgetbv(0) }
    }
    // SAFETY: OSXSAVE is set (checked above), so XGETBV is enabled.
    let xcr0 = unsafe { xgetbv0() };
    xcr0 & (0b11 << 17) == 0b11 << 17
}

/// Asks Linux for permission to use AMX tile data in this process; true on success.
#[cfg(all(target_arch = "x86_64", target_os = "linux"))]
fn request_tile_permission() -> bool {
    const SYS_ARCH_PRCTL: i64 = 158;
    const ARCH_REQ_XCOMP_PERM: i64 = 0x1023;
    const XFEATURE_XTILEDATA: i64 = 18;
    let ret: i64;
    // SAFETY: arch_prctl(ARCH_REQ_XCOMP_PERM) only changes this process's permitted
    // xsave features; the syscall clobbers rcx and r11 and touches no memory of ours.
    unsafe {
        std::arch::asm!(
            "syscall",
            inlateout("rax") SYS_ARCH_PRCTL => ret,
            in("rdi") ARCH_REQ_XCOMP_PERM,
            in("rsi") XFEATURE_XTILEDATA,
            lateout("rcx") _,
            lateout("r11") _,
            options(nostack),
        );
    }
    ret == 0
}

#[cfg(all(target_arch = "x86_64", not(target_os = "linux")))]
fn request_tile_permission() -> bool {
    false
}

/// CPUID bit (leaf 7, EDX) of AMX-INT8.
#[cfg(target_arch = "x86_64")]
const AMX_INT8_BIT: u32 = 25;
/// CPUID bit (leaf 7, EDX) of AMX-BF16.
#[cfg(target_arch = "x86_64")]
const AMX_BF16_BIT: u32 = 22;

/// Whether the OS granted tile data to this process (asked once).
#[cfg(target_arch = "x86_64")]
fn permitted() -> bool {
    static PERMITTED: OnceLock<bool> = OnceLock::new();
    *PERMITTED.get_or_init(request_tile_permission)
}

/// Whether this CPU and OS can run AMX-INT8 (`tdpbusd`) in this process. The first
/// call asks the OS for tile permission.
pub fn amx_int8_usable() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        static USABLE: OnceLock<bool> = OnceLock::new();
        *USABLE.get_or_init(|| cpuid_has(AMX_INT8_BIT) && permitted())
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// Whether this CPU and OS can run AMX-BF16 (`tdpbf16ps`) in this process. The first
/// call asks the OS for tile permission.
pub fn amx_bf16_usable() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        static USABLE: OnceLock<bool> = OnceLock::new();
        *USABLE.get_or_init(|| cpuid_has(AMX_BF16_BIT) && permitted())
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// Whether `EDGELPR_ISA` lets plans use AMX: when it is unset (no cap) or `amx`.
/// `avx512` caps the kernels at AVX-512 *without* tiles (so the VNNI and FMA paths stay
/// testable on an AMX machine); lower caps exclude AMX anyway.
pub fn amx_allowed() -> bool {
    match std::env::var(crate::isa::ISA_ENV) {
        Ok(v) => {
            let v = v.trim();
            v.is_empty() || v.eq_ignore_ascii_case("amx")
        }
        Err(_) => true,
    }
}

/// A palette-1 tile configuration (the 64-byte `ldtilecfg` operand).
#[repr(C, align(64))]
#[derive(Clone, Copy, Debug)]
pub struct TileConfig {
    palette: u8,
    start_row: u8,
    reserved: [u8; 14],
    colsb: [u16; 16],
    rows: [u8; 16],
}

impl TileConfig {
    /// Palette 1 with every tile unconfigured.
    pub const fn new() -> TileConfig {
        TileConfig {
            palette: 1,
            start_row: 0,
            reserved: [0; 14],
            colsb: [0; 16],
            rows: [0; 16],
        }
    }

    /// Configures tile `t` (0..8) as `rows` (1..=16) rows of `bytes` (1..=64) bytes.
    pub const fn tile(mut self, t: usize, rows: u8, bytes: u16) -> TileConfig {
        assert!(t < 8 && rows >= 1 && rows <= 16 && bytes >= 1 && bytes <= 64);
        self.rows[t] = rows;
        self.colsb[t] = bytes;
        self
    }
}

impl Default for TileConfig {
    fn default() -> TileConfig {
        TileConfig::new()
    }
}

/// Loads `cfg` into this thread's tile configuration (zeroing every tile).
///
/// # Safety
/// AMX is usable ([`amx_int8_usable`] or [`amx_bf16_usable`] returned true).
#[cfg(target_arch = "x86_64")]
#[inline]
pub unsafe fn load_config(cfg: &TileConfig) {
    // SAFETY: `cfg` is a valid, 64-byte aligned palette-1 block; the caller checked
    // that AMX is enabled for this process.
    unsafe {
        std::arch::asm!("ldtilecfg [{0}]", in(reg) cfg as *const TileConfig, options(nostack, readonly))
    };
}

/// Returns this thread's tiles to the init state.
///
/// # Safety
/// AMX is usable (see [`load_config`]).
#[cfg(target_arch = "x86_64")]
#[inline]
pub unsafe fn release() {
    // SAFETY: the caller checked that AMX is enabled for this process.
    unsafe { std::arch::asm!("tilerelease", options(nostack, nomem)) };
}

/// `tileloadd tmm$t, [ptr + stride]`: loads the configured rows of tile `$t` from
/// `$ptr` (`*const u8`-like), rows `$stride` bytes apart. Unsafe: every row must be
/// readable and the tile configured.
macro_rules! tile_load {
    ($t:literal, $ptr:expr, $stride:expr) => {
        std::arch::asm!(
            concat!("tileloadd tmm", $t, ", [{p} + {s}*1]"),
            p = in(reg) $ptr,
            s = in(reg) $stride,
            options(nostack, readonly)
        )
    };
}

/// `tilestored [ptr + stride], tmm$t`: stores the configured rows of tile `$t`.
/// Unsafe: every row must be writable and the tile configured.
macro_rules! tile_store {
    ($t:literal, $ptr:expr, $stride:expr) => {
        std::arch::asm!(
            concat!("tilestored [{p} + {s}*1], tmm", $t),
            p = in(reg) $ptr,
            s = in(reg) $stride,
            options(nostack)
        )
    };
}

/// `tilezero tmm$t`. Unsafe: the tile is configured.
macro_rules! tile_zero {
    ($t:literal) => {
        std::arch::asm!(concat!("tilezero tmm", $t), options(nostack, nomem))
    };
}

/// `tdpbusd tmm$c, tmm$a, tmm$b`: `C[m][n] += sum_k A[m][4k..4k+4] (u8) x
/// B[k][4n..4n+4] (s8)` in wrapping i32. Unsafe: the three tiles are configured with
/// compatible shapes.
#[allow(unused_macros)]
macro_rules! tile_dpbusd {
    ($c:literal, $a:literal, $b:literal) => {
        std::arch::asm!(
            concat!("tdpbusd tmm", $c, ", tmm", $a, ", tmm", $b),
            options(nostack, nomem)
        )
    };
}

/// `tdpbf16ps tmm$c, tmm$a, tmm$b`: `C[m][n] += sum_k A[m][2k..2k+2] x B[k][2n..2n+2]`
/// on bf16 pairs, accumulated in f32. Unsafe: the three tiles are configured with
/// compatible shapes.
macro_rules! tile_dpbf16ps {
    ($c:literal, $a:literal, $b:literal) => {
        std::arch::asm!(
            concat!("tdpbf16ps tmm", $c, ", tmm", $a, ", tmm", $b),
            options(nostack, nomem)
        )
    };
}

#[allow(unused_imports)]
pub(crate) use {tile_dpbf16ps, tile_dpbusd, tile_load, tile_store, tile_zero};

#[cfg(all(test, target_arch = "x86_64"))]
mod tests {
    use super::*;

    /// One 16 x 64 by 64 x 16 `tdpbusd` against a plain loop, when AMX is usable.
    #[test]
    fn tdpbusd_matches_a_plain_product() {
        if !amx_int8_usable() {
            eprintln!("AMX-INT8 not usable here: skipped");
            return;
        }
        let a: Vec<u8> = (0..16 * 64).map(|i| (i * 37 % 256) as u8).collect();
        // B in the VNNI layout: row k holds columns 0..16, 4 bytes (k-quad) each.
        let b: Vec<i8> = (0..16 * 64).map(|i| (i * 91 % 256) as u8 as i8).collect();
        let mut c = vec![7i32; 16 * 16];
        let cfg = TileConfig::new()
            .tile(0, 16, 64)
            .tile(1, 16, 64)
            .tile(2, 16, 64);
        // SAFETY: AMX is usable; the buffers hold 16 rows of 64 bytes each.
        unsafe {
            load_config(&cfg);
            tile_load!(0, c.as_ptr(), 64usize);
            tile_load!(1, a.as_ptr(), 64usize);
            tile_load!(2, b.as_ptr(), 64usize);
            tile_dpbusd!(0, 1, 2);
            tile_store!(0, c.as_mut_ptr(), 64usize);
            release();
        }
        for m in 0..16 {
            for n in 0..16 {
                let mut want = 7i32;
                for k in 0..64 {
                    let (g, t) = (k / 4, k % 4);
                    want += a[m * 64 + k] as i32 * b[g * 64 + n * 4 + t] as i32;
                }
                assert_eq!(c[m * 16 + n], want, "m {m} n {n}");
            }
        }
    }
}
