//! KITTI-360 for inference with a SemanticKITTI model: the rectified perspective camera 00
//! (`data_2d_raw/SEQ/image_00/data_rect/*.png`, 1408x376) with the reference's fixed
//! calibration. No labels.

use crate::camera::{invert4, vox2pix, Extrinsics, Intrinsics};
use crate::error::{DataError, Result};
use crate::image::{RgbImage, SizeRule};
use crate::kitti::{list_stems, volume};
use crate::sample::{Sample, ScaledProjection};
use std::path::{Path, PathBuf};

/// Image width of the rectified perspective camera.
pub const IMG_W: usize = 1408;
/// Image height.
pub const IMG_H: usize = 376;

/// The camera intrinsics (`P_rect_00` of `perspective.txt`).
pub fn intrinsics() -> Intrinsics {
    Intrinsics {
        fx: 552.554261,
        fy: 552.554261,
        cx: 682.049453,
        cy: 238.769549,
    }
}

/// The camera-to-velodyne transform of `calib_cam_to_velo.txt`.
pub const CAM_TO_VELO: [[f64; 4]; 4] = [
    [0.04307104361, -0.08829286498, 0.995162929, 0.8043914418],
    [-0.999004371, 0.007784614041, 0.04392796942, 0.2993489574],
    [-0.01162548558, -0.9960641394, -0.08786966659, -0.1770225824],
    [0.0, 0.0, 0.0, 1.0],
];

/// Velodyne-to-camera: the inverse of [`CAM_TO_VELO`], in `f64`.
pub fn extrinsics() -> Extrinsics {
    // CAM_TO_VELO is a rigid transform, so it is invertible; fall back to the analytic
    // inverse (R^T, -R^T t) should the LU ever report it singular.
    let inv = invert4(&CAM_TO_VELO).unwrap_or_else(|| {
        let m = &CAM_TO_VELO;
        let mut out = [[0.0; 4]; 4];
        for r in 0..3 {
            for c in 0..3 {
                out[r][c] = m[c][r];
            }
            out[r][3] = -(0..3).map(|k| m[k][r] * m[k][3]).sum::<f64>();
        }
        out[3][3] = 1.0;
        out
    });
    Extrinsics::F64(inv)
}

/// Builds an inference sample (projections at scales 1 and 2) from a KITTI-360 image, which
/// must be 1408x376.
pub fn build_sample(name: &str, image: RgbImage, image_path: &Path) -> Result<Sample> {
    image.check_size(image_path, SizeRule::Exact(IMG_W, IMG_H))?;
    let k = intrinsics();
    let e = extrinsics();
    let projections = [1usize, 2]
        .iter()
        .map(|&scale| ScaledProjection {
            scale,
            projection: vox2pix(&e, &k, &volume(scale), IMG_W, IMG_H),
        })
        .collect();
    Ok(Sample {
        name: name.to_string(),
        img_w: IMG_W,
        img_h: IMG_H,
        image: image.normalized(),
        projections,
        target_axes: [0, 1, 2],
        target: None,
        relations: None,
        frustums: None,
        intrinsics: k,
        extrinsics: e.matrix_f64(),
        flipped: false,
    })
}

/// The images of KITTI-360 sequences (e.g. `2013_05_28_drive_0009_sync`) under `root`.
#[derive(Debug, Clone)]
pub struct Kitti360Dataset {
    /// (sequence, frame id, image path), sorted.
    pub images: Vec<(String, String, PathBuf)>,
}

impl Kitti360Dataset {
    /// Lists `root/data_2d_raw/SEQ/image_00/data_rect/*.png`, keeping the first `max_scans`
    /// (all when `None`).
    pub fn open(root: &Path, sequences: &[&str], max_scans: Option<usize>) -> Result<Self> {
        let mut images = Vec::new();
        for &seq in sequences {
            let dir = root
                .join("data_2d_raw")
                .join(seq)
                .join("image_00")
                .join("data_rect");
            if !dir.is_dir() {
                return Err(DataError::format(&dir, "KITTI-360 image folder not found"));
            }
            for id in list_stems(&dir, "png")? {
                images.push((seq.to_string(), id.clone(), dir.join(format!("{id}.png"))));
            }
        }
        if let Some(n) = max_scans {
            images.truncate(n);
        }
        Ok(Kitti360Dataset { images })
    }

    /// Number of images.
    pub fn len(&self) -> usize {
        self.images.len()
    }

    /// True without images.
    pub fn is_empty(&self) -> bool {
        self.images.is_empty()
    }

    /// The inference sample of image `index`.
    pub fn sample(&self, index: usize) -> Result<Sample> {
        let (seq, id, path) = self.images.get(index).ok_or_else(|| {
            DataError::Invalid(format!(
                "image index {index} out of range ({} images)",
                self.images.len()
            ))
        })?;
        let image = RgbImage::open(path)?;
        build_sample(&format!("{seq}/{id}"), image, path)
    }
}
