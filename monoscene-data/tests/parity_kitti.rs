//! SemanticKITTI parity with the reference pipeline on `samples/semantic_kitti/.../08/000000`.
//! The KITTI fixtures are too large to copy into the crate: these tests read
//! `$MONOSCENE_FIXTURES` (default `../shared/reference` from the workspace root) and skip
//! loudly without it.

mod common;
use common::*;
use monoscene_data::cache::read_npy_labels;
use monoscene_data::kitti::{self, KittiCalib, KittiDataset, KittiOptions, KittiTargets};
use monoscene_data::labels::packbits;
use monoscene_data::rng::Rng;

#[test]
fn sample_matches_the_reference_dataset_exactly() {
    let Some(dir) = reference_dir() else { return };
    let fx = load(&dir.join("data_kitti.safetensors"));
    let root = dir.join("samples/semantic_kitti");
    let ds = KittiDataset::open(&root, &["08"], KittiOptions::eval()).unwrap();
    assert_eq!(ds.len(), 1);
    let s = ds.sample(0, &mut Rng::new(0)).unwrap();
    assert_eq!(s.name, "08/000000");

    let calib = ds.calib("08").unwrap();
    let k: Vec<f64> = calib.cam_k().iter().flatten().copied().collect();
    assert_eq!(k, f64s(&fx["cam_k"]));
    let tr: Vec<f64> = calib.tr.iter().flatten().copied().collect();
    assert_eq!(tr, f64s(&fx["T_velo_2_cam"]));

    let t = ds.targets(0).unwrap().unwrap();
    assert_eq!(diff(t.target_1_1.as_slice(), &u8s(&fx["target_1_1"])).0, 0);
    assert_eq!(t.target_1_8.dims(), [32, 32, 4]);
    assert_eq!(diff(t.target_1_8.as_slice(), &u8s(&fx["target_1_8"])).0, 0);
    assert_eq!(s.target.as_ref().unwrap(), &t.target_1_1);

    let p2 = s.projection(2).unwrap();
    assert_eq!(p2.dims, [128, 128, 16]);
    let (n, first) = diff(&p2.pix_flat(), &i64s(&fx["projected_pix_2"]));
    assert_eq!(n, 0, "projected_pix_2, first {first:?}");
    assert_eq!(p2.fov_u8(), u8s(&fx["fov_mask_2"]));
    let z2: Vec<f32> = p2.pix_z.iter().map(|&z| z as f32).collect();
    assert_eq!(z2, f32s(&fx["pix_z_2"]));

    let p1 = s.projection(1).unwrap();
    assert_eq!(p1.dims, [256, 256, 32]);
    let every: Vec<i64> = p1
        .pix
        .iter()
        .step_by(7)
        .flat_map(|q| [q[0], q[1]])
        .collect();
    let (n, first) = diff(&every, &i64s(&fx["projected_pix_1_every7"]));
    assert_eq!(n, 0, "projected_pix_1, first {first:?}");
    let z1: Vec<f32> = p1.pix_z.iter().step_by(7).map(|&z| z as f32).collect();
    assert_eq!(z1, f32s(&fx["pix_z_1_every7"]));
    assert_eq!(packbits(&p1.fov_mask), u8s(&fx["fov_mask_1_packbits"]));

    let f = s.frustums.as_ref().unwrap();
    let (n, first) = diff(f.ids.as_slice(), &u8s(&fx["frustum_id"]));
    assert_eq!(n, 0, "frustum_id, first {first:?}");
    assert_eq!(f.class_counts, f32s(&fx["frustums_class_dists"]));

    let r = s.relations.as_ref().unwrap();
    assert_eq!((r.n_relations, r.n_voxels, r.n_mega), (4, 4096, 512));
    let bits: Vec<bool> = r.data.iter().map(|&v| v == 1).collect();
    assert_eq!(packbits(&bits), u8s(&fx["cp_mega_matrix_packbits"]));

    // The PNG decodes to the same bytes, so the normalized image is exact.
    assert_eq!((s.img_w, s.img_h), (1220, 370));
    let img = f32s(&fx["img"]);
    let md = s
        .image
        .iter()
        .zip(&img)
        .map(|(a, b)| (a - b).abs())
        .fold(0f32, f32::max);
    assert!(md <= 1e-6, "normalized image differs by {md}");
}

