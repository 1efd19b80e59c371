//! A minimal f32 vector abstraction so one generic kernel body serves every path.
//!
//! [`Vf`] is implemented for AVX-512 (`__m512`, 16 lanes), AVX2+FMA (`__m256`, 8 lanes)
//! and a portable 4-lane vector built on the `wide` crate (SSE2 on x86-64, NEON on
//! aarch64, plain arrays elsewhere). Kernels are written once as `#[inline(always)]`
//! generic functions and instantiated inside a `#[target_feature]` entry point per ISA,
//! so the intrinsics inline into code compiled for that ISA.
//!
//! Tails (channel counts that are not a multiple of the width) use masked loads and
//! stores: a masked load never touches memory outside its lanes, so a kernel can read
//! the last channels of the last pixel of a view without over-reading the slice, and a
//! masked store never clobbers the channels beyond a channel-slice view.
//!
//! Every method is `unsafe`: pointers must be valid for the lanes touched, and the
//! x86 impls may only be called from code compiled with (or running on a CPU with)
//! their target features (the half loads and stores of `V256` also need F16C).
//!
//! [`lde`] / [`ste`] load and store any [`TileElem`] (f32, or IEEE half widened to /
//! narrowed from the f32 register), so one kernel body also serves f16 tensors.

use crate::ukernel_f32::TileElem;
use crate::Activation;
use half::f16;

/// One f32 SIMD register and the operations the kernels need.
pub(crate) trait Vf: Copy {
    /// Lanes.
    const W: usize;
    /// A lane mask selecting the first `n < W` lanes.
    type M: Copy;
    unsafe fn zero() -> Self;
    unsafe fn splat(v: f32) -> Self;
    unsafe fn load(p: *const f32) -> Self;
    unsafe fn store(self, p: *mut f32);
    unsafe fn mask(n: usize) -> Self::M;
    /// Loads the masked lanes, zero elsewhere; reads only the masked lanes.
    unsafe fn load_m(p: *const f32, m: Self::M) -> Self;
    /// Stores the masked lanes only.
    unsafe fn store_m(self, p: *mut f32, m: Self::M);
    /// Loads `W` halves, widened.
    unsafe fn load_h(p: *const f16) -> Self;
    /// Loads the masked halves (zero elsewhere), widened; reads only those lanes.
    unsafe fn load_hm(p: *const f16, m: Self::M) -> Self;
    /// Narrows (nearest-even) and stores `W` halves.
    unsafe fn store_h(self, p: *mut f16);
    /// Narrows and stores the masked lanes only.
    unsafe fn store_hm(self, p: *mut f16, m: Self::M);
    unsafe fn add(self, o: Self) -> Self;
    unsafe fn mul(self, o: Self) -> Self;
    unsafe fn div(self, o: Self) -> Self;
    /// `if self > o { self } else { o }` per lane (x86 `maxps` semantics).
    unsafe fn max(self, o: Self) -> Self;
    /// `if self < o { self } else { o }` per lane (x86 `minps` semantics).
    unsafe fn min(self, o: Self) -> Self;
    /// `self * b + c`, fused where the ISA has FMA.
    unsafe fn fma(self, b: Self, c: Self) -> Self;
    /// Max pooling's step, exactly as the scalar reference: `self` (a new value)
    /// replaces `acc` when `self > acc` or `self` is NaN.
    unsafe fn pool_max(self, acc: Self) -> Self;
    /// Sum of the lanes.
    unsafe fn hsum(self) -> f32;
    /// Interleaves two registers: `(a0 b0 a1 b1 ..., second half)`.
    unsafe fn zip(self, b: Self) -> (Self, Self);
}

/// Full or masked load, chosen at compile time.
#[inline(always)]
pub(crate) unsafe fn ld<V: Vf, const T: bool>(p: *const f32, m: V::M) -> V {
    if T {
        V::load_m(p, m)
    } else {
        V::load(p)
    }
}

/// Full or masked store, chosen at compile time.
#[inline(always)]
pub(crate) unsafe fn st<V: Vf, const T: bool>(v: V, p: *mut f32, m: V::M) {
    if T {
        v.store_m(p, m)
    } else {
        v.store(p)
    }
}

/// Full or masked load of `E` values as f32, chosen at compile time.
#[inline(always)]
pub(crate) unsafe fn lde<V: Vf, E: TileElem, const T: bool>(p: *const E, m: V::M) -> V {
    match (E::HALF, T) {
        (true, true) => V::load_hm(p.cast(), m),
        (true, false) => V::load_h(p.cast()),
        (false, _) => ld::<V, T>(p.cast(), m),
    }
}

/// Full or masked store of f32 lanes as `E` values, chosen at compile time.
#[inline(always)]
pub(crate) unsafe fn ste<V: Vf, E: TileElem, const T: bool>(v: V, p: *mut E, m: V::M) {
    match (E::HALF, T) {
        (true, true) => v.store_hm(p.cast(), m),
        (true, false) => v.store_h(p.cast()),
        (false, _) => st::<V, T>(v, p.cast(), m),
    }
}

