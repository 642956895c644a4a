//! Helpers of the kernels' unit tests: seeded inputs, geometries, comparisons.

use super::geometry::Geometry;
use super::isa::{with_isa, Isa};

/// Runs `f` on every kernel path this CPU runs (named in its output), best first.
pub fn for_each_isa(mut f: impl FnMut(Isa)) {
    let paths = Isa::available();
    eprintln!("kernel paths tested on this CPU: {paths:?}");
    for isa in paths {
        with_isa(isa, || f(isa)).expect("an available path");
    }
}

/// `n` values in [-1, 1) from a seeded LCG.
pub fn rand(n: usize, seed: u64) -> Vec<f32> {
    let step = |s: u64| {
        s.wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407)
    };
    let mut s = step(seed);
    (0..n)
        .map(|_| {
            s = step(s);
            ((s >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
        })
        .collect()
}

/// The geometry of a convolution with padding `lo` before and `hi` after each axis.
#[allow(clippy::too_many_arguments)]
pub fn geometry(
    n: usize,
    cin: usize,
    cout: usize,
    i: [usize; 3],
    k: [usize; 3],
    s: [usize; 3],
    d: [usize; 3],
    lo: [usize; 3],
    hi: [usize; 3],
) -> Geometry {
    let o = std::array::from_fn(|a| {
        Geometry::out_size(i[a], k[a], s[a], d[a], lo[a], hi[a]).expect("a valid test geometry")
    });
    Geometry {
        n,
        cin,
        cout,
        groups: 1,
        i,
        o,
        k,
        s,
        d,
        p: lo,
    }
}

/// Asserts max|a - b| <= 1e-5 * max(1, max|b|).
pub fn close(a: &[f32], b: &[f32], what: &str) {
    close_within(a, b, 1e-5, what);
}

/// Asserts max|a - b| <= `tol` * max(1, max|b|).
pub fn close_within(a: &[f32], b: &[f32], tol: f32, what: &str) {
    assert_eq!(a.len(), b.len(), "{what}: lengths");
    let scale = b.iter().fold(1f32, |m, v| m.max(v.abs()));
    let err = a.iter().zip(b).fold(0f32, |m, (x, y)| m.max((x - y).abs()));
    assert!(
        err <= tol * scale,
        "{what}: max error {err} (scale {scale})"
    );
}

/// Asserts that `yb` (bf16 products) is within 2e-2 * max|y| of `y` (f32) and not identical
/// to it (so that it did run in bf16).
pub fn bf16_close(yb: &[f32], y: &[f32], what: &str) {
    let scale = y.iter().fold(0f32, |m, v| m.max(v.abs()));
    let err = yb
        .iter()
        .zip(y)
        .fold(0f32, |m, (a, b)| m.max((a - b).abs()));
    assert!(
        err <= 2e-2 * scale,
        "bf16 {what}: max error {err} of {scale}"
    );
    assert!(err > 0.0, "bf16 {what}: identical to f32, not run in bf16?");
}
