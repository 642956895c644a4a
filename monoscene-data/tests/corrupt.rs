//! Corrupt inputs get errors that name the file and the problem, never a panic.

use monoscene_data::error::DataError;
use monoscene_data::image::RgbImage;
use monoscene_data::kitti::{self, KittiCalib, KittiTargets};
use monoscene_data::nyu::{self, NyuScan};
use monoscene_data::rng::Rng;
use std::path::{Path, PathBuf};

const TOTAL: usize = 240 * 144 * 240;

fn header() -> Vec<u8> {
    let mut b = Vec::new();
    for v in [0.5f32, -1.0, 0.0] {
        b.extend_from_slice(&v.to_le_bytes());
    }
    let pose = [
        1.0f32, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0,
    ];
    for v in pose {
        b.extend_from_slice(&v.to_le_bytes());
    }
    b
}

fn runs(b: &mut Vec<u8>, runs: &[(u32, u32)]) {
    for &(v, c) in runs {
        b.extend_from_slice(&v.to_le_bytes());
        b.extend_from_slice(&c.to_le_bytes());
    }
}

fn write(dir: &Path, name: &str, bytes: &[u8]) -> PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, bytes).unwrap();
    p
}

/// The error message names the file and contains `what`.
fn check(err: DataError, path: &Path, what: &str) {
    let msg = err.to_string();
    assert!(
        msg.contains(&path.display().to_string()),
        "message {msg:?} does not name {}",
        path.display()
    );
    assert!(msg.contains(what), "message {msg:?} does not say {what:?}");
}

#[test]
fn a_valid_bin_decodes() {
    let dir = tempfile::tempdir().unwrap();
    let mut b = header();
    runs(&mut b, &[(255, 1000), (5, 10), (0, TOTAL as u32 - 1010)]);
    let p = write(dir.path(), "ok.bin", &b);
    let s = NyuScan::read(&p).unwrap();
    assert_eq!(s.voxel_origin, [0.5, -1.0, 0.0]);
    assert_eq!(s.labels.as_slice()[999], 255);
    // 37-class id 5 is "objs" (11) among the 12 classes.
    assert_eq!(s.labels.as_slice()[1000], 11);
    assert_eq!(s.labels.as_slice()[1010], 0);
}

#[test]
fn truncated_bin() {
    let dir = tempfile::tempdir().unwrap();
    let p = write(dir.path(), "short.bin", &header()[..40]);
    check(NyuScan::read(&p).unwrap_err(), &p, "truncated");
    let mut b = header();
    runs(&mut b, &[(0, TOTAL as u32)]);
    b.truncate(b.len() - 3);
    let p = write(dir.path(), "cut.bin", &b);
    check(NyuScan::read(&p).unwrap_err(), &p, "truncated");
}

#[test]
fn rle_overrun_and_underfill() {
    let dir = tempfile::tempdir().unwrap();
    let mut b = header();
    runs(&mut b, &[(0, TOTAL as u32 - 5), (3, 6)]);
    let p = write(dir.path(), "over.bin", &b);
    check(NyuScan::read(&p).unwrap_err(), &p, "overruns");
    let mut b = header();
    runs(&mut b, &[(0, u32::MAX), (0, u32::MAX)]);
    let p = write(dir.path(), "huge.bin", &b);
    check(NyuScan::read(&p).unwrap_err(), &p, "overruns");
    let mut b = header();
    runs(&mut b, &[(0, TOTAL as u32 - 5)]);
    let p = write(dir.path(), "under.bin", &b);
    check(NyuScan::read(&p).unwrap_err(), &p, "underfills");
}

#[test]
fn unknown_class_id() {
    let dir = tempfile::tempdir().unwrap();
    let mut b = header();
    runs(&mut b, &[(0, 10), (37, 1), (0, TOTAL as u32 - 11)]);
    let p = write(dir.path(), "class.bin", &b);
    check(NyuScan::read(&p).unwrap_err(), &p, "unknown class id 37");
}

