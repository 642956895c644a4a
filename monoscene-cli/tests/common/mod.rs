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

/// `monoscene ARGS --checkpoint CHECKPOINT --image IMAGE --scan SCAN --out OUT`: a prediction
/// with `args` (the subcommand `predict` among them) and its four paths.
pub fn predict_command(
    args: &[&str],
    checkpoint: impl AsRef<Path>,
    image: impl AsRef<Path>,
    scan: impl AsRef<Path>,
    out: impl AsRef<Path>,
) -> Command {
    let mut c = bin();
    c.args(args)
        .arg("--checkpoint")
        .arg(checkpoint.as_ref())
        .arg("--image")
        .arg(image.as_ref())
        .arg("--scan")
        .arg(scan.as_ref())
        .arg("--out")
        .arg(out.as_ref());
    c
}

/// The reference fixture folder (`$MONOSCENE_FIXTURES`, default `../shared/reference` beside the
/// workspace), when present.
pub fn fixtures() -> Option<PathBuf> {
    let dir = std::env::var_os("MONOSCENE_FIXTURES")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("../../shared/reference"));
    dir.is_dir().then_some(dir)
}

pub fn nyu_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../monoscene-data/tests/fixtures")
}

/// The NYUv2 sample's image and scan.
pub fn nyu_sample() -> (PathBuf, PathBuf) {
    let dir = nyu_dir().join("NYUtest");
    (
        dir.join("NYU0001_0000_color.jpg"),
        dir.join("NYU0001_0000.bin"),
    )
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

/// A small SemanticKITTI-geometry model with seeded random weights.
pub fn kitti_checkpoint(dir: &Path) -> PathBuf {
    street_checkpoint(dir, Config::kitti())
}

/// [`kitti_checkpoint`] of another street preset (KITTI-360's: `Config::kitti360()`), written
/// as `DATASET_small.safetensors`.
pub fn street_checkpoint(dir: &Path, preset: Config) -> PathBuf {
    let cfg = Config {
        backbone: Backbone::B0,
        feature: 8,
        ..preset
    };
    let vm = VarMap::new();
    MonoScene::new(&cfg, VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu)).unwrap();
    init_weights(&vm, 2).unwrap();
    let ck = dir.join(format!("{}_small.safetensors", cfg.dataset.name()));
    save_weights(&vm, &cfg, &ck).unwrap();
    ck
}

