//! SSCBench-KITTI-360 through the binary, on synthetic sequences in its layout: train two
//! steps, eval (with the papers' table), predict and preprocess with `--preset kitti360`, and
//! the one-line errors of bad files.

mod common;
use common::*;
use monoscene::data::kitti360::{preprocessed_paths, sequence_name, TRAIN_SEQUENCES};
use monoscene::data::synthetic::write_street_sequence;
use std::path::Path;

/// Every training sequence with one frame, the validation sequence (06) with two.
fn write_dataset(root: &Path) {
    for (i, &n) in TRAIN_SEQUENCES.iter().enumerate() {
        write_street_sequence(root, &sequence_name(n), 1, 100 + i as u64).unwrap();
    }
    write_street_sequence(root, &sequence_name(6), 2, 7).unwrap();
}

#[test]
fn train_eval_predict_and_preprocess_kitti360() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("KITTI-360");
    write_dataset(&data);
    let pre = tmp.path().join("preprocess");
    let run = tmp.path().join("run");
    let st = bin()
        .args([
            "--quiet",
            "train",
            "--preset",
            "kitti360",
            "--backbone",
            "b0",
        ])
        .args([
            "--feature",
            "8",
            "--downscale",
            "4",
            "--max-steps",
            "2",
            "--data-root",
        ])
        .arg(&data)
        .arg("--preprocess-root")
        .arg(&pre)
        .arg("--out")
        .arg(&run)
        .output()
        .unwrap();
    assert_success(&st);
    let ck = run.join("last.safetensors");
    assert!(ck.is_file());
    let file = monoscene::model::weights::WeightFile::open(&ck).unwrap();
    let cfg = monoscene::model::MonoScene::config_of(&file).unwrap();
    assert_eq!(cfg.dataset, monoscene::model::Dataset::Kitti360);
    assert_eq!(cfg.n_classes, 19);
    let steps = std::fs::read_to_string(run.join("metrics.jsonl")).unwrap();
    assert!(steps.lines().count() >= 2, "{steps}");
    // The training filled the preprocess folder in the port's layout.
    let seq06 = sequence_name(6);
    for id in ["000000", "000005"] {
        for p in preprocessed_paths(&pre, &seq06, id) {
            assert!(p.is_file(), "{}", p.display());
        }
    }

    // eval scores the val split by default, and writes the papers' table.
    let (json, md, csv) = (
        tmp.path().join("m.json"),
        tmp.path().join("m.md"),
        tmp.path().join("m.csv"),
    );
    let st = bin()
        .args([
            "--quiet",
            "eval",
            "--preset",
            "kitti360",
            "--downscale",
            "4",
        ])
        .arg("--checkpoint")
        .arg(&ck)
        .arg("--data-root")
        .arg(&data)
        .arg("--preprocess-root")
        .arg(&pre)
        .arg("--json")
        .arg(&json)
        .arg("--markdown")
        .arg(&md)
        .arg("--csv")
        .arg(&csv)
        .output()
        .unwrap();
    assert_success(&st);
    let stdout = String::from_utf8_lossy(&st.stdout);
    let table = std::fs::read_to_string(&md).unwrap();
    assert!(
        stdout.contains(&table),
        "the table is printed too: {stdout}"
    );
    let header = table.lines().next().unwrap();
    assert!(
        header.starts_with("| Method | IoU | mIoU | car | bicycle | motorcycle | truck |"),
        "{header}"
    );
    assert!(
        header.ends_with("| other-structure | other-object |"),
        "{header}"
    );
    let m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    assert_eq!(m["scenes"], 2);
    let csv = std::fs::read_to_string(&csv).unwrap();
    let rows: Vec<Vec<&str>> = csv.lines().map(|l| l.split(',').collect()).collect();
    assert_eq!(rows.len(), 2);
    assert_eq!(rows[0][..3], ["method", "IoU", "mIoU"]);
    assert_eq!(rows[1][0], "last");
    let iou: f64 = rows[1][1].parse().unwrap();
    let miou: f64 = rows[1][2].parse().unwrap();
    assert!((iou - 100.0 * m["iou"].as_f64().unwrap()).abs() < 1e-4);
    assert!((miou - 100.0 * m["miou"].as_f64().unwrap()).abs() < 1e-4);
    let car: f64 = rows[1][3].parse().unwrap();
    assert!((car - 100.0 * m["iou_per_class"]["car"].as_f64().unwrap()).abs() < 1e-4);

    // predict on the sequence folder: KITTI-360's camera, 19 classes.
    let out = tmp.path().join("pred");
    let st = bin()
        .args([
            "--quiet",
            "predict",
            "--preset",
            "kitti360",
            "--downscale",
            "4",
        ])
        .arg("--checkpoint")
        .arg(&ck)
        .arg("--sequence")
        .arg(data.join("data_2d_raw").join(&seq06))
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    assert_success(&st);
    // A SemanticKITTI preset is not this checkpoint's.
    let st = bin()
        .args(["--quiet", "predict", "--preset", "kitti", "--checkpoint"])
        .arg(&ck)
        .arg("--sequence")
        .arg(data.join("data_2d_raw").join(&seq06))
        .arg("--out")
        .arg(tmp.path().join("refused"))
        .output()
        .unwrap();
    assert_one_line_error(&st, "--preset kitti");
    for id in ["000000", "000005"] {
        let labels = read_npy_u8(&out.join(format!("{id}.labels.npy")));
        assert_eq!(labels.len(), 256 * 256 * 32);
        assert!(labels.iter().all(|&c| c < 19), "{id}");
    }

    // preprocess writes what the training wrote, for every sequence present.
    let pre2 = tmp.path().join("preprocess2");
    let st = bin()
        .args([
            "--quiet",
            "preprocess",
            "--preset",
            "kitti360",
            "--data-root",
        ])
        .arg(&data)
        .arg("--out")
        .arg(&pre2)
        .output()
        .unwrap();
    assert_success(&st);
    for id in ["000000", "000005"] {
        for (a, b) in preprocessed_paths(&pre, &seq06, id)
            .iter()
            .zip(preprocessed_paths(&pre2, &seq06, id).iter())
        {
            assert_eq!(
                std::fs::read(a).unwrap(),
                std::fs::read(b).unwrap(),
                "{}",
                b.display()
            );
        }
    }
    let first = sequence_name(TRAIN_SEQUENCES[0]);
    assert!(preprocessed_paths(&pre2, &first, "000000")[0].is_file());
}