#[test]
fn non_finite_pose() {
    let dir = tempfile::tempdir().unwrap();
    let mut b = header();
    b[12..16].copy_from_slice(&f32::NAN.to_le_bytes());
    runs(&mut b, &[(0, TOTAL as u32)]);
    let p = write(dir.path(), "nan.bin", &b);
    check(NyuScan::read(&p).unwrap_err(), &p, "not finite");
}

#[test]
fn missing_bin() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("absent.bin");
    check(NyuScan::read(&p).unwrap_err(), &p, "No such file");
}

#[test]
fn label_file_of_the_wrong_size() {
    let dir = tempfile::tempdir().unwrap();
    let p = write(dir.path(), "000000.label", &[0u8; 1000]);
    check(kitti::read_label(&p).unwrap_err(), &p, "1000");
    let inv = write(dir.path(), "000000.invalid", &[0u8; 17]);
    check(kitti::read_bits(&inv).unwrap_err(), &inv, "17");
}

#[test]
fn label_id_beyond_the_learning_map() {
    let dir = tempfile::tempdir().unwrap();
    let mut raw = vec![0u8; 256 * 256 * 32 * 2];
    raw[20..22].copy_from_slice(&5000u16.to_le_bytes());
    let label = write(dir.path(), "000000.label", &raw);
    let inv = write(dir.path(), "000000.invalid", &vec![0u8; 256 * 256 * 4]);
    check(
        KittiTargets::read(&label, &inv).unwrap_err(),
        &label,
        "raw label id 5000",
    );
}

#[test]
fn calib_without_p2() {
    let dir = tempfile::tempdir().unwrap();
    let twelve = "1 0 0 0 0 1 0 0 0 0 1 0";
    let p = write(
        dir.path(),
        "calib.txt",
        format!("P0: {twelve}\nP1: {twelve}\nTr: {twelve}\n").as_bytes(),
    );
    check(KittiCalib::read(&p).unwrap_err(), &p, "no P2");
    let p = write(dir.path(), "c2.txt", format!("P2: {twelve}\n").as_bytes());
    check(KittiCalib::read(&p).unwrap_err(), &p, "no Tr");
    let p = write(dir.path(), "c3.txt", b"P2: 1 2 3\nTr: 1 2\n");
    check(KittiCalib::read(&p).unwrap_err(), &p, "expected 12 numbers");
    let p = write(
        dir.path(),
        "c4.txt",
        format!("P2: {twelve}\nTr 1 2\n").as_bytes(),
    );
    check(KittiCalib::read(&p).unwrap_err(), &p, "line 2");
    let p = write(
        dir.path(),
        "c5.txt",
        format!("P2: 1 x {twelve}\n").as_bytes(),
    );
    check(KittiCalib::read(&p).unwrap_err(), &p, "not a number");
    // Lines after the first empty line are ignored, as in the reference, but for an entry
    // missing before it.
    let p = write(
        dir.path(),
        "c6.txt",
        format!("P2: {twelve}\nTr: {twelve}\n\ngarbage\nP2: 1 2\nTr: {twelve}\n").as_bytes(),
    );
    assert!(KittiCalib::read(&p).is_ok());
    let p2 = "7 0 6 0 0 7 1 0 0 0 1 0";
    let late = format!("P0: {twelve}\r\n\r\nnotes\nP2: {p2}\nTr: {twelve}\n");
    let p = write(dir.path(), "c6b.txt", late.as_bytes());
    assert_eq!(KittiCalib::read(&p).unwrap().p2[0][0], 7.0);
    // A P2 after it that cannot be read is named, not reported missing.
    let p = write(
        dir.path(),
        "c6c.txt",
        format!("Tr: {twelve}\n\nP2: 1 2 3\n").as_bytes(),
    );
    check(KittiCalib::read(&p).unwrap_err(), &p, "expected 12 numbers");
    // A projection without positive focal lengths; lidar-to-camera transforms that are not
    // rigid (singular, scaled, mirrored); an entry given twice.
    for (name, p2, tr, what) in [
        ("c7.txt", "0 0 600 0 0 700 180 0 0 0 1 0", twelve, "fx 0"),
        (
            "c8.txt",
            "-707 0 600 0 0 707 180 0 0 0 1 0",
            twelve,
            "must be positive",
        ),
        (
            "c9.txt",
            twelve,
            "0 0 0 0 0 0 0 0 0 0 0 0",
            "not orthonormal",
        ),
        (
            "c10.txt",
            twelve,
            "2 0 0 0 0 1 0 0 0 0 1 0",
            "not orthonormal",
        ),
        ("c11.txt", twelve, "-1 0 0 0 0 1 0 0 0 0 1 0", "reflection"),
        (
            "c12.txt",
            twelve,
            &format!("{twelve}\nP2: {twelve}"),
            "line 3: a second P2",
        ),
    ] {
        let p = write(dir.path(), name, format!("P2: {p2}\nTr: {tr}\n").as_bytes());
        check(KittiCalib::read(&p).unwrap_err(), &p, what);
    }
}

