//! Inference-only data: KITTI-360 images and unlabelled SemanticKITTI sequences.

use monoscene_data::kitti::{self, KittiDataset, KittiOptions};
use monoscene_data::kitti360::{self, Kitti360Dataset};
use monoscene_data::rng::Rng;
use monoscene_data::Batch;

fn png(path: &std::path::Path, w: u32, h: u32) {
    std::fs::create_dir_all(path.parent().unwrap()).unwrap();
    image::RgbImage::from_fn(w, h, |x, y| {
        image::Rgb([(x % 256) as u8, (y % 256) as u8, 7])
    })
    .save(path)
    .unwrap();
}

#[test]
#[allow(clippy::needless_range_loop)]
fn kitti360_camera_and_samples() {
    let e = kitti360::extrinsics();
    let m = e.matrix_f64();
    for i in 0..4 {
        for j in 0..4 {
            let v: f64 = (0..4).map(|k| m[i][k] * kitti360::CAM_TO_VELO[k][j]).sum();
            assert!((v - (i == j) as u8 as f64).abs() < 1e-9);
        }
    }
    let dir = tempfile::tempdir().unwrap();
    let seq = "2013_05_28_drive_0009_sync";
    let imgs = dir
        .path()
        .join("data_2d_raw")
        .join(seq)
        .join("image_00/data_rect");
    png(&imgs.join("0000000001.png"), 1408, 376);
    png(&imgs.join("0000000000.png"), 1408, 376);
    png(&imgs.join("0000000002.png"), 1241, 376);
    let open = |p: &std::path::Path| monoscene_data::image::RgbImage::open(p).unwrap();
    let p0 = imgs.join("0000000000.png");
    let s = kitti360::build_sample(&format!("{seq}/0000000000"), open(&p0), &p0).unwrap();
    assert_eq!(s.name, format!("{seq}/0000000000"));
    assert_eq!(s.projection(1).unwrap().dims, [256, 256, 32]);
    assert_eq!(s.projection(2).unwrap().dims, [128, 128, 16]);
    let p = s.projection(2).unwrap();
    // The camera looks forward (+x in the lidar frame): a good part of the volume is visible.
    let visible = p.fov_mask.iter().filter(|&&m| m).count();
    assert!(visible > 20_000 && visible < p.len(), "{visible}");
    let b = Batch::collate(&[s], &candle_core::Device::Cpu).unwrap();
    assert_eq!(b.img.dims(), &[1, 3, 376, 1408]);
    let p2 = imgs.join("0000000002.png");
    let e = kitti360::build_sample("x", open(&p2), &p2)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("0000000002.png") && e.contains("1241x376, expected at least 1408x376"),
        "{e}"
    );
    // Training and evaluation need labelled sequences: images alone are refused, by name.
    let opts = KittiOptions::eval();
    let e = Kitti360Dataset::open(dir.path(), &[seq], opts)
        .unwrap_err()
        .to_string();
    assert!(e.contains("voxels") && e.contains("no voxel grids"), "{e}");
    let e = Kitti360Dataset::open(dir.path(), &["missing_seq"], opts)
        .unwrap_err()
        .to_string();
    assert!(e.contains("missing_seq"), "{e}");
}

#[test]
fn unlabelled_kitti_sequences_list_images_for_inference() {
    let dir = tempfile::tempdir().unwrap();
    let seq = dir.path().join("dataset/sequences/11");
    std::fs::create_dir_all(&seq).unwrap();
    let twelve = "7.0e+02 0 6.0e+02 4.6e+01 0 7.0e+02 1.8e+02 0.1 0 0 1 0.006";
    let tr = "0 -1 0 0 0 0 -1 -0.05 1 0 0 -0.3";
    std::fs::write(
        seq.join("calib.txt"),
        format!("P0: {twelve}\nP2: {twelve}\nTr: {tr}\n"),
    )
    .unwrap();
    png(&seq.join("image_2/000000.png"), 1241, 376);
    png(&seq.join("image_2/000001.png"), 1241, 376);
    let ds = KittiDataset::open(dir.path(), &["11"], KittiOptions::eval()).unwrap();
    assert_eq!(ds.len(), 2);
    assert!(ds.frames[0].label.is_none());
    assert!(ds.targets(0).unwrap().is_none());
    let s = ds.sample(1, &mut Rng::new(0)).unwrap();
    assert_eq!(s.name, "11/000001");
    assert!(s.target.is_none() && s.frustums.is_none() && s.relations.is_none());
    assert_eq!((s.img_w, s.img_h), (1220, 370));
    // Intrinsics are the 3x3 part of P2, ignoring its last column.
    assert_eq!(s.intrinsics.fx, 700.0);
    assert_eq!(s.intrinsics.cx, 600.0);
    assert!(KittiDataset::open_split(dir.path(), "nope", KittiOptions::eval()).is_err());
    assert_eq!(kitti::split_sequences("val").unwrap(), &["08"]);
    assert_eq!(kitti::split_sequences("train").unwrap().len(), 10);
    assert_eq!(kitti::split_sequences("test").unwrap().len(), 11);
}
