//! `SscMetrics` against hand-counted scores, batch accumulation, FOV scopes, the table and
//! the class name lists.

use candle_core::{Device, Tensor};
use monoscene_losses::{Scope, SscMetrics, KITTI_CLASS_NAMES, NYU_CLASS_NAMES};

fn t(v: &[u8]) -> Tensor {
    Tensor::from_slice(v, (1, v.len()), &Device::Cpu).unwrap()
}

#[test]
fn hand_counted_scores() {
    // 3 classes; the last voxel is unknown and ignored whatever its prediction.
    let truth = [0u8, 0, 1, 1, 2, 2, 1, 0, 255];
    let pred = [0u8, 1, 1, 2, 2, 2, 0, 0, 2];
    let mut m = SscMetrics::with_class_names(["empty", "a", "b"]);
    m.add_batch(&t(&pred), &t(&truth), None).unwrap();
    let s = m.stats(Scope::Whole).unwrap();
    // Completion (occupied = class > 0) over the 8 known voxels:
    // tp: (1,1) (1,2) (2,2) (2,2) = 4; fp: truth 0, pred > 0: 1; fn: truth > 0, pred 0: 1.
    assert_eq!(
        (s.completion_tp, s.completion_fp, s.completion_fn),
        (4, 1, 1)
    );
    assert_eq!(s.precision, 4.0 / 5.0);
    assert_eq!(s.recall, 4.0 / 5.0);
    assert_eq!(s.iou, 4.0 / 6.0);
    // Per class (tp, fp, fn): 0: (2, 1, 1); 1: (1, 1, 2); 2: (2, 1, 0).
    let want = [2.0 / 4.00001, 1.0 / 4.00001, 2.0 / 3.00001];
    for (c, (g, w)) in s.iou_per_class.iter().zip(want).enumerate() {
        assert!((g - w).abs() < 1e-12, "class {c}: {g} vs {w}");
    }
    assert!((s.miou - (want[1] + want[2]) / 2.0).abs() < 1e-12);
}

#[test]
fn no_true_positive_scores_zero() {
    let mut m = SscMetrics::new(3);
    m.add_batch(&t(&[0, 0, 0]), &t(&[1, 2, 0]), None).unwrap();
    let s = m.stats(Scope::Whole).unwrap();
    assert_eq!((s.precision, s.recall, s.iou), (0.0, 0.0, 0.0));
    // Class 0: tp 1, fp 2.
    assert!((s.iou_per_class[0] - 1.0 / 3.00001).abs() < 1e-12);
    assert_eq!(s.miou, 0.0);
}

#[test]
fn batches_accumulate() {
    let truth = [0u8, 1, 2, 1, 255, 2, 0, 1];
    let pred = [1u8, 1, 2, 0, 2, 2, 0, 2];
    let mut whole = SscMetrics::new(3);
    whole.add_batch(&t(&pred), &t(&truth), None).unwrap();
    let mut parts = SscMetrics::new(3);
    parts
        .add_batch(&t(&pred[..3]), &t(&truth[..3]), None)
        .unwrap();
    parts
        .add_batch(&t(&pred[3..]), &t(&truth[3..]), None)
        .unwrap();
    assert_eq!(parts.batches(), 2);
    assert_eq!(parts.stats(Scope::Whole), whole.stats(Scope::Whole));
    parts.reset();
    assert_eq!(parts.batches(), 0);
    assert_eq!(parts.stats(Scope::Whole).unwrap().completion_tp, 0);
}

#[test]
fn fov_scopes() {
    let truth = [0u8, 1, 2, 1, 255, 2, 0, 1, 2, 0];
    let pred = [1u8, 1, 2, 0, 2, 2, 0, 2, 2, 1];
    let fov = [1u8, 1, 0, 1, 1, 0, 0, 1, 1, 0];
    let mut m = SscMetrics::new(3);
    assert!(m.stats(Scope::InFov).is_none());
    m.add_batch(&t(&pred), &t(&truth), Some(&t(&fov))).unwrap();
    let whole = m.stats(Scope::Whole).unwrap();
    let inside = m.stats(Scope::InFov).unwrap();
    let outside = m.stats(Scope::OutFov).unwrap();
    assert_eq!(
        inside.completion_tp + outside.completion_tp,
        whole.completion_tp
    );
    assert_eq!(
        inside.completion_fp + outside.completion_fp,
        whole.completion_fp
    );
    // In-FOV scores equal the whole-scene scores of a target unknown outside the FOV.
    let masked: Vec<u8> = truth
        .iter()
        .zip(&fov)
        .map(|(&y, &f)| if f == 0 { 255 } else { y })
        .collect();
    let mut only_in = SscMetrics::new(3);
    only_in.add_batch(&t(&pred), &t(&masked), None).unwrap();
    assert_eq!(only_in.stats(Scope::Whole).unwrap(), inside);
    let table = m.to_string();
    assert!(
        table.contains("in-FOV") && table.contains("out-FOV"),
        "{table}"
    );
}

#[test]
fn table_lists_every_class() {
    let mut m = SscMetrics::nyu();
    let truth: Vec<u8> = (0..24).map(|i| (i % 12) as u8).collect();
    let pred: Vec<u8> = (0..24).map(|i| ((i / 2) % 12) as u8).collect();
    m.add_batch(&t(&pred), &t(&truth), None).unwrap();
    let table = m.to_string();
    for name in NYU_CLASS_NAMES {
        assert!(
            table.lines().any(|l| l.starts_with(name)),
            "{name} missing:\n{table}"
        );
    }
    assert!(table.contains("mIoU") && table.contains("precision"));
    let s = m.stats(Scope::Whole).unwrap();
    let miou_line = table.lines().find(|l| l.starts_with("mIoU")).unwrap();
    assert!(
        miou_line.contains(&format!("{:.2}", 100.0 * s.miou)),
        "{miou_line}"
    );
    assert!(!table.contains("in-FOV"));
}

#[test]
fn class_names_match_the_reference() {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/classes.json");
    let text = std::fs::read_to_string(path).unwrap();
    let json: serde_json::Value = serde_json::from_str(&text).unwrap();
    for (key, names) in [
        ("nyu", &NYU_CLASS_NAMES[..]),
        ("kitti", &KITTI_CLASS_NAMES[..]),
    ] {
        let want: Vec<&str> = json[key]["classes"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_str().unwrap())
            .collect();
        assert_eq!(names, want.as_slice(), "{key}");
    }
    assert_eq!(SscMetrics::kitti().n_classes(), 20);
}
