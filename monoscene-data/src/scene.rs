//! Where a dataset's voxel grid sits: the scene frame of its output labels (for renderings and
//! point clouds), and samples for a custom camera with the scene volume placed in front of it.

use crate::camera::{invert4, rigid_pose_error, vox2pix, Extrinsics, Intrinsics, VoxelVolume};
use crate::dataset::Dataset;
use crate::image::RgbImage;
use crate::sample::ScaledProjection;
use crate::{kitti, nyu, DataError, Sample};

/// The output grid of a sample in its scene frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct GridPlacement {
    /// Scene-frame corner of voxel (0, 0, 0).
    pub origin: [f64; 3],
    /// Voxel edge (metres).
    pub voxel_size: f64,
    /// Scene axis along which each label-grid axis runs.
    pub axes: [usize; 3],
    /// Up direction of the scene frame.
    pub up: [f64; 3],
    /// Camera-to-scene pose.
    pub cam_pose: [[f64; 4]; 4],
}

impl GridPlacement {
    /// The output grid of `sample` of `dataset` whose volume starts at `origin`.
    pub fn of(dataset: Dataset, sample: &Sample, origin: [f64; 3]) -> Option<Self> {
        let voxel_size = match dataset {
            Dataset::Nyu => nyu::VOXEL_SIZE,
            Dataset::Kitti | Dataset::Kitti360 => kitti::VOXEL_SIZE,
        };
        Some(Self {
            origin,
            voxel_size,
            axes: sample.target_axes,
            up: [0.0, 0.0, 1.0],
            cam_pose: invert4(&sample.extrinsics)?,
        })
    }
}

/// The default camera-to-scene pose of a custom camera: the camera at the scene origin,
/// looking along the scene's forward axis (NYUv2: +y, SemanticKITTI: +x) with z up.
pub fn default_pose(dataset: Dataset) -> [[f64; 4]; 4] {
    match dataset {
        // camera x -> scene x, camera y (down) -> -z, camera z (forward) -> +y
        Dataset::Nyu => [
            [1.0, 0.0, 0.0, 0.0],
            [0.0, 0.0, 1.0, 0.0],
            [0.0, -1.0, 0.0, 0.0],
            [0.0, 0.0, 0.0, 1.0],
        ],
        // camera x -> -y, camera y -> -z, camera z -> +x (the lidar frame)
        Dataset::Kitti | Dataset::Kitti360 => [
            [0.0, 0.0, 1.0, 0.0],
            [-1.0, 0.0, 0.0, 0.0],
            [0.0, -1.0, 0.0, 0.0],
            [0.0, 0.0, 0.0, 1.0],
        ],
    }
}

/// Why the camera-to-scene `pose` cannot place the volume, if it cannot: it must be a rigid
/// transform (an orthonormal rotation of determinant 1, last row `0 0 0 1`), and the camera
/// must not look (nearly) straight up or down, which leaves no horizontal direction to put the
/// gravity-aligned volume in.
pub fn check_pose(pose: &[[f64; 4]; 4]) -> Result<(), String> {
    if let Some(why) = rigid_pose_error(pose) {
        return Err(why);
    }
    if forward(pose).is_none() {
        return Err("the camera looks straight up or down (the scene's z is up)".into());
    }
    Ok(())
}

/// The horizontal unit direction (scene x, y) the camera of `pose` looks in: its optical axis
/// with the vertical part dropped; `None` when that is (nearly) vertical.
fn forward(pose: &[[f64; 4]; 4]) -> Option<[f64; 2]> {
    let (x, y) = (pose[0][2], pose[1][2]);
    let n = x.hypot(y);
    (n > 0.1).then(|| [x / n, y / n])
}

/// The dataset's scene volume placed in front of a camera with camera-to-scene `pose`, along
/// the camera's horizontal viewing direction (the volume stays aligned with the scene axes, z
/// up): NYUv2's 4.8 x 4.8 x 2.88 m room centred on that direction from 0.3 m ahead, its floor
/// 1.4 m below the camera; SemanticKITTI's 51.2 x 51.2 x 6.4 m volume as in the dataset (ahead,
/// centred on that direction, 2 m below the sensor). With the default poses the camera looks
/// along NYUv2's +y and SemanticKITTI's +x. A pose looking straight up or down (see
/// [`check_pose`]) is taken as looking along the default direction.
pub fn volume_in_front(dataset: Dataset, pose: &[[f64; 4]; 4]) -> VoxelVolume {
    let c = [pose[0][3], pose[1][3], pose[2][3]];
    let (size, voxel_size, ahead, below) = match dataset {
        Dataset::Nyu => (
            nyu::SCENE_SIZE,
            nyu::VOXEL_SIZE,
            0.3 + nyu::SCENE_SIZE[1] / 2.0,
            1.4,
        ),
        Dataset::Kitti | Dataset::Kitti360 => (
            kitti::SCENE_SIZE,
            kitti::VOXEL_SIZE,
            kitti::SCENE_SIZE[0] / 2.0,
            -kitti::VOX_ORIGIN[2],
        ),
    };
    let f = forward(pose).unwrap_or(match dataset {
        Dataset::Nyu => [0.0, 1.0],
        Dataset::Kitti | Dataset::Kitti360 => [1.0, 0.0],
    });
    VoxelVolume {
        origin: [
            c[0] + ahead * f[0] - size[0] / 2.0,
            c[1] + ahead * f[1] - size[1] / 2.0,
            c[2] - below,
        ],
        voxel_size,
        scene_size: size,
    }
}

