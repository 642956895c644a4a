//! Shared helpers of the integration tests: fixture loading and comparisons.
#![allow(dead_code)]

use std::collections::HashMap;
use std::path::PathBuf;

use candle_core::{DType, Device, Tensor};

pub mod oracle;
pub mod parity;

/// The small fixture committed with the crate (`tools/make_fixture.py` wrote it).
pub fn local_fixture() -> HashMap<String, Tensor> {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/losses_nyu_like.safetensors");
    candle_core::safetensors::load(&path, &Device::Cpu)
        .unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

/// The shared reference directory: `MONOSCENE_FIXTURES`, else `../shared/reference` next to
/// the workspace root. `None` (after a loud message) when it does not exist.
pub fn reference_dir() -> Option<PathBuf> {
    let dir = match std::env::var_os("MONOSCENE_FIXTURES") {
        Some(d) => PathBuf::from(d),
        None => PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../shared/reference"),
    };
    if dir.join("losses.safetensors").is_file() {
        Some(dir)
    } else {
        eprintln!(
            "SKIPPED: {} (losses.safetensors) fixture dir not found, set MONOSCENE_FIXTURES",
            dir.display()
        );
        None
    }
}

/// The full `losses.safetensors`, or `None` (skipped loudly).
pub fn full_fixture() -> Option<HashMap<String, Tensor>> {
    let path = reference_dir()?.join("losses.safetensors");
    Some(
        candle_core::safetensors::load(&path, &Device::Cpu)
            .unwrap_or_else(|e| panic!("{}: {e}", path.display())),
    )
}

pub fn get<'a>(m: &'a HashMap<String, Tensor>, key: &str) -> &'a Tensor {
    m.get(key)
        .unwrap_or_else(|| panic!("fixture tensor `{key}` missing"))
}

pub fn scalar(t: &Tensor) -> f64 {
    t.to_dtype(DType::F64)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1::<f64>()
        .unwrap()[0]
}

pub fn values(t: &Tensor) -> Vec<f64> {
    t.to_dtype(DType::F64)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1::<f64>()
        .unwrap()
}

/// Asserts `|got - want| <= rel * |want|` and returns the relative error.
pub fn assert_rel(what: &str, got: f64, want: f64, rel: f64) -> f64 {
    let err = (got - want).abs() / want.abs().max(f64::MIN_POSITIVE);
    assert!(
        err <= rel,
        "{what}: got {got}, want {want}, relative error {err:.3e} > {rel:.1e}"
    );
    err
}

/// Asserts `max|got - want| <= tol * max(1, max|want|)` (the acceptance tolerance) and also
/// `max|got - want| <= scaled * max|want|` (a tolerance relative to the gradient's own scale,
/// which the tiny gradients of these fixtures need to make the check meaningful). Returns
/// `max|got - want| / max|want|`.
pub fn assert_grad(what: &str, got: &Tensor, want: &Tensor, tol: f64, scaled: f64) -> f64 {
    assert_eq!(got.dims(), want.dims(), "{what}: shape");
    let g = values(got);
    let w = values(want);
    let max_w = w.iter().fold(0f64, |a, x| a.max(x.abs()));
    let max_err = g
        .iter()
        .zip(&w)
        .fold(0f64, |a, (x, y)| a.max((x - y).abs()));
    assert!(
        g.iter().all(|x| x.is_finite()),
        "{what}: non-finite gradient"
    );
    assert!(
        max_err <= tol * max_w.max(1.0),
        "{what}: max abs error {max_err:.3e} > {tol:.1e} * max(1, {max_w:.3e})"
    );
    assert!(
        max_err <= scaled * max_w,
        "{what}: max abs error {max_err:.3e} > {scaled:.1e} * max|g| = {:.3e}",
        scaled * max_w
    );
    max_err / max_w
}

/// Frustum masks `(B, F, X, Y, Z)` u8 from the fixture's voxel -> frustum index (`F` = none)
/// and the target (masks exclude unknown voxels), as the reference data pipeline builds them.
pub fn frustum_masks(frustum_id: &Tensor, target: &Tensor, n_frustums: usize) -> Tensor {
    let known = target.ne(255.0).unwrap();
    let masks: Vec<Tensor> = (0..n_frustums)
        .map(|f| {
            (frustum_id.eq(f as f64).unwrap() * &known)
                .unwrap()
                .unsqueeze(1)
                .unwrap()
        })
        .collect();
    Tensor::cat(&masks, 1).unwrap()
}