/// The activation on a register. Hardsigmoid is `clamp(x * (1 / 6) + 0.5, 0, 1)`, one
/// FMA and two compares, and hardswish `x` times that: the GEMM epilogue's form, one
/// operation fewer than `x * clamp(x + 3, 0, 6) / 6`. Results differ from the
/// reference's by an ulp or so. A NaN gives NaN through hardswish but 0 through
/// hardsigmoid (maxps semantics), where the reference gives NaN.
#[inline(always)]
pub(crate) unsafe fn act<V: Vf>(x: V, a: Activation) -> V {
    match a {
        Activation::None => x,
        // maxps(x, 0) returns 0 for NaN, as f32::max does.
        Activation::Relu => x.max(V::zero()),
        Activation::Hardswish => x.mul(hardsigmoid(x)),
        Activation::Hardsigmoid => hardsigmoid(x),
    }
}

/// `clamp(x * (1 / 6) + 0.5, 0, 1)`.
#[inline(always)]
unsafe fn hardsigmoid<V: Vf>(x: V) -> V {
    x.fma(V::splat(1.0 / 6.0), V::splat(0.5))
        .max(V::zero())
        .min(V::splat(1.0))
}

/// The activation on `N` registers, choosing the activation once. (Plain loops, no
/// closures, so nothing stands between the intrinsics and the `#[target_feature]` entry.)
#[inline(always)]
pub(crate) unsafe fn act_n<V: Vf, const N: usize>(xs: &mut [V; N], a: Activation) {
    match a {
        Activation::None => {}
        Activation::Relu => {
            for x in xs.iter_mut() {
                *x = act(*x, Activation::Relu);
            }
        }
        Activation::Hardswish => {
            for x in xs.iter_mut() {
                *x = act(*x, Activation::Hardswish);
            }
        }
        Activation::Hardsigmoid => {
            for x in xs.iter_mut() {
                *x = act(*x, Activation::Hardsigmoid);
            }
        }
    }
}

/// The portable path: four lanes from `wide` (SSE2 / NEON / arrays).
#[derive(Clone, Copy)]
pub(crate) struct Portable(wide::f32x4);

impl Vf for Portable {
    const W: usize = 4;
    type M = usize;
    #[inline(always)]
    unsafe fn zero() -> Self {
        Portable(wide::f32x4::ZERO)
    }
    #[inline(always)]
    unsafe fn splat(v: f32) -> Self {
        Portable(wide::f32x4::splat(v))
    }
    #[inline(always)]
    unsafe fn load(p: *const f32) -> Self {
        Portable(wide::f32x4::new(p.cast::<[f32; 4]>().read_unaligned()))
    }
    #[inline(always)]
    unsafe fn store(self, p: *mut f32) {
        p.cast::<[f32; 4]>().write_unaligned(self.0.to_array())
    }
    #[inline(always)]
    unsafe fn mask(n: usize) -> usize {
        n
    }
    #[inline(always)]
    unsafe fn load_m(p: *const f32, n: usize) -> Self {
        // A fixed 4-step loop, not copy_nonoverlapping: a runtime-length copy becomes
        // a memcpy call per tail load.
        let mut a = [0.0f32; 4];
        for (i, v) in a.iter_mut().enumerate() {
            if i < n {
                *v = *p.add(i);
            }
        }
        Portable(wide::f32x4::new(a))
    }
    #[inline(always)]
    unsafe fn store_m(self, p: *mut f32, n: usize) {
        let a = self.0.to_array();
        for (i, v) in a.iter().enumerate() {
            if i < n {
                *p.add(i) = *v;
            }
        }
    }
    #[inline(always)]
    unsafe fn load_h(p: *const f16) -> Self {
        Portable::load_hm(p, 4)
    }
    #[inline(always)]
    unsafe fn load_hm(p: *const f16, n: usize) -> Self {
        let mut a = [0.0f32; 4];
        for (i, v) in a.iter_mut().enumerate() {
            if i < n {
                *v = (*p.add(i)).to_f32();
            }
        }
        Portable(wide::f32x4::new(a))
    }
    #[inline(always)]
    unsafe fn store_h(self, p: *mut f16) {
        self.store_hm(p, 4)
    }
    #[inline(always)]
    unsafe fn store_hm(self, p: *mut f16, n: usize) {
        let a = self.0.to_array();
        for (i, v) in a.iter().enumerate() {
            if i < n {
                *p.add(i) = f16::from_f32(*v);
            }
        }
    }
    #[inline(always)]
    unsafe fn add(self, o: Self) -> Self {
        Portable(self.0 + o.0)
    }
    #[inline(always)]
    unsafe fn mul(self, o: Self) -> Self {
        Portable(self.0 * o.0)
    }
    #[inline(always)]
    unsafe fn div(self, o: Self) -> Self {
        Portable(self.0 / o.0)
    }
    #[inline(always)]
    unsafe fn max(self, o: Self) -> Self {
        use wide::CmpGt;
        Portable(self.0.cmp_gt(o.0).blend(self.0, o.0))
    }
    #[inline(always)]
    unsafe fn min(self, o: Self) -> Self {
        use wide::CmpLt;
        Portable(self.0.cmp_lt(o.0).blend(self.0, o.0))
    }
    #[inline(always)]
    unsafe fn fma(self, b: Self, c: Self) -> Self {
        Portable(self.0.mul_add(b.0, c.0))
    }
    #[inline(always)]
    unsafe fn pool_max(self, acc: Self) -> Self {
        use wide::CmpGt;
        let take = self.0.cmp_gt(acc.0) | self.0.is_nan();
        Portable(take.blend(self.0, acc.0))
    }
    #[inline(always)]
    unsafe fn hsum(self) -> f32 {
        self.0.reduce_add()
    }
    #[inline(always)]
    unsafe fn zip(self, b: Self) -> (Self, Self) {
        let (a, b) = (self.0.to_array(), b.0.to_array());
        (
            Portable(wide::f32x4::new([a[0], b[0], a[1], b[1]])),
            Portable(wide::f32x4::new([a[2], b[2], a[3], b[3]])),
        )
    }
}

