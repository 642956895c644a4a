//! NYUv2 parity with the reference pipeline on `samples/NYU/depthbin/NYUtest/NYU0001_0000`.
//!
//! The default tests use the copies in `tests/fixtures/` (the sample's `.bin` and `_color.jpg`
//! and `nyu_subset.safetensors`, a lossless subset of `data_nyu.safetensors`: every field but
//! the normalized image, which is stored as the reference decoder's RGB bytes, and
//! `projected_pix_1` stored as i32). The tests against the full fixture read
//! `$MONOSCENE_FIXTURES` and skip loudly without it. The subset is rebuilt with
//! `cargo test --release -p monoscene-data --test parity_nyu -- --ignored make_subset`.

mod common;
use candle_core::{DType, Device, Tensor};
use common::*;
use monoscene_data::image::{RgbImage, IMAGENET_MEAN, IMAGENET_STD};
use monoscene_data::labels::packbits;
use monoscene_data::nyu::{self, NyuOptions, NyuScan};
use monoscene_data::rng::Rng;
use std::collections::HashMap;

fn local_sample_dir() -> std::path::PathBuf {
    local_dir().join("NYUtest")
}

fn subset() -> HashMap<String, Tensor> {
    load(&local_dir().join("nyu_subset.safetensors"))
}

#[test]
fn full_resolution_labels_match_the_reference_checksum_and_unknown_mask() {
    let fx = subset();
    let scan = NyuScan::read(&local_sample_dir().join("NYU0001_0000.bin")).unwrap();
    let l = scan.labels.as_slice();
    assert_eq!(scan.labels.dims(), [240, 144, 240]);
    let sum: i64 = l.iter().map(|&v| v as i64).sum();
    let zeros = l.iter().filter(|&&v| v == 0).count() as i64;
    let unknown = l.iter().filter(|&&v| v == 255).count() as i64;
    assert_eq!(vec![sum, zeros, unknown], i64s(&fx["target_1_1_checksum"]));
    let mask: Vec<bool> = l.iter().map(|&v| v == 255).collect();
    assert_eq!(packbits(&mask), u8s(&fx["target_1_1"]));
    assert_eq!(scan.voxel_origin.to_vec(), f32s(&fx["voxel_origin"]));
    let pose: Vec<f32> = scan.cam_pose.iter().flatten().copied().collect();
    assert_eq!(pose, f32s(&fx["cam_pose"]));
}

#[test]
fn sample_matches_the_reference_dataset_exactly() {
    let fx = subset();
    let ds = nyu::NyuDataset::open(&local_sample_dir(), "", NyuOptions::eval()).unwrap();
    assert_eq!(ds.len(), 1);
    let s = ds.sample(0, &mut Rng::new(0)).unwrap();
    let t = s.target.as_ref().unwrap();
    assert_eq!(t.dims(), [60, 36, 60]);
    assert_eq!(
        diff(t.as_slice(), &u8s(&fx["target_1_4"])).0,
        0,
        "target_1_4"
    );
    let t16 = ds.targets(0).unwrap().target_1_16;
    assert_eq!(t16.dims(), [15, 9, 15]);
    assert_eq!(
        diff(t16.as_slice(), &u8s(&fx["target_1_16"])).0,
        0,
        "target_1_16"
    );

    let p = s.projection(1).unwrap();
    assert_eq!(p.dims, [60, 60, 36]);
    let (n, first) = diff(&p.pix_flat(), &i64s(&fx["projected_pix_1"]));
    assert_eq!(n, 0, "projected_pix_1 differs, first {first:?}");
    let (n, first) = diff(&p.fov_u8(), &u8s(&fx["fov_mask_1"]));
    assert_eq!(n, 0, "fov_mask_1 differs, first {first:?}");

    let f = s.frustums.as_ref().unwrap();
    assert_eq!(f.count(), 64);
    let (n, first) = diff(f.ids.as_slice(), &u8s(&fx["frustum_id"]));
    assert_eq!(n, 0, "frustum_id differs, first {first:?}");
    assert_eq!(f.class_counts, f32s(&fx["frustums_class_dists"]));

    let r = s.relations.as_ref().unwrap();
    assert_eq!((r.n_relations, r.n_voxels, r.n_mega), (4, 2025, 196));
    let bits: Vec<bool> = r.data.iter().map(|&v| v == 1).collect();
    assert_eq!(packbits(&bits), u8s(&fx["cp_mega_matrix_packbits"]));
}

