//! Shared helpers of the integration tests: locating the reference fixtures.
#![allow(dead_code)]

use candle_core::{Device, Tensor};
use std::collections::HashMap;
use std::path::PathBuf;

/// The reference fixture folder: `$MONOSCENE_FIXTURES`, else `../shared/reference` relative to
/// the workspace root. `None` (after a loud message) when it does not exist.
pub fn reference_dir() -> Option<PathBuf> {
    let dir = match std::env::var_os("MONOSCENE_FIXTURES") {
        Some(d) => PathBuf::from(d),
        None => PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../shared/reference"),
    };
    if dir.is_dir() {
        Some(dir)
    } else {
        eprintln!(
            "SKIPPED: reference fixture dir not found ({}), set MONOSCENE_FIXTURES",
            dir.display()
        );
        None
    }
}

/// The fixtures copied into this crate (`tests/fixtures`).
pub fn local_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures")
}

/// Loads a safetensors file into CPU tensors.
pub fn load(path: &std::path::Path) -> HashMap<String, Tensor> {
    candle_core::safetensors::load(path, &Device::Cpu)
        .unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

pub fn u8s(t: &Tensor) -> Vec<u8> {
    t.flatten_all().unwrap().to_vec1::<u8>().unwrap()
}
pub fn f32s(t: &Tensor) -> Vec<f32> {
    t.flatten_all().unwrap().to_vec1::<f32>().unwrap()
}
pub fn f64s(t: &Tensor) -> Vec<f64> {
    t.flatten_all().unwrap().to_vec1::<f64>().unwrap()
}
pub fn i64s(t: &Tensor) -> Vec<i64> {
    t.flatten_all()
        .unwrap()
        .to_dtype(candle_core::DType::I64)
        .unwrap()
        .to_vec1::<i64>()
        .unwrap()
}

/// Count of positions where two slices differ, and the first few of them.
pub fn diff<T: PartialEq + Copy + std::fmt::Debug>(
    a: &[T],
    b: &[T],
) -> (usize, Vec<(usize, T, T)>) {
    assert_eq!(a.len(), b.len(), "length mismatch");
    let mut n = 0;
    let mut first = Vec::new();
    for (i, (&x, &y)) in a.iter().zip(b).enumerate() {
        if x != y {
            n += 1;
            if first.len() < 8 {
                first.push((i, x, y));
            }
        }
    }
    (n, first)
}