/// An inference sample for any image and pinhole camera: the dataset's volume placed by
/// [`volume_in_front`], projected at the scales the network needs (1, and 2 for
/// SemanticKITTI's FLoSP).
pub fn custom_sample(
    dataset: Dataset,
    name: &str,
    image: &RgbImage,
    k: Intrinsics,
    pose: [[f64; 4]; 4],
) -> Option<(Sample, VoxelVolume)> {
    let volume = volume_in_front(dataset, &pose);
    let extrinsics = invert4(&pose)?;
    let e = Extrinsics::F64(extrinsics);
    let scales: &[usize] = match dataset {
        Dataset::Nyu => &[1],
        Dataset::Kitti | Dataset::Kitti360 => &[1, 2],
    };
    let projections = scales
        .iter()
        .map(|&s| ScaledProjection {
            scale: s,
            projection: vox2pix(&e, &k, &volume.scaled(s), image.width, image.height),
        })
        .collect();
    let target_axes = match dataset {
        Dataset::Nyu => nyu::TARGET_AXES,
        Dataset::Kitti | Dataset::Kitti360 => [0, 1, 2],
    };
    Some((
        Sample {
            name: name.to_string(),
            image: image.normalized(),
            img_w: image.width,
            img_h: image.height,
            projections,
            target_axes,
            target: None,
            relations: None,
            frustums: None,
            intrinsics: k,
            extrinsics,
            flipped: false,
            draw_key: None,
        },
        volume,
    ))
}

/// Fewest pixels per side of an image: the network's deepest features are 1:32.
pub const MIN_SIDE: usize = 32;

/// Most pixels of a custom camera's image: 4x the dataset's own image (the network's memory
/// grows with the image; larger ones are scaled down by [`fit_image`]).
pub fn max_pixels(dataset: Dataset) -> usize {
    let (w, h) = crate::dataset::image_size(dataset);
    4 * w * h
}

/// Checks a custom pinhole camera: finite, focal lengths of at least one pixel, no value
/// beyond [`MAX_INTRINSIC`](crate::camera::MAX_INTRINSIC) pixels.
pub fn check_intrinsics(k: &Intrinsics) -> Result<(), String> {
    let max = crate::camera::MAX_INTRINSIC;
    let v = [k.fx, k.fy, k.cx, k.cy];
    if v.iter().any(|x| !x.is_finite() || x.abs() > max) || k.fx < 1.0 || k.fy < 1.0 {
        return Err(format!(
            "fx, fy must be at least 1 pixel and all values finite and at most {max:e} pixels, \
             got {v:?}"
        ));
    }
    Ok(())
}

/// A custom camera's image and intrinsics, scaled down to [`max_pixels`] when larger (the
/// intrinsics with it: [`Intrinsics::scaled`]). Images with a side under [`MIN_SIDE`] are
/// refused.
pub fn fit_image(
    image: RgbImage,
    k: Intrinsics,
    dataset: Dataset,
) -> Result<(RgbImage, Intrinsics), DataError> {
    let (w, h) = (image.width, image.height);
    if w < MIN_SIDE || h < MIN_SIDE {
        return Err(DataError::Invalid(format!(
            "{w}x{h} is too small (at least {MIN_SIDE} pixels a side)"
        )));
    }
    let max = max_pixels(dataset);
    if w * h <= max {
        return Ok((image, k));
    }
    let f = (max as f64 / (w * h) as f64).sqrt();
    let (nw, nh) = (
        ((w as f64 * f).floor() as usize).max(MIN_SIDE),
        ((h as f64 * f).floor() as usize).max(MIN_SIDE),
    );
    let k = k.scaled(nw as f64 / w as f64, nh as f64 / h as f64);
    Ok((image.resized(nw, nh)?, k))
}