/// A truncated JPEG decodes without an error (its missing rows filled in), so it is refused
/// by its missing end-of-image marker; the whole file reads.
#[test]
fn truncated_jpeg() {
    let dir = tempfile::tempdir().unwrap();
    let img = image::RgbImage::from_fn(64, 48, |x, y| image::Rgb([x as u8 * 4, y as u8 * 5, 7]));
    let mut bytes = Vec::new();
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut bytes, 90)
        .encode(&img, 64, 48, image::ExtendedColorType::Rgb8)
        .unwrap();
    let whole = write(dir.path(), "whole.jpg", &bytes);
    let rgb = RgbImage::open(&whole).unwrap();
    assert_eq!((rgb.width, rgb.height), (64, 48));
    for cut in [bytes.len() / 2, bytes.len() - 2, 3, 7] {
        let p = write(dir.path(), "cut.jpg", &bytes[..cut]);
        check(RgbImage::open(&p).unwrap_err(), &p, "truncated JPEG");
    }
    // What follows the end marker is not the image's, a scan marker included: a phone's
    // motion photo appends its video, and some files another JPEG cut short.
    for tail in [
        b"\xff\xda\x00\x08junkjunk".to_vec(),
        bytes[..bytes.len() / 2].to_vec(),
        vec![0; 100],
    ] {
        let p = write(dir.path(), "tail.jpg", &[&bytes[..], &tail[..]].concat());
        assert_eq!(RgbImage::open(&p).unwrap(), rgb);
    }
}

fn write_png(path: &Path, w: u32, h: u32) {
    image::RgbImage::from_pixel(w, h, image::Rgb([10, 20, 30]))
        .save(path)
        .unwrap();
}

#[test]
fn image_of_an_unexpected_size() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("small.png");
    write_png(&p, 320, 240);
    let e = RgbImage::open_exact(&p, 640, 480).unwrap_err();
    assert!(matches!(e, DataError::ImageSize { .. }));
    check(e, &p, "320x240, expected 640x480");
    // KITTI needs at least the 1220x370 crop.
    let e = RgbImage::open_cropped(&p, 1220, 370).unwrap_err();
    check(e, &p, "expected at least 1220x370");
    // And the NYU dataset refuses it when building a sample.
    let nyu_dir = dir.path().join("NYUtest");
    std::fs::create_dir_all(&nyu_dir).unwrap();
    let mut b = header();
    runs(&mut b, &[(0, TOTAL as u32)]);
    write(&nyu_dir, "A.bin", &b);
    let jpg = nyu_dir.join("A_color.jpg");
    image::RgbImage::from_pixel(100, 80, image::Rgb([1, 2, 3]))
        .save(&jpg)
        .unwrap();
    let ds = nyu::NyuDataset::open(dir.path(), "test", nyu::NyuOptions::eval()).unwrap();
    check(ds.sample(0, &mut Rng::new(0)).unwrap_err(), &jpg, "100x80");
}