#[cfg(target_arch = "x86_64")]
pub(crate) use x86::{store_prefix_ps, transpose8x8, V256, V512};

// The AVX-512 intrinsics (and `target_feature(enable = "avx512f")`) are stable since
// Rust 1.89: this module needs 1.89 even though the workspace still declares 1.80.
#[cfg(target_arch = "x86_64")]
#[clippy::msrv = "1.89"]
mod x86 {
    use super::Vf;
    use half::f16;
    use std::arch::x86_64::*;

    /// Transposes the 8 x 8 block at `src` (row stride `lds`) into `dst` (row stride
    /// `ldd`): `dst[j * ldd + i] = src[i * lds + j]`.
    #[inline(always)]
    pub(crate) unsafe fn transpose8x8(src: *const f32, lds: usize, dst: *mut f32, ldd: usize) {
        // Plain loads, no closure: a closure would not inherit the target features.
        let r = [
            _mm256_loadu_ps(src),
            _mm256_loadu_ps(src.add(lds)),
            _mm256_loadu_ps(src.add(2 * lds)),
            _mm256_loadu_ps(src.add(3 * lds)),
            _mm256_loadu_ps(src.add(4 * lds)),
            _mm256_loadu_ps(src.add(5 * lds)),
            _mm256_loadu_ps(src.add(6 * lds)),
            _mm256_loadu_ps(src.add(7 * lds)),
        ];
        let t0 = _mm256_unpacklo_ps(r[0], r[1]);
        let t1 = _mm256_unpackhi_ps(r[0], r[1]);
        let t2 = _mm256_unpacklo_ps(r[2], r[3]);
        let t3 = _mm256_unpackhi_ps(r[2], r[3]);
        let t4 = _mm256_unpacklo_ps(r[4], r[5]);
        let t5 = _mm256_unpackhi_ps(r[4], r[5]);
        let t6 = _mm256_unpacklo_ps(r[6], r[7]);
        let t7 = _mm256_unpackhi_ps(r[6], r[7]);
        let u0 = _mm256_shuffle_ps::<0x44>(t0, t2);
        let u1 = _mm256_shuffle_ps::<0xEE>(t0, t2);
        let u2 = _mm256_shuffle_ps::<0x44>(t1, t3);
        let u3 = _mm256_shuffle_ps::<0xEE>(t1, t3);
        let u4 = _mm256_shuffle_ps::<0x44>(t4, t6);
        let u5 = _mm256_shuffle_ps::<0xEE>(t4, t6);
        let u6 = _mm256_shuffle_ps::<0x44>(t5, t7);
        let u7 = _mm256_shuffle_ps::<0xEE>(t5, t7);
        let o = [
            _mm256_permute2f128_ps::<0x20>(u0, u4),
            _mm256_permute2f128_ps::<0x20>(u1, u5),
            _mm256_permute2f128_ps::<0x20>(u2, u6),
            _mm256_permute2f128_ps::<0x20>(u3, u7),
            _mm256_permute2f128_ps::<0x31>(u0, u4),
            _mm256_permute2f128_ps::<0x31>(u1, u5),
            _mm256_permute2f128_ps::<0x31>(u2, u6),
            _mm256_permute2f128_ps::<0x31>(u3, u7),
        ];
        for (j, v) in o.iter().enumerate() {
            _mm256_storeu_ps(dst.add(j * ldd), *v);
        }
    }

    /// Stores the first `n` (0..=8) lanes of `v` at `p` with plain stores: all 8, or
    /// 4, 2 and 1 lanes as `n` needs. AVX2's masked store (`vmaskmovps`) is microcoded
    /// on AMD Zen: about 12 cycles a store against 2-4 for a plain one, measured on
    /// Zen 3, and channel tails (ShuffleNetV2's 58 and 116 channels) store one
    /// vector in 8 or 15 that way.
    ///
    /// # Safety
    /// `p` is valid for `n` writes.
    #[inline(always)]
    pub(crate) unsafe fn store_prefix_ps(p: *mut f32, v: __m256, n: usize) {
        // SAFETY: every store below writes lanes `..n` of `p` only.
        unsafe {
            if n >= 8 {
                _mm256_storeu_ps(p, v);
                return;
            }
            let (mut x, mut q, mut r) = (_mm256_castps256_ps128(v), p, n);
            if r >= 4 {
                _mm_storeu_ps(q, x);
                x = _mm256_extractf128_ps::<1>(v);
                q = q.add(4);
                r -= 4;
            }
            if r >= 2 {
                _mm_storel_epi64(q.cast(), _mm_castps_si128(x));
                x = _mm_movehl_ps(x, x);
                q = q.add(2);
                r -= 2;
            }
            if r == 1 {
                _mm_store_ss(q, x);
            }
        }
    }

    /// AVX2 + FMA, 8 lanes.
    #[derive(Clone, Copy)]
    pub(crate) struct V256(pub(crate) __m256);

