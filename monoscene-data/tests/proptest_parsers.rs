//! Property tests of the `.bin`, `calib.txt`, `.npy` and cache readers: arbitrary input and
//! mutations of valid files never panic, and well-formed input decodes to what was encoded.

use monoscene_data::kitti::KittiCalib;
use monoscene_data::labels::NYU_37_TO_12;
use monoscene_data::nyu::{encode_bin, NyuScan};
use proptest::prelude::*;
use std::path::Path;

const TOTAL: usize = 240 * 144 * 240;

proptest! {
    #![proptest_config(ProptestConfig::with_cases(200))]

    #[test]
    fn bin_parser_never_panics(bytes in proptest::collection::vec(any::<u8>(), 0..400)) {
        let _ = NyuScan::parse(&bytes, Path::new("fuzz.bin"));
    }

    #[test]
    fn bin_parser_never_panics_on_a_valid_header(
        words in proptest::collection::vec(any::<u32>(), 0..64),
        tail in 0usize..8,
    ) {
        let mut b = vec![0u8; 76];
        for w in &words {
            b.extend_from_slice(&w.to_le_bytes());
        }
        b.extend(std::iter::repeat_n(7u8, tail));
        if let Err(e) = NyuScan::parse(&b, Path::new("fuzz.bin")) {
            prop_assert!(e.to_string().starts_with("fuzz.bin: "));
        }
    }

    #[test]
    fn bin_round_trips(
        runs in proptest::collection::vec((0u8..38, 1usize..400_000), 1..40),
        origin in proptest::array::uniform3(-10f32..10.0),
    ) {
        // Build a grid from runs (id 37 stands for 255), cut / padded to the grid size.
        let mut labels = Vec::with_capacity(TOTAL);
        for (v, c) in runs {
            let v = if v == 37 { 255 } else { v };
            labels.extend(std::iter::repeat_n(v, c));
        }
        labels.resize(TOTAL, 0);
        let pose = [[1.0, 0.0, 0.0, 0.1], [0.0, 0.0, 1.0, 0.0], [0.0, -1.0, 0.0, 1.4], [0.0, 0.0, 0.0, 1.0]];
        let bytes = encode_bin(origin, &pose, &labels).unwrap();
        let scan = NyuScan::parse(&bytes, Path::new("rt.bin")).unwrap();
        prop_assert_eq!(scan.voxel_origin, origin);
        prop_assert_eq!(scan.cam_pose, pose);
        for (a, &b) in scan.labels.as_slice().iter().zip(&labels).step_by(997) {
            let want = if b == 255 { 255 } else { NYU_37_TO_12[b as usize] };
            prop_assert_eq!(*a, want);
        }
    }

    #[test]
    fn calib_parser_never_panics(text in "\\PC{0,300}") {
        let _ = KittiCalib::parse(text.as_bytes(), Path::new("calib.txt"));
    }

    #[test]
    fn calib_parser_never_panics_on_bytes(bytes in proptest::collection::vec(any::<u8>(), 0..300)) {
        let _ = KittiCalib::parse(&bytes, Path::new("calib.txt"));
    }

    #[test]
    fn calib_parser_never_panics_on_near_valid_lines(
        keys in proptest::collection::vec(prop::sample::select(vec!["P0", "P2", "Tr", "R0_rect", ""]), 0..6),
        counts in proptest::collection::vec(0usize..14, 6),
        sep in prop::sample::select(vec![": ", ":", " ", ":\t"]),
    ) {
        let mut text = String::new();
        for (k, n) in keys.iter().zip(&counts) {
            let nums: Vec<String> = (0..*n).map(|i| format!("{}e-1", i)).collect();
            text.push_str(&format!("{k}{sep}{}\n", nums.join(" ")));
        }
        let _ = KittiCalib::parse(text.as_bytes(), Path::new("calib.txt"));
    }

    #[test]
    fn calib_round_trips(
        p2 in proptest::array::uniform12(-1e3f64..1e3),
        angles in proptest::array::uniform3(-3.2f64..3.2),
        t in proptest::array::uniform3(-10f64..10.0),
    ) {
        // A camera projection (positive focal lengths, non-zero scale) and a rigid transform
        // (a rotation about z, y and x, and a translation): the parser refuses the others.
        let mut p2 = p2;
        p2[0] = p2[0].abs() + 1.0;
        p2[5] = p2[5].abs() + 1.0;
        p2[10] = p2[10].abs() + 1.0;
        let [(sa, ca), (sb, cb), (sc, cc)] = angles.map(f64::sin_cos);
        let r = [
            [ca * cb, ca * sb * sc - sa * cc, ca * sb * cc + sa * sc],
            [sa * cb, sa * sb * sc + ca * cc, sa * sb * cc - ca * sc],
            [-sb, cb * sc, cb * cc],
        ];
        let mut tr = [0.0; 12];
        for i in 0..3 {
            tr[4 * i..4 * i + 3].copy_from_slice(&r[i]);
            tr[4 * i + 3] = t[i];
        }
        let fmt = |v: &[f64; 12]| v.iter().map(|x| format!("{x:e}")).collect::<Vec<_>>().join(" ");
        let text = format!("P0: {}\nP2: {}\nTr: {}\n", fmt(&p2), fmt(&p2), fmt(&tr));
        let c = KittiCalib::parse(text.as_bytes(), Path::new("calib.txt")).unwrap();
        for i in 0..12 {
            prop_assert_eq!(c.p2[i / 4][i % 4], p2[i]);
            prop_assert_eq!(c.tr[i / 4][i % 4], tr[i]);
        }
        prop_assert_eq!(c.tr[3], [0.0, 0.0, 0.0, 1.0]);
    }

    #[test]
    fn mutated_files_never_panic(
        which in 0usize..3,
        edits in proptest::collection::vec((any::<usize>(), any::<u8>(), 0u8..3), 1..8),
    ) {
        let valid = valid_files();
        let mut b = valid[which].clone();
        for (at, v, kind) in edits {
            let at = at % b.len();
            match kind {
                0 => b[at] = v,
                1 => b.truncate(at.max(1)),
                _ => b.insert(at, v),
            }
        }
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("m");
        std::fs::write(&p, &b).unwrap();
        let e = match which {
            0 => NyuScan::parse(&b, Path::new("m")).err().map(|e| e.to_string()),
            1 => monoscene_data::cache::read_npy_labels(&p).err().map(|e| e.to_string()),
            _ => monoscene_data::kitti::KittiTargets::read_cache(&p).err().map(|e| e.to_string()),
        };
        if let Some(e) = e {
            prop_assert!(e.contains('m') && e.len() < 600, "{e}");
        }
    }
}

