//! The synthetic scene generator: deterministic, exact ground truth in the NYUv2 format,
//! consistent class appearance.

use monoscene_data::labels::{downsample_labels, UNKNOWN};
use monoscene_data::nyu::{NyuDataset, NyuOptions, NyuScan};
use monoscene_data::rng::Rng;
use monoscene_data::synthetic::{self, generate, render, render_classes, render_hits};

#[test]
fn scenes_are_deterministic_from_the_seed() {
    let a = generate(11);
    let b = generate(11);
    assert_eq!(a.labels37, b.labels37);
    assert_eq!(a.cam_pose, b.cam_pose);
    assert_eq!(a.parts, b.parts);
    assert_eq!(render(&a), render(&b));
    assert_eq!(a.jpeg().unwrap(), b.jpeg().unwrap());
    let c = generate(12);
    assert_ne!(a.labels37, c.labels37);
    assert_ne!(a.cam_pose, c.cam_pose);
}

#[test]
fn written_files_read_back_through_the_nyu_reader_exactly() {
    let dir = tempfile::tempdir().unwrap();
    let bins = synthetic::write_split(dir.path(), "test", 3, 5).unwrap();
    assert_eq!(bins.len(), 3);
    let ds = NyuDataset::open(dir.path(), "test", NyuOptions::eval()).unwrap();
    assert_eq!(ds.len(), 3);
    for i in 0..3 {
        let scene = generate(synthetic::scene_seed(5, i));
        let scan = NyuScan::read(&ds.scans[i].1).unwrap();
        assert_eq!(scan.labels, scene.labels12);
        assert_eq!(scan.voxel_origin, scene.voxel_origin);
        assert_eq!(scan.cam_pose, scene.cam_pose);
        let s = ds.sample(i, &mut Rng::new(0)).unwrap();
        assert_eq!(
            s.target.as_ref().unwrap(),
            &downsample_labels(&scene.labels12, 4)
        );
        // The JPEG is the rendered image up to compression.
        let jpg = monoscene_data::image::RgbImage::open(&ds.scans[i].2).unwrap();
        let img = render(&scene);
        let mean_abs: f64 = jpg
            .data
            .iter()
            .zip(&img.data)
            .map(|(a, b)| (*a as f64 - *b as f64).abs())
            .sum::<f64>()
            / img.data.len() as f64;
        assert!(
            mean_abs < 3.0,
            "JPEG differs from the render by {mean_abs} on average"
        );
        // Visible voxels exist in every class image region: the FOV has known labels.
        let p = s.projection(1).unwrap();
        assert!(p.fov_mask.iter().filter(|&&m| m).count() > 20_000);
    }
    // No temporary files are left behind.
    for e in std::fs::read_dir(dir.path().join("NYUtest")).unwrap() {
        let name = e.unwrap().file_name().into_string().unwrap();
        assert!(!name.ends_with(".tmp"), "{name}");
    }
}

#[test]
fn the_image_sees_the_labelled_surfaces() {
    for seed in [1u64, 2, 3] {
        let scene = generate(seed);
        let hits = render_hits(&scene);
        let (mut agree, mut total) = (0usize, 0usize);
        for h in hits.iter().flatten() {
            // A point 1.5 cm behind the surface the pixel sees lies in that surface's voxels.
            let (p, n) = (h.point, h.normal);
            let q = [
                p[0] - 0.015 * n[0],
                p[1] - 0.015 * n[1],
                p[2] - 0.015 * n[2],
            ];
            let l = scene.label_at(q);
            if l == UNKNOWN {
                continue;
            }
            total += 1;
            agree += (l == h.class) as usize;
        }
        let frac = agree as f64 / total as f64;
        assert!(
            total > 100_000,
            "seed {seed}: only {total} pixels see the grid"
        );
        assert!(
            frac > 0.97,
            "seed {seed}: labels agree with the image on {frac}"
        );
    }
}