/// A `u8` `.npy` file's values, read with candle's reader (a check of our writer too).
pub fn read_npy_u8(p: &Path) -> Vec<u8> {
    candle_core::Tensor::read_npy(p)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1::<u8>()
        .unwrap()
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

/// The data a viewer page (`STEM.html`) embeds, parsed.
pub fn page_data(html: &str) -> serde_json::Value {
    let start = html.find("id=\"data\">").expect("a data element") + "id=\"data\">".len();
    let end = start + html[start..].find("</script>").expect("its end");
    serde_json::from_str(&html[start..end]).expect("JSON data")
}

/// A panel's labels, decoded as the page decodes them (base64 of value / LEB128 run pairs).
pub fn page_labels(scene: &serde_json::Value) -> Vec<u8> {
    use base64::Engine;
    let code = base64::engine::general_purpose::STANDARD
        .decode(scene["labels"].as_str().unwrap())
        .unwrap();
    let (mut out, mut i) = (Vec::new(), 0);
    while i < code.len() {
        let v = code[i];
        let (mut n, mut shift) = (0usize, 0);
        loop {
            let c = code[i + 1];
            i += 1;
            n |= ((c & 127) as usize) << shift;
            shift += 7;
            if c & 128 == 0 {
                break;
            }
        }
        i += 1;
        out.extend(std::iter::repeat_n(v, n));
    }
    out
}

/// A headless Chromium for the viewer tests: `$MONOSCENE_CHROMIUM`, or `chromium` on the
/// path (Debian's package; `.ci/run` installs it).
pub fn chromium() -> Option<PathBuf> {
    if let Some(p) = std::env::var_os("MONOSCENE_CHROMIUM") {
        return Some(PathBuf::from(p));
    }
    let path = std::env::var_os("PATH")?;
    std::env::split_paths(&path)
        .flat_map(|d| ["chromium", "chromium-browser"].map(|n| d.join(n)))
        .find(|p| p.is_file())
}

/// Chromium headless on `page` (a file, with `hash` after `#`): software WebGL2, a fixed
/// window, scripts given 8 s of virtual time. `what` is `--screenshot=OUT.png` or
/// `--dump-dom`; returns stdout.
pub fn browse(browser: &Path, page: &Path, hash: &str, what: &str) -> String {
    let url = format!("file://{}#{hash}", page.canonicalize().unwrap().display());
    let profile = tempfile::tempdir().unwrap();
    let out = Command::new(browser)
        .args([
            "--headless=new",
            "--no-sandbox",
            "--disable-gpu",
            "--use-gl=swiftshader",
            "--enable-unsafe-swiftshader",
            "--window-size=1200,800",
            "--hide-scrollbars",
            "--virtual-time-budget=8000",
        ])
        .arg(format!("--user-data-dir={}", profile.path().display()))
        .arg(what)
        .arg(url)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

/// Checks a page in the browser: it renders without errors, its screenshot shows the scene in
/// the class colours, and a drag turns it. `colors` are the class colours (id 0 = empty).
pub fn check_in_browser(browser: &Path, page: &Path, colors: &[[u8; 3]], dir: &Path) {
    let dom = browse(browser, page, "", "--dump-dom");
    let body = &dom[dom.find("<body").unwrap()..];
    let body = &body[..body.find('>').unwrap()];
    assert!(!body.contains("data-errors"), "errors in the page: {dom}");
    assert!(body.contains("data-frames=\""), "never drawn: {body}");
    let voxels: usize = body
        .split("data-voxels=\"")
        .nth(1)
        .and_then(|r| r.split('"').next())
        .and_then(|n| n.parse().ok())
        .expect("data-voxels");
    assert!(voxels > 0, "no voxel drawn: {body}");

    let shot = |hash: &str, name: &str| {
        let png = dir.join(name);
        browse(
            browser,
            page,
            hash,
            &format!("--screenshot={}", png.display()),
        );
        image::open(&png).unwrap().to_rgb8()
    };
    let a = shot("", "a.png");
    // The canvas is right of the 310-pixel side column.
    let (mut scene, mut matched) = (0usize, 0usize);
    for (x, _, p) in a.enumerate_pixels() {
        if x < 320 || p.0.iter().all(|&v| v > 245) {
            continue;
        }
        scene += 1;
        let q = p.0.map(|v| v as f64);
        // A class colour, shaded (faces, edges, outside the view): q = s c.
        let hit = colors[1..].iter().any(|c| {
            let c = c.map(|v| v as f64);
            let s = (q[0] * c[0] + q[1] * c[1] + q[2] * c[2])
                / (c[0] * c[0] + c[1] * c[1] + c[2] * c[2]).max(1.0);
            (0.15..=1.05).contains(&s) && (0..3).all(|k| (q[k] - s * c[k]).abs() <= 10.0)
        });
        matched += hit as usize;
    }
    let canvas = ((a.width() - 320) * a.height()) as usize;
    assert!(
        scene * 50 > canvas,
        "the scene covers {scene} of {canvas} pixels"
    );
    assert!(
        matched * 100 > scene * 85,
        "{matched} of {scene} scene pixels in class colours"
    );
    let b = shot("drag=160,60", "b.png");
    let moved = a.pixels().zip(b.pixels()).filter(|(p, q)| p != q).count();
    assert!(moved * 100 > canvas, "a drag changed {moved} pixels");
}

/// The (step, loss) of every training record in a run folder's `metrics.jsonl`.
pub fn step_losses(run: &Path) -> Vec<(u64, f64)> {
    let text = std::fs::read_to_string(run.join("metrics.jsonl")).unwrap();
    text.lines()
        .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap())
        .filter(|v| v.get("kind").is_none())
        .map(|v| (v["step"].as_u64().unwrap(), v["loss"].as_f64().unwrap()))
        .collect()
}

/// The run state a run folder's checkpoint holds.
pub fn run_state(run: &Path) -> serde_json::Value {
    let file = monoscene::model::weights::SafetensorsFile::open(run.join("checkpoint.safetensors"))
        .unwrap();
    serde_json::from_str(&file.metadata()["monoscene_run_state"]).unwrap()
}
