//! `monoscene submit`: the SemanticKITTI completion benchmark's submission, on sequences made
//! of the fixtures' SemanticKITTI frame with a small model.

use std::io::Read;
use std::path::{Path, PathBuf};

mod common;
use common::*;

const MAP_INV: [u16; 20] = monoscene::data::labels::KITTI_LEARNING_MAP_INV;

/// A SemanticKITTI root of the fixtures' frame (sequence 08, its calibration and labels): `08`
/// as it is, the test split `11` to `21` of it (their voxels name the scored frame; `11` has
/// five more images, not scored) and `22`, whose only scored image is no PNG.
fn dataset(fx: &Path, dir: &Path) -> PathBuf {
    let src = fx.join("samples/semantic_kitti/dataset/sequences/08");
    let root = dir.join("kitti");
    let seqs = root.join("dataset/sequences");
    let copy = |from: &str, seq: &str, to: &str| {
        let dst = seqs.join(seq).join(to);
        std::fs::create_dir_all(dst.parent().unwrap()).unwrap();
        std::fs::copy(src.join(from), dst).unwrap();
    };
    for seq in (8..=8).chain(11..=22).map(|s| format!("{s:02}")) {
        copy("calib.txt", &seq, "calib.txt");
        copy("image_2/000000.png", &seq, "image_2/000000.png");
        copy("voxels/000000.bin", &seq, "voxels/000000.bin");
    }
    for f in ["voxels/000000.label", "voxels/000000.invalid"] {
        copy(f, "08", f);
    }
    for i in 1..6 {
        copy("image_2/000000.png", "11", &format!("image_2/{i:06}.png"));
    }
    std::fs::write(seqs.join("22/image_2/000000.png"), b"not a png").unwrap();
    root
}

/// The test split's sequences, `11` to `21`.
fn test_split() -> Vec<String> {
    (11..=21).map(|s| format!("{s:02}")).collect()
}

fn submit(ck: &Path, root: &Path, out: &Path, extra: &[&str]) -> std::process::Output {
    bin()
        .args(["--quiet", "submit", "--checkpoint"])
        .arg(ck)
        .arg("--data-root")
        .arg(root)
        .arg("--out")
        .arg(out)
        .args(extra)
        .output()
        .unwrap()
}