#[test]
fn bad_kitti360_files_are_one_line_errors() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("KITTI-360");
    let seq06 = sequence_name(6);
    write_street_sequence(&data, &seq06, 2, 7).unwrap();
    let voxels = data.join("data_2d_raw").join(&seq06).join("voxels");
    let preprocess = |out: &Path| {
        bin()
            .args([
                "--quiet",
                "preprocess",
                "--preset",
                "kitti360",
                "--data-root",
            ])
            .arg(&data)
            .arg("--out")
            .arg(out)
            .output()
            .unwrap()
    };
    let out = tmp.path().join("pre");
    // A truncated .label.
    let label = voxels.join("000005.label");
    let bytes = std::fs::read(&label).unwrap();
    std::fs::write(&label, &bytes[..1000]).unwrap();
    let st = preprocess(&out);
    assert_one_line_error(&st, "000005.label");
    assert_one_line_error(&st, "1000");
    assert!(!out.exists(), "nothing half-written");
    std::fs::write(&label, &bytes).unwrap();
    // A .invalid of neither size.
    let invalid = voxels.join("000000.invalid");
    let inv = std::fs::read(&invalid).unwrap();
    std::fs::write(&invalid, &inv[..4096]).unwrap();
    assert_one_line_error(&preprocess(&out), "000000.invalid");
    // A missing .invalid.
    std::fs::remove_file(&invalid).unwrap();
    let st = preprocess(&out);
    assert_one_line_error(&st, "000000.invalid");
    assert_one_line_error(&st, "missing");
    assert!(!out.exists());
    std::fs::write(&invalid, &inv).unwrap();
    // A sequence with no voxels: eval names its folder.
    let ck = street_checkpoint(tmp.path(), monoscene::model::Config::kitti360());
    for f in std::fs::read_dir(&voxels).unwrap() {
        std::fs::remove_file(f.unwrap().path()).unwrap();
    }
    let st = bin()
        .args(["--quiet", "eval", "--downscale", "4", "--checkpoint"])
        .arg(&ck)
        .arg("--data-root")
        .arg(&data)
        .output()
        .unwrap();
    assert_one_line_error(&st, "voxels");
    assert_one_line_error(&st, "no voxel grids");
    // A predicted SemanticKITTI submission needs a SemanticKITTI model.
    let st = bin()
        .args(["--quiet", "submit", "--checkpoint"])
        .arg(&ck)
        .arg("--data-root")
        .arg(&data)
        .arg("--out")
        .arg(tmp.path().join("sub"))
        .output()
        .unwrap();
    assert_one_line_error(&st, "SemanticKITTI");
}