#[test]
fn missing_image() {
    let dir = tempfile::tempdir().unwrap();
    let nyu_dir = dir.path().join("NYUtrain");
    std::fs::create_dir_all(&nyu_dir).unwrap();
    let mut b = header();
    runs(&mut b, &[(0, TOTAL as u32)]);
    write(&nyu_dir, "B.bin", &b);
    let ds = nyu::NyuDataset::open(dir.path(), "train", nyu::NyuOptions::eval()).unwrap();
    let e = ds.sample(0, &mut Rng::new(0)).unwrap_err();
    assert!(matches!(e, DataError::MissingImage { .. }));
    check(e, &nyu_dir.join("B_color.jpg"), "not found");
}

#[test]
fn undecodable_image() {
    let dir = tempfile::tempdir().unwrap();
    let p = write(dir.path(), "bad.png", b"\x89PNG\r\n\x1a\nnot really");
    check(RgbImage::open(&p).unwrap_err(), &p, "cannot decode");
}

#[test]
fn corrupt_cache_file() {
    let dir = tempfile::tempdir().unwrap();
    let p = write(dir.path(), "X.safetensors", b"garbage");
    check(
        monoscene_data::nyu::NyuTargets::read_cache(&p).unwrap_err(),
        &p,
        "cache",
    );
    let p = write(
        dir.path(),
        "x.npy",
        b"\x93NUMPY\x01\x00\x10\x00{'descr': '<i2'}",
    );
    check(
        monoscene_data::cache::read_npy_labels(&p).unwrap_err(),
        &p,
        "npy",
    );
}

/// Finite but meaningless poses: a scaled rotation of 3e38 entries, a translation beyond any
/// scene.
#[test]
fn non_rigid_pose() {
    let dir = tempfile::tempdir().unwrap();
    let mut b = header();
    b[12..16].copy_from_slice(&3e38f32.to_le_bytes());
    runs(&mut b, &[(0, TOTAL as u32)]);
    let p = write(dir.path(), "scaled.bin", &b);
    check(NyuScan::read(&p).unwrap_err(), &p, "not orthonormal");
    let mut b = header();
    // Row 0, column 3: the x translation.
    b[24..28].copy_from_slice(&1e30f32.to_le_bytes());
    runs(&mut b, &[(0, TOTAL as u32)]);
    let p = write(dir.path(), "far.bin", &b);
    check(NyuScan::read(&p).unwrap_err(), &p, "translation");
}

/// A calibration finite in f64 but not in the f32 the projection runs in.
#[test]
fn calib_beyond_single_precision() {
    let dir = tempfile::tempdir().unwrap();
    let tr = "1 0 0 0 0 1 0 0 0 0 1 0";
    for (name, p2, what) in [
        (
            "f1.txt",
            "1e308 0 600 0 0 707 180 0 0 0 1 0",
            "single precision",
        ),
        (
            "f2.txt",
            "1e20 0 600 0 0 707 180 0 0 0 1 0",
            "beyond any camera",
        ),
    ] {
        let p = write(dir.path(), name, format!("P2: {p2}\nTr: {tr}\n").as_bytes());
        check(KittiCalib::read(&p).unwrap_err(), &p, what);
    }
}

