//! The scene volume of a custom camera follows the camera's horizontal viewing direction, and
//! only rigid, non-vertical poses are accepted.

use monoscene::data::camera::Intrinsics;
use monoscene::data::image::RgbImage;
use monoscene::model::Dataset;
use monoscene::scene::{check_pose, custom_sample, default_pose};

/// `pose` turned by `yaw` radians about the scene's vertical axis through the camera.
fn turned(pose: [[f64; 4]; 4], yaw: f64) -> [[f64; 4]; 4] {
    let (s, c) = yaw.sin_cos();
    let mut out = pose;
    for j in 0..3 {
        let (x, y) = (pose[0][j], pose[1][j]);
        out[0][j] = c * x - s * y;
        out[1][j] = s * x + c * y;
    }
    out
}

fn in_view(dataset: Dataset, pose: [[f64; 4]; 4]) -> usize {
    let image = RgbImage {
        width: 320,
        height: 240,
        data: vec![128; 320 * 240 * 3],
    };
    let k = Intrinsics {
        fx: 260.0,
        fy: 260.0,
        cx: 160.0,
        cy: 120.0,
    };
    let (s, _) = custom_sample(dataset, "t", &image, k, pose).expect("an invertible pose");
    s.projections[0]
        .projection
        .fov_mask
        .iter()
        .filter(|&&v| v)
        .count()
}

#[test]
fn the_volume_turns_with_the_camera() {
    for dataset in [Dataset::Nyu, Dataset::Kitti] {
        let pose = default_pose(dataset);
        let want = in_view(dataset, pose);
        assert!(want > 1000, "{dataset:?}: {want} voxels in view");
        // A quarter and a half turn: the axis-aligned volume is square in plan, so the same
        // voxels fall in view. (An eighth turn still sees most of it.)
        for yaw in [std::f64::consts::FRAC_PI_2, std::f64::consts::PI, -1.2] {
            let got = in_view(dataset, turned(pose, yaw));
            if yaw == -1.2 {
                assert!(got * 2 > want, "{dataset:?} yaw {yaw}: {got} of {want}");
            } else {
                assert_eq!(got, want, "{dataset:?} yaw {yaw}");
            }
        }
    }
}

#[test]
fn only_rigid_non_vertical_poses_place_the_volume() {
    let pose = default_pose(Dataset::Nyu);
    assert!(check_pose(&pose).is_ok());
    assert!(check_pose(&turned(pose, 0.7)).is_ok());
    let mut scaled = pose;
    for row in scaled.iter_mut().take(3) {
        for v in row.iter_mut().take(3) {
            *v *= 2.0;
        }
    }
    assert!(check_pose(&scaled).unwrap_err().contains("orthonormal"));
    let mut row = pose;
    row[3] = [1.0, 1.0, 1.0, 1.0];
    assert!(check_pose(&row).unwrap_err().contains("last row"));
    let mut mirrored = pose;
    for r in mirrored.iter_mut().take(3) {
        r[0] = -r[0];
    }
    assert!(check_pose(&mirrored).unwrap_err().contains("reflection"));
    // Looking straight down: camera z along -scene z.
    let down = [
        [1.0, 0.0, 0.0, 0.0],
        [0.0, -1.0, 0.0, 0.0],
        [0.0, 0.0, -1.0, 0.0],
        [0.0, 0.0, 0.0, 1.0],
    ];
    assert!(check_pose(&down)
        .unwrap_err()
        .contains("straight up or down"));
    let mut nan = pose;
    nan[0][3] = f64::NAN;
    assert!(check_pose(&nan).is_err());
}

/// `infer::prepare` keeps the model's rules for every caller: the camera must suit the
/// dataset, a custom image at least 32 pixels a side (a large one scaled down with its
/// intrinsics), intrinsics of at least a pixel.
#[test]
fn prepare_checks_cameras_and_image_sizes_for_every_caller() {
    use monoscene::infer::{prepare, Camera};
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("monoscene-data/tests/fixtures/NYUtest");
    let image = dir.join("NYU0001_0000_color.jpg");
    let scan = Camera::NyuScan(dir.join("NYU0001_0000.bin"));
    let p = prepare(Dataset::Nyu, &image, &scan).unwrap();
    assert_eq!(
        (p.sample.img_w, p.sample.img_h, p.scaled_from),
        (640, 480, None)
    );
    let e = prepare(Dataset::Kitti, &image, &scan)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("NYUv2 scan") && e.contains("SemanticKITTI model"),
        "{e}"
    );
    let e = prepare(Dataset::Nyu, &image, &Camera::Kitti360)
        .unwrap_err()
        .to_string();
    assert!(e.contains("NYUv2 model"), "{e}");
    let missing = Camera::NyuScan(dir.join("nope.bin"));
    let e = prepare(Dataset::Nyu, &image, &missing)
        .unwrap_err()
        .to_string();
    assert!(e.contains("nope.bin"), "{e}");

    let pinhole = |fx: f64| Camera::Pinhole {
        intrinsics: Intrinsics {
            fx,
            fy: fx,
            cx: 320.0,
            cy: 240.0,
        },
        pose: None,
    };
    let e = prepare(Dataset::Nyu, &image, &pinhole(0.5))
        .unwrap_err()
        .to_string();
    assert!(e.contains("at least 1 pixel"), "{e}");
    let tmp = std::env::temp_dir().join(format!("monoscene-prepare-{}", std::process::id()));
    std::fs::create_dir_all(&tmp).unwrap();
    let tiny = tmp.join("tiny.png");
    RgbImage::from_raw(16, 40, vec![128; 16 * 40 * 3])
        .unwrap()
        .to_png(&tiny)
        .unwrap();
    let e = prepare(Dataset::Nyu, &tiny, &pinhole(500.0))
        .unwrap_err()
        .to_string();
    assert!(e.contains("too small") && e.contains("tiny.png"), "{e}");
    // 2560x1920 is 16x NYUv2's pixels: scaled to 4x (1280x960), the intrinsics with it.
    let big = tmp.join("big.png");
    RgbImage::from_raw(2560, 1920, vec![90; 2560 * 1920 * 3])
        .unwrap()
        .to_png(&big)
        .unwrap();
    let cam = Camera::Pinhole {
        intrinsics: Intrinsics {
            fx: 2000.0,
            fy: 2000.0,
            cx: 1279.5,
            cy: 959.5,
        },
        pose: None,
    };
    let p = prepare(Dataset::Nyu, &big, &cam).unwrap();
    assert_eq!(p.scaled_from, Some((2560, 1920)));
    assert_eq!((p.sample.img_w, p.sample.img_h), (1280, 960));
    let k = p.sample.intrinsics;
    assert!(
        (k.fx - 1000.0).abs() < 1e-9 && (k.cx - 639.5).abs() < 1e-9,
        "{k:?}"
    );
    std::fs::remove_dir_all(&tmp).unwrap();
}