    impl Vf for V256 {
        const W: usize = 8;
        type M = __m256i;
        #[inline(always)]
        unsafe fn zero() -> Self {
            V256(_mm256_setzero_ps())
        }
        #[inline(always)]
        unsafe fn splat(v: f32) -> Self {
            V256(_mm256_set1_ps(v))
        }
        #[inline(always)]
        unsafe fn load(p: *const f32) -> Self {
            V256(_mm256_loadu_ps(p))
        }
        #[inline(always)]
        unsafe fn store(self, p: *mut f32) {
            _mm256_storeu_ps(p, self.0)
        }
        #[inline(always)]
        unsafe fn mask(n: usize) -> __m256i {
            _mm256_cmpgt_epi32(
                _mm256_set1_epi32(n as i32),
                _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7),
            )
        }
        #[inline(always)]
        unsafe fn load_m(p: *const f32, m: __m256i) -> Self {
            V256(_mm256_maskload_ps(p, m))
        }
        #[inline(always)]
        unsafe fn store_m(self, p: *mut f32, m: __m256i) {
            // The mask is a prefix of lanes (`mask`): its length is the highest set bit.
            let bits = _mm256_movemask_ps(_mm256_castsi256_ps(m)) as u32;
            store_prefix_ps(p, self.0, (32 - bits.leading_zeros()) as usize)
        }
        #[inline(always)]
        unsafe fn load_h(p: *const f16) -> Self {
            V256(_mm256_cvtph_ps(_mm_loadu_si128(p.cast())))
        }
        #[inline(always)]
        unsafe fn load_hm(p: *const f16, m: __m256i) -> Self {
            // No 16-bit masked load in AVX2, and a stack copy stalls on store
            // forwarding: the mask's prefix of `n` halves is `n / 2` masked 32-bit
            // lanes plus, for odd `n`, the last half blended into its lane.
            let n = _mm256_movemask_ps(_mm256_castsi256_ps(m)).count_ones() as i32;
            let pairs = _mm_cmpgt_epi32(_mm_set1_epi32(n / 2), _mm_setr_epi32(0, 1, 2, 3));
            let mut h = _mm_maskload_epi32(p.cast::<i32>(), pairs);
            if n & 1 == 1 {
                let last = _mm_set1_epi16(p.add(n as usize - 1).cast::<i16>().read_unaligned());
                let lanes = _mm_setr_epi16(0, 1, 2, 3, 4, 5, 6, 7);
                let sel = _mm_cmpeq_epi16(lanes, _mm_set1_epi16(n as i16 - 1));
                h = _mm_blendv_epi8(h, last, sel);
            }
            V256(_mm256_cvtph_ps(h))
        }
        #[inline(always)]
        unsafe fn store_h(self, p: *mut f16) {
            let h = _mm256_cvtps_ph::<_MM_FROUND_TO_NEAREST_INT>(self.0);
            _mm_storeu_si128(p.cast(), h)
        }
        #[inline(always)]
        unsafe fn store_hm(self, p: *mut f16, m: __m256i) {
            // As `load_hm`: `n / 2` masked 32-bit lanes, then the odd last half.
            let n = _mm256_movemask_ps(_mm256_castsi256_ps(m)).count_ones() as i32;
            let h = _mm256_cvtps_ph::<_MM_FROUND_TO_NEAREST_INT>(self.0);
            let pairs = _mm_cmpgt_epi32(_mm_set1_epi32(n / 2), _mm_setr_epi32(0, 1, 2, 3));
            _mm_maskstore_epi32(p.cast::<i32>(), pairs, h);
            if n & 1 == 1 {
                // Move half `n - 1` to lane 0 (bytes 2n - 2, 2n - 1).
                let b = (2 * n - 2) as i16;
                let ctrl = _mm_set1_epi16(b | ((b + 1) << 8));
                let last = _mm_extract_epi16::<0>(_mm_shuffle_epi8(h, ctrl)) as u16;
                p.add(n as usize - 1).cast::<u16>().write_unaligned(last);
            }
        }
        #[inline(always)]
        unsafe fn add(self, o: Self) -> Self {
            V256(_mm256_add_ps(self.0, o.0))
        }
        #[inline(always)]
        unsafe fn mul(self, o: Self) -> Self {
            V256(_mm256_mul_ps(self.0, o.0))
        }
        #[inline(always)]
        unsafe fn div(self, o: Self) -> Self {
            V256(_mm256_div_ps(self.0, o.0))
        }
        #[inline(always)]
        unsafe fn max(self, o: Self) -> Self {
            V256(_mm256_max_ps(self.0, o.0))
        }
        #[inline(always)]
        unsafe fn min(self, o: Self) -> Self {
            V256(_mm256_min_ps(self.0, o.0))
        }
        #[inline(always)]
        unsafe fn fma(self, b: Self, c: Self) -> Self {
            V256(_mm256_fmadd_ps(self.0, b.0, c.0))
        }
        #[inline(always)]
        unsafe fn pool_max(self, acc: Self) -> Self {
            let nan = _mm256_cmp_ps::<_CMP_UNORD_Q>(self.0, self.0);
            V256(_mm256_blendv_ps(_mm256_max_ps(self.0, acc.0), self.0, nan))
        }
        #[inline(always)]
        unsafe fn hsum(self) -> f32 {
            let s = _mm_add_ps(
                _mm256_castps256_ps128(self.0),
                _mm256_extractf128_ps::<1>(self.0),
            );
            let s = _mm_add_ps(s, _mm_movehl_ps(s, s));
            let s = _mm_add_ss(s, _mm_shuffle_ps::<1>(s, s));
            _mm_cvtss_f32(s)
        }
        #[inline(always)]
        unsafe fn zip(self, b: Self) -> (Self, Self) {
            // unpack works within 128-bit lanes: [a0 b0 a1 b1 | a4 b4 a5 b5], [a2 .. | a6 ..].
            let lo = _mm256_unpacklo_ps(self.0, b.0);
            let hi = _mm256_unpackhi_ps(self.0, b.0);
            (
                V256(_mm256_permute2f128_ps::<0x20>(lo, hi)),
                V256(_mm256_permute2f128_ps::<0x31>(lo, hi)),
            )
        }
    }

    /// AVX-512F, 16 lanes.
    #[derive(Clone, Copy)]
    pub(crate) struct V512(pub(crate) __m512);

    impl Vf for V512 {
        const W: usize = 16;
        type M = __mmask16;
        #[inline(always)]
        unsafe fn zero() -> Self {
            V512(_mm512_setzero_ps())
        }
        #[inline(always)]
        unsafe fn splat(v: f32) -> Self {
            V512(_mm512_set1_ps(v))
        }
        #[inline(always)]
        unsafe fn load(p: *const f32) -> Self {
            V512(_mm512_loadu_ps(p))
        }
        #[inline(always)]
        unsafe fn store(self, p: *mut f32) {
            _mm512_storeu_ps(p, self.0)
        }
        #[inline(always)]
        unsafe fn mask(n: usize) -> __mmask16 {
            ((1u32 << n) - 1) as __mmask16
        }
        #[inline(always)]
        unsafe fn load_m(p: *const f32, m: __mmask16) -> Self {
            V512(_mm512_maskz_loadu_ps(m, p))
        }
        #[inline(always)]
        unsafe fn store_m(self, p: *mut f32, m: __mmask16) {
            _mm512_mask_storeu_ps(p, m, self.0)
        }
        #[inline(always)]
        unsafe fn load_h(p: *const f16) -> Self {
            V512(_mm512_cvtph_ps(_mm256_loadu_si256(p.cast())))
        }
        #[inline(always)]
        unsafe fn load_hm(p: *const f16, m: __mmask16) -> Self {
            V512(_mm512_cvtph_ps(_mm256_maskz_loadu_epi16(m, p.cast())))
        }
        #[inline(always)]
        unsafe fn store_h(self, p: *mut f16) {
            let h = _mm512_cvtps_ph::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(self.0);
            _mm256_storeu_si256(p.cast(), h)
        }
        #[inline(always)]
        unsafe fn store_hm(self, p: *mut f16, m: __mmask16) {
            let h = _mm512_cvtps_ph::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(self.0);
            _mm256_mask_storeu_epi16(p.cast(), m, h)
        }
        #[inline(always)]
        unsafe fn add(self, o: Self) -> Self {
            V512(_mm512_add_ps(self.0, o.0))
        }
        #[inline(always)]
        unsafe fn mul(self, o: Self) -> Self {
            V512(_mm512_mul_ps(self.0, o.0))
        }
        #[inline(always)]
        unsafe fn div(self, o: Self) -> Self {
            V512(_mm512_div_ps(self.0, o.0))
        }
        #[inline(always)]
        unsafe fn max(self, o: Self) -> Self {
            V512(_mm512_max_ps(self.0, o.0))
        }
        #[inline(always)]
        unsafe fn min(self, o: Self) -> Self {
            V512(_mm512_min_ps(self.0, o.0))
        }
        #[inline(always)]
        unsafe fn fma(self, b: Self, c: Self) -> Self {
            V512(_mm512_fmadd_ps(self.0, b.0, c.0))
        }
        #[inline(always)]
        unsafe fn pool_max(self, acc: Self) -> Self {
            let nan = _mm512_cmp_ps_mask::<_CMP_UNORD_Q>(self.0, self.0);
            V512(_mm512_mask_mov_ps(
                _mm512_max_ps(self.0, acc.0),
                nan,
                self.0,
            ))
        }
        #[inline(always)]
        unsafe fn hsum(self) -> f32 {
            _mm512_reduce_add_ps(self.0)
        }
        #[inline(always)]
        unsafe fn zip(self, b: Self) -> (Self, Self) {
            let lo = _mm512_setr_epi32(0, 16, 1, 17, 2, 18, 3, 19, 4, 20, 5, 21, 6, 22, 7, 23);
            let hi =
                _mm512_setr_epi32(8, 24, 9, 25, 10, 26, 11, 27, 12, 28, 13, 29, 14, 30, 15, 31);
            (
                V512(_mm512_permutex2var_ps(self.0, lo, b.0)),
                V512(_mm512_permutex2var_ps(self.0, hi, b.0)),
            )
        }
    }
}