/// The reference decodes the JPEG with PIL (libjpeg); we decode it with zune-jpeg. Measured on
/// this sample: 99.18 % of the bytes are equal, 0.70 % differ by 1, 0.16 % by 2 and 3 bytes by
/// 3 levels (3 / 255 / 0.225 = 0.0523 in normalized units at most).
#[test]
fn jpeg_decoding_differs_from_the_reference_decoder_by_rounding_only() {
    let fx = subset();
    let pil = u8s(&fx["img_rgb_u8"]);
    let ours = RgbImage::open(&local_sample_dir().join("NYU0001_0000_color.jpg")).unwrap();
    assert_eq!((ours.width, ours.height), (640, 480));
    let mut hist = [0usize; 256];
    for (a, b) in ours.data.iter().zip(&pil) {
        hist[(*a as i32 - *b as i32).unsigned_abs() as usize] += 1;
    }
    let total = pil.len() as f64;
    let max = hist.iter().rposition(|&c| c > 0).unwrap();
    eprintln!(
        "JPEG vs PIL: equal {:.3} %, |d|=1 {:.3} %, |d|=2 {:.3} %, max |d| = {max}",
        100.0 * hist[0] as f64 / total,
        100.0 * hist[1] as f64 / total,
        100.0 * hist[2] as f64 / total
    );
    assert!(max <= 3, "decoder differs by {max} levels");
    assert!(hist[0] as f64 / total > 0.99);
    // On the reference decoder's bytes the normalization is exact.
    let norm = RgbImage::from_raw(640, 480, pil).unwrap().normalized();
    let s = nyu::build_sample(
        "x",
        &NyuScan::read(&local_sample_dir().join("NYU0001_0000.bin"))
            .unwrap()
            .targets(),
        ours,
        std::path::Path::new("x.jpg"),
        &NyuOptions::eval(),
        &mut Rng::new(0),
    )
    .unwrap();
    let md = s
        .image
        .iter()
        .zip(&norm)
        .map(|(a, b)| (a - b).abs())
        .fold(0f32, f32::max);
    assert!(
        md <= 3.0 / 255.0 / 0.224 + 1e-6,
        "normalized image differs by {md}"
    );
}

#[test]
fn normalized_image_matches_the_full_fixture() {
    let Some(dir) = reference_dir() else { return };
    let full = load(&dir.join("data_nyu.safetensors"));
    let pil = u8s(&subset()["img_rgb_u8"]);
    let norm = RgbImage::from_raw(640, 480, pil).unwrap().normalized();
    let img = f32s(&full["img"]);
    let md = norm
        .iter()
        .zip(&img)
        .map(|(a, b)| (a - b).abs())
        .fold(0f32, f32::max);
    assert!(md <= 1e-6, "normalization differs by {md}");
    // And the subset's projected pixels are the full fixture's.
    assert_eq!(
        i64s(&full["projected_pix_1"]),
        i64s(&subset()["projected_pix_1"])
    );
}

#[test]
fn flip_mirrors_image_and_projections_like_the_reference() {
    let dir = local_sample_dir();
    let ds = nyu::NyuDataset::open(&dir, "", NyuOptions::eval()).unwrap();
    let plain = ds.sample(0, &mut Rng::new(1)).unwrap();
    let mut opts = NyuOptions::eval();
    opts.fliplr = 1.0;
    let ds = nyu::NyuDataset::open(&dir, "", opts).unwrap();
    let flipped = ds.sample(0, &mut Rng::new(1)).unwrap();
    assert!(flipped.flipped && !plain.flipped);
    let (a, b) = (plain.projection(1).unwrap(), flipped.projection(1).unwrap());
    for (p, q) in a.pix.iter().zip(&b.pix) {
        assert_eq!(q[0], 639 - p[0]);
        assert_eq!(q[1], p[1]);
    }
    assert_eq!(a.fov_mask, b.fov_mask);
    // Frustums are computed before the flip, as in the reference.
    assert_eq!(plain.frustums, flipped.frustums);
    let n = 640 * 480;
    for y in [0usize, 100, 479] {
        for x in [0usize, 5, 639] {
            for c in 0..3 {
                assert_eq!(
                    plain.image[c * n + y * 640 + x],
                    flipped.image[c * n + y * 640 + 639 - x]
                );
            }
        }
    }
}

