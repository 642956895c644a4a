//! One vector register of f32 lanes, over the widths the kernels are written for: each kernel
//! is one generic source (`#[inline(always)]`, generic over [`F32x`]) compiled inside a
//! `#[target_feature]` function per instruction set, which the dispatcher picks at run time
//! ([`super::isa`]). The register tile sizes stay per instruction set (32 zmm against 16 ymm
//! registers), as const parameters of the generic kernels.
//!
//! Every method is `unsafe`: it may only run inside a function compiled with the vector
//! type's target features, on pointers valid for the lanes it touches.

use super::isa::Isa;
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

/// `out[k][j] = sum_e c[k][e] * inp[e][j]` for `j < n`: `c.len()` linear combinations of
/// `E` rows (the Winograd transforms), in vectors of `isa`, one lane at a time for the rest.
///
/// # Panics
/// If a row of `inp` is shorter than `n`, `out` has fewer rows than `c`, or one is shorter
/// than `n` (callers size them from the same geometry).
pub(super) fn combine<const E: usize>(
    isa: Isa,
    inp: [&[f32]; E],
    c: &[[f32; E]],
    out: &mut [&mut [f32]],
    n: usize,
) {
    assert!(
        inp.iter().all(|r| r.len() >= n)
            && out.len() >= c.len()
            && out.iter().all(|r| r.len() >= n)
    );
    // SAFETY: the rows were checked above; each path runs only where the CPU has it.
    unsafe {
        let done = match isa {
            #[cfg(target_arch = "x86_64")]
            Isa::Avx512 => combine_avx512(&inp, c, out, n),
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2 => combine_avx2(&inp, c, out, n),
            _ => 0,
        };
        combine_lanes::<f32, E>(&inp, c, out, done, n);
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn combine_avx512<const E: usize>(
    inp: &[&[f32]; E],
    c: &[[f32; E]],
    out: &mut [&mut [f32]],
    n: usize,
) -> usize {
    // SAFETY: the caller's contract.
    unsafe { combine_lanes::<__m512, E>(inp, c, out, 0, n) }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn combine_avx2<const E: usize>(
    inp: &[&[f32]; E],
    c: &[[f32; E]],
    out: &mut [&mut [f32]],
    n: usize,
) -> usize {
    // SAFETY: the caller's contract.
    unsafe { combine_lanes::<__m256, E>(inp, c, out, 0, n) }
}

/// [`combine`] for the whole vectors of `V` in `from..to`; returns where it stopped.
///
/// # Safety
/// Inside a function with `V`'s target features; the rows as [`combine`] checks them, for `to`.
#[inline(always)]
unsafe fn combine_lanes<V: F32x, const E: usize>(
    inp: &[&[f32]; E],
    c: &[[f32; E]],
    out: &mut [&mut [f32]],
    from: usize,
    to: usize,
) -> usize {
    let mut j = from;
    // SAFETY: j + LANES <= to, within every row (the caller's contract).
    unsafe {
        while j + V::LANES <= to {
            let x: [V; E] = std::array::from_fn(|e| V::load(inp[e].as_ptr().add(j)));
            for (ck, o) in c.iter().zip(out.iter_mut()) {
                let mut acc = V::zero();
                for (&ce, &xe) in ck.iter().zip(&x) {
                    acc = acc.fmadd(V::splat(ce), xe);
                }
                acc.store(o.as_mut_ptr().add(j));
            }
            j += V::LANES;
        }
    }
    j
}