/// AVX512-FP16: 32 IEEE-half lanes, for kernels whose arithmetic may be native half
/// (the f16 depthwise convolution, [`crate::dwconv_f16`]). The `Vf` operations work on
/// half lanes and round each result to half; f32 loads and stores convert (32 f32 to
/// or from the 32 lanes), half loads and stores move the lanes as they are. Only for
/// code compiled with `avx512fp16,avx512f,avx512bw,avx512vl` (on a CPU with them).
#[cfg(target_arch = "x86_64")]
#[derive(Clone, Copy)]
pub(crate) struct V512h(pub(crate) std::arch::x86_64::__m512h);

#[cfg(target_arch = "x86_64")]
mod fp16 {
    use super::{V512h, Vf};
    use half::f16;
    use std::arch::x86_64::*;

    /// Narrows 16 f32 lanes to 16 halves (nearest-even).
    #[inline(always)]
    unsafe fn narrow(v: __m512) -> __m256i {
        _mm512_cvtps_ph::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(v)
    }

    #[inline(always)]
    unsafe fn join(lo: __m256i, hi: __m256i) -> V512h {
        V512h(_mm512_castsi512_ph(_mm512_inserti64x4::<1>(
            _mm512_castsi256_si512(lo),
            hi,
        )))
    }

    /// The 32 lanes widened: `(lanes 0..16, lanes 16..32)`.
    #[inline(always)]
    unsafe fn widen(v: V512h) -> (__m512, __m512) {
        let bits = _mm512_castph_si512(v.0);
        (
            _mm512_cvtph_ps(_mm512_castsi512_si256(bits)),
            _mm512_cvtph_ps(_mm512_extracti64x4_epi64::<1>(bits)),
        )
    }

