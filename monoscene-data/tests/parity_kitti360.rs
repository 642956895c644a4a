//! SSCBench-KITTI-360 parity with the MonoScene port of ai4ce/SSCBench (`method/MonoScene`):
//! its preprocessing and its `Kitti360Dataset("val")` items, recorded by
//! `tools/make_kitti360_fixture.py` on the synthetic sequence that
//! `synthetic::write_street_sequence(root, "2013_05_28_drive_0006_sync", 2, 7)` writes.

mod common;
use common::*;
use monoscene_data::kitti::KittiOptions;
use monoscene_data::kitti360::{self, Kitti360Dataset};
use monoscene_data::labels::packbits;
use monoscene_data::rng::Rng;
use monoscene_data::synthetic::write_street_sequence;

const SEQ: &str = "2013_05_28_drive_0006_sync";

/// The fixture's checksum: sum((i + 1) * (v + 1)) wrapping at 2^64.
fn checksum(values: impl Iterator<Item = u8>) -> i64 {
    values.enumerate().fold(0u64, |s, (i, v)| {
        s.wrapping_add((i as u64 + 1).wrapping_mul(v as u64 + 1))
    }) as i64
}

fn every<T: Copy>(v: &[T], n: usize) -> Vec<T> {
    v.iter().step_by(n).copied().collect()
}

#[test]
fn preprocessing_and_samples_match_the_port() {
    let fx = load(&local_dir().join("kitti360_port.safetensors"));
    let dir = tempfile::tempdir().unwrap();
    let ids = write_street_sequence(dir.path(), SEQ, 2, 7).unwrap();
    assert_eq!(ids, ["000000", "000005"]);
    let pre = dir.path().join("preprocess");
    let ds = Kitti360Dataset::open_split(dir.path(), "val", KittiOptions::eval())
        .unwrap()
        .with_preprocess(&pre);
    assert_eq!(ds.len(), 2);

    let k: Vec<f64> = {
        let k = kitti360::intrinsics();
        vec![k.fx, 0.0, k.cx, 0.0, k.fy, k.cy, 0.0, 0.0, 1.0]
    };
    assert_eq!(k, f64s(&fx["cam_k"]));
    let e = kitti360::extrinsics().matrix_f64();
    let (got, want) = (e.iter().flatten().copied(), f64s(&fx["T_velo_2_cam"]));
    for (a, b) in got.zip(want) {
        assert!(
            (a - b).abs() <= 1e-12 * b.abs().max(1.0),
            "T_velo_2_cam {a} vs {b}"
        );
    }

    for (i, id) in ids.iter().enumerate() {
        // Read from the labels the first time (and written), from the .npy files the second.
        for pass in 0..2 {
            let t = ds.targets(i).unwrap();
            let p = format!("f{i}_");
            let t11 = t.target_1_1.as_slice();
            assert_eq!(
                checksum(t11.iter().copied()),
                i64s(&fx[&format!("{p}target_1_1_checksum")])[0],
                "frame {i} pass {pass}: 1:1 labels"
            );
            let (n, first) = diff(
                &every(t11, 13),
                &u8s(&fx[&format!("{p}target_1_1_every13")]),
            );
            assert_eq!(n, 0, "frame {i}: 1:1 labels, first {first:?}");
            assert_eq!(t.target_1_8.dims(), [32, 32, 4]);
            let (n, first) = diff(
                t.target_1_8.as_slice(),
                &u8s(&fx[&format!("{p}target_1_8")]),
            );
            assert_eq!(n, 0, "frame {i}: 1:8 labels, first {first:?}");
        }
        let [p11, p18] = kitti360::preprocessed_paths(&pre, SEQ, id);
        assert!(p11.is_file() && p18.is_file());
    }

    let s = ds.sample(0, &mut Rng::new(0)).unwrap();
    assert_eq!(s.name, format!("{SEQ}/000000"));
    let p2 = s.projection(2).unwrap();
    assert_eq!(p2.dims, [128, 128, 16]);
    let (n, first) = diff(
        &every(&p2.pix, 23).concat(),
        &i64s(&fx["f0_projected_pix_2_every23"]),
    );
    assert_eq!(n, 0, "projected_pix_2, first {first:?}");
    assert_eq!(packbits(&p2.fov_mask), u8s(&fx["f0_fov_mask_2_packbits"]));
    let want = f32s(&fx["f0_pix_z_2_every23"]);
    for (j, (&z, &w)) in every(&p2.pix_z, 23).iter().zip(&want).enumerate() {
        assert!(
            ((z as f32) - w).abs() <= 1e-5 * w.abs().max(1.0),
            "pix_z_2[{j}] {z} vs {w}"
        );
    }
    let p1 = s.projection(1).unwrap();
    let (n, first) = diff(
        &every(&p1.pix, 199).concat(),
        &i64s(&fx["f0_projected_pix_1_every199"]),
    );
    assert_eq!(n, 0, "projected_pix_1, first {first:?}");
    assert_eq!(packbits(&p1.fov_mask), u8s(&fx["f0_fov_mask_1_packbits"]));

    let f = s.frustums.as_ref().unwrap();
    let fid = f.ids.as_slice();
    assert_eq!(
        checksum(fid.iter().copied()),
        i64s(&fx["f0_frustum_id_checksum"])[0]
    );
    let (n, first) = diff(&every(fid, 13), &u8s(&fx["f0_frustum_id_every13"]));
    assert_eq!(n, 0, "frustum ids, first {first:?}");
    let counts: Vec<i64> = (0..64u8)
        .map(|k| fid.iter().filter(|&&v| v == k).count() as i64)
        .collect();
    assert_eq!(counts, i64s(&fx["f0_frustum_voxels"]));
    assert_eq!(
        f.class_counts,
        f32s(&fx["f0_frustums_class_dists"]),
        "19 classes a frustum"
    );

    let r = s.relations.as_ref().unwrap();
    assert_eq!(
        vec![r.n_relations as i64, r.n_voxels as i64, r.n_mega as i64],
        i64s(&fx["f0_cp_shape"])
    );
    assert_eq!(
        checksum(r.data.iter().copied()),
        i64s(&fx["f0_cp_checksum"])[0]
    );
    let per: Vec<i64> = r
        .data
        .chunks(r.n_voxels * r.n_mega)
        .map(|c| c.iter().map(|&v| v as i64).sum())
        .collect();
    assert_eq!(per, i64s(&fx["f0_cp_per_relation"]));

    assert_eq!((s.img_w, s.img_h), (1408, 376));
    assert_eq!(i64s(&fx["f0_img_shape"]), [3, 376, 1408]);
    let want = f32s(&fx["f0_img_every61"]);
    let md = every(&s.image, 61)
        .iter()
        .zip(&want)
        .map(|(a, b)| (a - b).abs())
        .fold(0f32, f32::max);
    assert!(md <= 1e-6, "normalized image differs by {md}");
}