/// A cache file tampered with: a label beyond the classes, a wrong dtype, a wrong shape; each
/// error names the cache file.
#[test]
fn tampered_cache_files() {
    use candle_core::{DType, Device, Tensor};
    let dir = tempfile::tempdir().unwrap();
    let grid = monoscene_data::Grid::from_vec([256, 256, 32], vec![0u8; 256 * 256 * 32]).unwrap();
    let good = dir.path().join("good.safetensors");
    KittiTargets::from_1_1(grid).write_cache(&good).unwrap();
    let tensors = candle_core::safetensors::load(&good, &Device::Cpu).unwrap();
    let with = |name: &str, key: &str, t: Tensor| {
        let mut m = tensors.clone();
        m.insert(key.to_string(), t);
        let p = dir.path().join(name);
        candle_core::safetensors::save(&m, &p).unwrap();
        p
    };
    let mut labels = vec![0u8; 32 * 32 * 4];
    labels[7] = 200;
    let cases = [
        (
            with(
                "label.safetensors",
                "target_1_8",
                Tensor::from_vec(labels, (32, 32, 4), &Device::Cpu).unwrap(),
            ),
            "label 200",
        ),
        (
            with(
                "dtype.safetensors",
                "target_1_8",
                Tensor::zeros((32, 32, 4), DType::F32, &Device::Cpu).unwrap(),
            ),
            "expected u8",
        ),
        (
            with(
                "shape.safetensors",
                "target_1_8",
                Tensor::zeros((32, 32, 5), DType::U8, &Device::Cpu).unwrap(),
            ),
            "expected u8",
        ),
    ];
    for (p, what) in cases {
        check(KittiTargets::read_cache(&p).unwrap_err(), &p, what);
    }
}

/// An image of the wrong size for its camera is refused from its header, before a pixel is
/// decoded: here a PNG cut inside its pixel data, which decoding would call truncated.
#[test]
fn a_wrong_size_is_refused_before_decoding() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("small.png");
    image::RgbImage::new(64, 48).save(&p).unwrap();
    let bytes = std::fs::read(&p).unwrap();
    // Without its end chunk (12 bytes) and the last bytes of its data.
    std::fs::write(&p, &bytes[..bytes.len() - 20]).unwrap();
    assert!(matches!(
        RgbImage::open(&p).unwrap_err(),
        DataError::ImageDecode { .. }
    ));
    check(
        RgbImage::open_exact(&p, 640, 480).unwrap_err(),
        &p,
        "640x480",
    );
    check(
        RgbImage::open_cropped(&p, 1220, 370).unwrap_err(),
        &p,
        "at least 1220x370",
    );
}