    impl Vf for V512h {
        const W: usize = 32;
        type M = __mmask32;
        #[inline(always)]
        unsafe fn zero() -> Self {
            V512h(_mm512_setzero_ph())
        }
        #[inline(always)]
        unsafe fn splat(v: f32) -> Self {
            V512h(_mm512_castsi512_ph(_mm512_set1_epi16(
                f16::from_f32(v).to_bits() as i16,
            )))
        }
        #[inline(always)]
        unsafe fn load(p: *const f32) -> Self {
            join(
                narrow(_mm512_loadu_ps(p)),
                narrow(_mm512_loadu_ps(p.add(16))),
            )
        }
        #[inline(always)]
        unsafe fn store(self, p: *mut f32) {
            let (lo, hi) = widen(self);
            _mm512_storeu_ps(p, lo);
            _mm512_storeu_ps(p.add(16), hi);
        }
        #[inline(always)]
        unsafe fn mask(n: usize) -> __mmask32 {
            ((1u64 << n) - 1) as __mmask32
        }
        #[inline(always)]
        unsafe fn load_m(p: *const f32, m: __mmask32) -> Self {
            let lo = _mm512_maskz_loadu_ps(m as __mmask16, p);
            let hi = _mm512_maskz_loadu_ps((m >> 16) as __mmask16, p.add(16));
            join(narrow(lo), narrow(hi))
        }
        #[inline(always)]
        unsafe fn store_m(self, p: *mut f32, m: __mmask32) {
            let (lo, hi) = widen(self);
            _mm512_mask_storeu_ps(p, m as __mmask16, lo);
            _mm512_mask_storeu_ps(p.add(16), (m >> 16) as __mmask16, hi);
        }
        #[inline(always)]
        unsafe fn load_h(p: *const f16) -> Self {
            V512h(_mm512_castsi512_ph(_mm512_loadu_si512(p.cast())))
        }
        #[inline(always)]
        unsafe fn load_hm(p: *const f16, m: __mmask32) -> Self {
            V512h(_mm512_castsi512_ph(_mm512_maskz_loadu_epi16(m, p.cast())))
        }
        #[inline(always)]
        unsafe fn store_h(self, p: *mut f16) {
            _mm512_storeu_si512(p.cast(), _mm512_castph_si512(self.0))
        }
        #[inline(always)]
        unsafe fn store_hm(self, p: *mut f16, m: __mmask32) {
            _mm512_mask_storeu_epi16(p.cast(), m, _mm512_castph_si512(self.0))
        }
        #[inline(always)]
        unsafe fn add(self, o: Self) -> Self {
            V512h(_mm512_add_ph(self.0, o.0))
        }
        #[inline(always)]
        unsafe fn mul(self, o: Self) -> Self {
            V512h(_mm512_mul_ph(self.0, o.0))
        }
        #[inline(always)]
        unsafe fn div(self, o: Self) -> Self {
            V512h(_mm512_div_ph(self.0, o.0))
        }
        #[inline(always)]
        unsafe fn max(self, o: Self) -> Self {
            V512h(_mm512_max_ph(self.0, o.0))
        }
        #[inline(always)]
        unsafe fn min(self, o: Self) -> Self {
            V512h(_mm512_min_ph(self.0, o.0))
        }
        #[inline(always)]
        unsafe fn fma(self, b: Self, c: Self) -> Self {
            V512h(_mm512_fmadd_ph(self.0, b.0, c.0))
        }
        #[inline(always)]
        unsafe fn pool_max(self, acc: Self) -> Self {
            let nan = _mm512_cmp_ph_mask::<_CMP_UNORD_Q>(self.0, self.0);
            V512h(_mm512_mask_blend_ph(
                nan,
                _mm512_max_ph(self.0, acc.0),
                self.0,
            ))
        }
        #[inline(always)]
        unsafe fn hsum(self) -> f32 {
            let (lo, hi) = widen(self);
            _mm512_reduce_add_ps(_mm512_add_ps(lo, hi))
        }
        #[inline(always)]
        unsafe fn zip(self, b: Self) -> (Self, Self) {
            let (a, b) = (_mm512_castph_si512(self.0), _mm512_castph_si512(b.0));
            let lo = _mm512_set_epi16(
                47, 15, 46, 14, 45, 13, 44, 12, 43, 11, 42, 10, 41, 9, 40, 8, 39, 7, 38, 6, 37, 5,
                36, 4, 35, 3, 34, 2, 33, 1, 32, 0,
            );
            let hi = _mm512_set_epi16(
                63, 31, 62, 30, 61, 29, 60, 28, 59, 27, 58, 26, 57, 25, 56, 24, 55, 23, 54, 22, 53,
                21, 52, 20, 51, 19, 50, 18, 49, 17, 48, 16,
            );
            (
                V512h(_mm512_castsi512_ph(_mm512_permutex2var_epi16(a, lo, b))),
                V512h(_mm512_castsi512_ph(_mm512_permutex2var_epi16(a, hi, b))),
            )
        }
    }
}