#[test]
fn batch_tensors_have_the_shapes_the_model_and_losses_take() {
    let ds = nyu::NyuDataset::open(&local_sample_dir(), "", NyuOptions::eval()).unwrap();
    let s = ds.sample(0, &mut Rng::new(0)).unwrap();
    let b = monoscene_data::Batch::collate(&[s.clone(), s], &Device::Cpu).unwrap();
    assert_eq!(b.img.dims(), &[2, 3, 480, 640]);
    assert_eq!(b.img.dtype(), DType::F32);
    assert_eq!(b.projected_pix(1).unwrap().dims(), &[2, 129600, 2]);
    assert_eq!(b.projected_pix(1).unwrap().dtype(), DType::I64);
    assert_eq!(b.fov_mask(1).unwrap().dims(), &[2, 129600]);
    assert_eq!(b.target.as_ref().unwrap().dims(), &[2, 60, 36, 60]);
    assert_eq!(b.cp_matrices.as_ref().unwrap().dims(), &[2, 4, 2025, 196]);
    assert_eq!(
        b.frustums_class_dists.as_ref().unwrap().dims(),
        &[2, 64, 12]
    );
    let masks = b.frustum_masks().unwrap().unwrap();
    assert_eq!(masks.dims(), &[2, 64, 60, 36, 60]);
    // Masks are the one-hot of the ids: every voxel in at most one frustum, and the per-frustum
    // voxel counts equal the class-count row sums.
    let per_f: Vec<f32> = masks
        .to_dtype(DType::F32)
        .unwrap()
        .sum((2, 3, 4))
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap();
    let dists = f32s(b.frustums_class_dists.as_ref().unwrap());
    for (f, &cnt) in per_f.iter().enumerate() {
        let row: f32 = dists[f * 12..(f + 1) * 12].iter().sum();
        assert_eq!(cnt, row, "frustum {f}");
    }
}

/// Rebuilds `tests/fixtures/nyu_subset.safetensors` and the copied sample files from the full
/// reference fixtures.
#[test]
#[ignore]
fn make_subset() {
    let Some(dir) = reference_dir() else { return };
    let full = load(&dir.join("data_nyu.safetensors"));
    let mut out: HashMap<String, Tensor> = HashMap::new();
    for k in [
        "target_1_1_checksum",
        "cam_pose",
        "voxel_origin",
        "frustums_class_dists",
        "cp_mega_matrix_packbits",
        "fov_mask_1",
        "frustum_id",
        "target_1_1",
        "target_1_16",
        "target_1_4",
    ] {
        out.insert(k.to_string(), full[k].clone());
    }
    let pix = full["projected_pix_1"].to_dtype(DType::I32).unwrap();
    assert_eq!(i64s(&pix), i64s(&full["projected_pix_1"]));
    out.insert("projected_pix_1".into(), pix);
    // The reference decoder's bytes, recovered exactly from the normalized image.
    let img = f32s(&full["img"]);
    let n = 640 * 480;
    let mut rgb = vec![0u8; 3 * n];
    for c in 0..3 {
        for i in 0..n {
            let v = (img[c * n + i] * IMAGENET_STD[c] + IMAGENET_MEAN[c]) * 255.0;
            assert!((v - v.round()).abs() < 1e-3);
            rgb[i * 3 + c] = v.round() as u8;
        }
    }
    out.insert(
        "img_rgb_u8".into(),
        Tensor::from_vec(rgb, (480, 640, 3), &Device::Cpu).unwrap(),
    );
    std::fs::create_dir_all(local_sample_dir()).unwrap();
    candle_core::safetensors::save(&out, local_dir().join("nyu_subset.safetensors")).unwrap();
    for f in ["NYU0001_0000.bin", "NYU0001_0000_color.jpg"] {
        std::fs::copy(
            dir.join("samples/NYU/depthbin/NYUtest").join(f),
            local_sample_dir().join(f),
        )
        .unwrap();
    }
}

#[test]
fn inference_sample_projects_like_the_training_sample() {
    let dir = local_sample_dir();
    let scan = NyuScan::read(&dir.join("NYU0001_0000.bin")).unwrap();
    let jpg = dir.join("NYU0001_0000_color.jpg");
    let img = RgbImage::open(&jpg).unwrap();
    let s = nyu::inference_sample("x", img, &jpg, &scan.cam_pose, scan.voxel_origin).unwrap();
    assert!(s.target.is_none() && s.frustums.is_none() && s.relations.is_none());
    let fx = subset();
    assert_eq!(
        s.projection(1).unwrap().pix_flat(),
        i64s(&fx["projected_pix_1"])
    );
    let b = s.to_batch(&Device::Cpu).unwrap();
    assert!(b.target.is_none() && b.frustum_masks().unwrap().is_none());
    let small = RgbImage::from_raw(2, 2, vec![0; 12]).unwrap();
    let e = nyu::inference_sample("x", small, &jpg, &scan.cam_pose, scan.voxel_origin).unwrap_err();
    assert!(e.to_string().contains("2x2, expected 640x480"));
}
