//! Where a dataset's voxel grid sits: the scene frame of its output labels (for renderings and
//! point clouds), and samples for a custom camera with the scene volume placed in front of it.

use monoscene_data::camera::{invert4, vox2pix, Extrinsics, Intrinsics, VoxelVolume};
use monoscene_data::image::RgbImage;
use monoscene_data::sample::ScaledProjection;
use monoscene_data::{kitti, nyu, Sample};
use monoscene_model::Dataset;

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
            Dataset::Kitti => kitti::VOXEL_SIZE,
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
        Dataset::Kitti => [
            [0.0, 0.0, 1.0, 0.0],
            [-1.0, 0.0, 0.0, 0.0],
            [0.0, -1.0, 0.0, 0.0],
            [0.0, 0.0, 0.0, 1.0],
        ],
    }
}

/// The dataset's scene volume placed in front of a camera with camera-to-scene `pose`: NYUv2's
/// 4.8 x 4.8 x 2.88 m room centred on the optical axis from 0.3 m ahead, its floor 1.4 m below
/// the camera; SemanticKITTI's 51.2 x 51.2 x 6.4 m volume as in the dataset (x ahead, y
/// centred, 2 m below the sensor).
pub fn volume_in_front(dataset: Dataset, pose: &[[f64; 4]; 4]) -> VoxelVolume {
    let at = |p: [f64; 3]| -> [f64; 3] {
        let mut o = [0.0; 3];
        for (r, v) in o.iter_mut().enumerate() {
            *v = pose[r][0] * p[0] + pose[r][1] * p[1] + pose[r][2] * p[2] + pose[r][3];
        }
        o
    };
    let c = at([0.0; 3]);
    match dataset {
        Dataset::Nyu => VoxelVolume {
            origin: [c[0] - nyu::SCENE_SIZE[0] / 2.0, c[1] + 0.3, c[2] - 1.4],
            voxel_size: nyu::VOXEL_SIZE,
            scene_size: nyu::SCENE_SIZE,
        },
        Dataset::Kitti => VoxelVolume {
            origin: [
                c[0] + kitti::VOX_ORIGIN[0],
                c[1] + kitti::VOX_ORIGIN[1],
                c[2] + kitti::VOX_ORIGIN[2],
            ],
            voxel_size: kitti::VOXEL_SIZE,
            scene_size: kitti::SCENE_SIZE,
        },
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
        Dataset::Kitti => &[1, 2],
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
        Dataset::Kitti => [0, 1, 2],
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
        },
        volume,
    ))
}