/// A valid NYUv2 `.bin`, `.npy` label grid and SemanticKITTI cache file (built once).
fn valid_files() -> &'static [Vec<u8>; 3] {
    static FILES: std::sync::OnceLock<[Vec<u8>; 3]> = std::sync::OnceLock::new();
    FILES.get_or_init(|| {
        let pose = [
            [1.0, 0.0, 0.0, 0.1],
            [0.0, 0.0, 1.0, 0.0],
            [0.0, -1.0, 0.0, 1.4],
            [0.0, 0.0, 0.0, 1.0],
        ];
        let mut labels = vec![0u8; TOTAL];
        labels[..5000].fill(3);
        let bin = encode_bin([0.0, 0.0, 0.0], &pose, &labels).unwrap();
        let header = "{'descr': '|u1', 'fortran_order': False, 'shape': (32, 32, 4), }";
        let mut npy = b"\x93NUMPY\x01\x00".to_vec();
        let padded = format!("{header:<117}\n");
        npy.extend((padded.len() as u16).to_le_bytes());
        npy.extend(padded.as_bytes());
        npy.extend(vec![1u8; 32 * 32 * 4]);
        let dir = tempfile::tempdir().unwrap();
        let c = dir.path().join("c.safetensors");
        let grid =
            monoscene_data::Grid::from_vec([256, 256, 32], vec![0u8; 256 * 256 * 32]).unwrap();
        monoscene_data::kitti::KittiTargets::from_1_1(grid)
            .write_cache(&c)
            .unwrap();
        let cache = std::fs::read(&c).unwrap();
        // The seeds are valid: the mutations start from files the readers accept.
        let n = dir.path().join("n.npy");
        std::fs::write(&n, &npy).unwrap();
        monoscene_data::cache::read_npy_labels(&n).unwrap();
        monoscene_data::kitti::KittiTargets::read_cache(&c).unwrap();
        NyuScan::parse(&bin, Path::new("b")).unwrap();
        [bin, npy, cache]
    })
}