/// A NYUv2 cache file whose placement places no scene (an origin not finite or beyond any
/// scene, a pose that is no rigid motion) is refused as its `.bin` would be, naming the file.
#[test]
fn nyu_cache_placements_are_checked_like_the_scans() {
    use candle_core::{Device, Tensor};
    let dir = tempfile::tempdir().unwrap();
    monoscene_data::synthetic::write_split(dir.path(), "test", 1, 3).unwrap();
    let bin = std::fs::read_dir(dir.path().join("NYUtest"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .find(|p| p.extension().is_some_and(|e| e == "bin"))
        .unwrap();
    let good = dir.path().join("good.safetensors");
    NyuScan::read(&bin)
        .unwrap()
        .targets()
        .write_cache(&good)
        .unwrap();
    monoscene_data::nyu::NyuTargets::read_cache(&good).unwrap();
    let tensors = candle_core::safetensors::load(&good, &Device::Cpu).unwrap();
    let with = |name: &str, key: &str, v: Vec<f32>| {
        let mut m = tensors.clone();
        let shape = m[key].dims().to_vec();
        m.insert(
            key.to_string(),
            Tensor::from_vec(v, shape, &Device::Cpu).unwrap(),
        );
        let p = dir.path().join(name);
        candle_core::safetensors::save(&m, &p).unwrap();
        p
    };
    let mut scaled: Vec<f32> = vec![0.0; 16];
    for i in 0..4 {
        scaled[i * 5] = 2.0;
    }
    for (p, what) in [
        (
            with("nan.safetensors", "voxel_origin", vec![f32::NAN, 0.0, 0.0]),
            "not finite",
        ),
        (
            with("far.safetensors", "voxel_origin", vec![1e7, 0.0, 0.0]),
            "beyond",
        ),
        (with("pose.safetensors", "cam_pose", scaled), "camera pose"),
    ] {
        check(
            monoscene_data::nyu::NyuTargets::read_cache(&p).unwrap_err(),
            &p,
            what,
        );
    }
}

/// Inputs that are not regular files, or larger than any such file can be, are refused before
/// they are read: a FIFO would block the open until something writes to it, `/dev/zero`
/// never ends, and a sparse file of a gigabyte costs a gigabyte to read.
#[cfg(unix)]
#[test]
fn fifos_devices_folders_and_oversized_files_are_refused_unread() {
    let dir = tempfile::tempdir().unwrap();
    let fifo = dir.path().join("calib.txt");
    let made = std::process::Command::new("mkfifo").arg(&fifo).status();
    assert!(made.unwrap().success());
    let zero = dir.path().join("zero.bin");
    std::os::unix::fs::symlink("/dev/zero", &zero).unwrap();
    for p in [&fifo, &zero] {
        check(KittiCalib::read(p).unwrap_err(), p, "not a regular file");
        check(NyuScan::read(p).unwrap_err(), p, "not a regular file");
        check(RgbImage::open(p).unwrap_err(), p, "not a regular file");
        check(kitti::read_label(p).unwrap_err(), p, "not a regular file");
    }
    check(
        NyuScan::read(dir.path()).unwrap_err(),
        dir.path(),
        "a folder",
    );
    let big = dir.path().join("big.bin");
    std::fs::File::create(&big)
        .unwrap()
        .set_len(1 << 30)
        .unwrap();
    for e in [
        NyuScan::read(&big).unwrap_err(),
        KittiCalib::read(&big).unwrap_err(),
        kitti::read_label(&big).unwrap_err(),
        kitti::read_bits(&big).unwrap_err(),
        monoscene_data::cache::read_npy_labels(&big).unwrap_err(),
    ] {
        check(e, &big, "more than such a file can hold");
    }
}

/// A `.npy` file of version 1.0 with `header` (padded as numpy pads it) and `data`.
fn npy(header: &str, data: &[u8]) -> Vec<u8> {
    let mut h = header.to_string();
    while !(10 + h.len() + 1).is_multiple_of(64) {
        h.push(' ');
    }
    h.push('\n');
    let mut b = b"\x93NUMPY\x01\x00".to_vec();
    b.extend((h.len() as u16).to_le_bytes());
    b.extend(h.as_bytes());
    b.extend(data);
    b
}

/// Shapes whose products wrap, shapes with an empty axis and long header fields.
#[test]
fn npy_headers_that_lie_are_refused_and_quoted_short() {
    let dir = tempfile::tempdir().unwrap();
    let read = |name: &str, bytes: Vec<u8>| {
        let p = write(dir.path(), name, &bytes);
        let e = monoscene_data::cache::read_npy_labels(&p).unwrap_err();
        let msg = e.to_string();
        assert!(msg.len() < 300, "{msg}");
        (p, e)
    };
    let fields =
        |shape: &str| format!("{{'descr': '|u1', 'fortran_order': False, 'shape': {shape}, }}");
    for (name, shape, data) in [
        ("wrap.npy", "(4294967296, 4294967296, 8)", &[][..]),
        ("wrap_one.npy", "(4294967296, 4294967296, 1)", &[0u8][..]),
        (
            "empty_axis.npy",
            "(0, 1000000000000, 1000000000000)",
            &[][..],
        ),
        ("short.npy", "(2, 2, 2)", &[0u8; 7][..]),
    ] {
        let (p, e) = read(name, npy(&fields(shape), data));
        check(e, &p, "data bytes");
    }
    let long = "x".repeat(20_000);
    let (p, e) = read(
        "dtype.npy",
        npy(
            &format!("{{'descr': '{long}', 'fortran_order': False, 'shape': (1, 1, 1), }}"),
            &[0],
        ),
    );
    check(e, &p, "unsupported .npy dtype");
    let (p, e) = read(
        "shape.npy",
        npy(
            &format!("{{'descr': '|u1', 'fortran_order': False, 'shape': ({long}), }}"),
            &[0],
        ),
    );
    check(e, &p, "bad shape");
    let ok = write(
        dir.path(),
        "ok.npy",
        &npy(&fields("(1, 2, 3)"), &[1, 2, 3, 4, 5, 6]),
    );
    let g = monoscene_data::cache::read_npy_labels(&ok).unwrap();
    assert_eq!(g.dims(), [1, 2, 3]);
    assert_eq!(g.as_slice(), &[1, 2, 3, 4, 5, 6]);
}

/// SSCBench-KITTI-360's preprocessed labels from a stranger: a wrong shape, a class beyond
/// its 19, a file that is no `.npy`; each named, never read past its end.
#[test]
fn kitti360_preprocessed_labels_are_checked() {
    use monoscene_data::cache::{write_npy_labels, NpyLabelType};
    use monoscene_data::kitti::KittiTargets;
    use monoscene_data::kitti360::{preprocessed_paths, read_preprocessed, write_preprocessed};
    use monoscene_data::Grid;
    let dir = tempfile::tempdir().unwrap();
    let (seq, frame) = ("2013_05_28_drive_0006_sync", "000000");
    let t = KittiTargets::from_1_1(Grid::filled([256, 256, 32], 7u8));
    write_preprocessed(dir.path(), seq, frame, &t).unwrap();
    assert_eq!(read_preprocessed(dir.path(), seq, frame).unwrap(), t);
    let [p11, p18] = preprocessed_paths(dir.path(), seq, frame);
    write_npy_labels(&p18, &Grid::filled([32, 32, 8], 1u8), NpyLabelType::U8).unwrap();
    let e = read_preprocessed(dir.path(), seq, frame)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("000000_1_8.npy") && e.contains("[32, 32, 8]"),
        "{e}"
    );
    write_npy_labels(&p18, &Grid::filled([32, 32, 4], 19u8), NpyLabelType::U8).unwrap();
    let e = read_preprocessed(dir.path(), seq, frame)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("000000_1_8.npy") && e.contains("label 19"),
        "{e}"
    );
    std::fs::write(&p11, b"\x93NUMPY\x01\x00\xff\xff{'descr'").unwrap();
    let e = read_preprocessed(dir.path(), seq, frame)
        .unwrap_err()
        .to_string();
    assert!(e.contains("000000_1_1.npy"), "{e}");
}

/// A 16-bit PNG reads as PIL reads it for the reference: each colour channel's high byte, a
/// grey value clipped to 255.
#[test]
fn sixteen_bit_png_keeps_the_high_byte() {
    let dir = tempfile::tempdir().unwrap();
    // 0x80FF rounds to 0x81 as v / 257, and its high byte is 0x80.
    let img = image::ImageBuffer::<image::Rgb<u16>, _>::from_pixel(
        8,
        6,
        image::Rgb([0x80FF, 0x00FF, 0xFFFF]),
    );
    let p = dir.path().join("deep.png");
    img.save(&p).unwrap();
    let rgb = RgbImage::open(&p).unwrap();
    assert_eq!(&rgb.data[..3], &[0x80, 0x00, 0xFF]);
    for (v, want) in [(0x0050u16, 0x50u8), (0x80FF, 0xFF)] {
        let grey = image::ImageBuffer::<image::Luma<u16>, _>::from_pixel(8, 6, image::Luma([v]));
        grey.save(&p).unwrap();
        assert_eq!(&RgbImage::open(&p).unwrap().data[..3], &[want; 3]);
    }
}
