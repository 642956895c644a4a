//! What the binary's tests share: the binary, the NYUv2 sample, a small checkpoint, checks of
//! a command's exit and error line.
#![allow(dead_code)]

use candle_core::{DType, Device};
use candle_nn::{VarBuilder, VarMap};
use monoscene::model::{Backbone, Config, MonoScene};
use monoscene::train::{init_weights, save_weights};
use std::path::{Path, PathBuf};
use std::process::Command;

pub fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_monoscene"))
}

pub fn nyu_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../monoscene-data/tests/fixtures")
}

/// A small NYUv2-geometry model (B0, feature 8) with seeded random weights, saved with its config.
pub fn small_checkpoint(dir: &Path) -> PathBuf {
    let cfg = Config {
        backbone: Backbone::B0,
        feature: 8,
        ..Config::nyu()
    };
    let vm = VarMap::new();
    MonoScene::new(&cfg, VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu)).unwrap();
    init_weights(&vm, 7).unwrap();
    let p = dir.join("small.safetensors");
    save_weights(&vm, &cfg, &p).unwrap();
    p
}

pub fn read_npy_u8(p: &Path) -> Vec<u8> {
    let b = std::fs::read(p).unwrap();
    let hl = u16::from_le_bytes([b[8], b[9]]) as usize;
    b[10 + hl..].to_vec()
}

pub fn assert_success(out: &std::process::Output) {
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

pub fn assert_one_line_error(out: &std::process::Output, needle: &str) {
    assert_eq!(
        out.status.code(),
        Some(2),
        "exit code; stderr: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let err = String::from_utf8_lossy(&out.stderr);
    let lines: Vec<&str> = err.lines().filter(|l| !l.trim().is_empty()).collect();
    assert_eq!(lines.len(), 1, "one line: {err}");
    assert!(lines[0].contains(needle), "{needle:?} in {err}");
    assert!(!err.contains("panicked"), "{err}");
}