/// Defines `unsafe fn $name(isa: Isa, args...)` that runs `$callee::<V, P>(args...)`
/// on the path `isa` names: for AVX-512 and AVX2 inside a `#[target_feature]` function,
/// so that the `#[inline(always)]` generic kernel body and the intrinsics it calls
/// inline into code compiled for that ISA (a closure in between defeats this: LLVM
/// then leaves every intrinsic as a call). `P` is a register-tile size the callee may
/// use: 4 everywhere. (8 on AVX-512 measured 10-30% slower on most depthwise layer
/// shapes, faster only on the widest 3x3 stride-1 rows: more live inputs per tile and
/// longer remainders on 8- and 16-pixel rows.)
///
/// The engine passes only supported ISAs (see [`crate::Isa::supported`]); on targets
/// other than x86-64 every ISA takes the portable path.
macro_rules! simd_entry {
    ($(#[$meta:meta])* $vis:vis unsafe fn $name:ident($($a:ident: $t:ty),* $(,)?) $(-> $r:ty)? => $callee:ident) => {
        $(#[$meta])*
        #[allow(clippy::too_many_arguments)]
        $vis unsafe fn $name(isa: $crate::Isa, $($a: $t),*) $(-> $r)? {
            #[cfg(target_arch = "x86_64")]
            #[target_feature(enable = "avx512f,avx512bw,avx512dq,avx512vl,avx2,fma")]
            #[allow(clippy::too_many_arguments)]
            unsafe fn avx512($($a: $t),*) $(-> $r)? {
                $callee::<$crate::simd::V512, 4>($($a),*)
            }
            #[cfg(target_arch = "x86_64")]
            #[target_feature(enable = "avx2,fma")]
            #[allow(clippy::too_many_arguments)]
            unsafe fn avx2($($a: $t),*) $(-> $r)? {
                $callee::<$crate::simd::V256, 4>($($a),*)
            }
            match isa {
                #[cfg(target_arch = "x86_64")]
                $crate::Isa::Avx512 => {
                    debug_assert!($crate::Isa::Avx512.is_supported());
                    avx512($($a),*)
                }
                #[cfg(target_arch = "x86_64")]
                $crate::Isa::Avx2 => {
                    debug_assert!($crate::Isa::Avx2.is_supported());
                    avx2($($a),*)
                }
                _ => $callee::<$crate::simd::Portable, 4>($($a),*),
            }
        }
    };
}
pub(crate) use simd_entry;

#[cfg(test)]
mod tests {
    use super::*;

    /// Masked half loads and stores, and masked f32 stores, touch exactly the mask's
    /// lanes, on every path.
    #[test]
    fn masked_half_loads_and_stores_keep_to_their_lanes() {
        #[inline(always)]
        fn check<V: Vf>() {
            let src: Vec<f16> = (0..V::W).map(|i| f16::from_f32(i as f32 + 0.5)).collect();
            for n in 0..=V::W {
                // SAFETY: `src` holds `W >= n` halves; the mask covers lanes `..n`.
                unsafe {
                    let m = V::mask(n);
                    let mut got = [7.0f32; 32];
                    V::load_hm(src.as_ptr(), m).store(got.as_mut_ptr());
                    for (i, &g) in got[..V::W].iter().enumerate() {
                        let want = if i < n { i as f32 + 0.5 } else { 0.0 };
                        assert_eq!(g, want, "load, {n} lanes of {}", V::W);
                    }
                    let mut dst32 = vec![-1.0f32; V::W + 2];
                    V::load(got.as_ptr()).store_m(dst32[1..].as_mut_ptr(), m);
                    for (i, &d) in dst32.iter().enumerate() {
                        let want = if (1..=n).contains(&i) {
                            got[i - 1]
                        } else {
                            -1.0
                        };
                        assert_eq!(d, want, "f32 store, {n} lanes of {}", V::W);
                    }
                    let mut dst = vec![f16::from_f32(-1.0); V::W + 2];
                    V::load_h(src.as_ptr()).store_hm(dst[1..].as_mut_ptr(), m);
                    for (i, &d) in dst.iter().enumerate() {
                        let want = if (1..=n).contains(&i) {
                            i as f32 - 0.5
                        } else {
                            -1.0
                        };
                        assert_eq!(d.to_f32(), want, "store, {n} lanes of {}", V::W);
                    }
                }
            }
        }
        check::<Portable>();
        #[cfg(target_arch = "x86_64")]
        {
            #[target_feature(enable = "avx2,fma,f16c")]
            unsafe fn avx2() {
                check::<V256>()
            }
            #[target_feature(enable = "avx512f,avx512bw,avx512dq,avx512vl,avx2,fma,f16c")]
            unsafe fn avx512() {
                check::<V512>()
            }
            #[target_feature(enable = "avx512fp16,avx512f,avx512bw,avx512vl")]
            unsafe fn avx512fp16() {
                check::<V512h>()
            }
            // SAFETY: each runs only when the CPU has its features.
            unsafe {
                if crate::Isa::Avx2.is_supported() {
                    avx2();
                }
                if crate::Isa::Avx512.is_supported() {
                    avx512();
                }
                if crate::isa_f16::has_avx512_fp16() {
                    avx512fp16();
                }
            }
        }
    }

    /// `V512h`'s arithmetic is IEEE half arithmetic lane by lane (each result the
    /// correctly rounded half of the exact one, which f32 computes exactly for
    /// add / mul / fma of halves up to one more rounding, checked against f64), and its
    /// f32 loads, stores and masks convert exactly the lanes they name.
    #[cfg(target_arch = "x86_64")]
    #[test]
    fn half_lanes_are_half_arithmetic() {
        if !crate::isa_f16::has_avx512_fp16() {
            return;
        }
        #[target_feature(enable = "avx512fp16,avx512f,avx512bw,avx512vl")]
        unsafe fn run() {
            let h = |i: usize, s: f32| f16::from_f32(((i * 37 % 23) as f32 - 11.0) * s);
            let a: Vec<f16> = (0..32).map(|i| h(i, 0.37)).collect();
            let b: Vec<f16> = (0..32).map(|i| h(i + 5, 1.9)).collect();
            let c: Vec<f16> = (0..32).map(|i| h(i + 9, 0.011)).collect();
            let r = |x: f64| f16::from_f64(x);
            let mut out = [f16::ZERO; 32];
            // SAFETY: every buffer holds 32 lanes; the CPU has the features (checked).
            unsafe {
                let (va, vb, vc) = (
                    V512h::load_h(a.as_ptr()),
                    V512h::load_h(b.as_ptr()),
                    V512h::load_h(c.as_ptr()),
                );
                type Want<'a> = &'a dyn Fn(usize) -> f16;
                let ops: [(&str, V512h, Want); 5] = [
                    ("add", va.add(vb), &|i| r(a[i].to_f64() + b[i].to_f64())),
                    ("mul", va.mul(vb), &|i| r(a[i].to_f64() * b[i].to_f64())),
                    ("fma", va.fma(vb, vc), &|i| {
                        r(a[i].to_f64() * b[i].to_f64() + c[i].to_f64())
                    }),
                    ("max", va.max(vb), &|i| a[i].max(b[i])),
                    ("min", va.min(vb), &|i| a[i].min(b[i])),
                ];
                for (name, v, want) in ops {
                    v.store_h(out.as_mut_ptr());
                    for (i, o) in out.iter().enumerate() {
                        assert_eq!(o.to_bits(), want(i).to_bits(), "{name} lane {i}");
                    }
                }
                let sum: f32 = a.iter().map(|x| x.to_f32()).sum();
                assert!((va.hsum() - sum).abs() <= 1e-4 * sum.abs().max(1.0));
                let (lo, hi) = va.zip(vb);
                lo.store_h(out.as_mut_ptr());
                assert_eq!(
                    (out[0], out[1], out[30], out[31]),
                    (a[0], b[0], a[15], b[15])
                );
                hi.store_h(out.as_mut_ptr());
                assert_eq!((out[0], out[1], out[31]), (a[16], b[16], b[31]));
                // f32 loads and stores convert, masked ones only the first `n` lanes.
                let f: Vec<f32> = a.iter().map(|x| x.to_f32()).collect();
                for n in [0usize, 1, 15, 16, 17, 31] {
                    let m = V512h::mask(n);
                    let mut got = [9.0f32; 33];
                    V512h::load_m(f.as_ptr(), m).store(got.as_mut_ptr());
                    for (i, &g) in got[..32].iter().enumerate() {
                        assert_eq!(g, if i < n { f[i] } else { 0.0 }, "load_m {n} lane {i}");
                    }
                    let mut dst = [9.0f32; 33];
                    V512h::load(f.as_ptr()).store_m(dst.as_mut_ptr(), m);
                    for (i, &d) in dst.iter().enumerate() {
                        assert_eq!(d, if i < n { f[i] } else { 9.0 }, "store_m {n} lane {i}");
                    }
                }
                V512h::splat(0.1).store_h(out.as_mut_ptr());
                assert!(out.iter().all(|&o| o == f16::from_f32(0.1)));
                let nan = V512h::splat(f32::NAN);
                nan.pool_max(va).store_h(out.as_mut_ptr());
                assert!(out.iter().all(|o| o.is_nan()), "pool_max keeps a new NaN");
                va.pool_max(nan).store_h(out.as_mut_ptr());
                assert!(
                    out.iter().all(|o| o.is_nan()),
                    "pool_max keeps a NaN maximum"
                );
                va.pool_max(vb).store_h(out.as_mut_ptr());
                for (i, o) in out.iter().enumerate() {
                    assert_eq!(*o, a[i].max(b[i]), "pool_max lane {i}");
                }
            }
        }
        // SAFETY: the CPU has AVX512-FP16 (checked above).
        unsafe { run() }
    }
}
