//! One vector register of f32 lanes, over the widths the kernels are written for: each kernel
//! is one generic source (`#[inline(always)]`, generic over [`F32x`]) compiled inside a
//! `#[target_feature]` function per instruction set, which the dispatcher picks at run time
//! ([`super::isa`]). The register tile sizes stay per instruction set (32 zmm against 16 ymm
//! registers), as const parameters of the generic kernels.
//!
//! Every method is `unsafe`: it may only run inside a function compiled with the vector
//! type's target features, on pointers valid for the lanes it touches.

#[cfg(target_arch = "x86_64")]
use std::arch::x86_64::*;

/// A vector of `LANES` f32.
pub(super) trait F32x: Copy {
    /// Lanes per vector.
    const LANES: usize;
    /// All zeros.
    unsafe fn zero() -> Self;
    /// `v` in every lane.
    unsafe fn splat(v: f32) -> Self;
    /// `LANES` floats from `p` (unaligned).
    unsafe fn load(p: *const f32) -> Self;
    /// Stores all lanes at `p` (unaligned).
    unsafe fn store(self, p: *mut f32);
    /// `a * b + self`, fused.
    unsafe fn fmadd(self, a: Self, b: Self) -> Self;
    /// `self + b`.
    unsafe fn add(self, b: Self) -> Self;
}

#[cfg(target_arch = "x86_64")]
impl F32x for __m512 {
    const LANES: usize = 16;
    #[inline(always)]
    unsafe fn zero() -> Self {
        unsafe { _mm512_setzero_ps() }
    }
    #[inline(always)]
    unsafe fn splat(v: f32) -> Self {
        unsafe { _mm512_set1_ps(v) }
    }
    #[inline(always)]
    unsafe fn load(p: *const f32) -> Self {
        unsafe { _mm512_loadu_ps(p) }
    }
    #[inline(always)]
    unsafe fn store(self, p: *mut f32) {
        unsafe { _mm512_storeu_ps(p, self) }
    }
    #[inline(always)]
    unsafe fn fmadd(self, a: Self, b: Self) -> Self {
        unsafe { _mm512_fmadd_ps(a, b, self) }
    }
    #[inline(always)]
    unsafe fn add(self, b: Self) -> Self {
        unsafe { _mm512_add_ps(self, b) }
    }
}

#[cfg(target_arch = "x86_64")]
impl F32x for __m256 {
    const LANES: usize = 8;
    #[inline(always)]
    unsafe fn zero() -> Self {
        unsafe { _mm256_setzero_ps() }
    }
    #[inline(always)]
    unsafe fn splat(v: f32) -> Self {
        unsafe { _mm256_set1_ps(v) }
    }
    #[inline(always)]
    unsafe fn load(p: *const f32) -> Self {
        unsafe { _mm256_loadu_ps(p) }
    }
    #[inline(always)]
    unsafe fn store(self, p: *mut f32) {
        unsafe { _mm256_storeu_ps(p, self) }
    }
    #[inline(always)]
    unsafe fn fmadd(self, a: Self, b: Self) -> Self {
        unsafe { _mm256_fmadd_ps(a, b, self) }
    }
    #[inline(always)]
    unsafe fn add(self, b: Self) -> Self {
        unsafe { _mm256_add_ps(self, b) }
    }
}

/// Asks for the cache line that holds `p` to be brought into L2 ahead of its use (a hint: it
/// never faults, so `p` may be any address; a no-op off x86-64).
#[inline(always)]
pub(super) fn prefetch_l2(p: *const f32) {
    #[cfg(target_arch = "x86_64")]
    // SAFETY: a prefetch is a hint that reads nothing architecturally and never faults; SSE is
    // part of x86-64.
    unsafe {
        _mm_prefetch::<_MM_HINT_T1>(p.cast())
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = p;
}

/// One lane: the kernels' portable form (the generic path, other architectures).
impl F32x for f32 {
    const LANES: usize = 1;
    #[inline(always)]
    unsafe fn zero() -> Self {
        0.0
    }
    #[inline(always)]
    unsafe fn splat(v: f32) -> Self {
        v
    }
    #[inline(always)]
    unsafe fn load(p: *const f32) -> Self {
        unsafe { *p }
    }
    #[inline(always)]
    unsafe fn store(self, p: *mut f32) {
        unsafe { *p = self }
    }
    #[inline(always)]
    unsafe fn fmadd(self, a: Self, b: Self) -> Self {
        // Unfused: `mul_add` is a library call without hardware FMA.
        a * b + self
    }
    #[inline(always)]
    unsafe fn add(self, b: Self) -> Self {
        self + b
    }
}

/// The register tile of the sums whose broadcasts come from M separate rows (the direct
/// kernel's weight gradient, the valid-tap boxes both ways): `acc[m][..N * LANES] +=
/// sum_{k < kn} x[m][k * xstep] * w[k * ldw..][..N * LANES]`, M x N vectors of sums held in
/// registers across the `kn` steps.
///
/// # Safety
/// Inside a function with `V`'s target features; `x[m] + k * xstep` readable for k < kn,
/// `w + k * ldw` has `N * LANES` readable floats for k < kn, `acc[m]` has `N * LANES`
/// readable and writable floats.
#[inline(always)]
pub(super) unsafe fn outer_tile<V: F32x, const M: usize, const N: usize>(
    kn: usize,
    x: &[*const f32; M],
    xstep: usize,
    w: *const f32,
    ldw: usize,
    acc: &[*mut f32; M],
) {
    // SAFETY: the caller's contract.
    unsafe {
        let mut r = [[V::zero(); N]; M];
        for (row, a) in r.iter_mut().zip(acc) {
            for (j, v) in row.iter_mut().enumerate() {
                *v = V::load(a.add(V::LANES * j));
            }
        }
        for k in 0..kn {
            let mut wv = [V::zero(); N];
            for (j, v) in wv.iter_mut().enumerate() {
                *v = V::load(w.add(k * ldw + V::LANES * j));
            }
            for (row, xm) in r.iter_mut().zip(x) {
                let xb = V::splat(*xm.add(k * xstep));
                for (a, v) in row.iter_mut().zip(&wv) {
                    *a = a.fmadd(xb, *v);
                }
            }
        }
        for (row, a) in r.iter().zip(acc) {
            for (j, v) in row.iter().enumerate() {
                v.store(a.add(V::LANES * j));
            }
        }
    }
}