#[test]
fn rooms_have_structure_free_space_and_unknown_outside() {
    let mut seen = [0usize; 12];
    for seed in 0..10u64 {
        let s = generate(seed);
        let l = s.labels12.as_slice();
        let mut counts = [0usize; 256];
        for &v in l {
            counts[v as usize] += 1;
        }
        for c in 0..12 {
            if counts[c] > 0 {
                seen[c] += 1;
            }
        }
        for c in [0usize, 2, 3] {
            assert!(counts[c] > 0, "seed {seed} lacks class {c}");
        }
        // Voxel centres outside the walls are unknown, inside the free room empty or a class.
        let r = s.room;
        let [di, dj, dk] = s.labels12.dims();
        for i in (0..di).step_by(7) {
            for j in (0..dj).step_by(5) {
                for k in (0..dk).step_by(7) {
                    let p = s.voxel_centre(i, j, k);
                    let v = s.labels12.get(i, j, k);
                    let outside = p[0] < r.x0 - r.thickness
                        || p[0] >= r.x1 + r.thickness
                        || p[1] >= r.y1 + r.thickness
                        || p[2] >= r.ceiling + r.thickness;
                    if outside {
                        assert_eq!(v, UNKNOWN, "seed {seed} voxel {i},{j},{k}");
                    }
                    if r.interior(p) {
                        assert_ne!(v, UNKNOWN, "seed {seed} voxel {i},{j},{k}");
                    }
                }
            }
        }
    }
    for (c, &n) in seen.iter().enumerate() {
        assert!(n > 0, "class {c} never generated in 10 scenes");
    }
    // Varied: the classes other than the structure are not in every scene.
    assert!(seen[6] < 10 || seen[7] < 10);
}

#[test]
fn class_appearance_is_consistent_across_scenes() {
    // Mean colour of the pixels of each object class, per scene.
    let classes = [4u8, 5, 7, 8, 9];
    let mut means: Vec<(u8, [f64; 3])> = Vec::new();
    for seed in 20..32u64 {
        let s = generate(seed);
        let img = render(&s);
        let cls = render_classes(&s);
        for &c in &classes {
            let mut acc = [0.0; 3];
            let mut n = 0usize;
            for (px, &k) in img.data.chunks_exact(3).zip(&cls) {
                if k == c {
                    for (a, &v) in acc.iter_mut().zip(px) {
                        *a += v as f64;
                    }
                    n += 1;
                }
            }
            if n > 500 {
                // Chromaticity, so that shading does not matter.
                let sum: f64 = acc.iter().sum::<f64>().max(1.0);
                means.push((c, [acc[0] / sum, acc[1] / sum, acc[2] / sum]));
            }
        }
    }
    let centroid = |c: u8| {
        let v: Vec<_> = means.iter().filter(|m| m.0 == c).collect();
        let mut a = [0.0; 3];
        for m in &v {
            for (ak, mk) in a.iter_mut().zip(m.1) {
                *ak += mk / v.len() as f64;
            }
        }
        a
    };
    let cents: Vec<(u8, [f64; 3])> = classes
        .iter()
        .filter(|&&c| means.iter().filter(|m| m.0 == c).count() >= 2)
        .map(|&c| (c, centroid(c)))
        .collect();
    assert!(cents.len() >= 4, "too few object classes seen: {cents:?}");
    let dist = |a: &[f64; 3], b: &[f64; 3]| (0..3).map(|k| (a[k] - b[k]).powi(2)).sum::<f64>();
    let mut correct = 0;
    for (c, m) in &means {
        let nearest = cents
            .iter()
            .min_by(|a, b| dist(&a.1, m).total_cmp(&dist(&b.1, m)))
            .map(|x| x.0);
        correct += (nearest == Some(*c)) as usize;
    }
    let frac = correct as f64 / means.len() as f64;
    assert!(frac > 0.9, "nearest-centroid colour accuracy {frac}");
}