#[test]
fn targets_match_the_reference_preprocess_npy_files() {
    let Some(dir) = reference_dir() else { return };
    let vox = dir.join("samples/semantic_kitti/dataset/sequences/08/voxels");
    let t = KittiTargets::read(&vox.join("000000.label"), &vox.join("000000.invalid")).unwrap();
    let pre = dir.join("samples/kitti_preprocess/labels/08");
    assert_eq!(
        read_npy_labels(&pre.join("000000_1_1.npy")).unwrap(),
        t.target_1_1
    );
    assert_eq!(
        read_npy_labels(&pre.join("000000_1_8.npy")).unwrap(),
        t.target_1_8
    );
}

#[test]
fn other_voxel_files_read_with_bit_unpacking() {
    let Some(dir) = reference_dir() else { return };
    let vox = dir.join("samples/semantic_kitti/dataset/sequences/08/voxels");
    for f in ["000000.bin", "000000.occluded", "000000.invalid"] {
        let bits = kitti::read_bits(&vox.join(f)).unwrap();
        assert_eq!(bits.len(), 256 * 256 * 32);
        let raw = std::fs::read(vox.join(f)).unwrap();
        assert_eq!(packbits(&bits), raw, "{f}: unpack then pack round-trips");
        if f != "000000.occluded" {
            // (this sample's .occluded mask happens to be all zeros)
            assert!(bits.iter().any(|&b| b), "{f} has set bits");
        }
    }
    // Occupied voxels (.bin) carry a non-empty label where they are valid.
    let occ = kitti::read_bits(&vox.join("000000.bin")).unwrap();
    let t = KittiTargets::read(&vox.join("000000.label"), &vox.join("000000.invalid")).unwrap();
    let occupied_labels = occ
        .iter()
        .zip(t.target_1_1.as_slice())
        .filter(|(&o, &l)| o && l != 255)
        .count();
    assert!(occupied_labels > 0);
}

#[test]
fn flip_mirrors_both_projection_scales() {
    let Some(dir) = reference_dir() else { return };
    let root = dir.join("samples/semantic_kitti");
    let calib = KittiCalib::read(&root.join("dataset/sequences/08/calib.txt")).unwrap();
    let img = monoscene_data::image::RgbImage::open(
        &root.join("dataset/sequences/08/image_2/000000.png"),
    )
    .unwrap();
    let mut opts = KittiOptions::eval();
    opts.fliplr = 1.0;
    let p = std::path::Path::new("x.png");
    let a = kitti::build_sample(
        "a",
        &calib.spec(),
        None,
        img.clone(),
        p,
        &KittiOptions::eval(),
        &mut Rng::new(0),
    )
    .unwrap();
    let b = kitti::build_sample("b", &calib.spec(), None, img, p, &opts, &mut Rng::new(0)).unwrap();
    for scale in [1, 2] {
        let (pa, pb) = (a.projection(scale).unwrap(), b.projection(scale).unwrap());
        assert!(pa
            .pix
            .iter()
            .zip(&pb.pix)
            .all(|(x, y)| y[0] == 1219 - x[0] && y[1] == x[1]));
    }
}

#[test]
fn label_maps_and_class_names_match_classes_json() {
    let Some(dir) = reference_dir() else { return };
    let text = std::fs::read_to_string(dir.join("classes.json")).unwrap();
    let j: serde_json::Value = serde_json::from_str(&text).unwrap();
    let names = |k: &str| -> Vec<String> {
        j[k]["classes"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_str().unwrap().to_string())
            .collect()
    };
    assert_eq!(names("nyu"), monoscene_data::labels::NYU_CLASS_NAMES);
    assert_eq!(names("kitti"), monoscene_data::labels::KITTI_CLASS_NAMES);
    let map: Vec<u8> = j["nyu"]["seg_class_map_37_to_12"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_u64().unwrap() as u8)
        .collect();
    assert_eq!(map, monoscene_data::labels::NYU_37_TO_12);
    let lm = j["kitti"]["learning_map"].as_object().unwrap();
    assert_eq!(lm.len(), monoscene_data::labels::KITTI_LEARNING_MAP.len());
    for &(raw, class) in &monoscene_data::labels::KITTI_LEARNING_MAP {
        assert_eq!(
            lm[&raw.to_string()].as_u64().unwrap(),
            class as u64,
            "raw {raw}"
        );
    }
    let inv = j["kitti"]["learning_map_inv"].as_object().unwrap();
    for (c, &raw) in monoscene_data::labels::KITTI_LEARNING_MAP_INV
        .iter()
        .enumerate()
    {
        assert_eq!(inv[&c.to_string()].as_u64().unwrap(), raw as u64);
    }
}