#[test]
fn submit_writes_the_scored_frames_as_the_server_takes_them() {
    let Some(fx) = fixtures() else {
        eprintln!("SKIPPED: no $MONOSCENE_FIXTURES (the SemanticKITTI sample)");
        return;
    };
    let tmp = tempfile::tempdir().unwrap();
    let ck = kitti_checkpoint(tmp.path());
    let root = dataset(&fx, tmp.path());
    let out = tmp.path().join("submission");
    // The test split by default; 08 (the val split, with labels) beside it.
    let st = submit(&ck, &root, &out, &["--zip"]);
    assert_success(&st);
    let stdout = String::from_utf8_lossy(&st.stdout);
    assert!(stdout.contains("submission.zip"), "{stdout}");
    let st = submit(&ck, &root, &tmp.path().join("val"), &["--sequences", "08"]);
    assert_success(&st);
    let stdout = String::from_utf8_lossy(&st.stdout);
    assert!(stdout.contains("val"), "{stdout}");
    let zip_path = tmp.path().join("submission.zip");
    let label = |rel: &str| std::fs::read(out.join(rel)).unwrap();
    let files: Vec<String> = test_split()
        .iter()
        .map(|s| format!("sequences/{s}/predictions/000000.label"))
        .collect();
    for f in &files {
        let bytes = label(f);
        assert_eq!(bytes.len(), 2 * 256 * 256 * 32, "{f}");
        let raw: Vec<u16> = bytes
            .chunks_exact(2)
            .map(|c| u16::from_le_bytes([c[0], c[1]]))
            .collect();
        assert!(
            raw.iter().all(|r| MAP_INV.contains(r)),
            "{f}: raw ids of classes only"
        );
    }
    if let Some(keep) = std::env::var_os("MONOSCENE_KEEP_SUBMISSION") {
        // For the official scripts (see `official_scripts_agree`): the data, the submission.
        let keep = PathBuf::from(keep);
        for (from, to) in [
            (&root, "kitti"),
            (&out, "submission"),
            (&tmp.path().join("val"), "val"),
        ] {
            let st = std::process::Command::new("cp")
                .arg("-r")
                .arg(from)
                .arg(keep.join(to))
                .status()
                .unwrap();
            assert!(st.success());
        }
        std::fs::copy(&zip_path, keep.join("submission.zip")).unwrap();
        std::fs::copy(&ck, keep.join("kitti_small.safetensors")).unwrap();
    }
    // Nothing else: the other images of 11 are not scored.
    let listed: Vec<_> = std::fs::read_dir(out.join("sequences/11/predictions"))
        .unwrap()
        .collect();
    assert_eq!(listed.len(), 1);
    // The same labels as `predict` gives the frame, through the inverse learning map.
    let pred = tmp.path().join("predict");
    assert_success(
        &bin()
            .args(["--quiet", "predict", "--no-html", "--checkpoint"])
            .arg(&ck)
            .arg("--sequence")
            .arg(root.join("dataset/sequences/08"))
            .arg("--out")
            .arg(&pred)
            .output()
            .unwrap(),
    );
    let classes = read_npy_u8(&pred.join("000000.labels.npy"));
    let want: Vec<u8> = classes
        .iter()
        .flat_map(|&c| MAP_INV[c as usize].to_le_bytes())
        .collect();
    let val = std::fs::read(tmp.path().join("val/sequences/08/predictions/000000.label")).unwrap();
    assert!(val == want, "submission and predict differ");
    // The archive: the folders as entries of their own, then every prediction.
    let mut z = zip::ZipArchive::new(std::fs::File::open(&zip_path).unwrap()).unwrap();
    let names: Vec<String> = (0..z.len())
        .map(|i| z.by_index(i).unwrap().name().unwrap().to_string())
        .collect();
    let mut dirs = vec!["sequences/".to_string()];
    for s in test_split() {
        dirs.push(format!("sequences/{s}/"));
        dirs.push(format!("sequences/{s}/predictions/"));
    }
    for d in &dirs {
        assert!(names.contains(d), "{d} in {names:?}");
    }
    for f in &files {
        let mut bytes = Vec::new();
        z.by_name(f).unwrap().read_to_end(&mut bytes).unwrap();
        assert!(bytes == label(f), "{f} in the zip");
    }
    assert_eq!(names.len(), dirs.len() + files.len(), "{names:?}");
    // The official `evaluate_completion.py` (PRBonn/semantic-kitti-api, numpy 1.23) on the
    // val submission above printed "IoU Cmpltn = 26.75", "mIoU SSC = 0.04", "IoU class 13
    // [building] = 0.002", "IoU class 14 [fence] = 0.005", every other class 0.000; and
    // `validate_submission.py --task completion` accepted the test split's zip. (Made with
    // MONOSCENE_KEEP_SUBMISSION=DIR, then the scripts on DIR.) `eval` scores the same.
    let json = tmp.path().join("eval.json");
    let st = bin()
        .args(["--quiet", "eval", "--checkpoint"])
        .arg(&ck)
        .arg("--data-root")
        .arg(&root)
        .arg("--json")
        .arg(&json)
        .output()
        .unwrap();
    assert_success(&st);
    let m: serde_json::Value = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
    let pct = |v: &serde_json::Value| (v.as_f64().unwrap() * 1e4).round() / 1e2;
    assert_eq!((pct(&m["iou"]), pct(&m["miou"])), (26.75, 0.04), "{m}");
    for (class, official) in m["iou_per_class"].as_object().unwrap() {
        let want = match class.as_str() {
            "building" => 0.002,
            "fence" => 0.005,
            _ => 0.0,
        };
        let got = (official.as_f64().unwrap() * 1e3).round() / 1e3;
        assert_eq!(got, want, "{class}");
    }
    // A second submission into the same folder is refused; so is a NYUv2 model.
    assert_one_line_error(
        &submit(&ck, &root, &out, &["--sequences", "08"]),
        "holds files already",
    );
    let nyu = small_checkpoint(tmp.path());
    let o = tmp.path().join("nyu");
    assert_one_line_error(
        &submit(&nyu, &root, &o, &["--sequences", "08"]),
        "NYUv2 model",
    );
    assert!(!o.exists());
}

#[test]
fn a_frame_that_fails_leaves_nothing() {
    let Some(fx) = fixtures() else {
        eprintln!("SKIPPED: no $MONOSCENE_FIXTURES (the SemanticKITTI sample)");
        return;
    };
    let tmp = tempfile::tempdir().unwrap();
    let ck = kitti_checkpoint(tmp.path());
    let root = dataset(&fx, tmp.path());
    let out = tmp.path().join("submission");
    let st = submit(&ck, &root, &out, &["--sequences", "08,22", "--zip"]);
    assert_one_line_error(&st, "22/image_2/000000.png");
    assert!(!out.exists(), "a failed submission left its folder");
    assert!(!tmp.path().join("submission.zip").exists());
    for bad in ["8", "1x", "../08"] {
        let st = submit(&ck, &root, &out, &["--sequences", bad]);
        assert_one_line_error(&st, "no SemanticKITTI sequence");
    }
    let st = submit(&ck, &root, &out, &["--sequences", "23"]);
    assert_one_line_error(&st, "23: no such sequence folder");
    let st = submit(&ck, &root, &out, &["--sequences", "08,08", "--zip"]);
    assert_one_line_error(&st, "--sequences: 08 is given twice");
    assert!(!out.exists());
}
