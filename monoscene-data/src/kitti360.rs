//! SSCBench-KITTI-360 (ai4ce/SSCBench) in its release layout, as the MonoScene port of that
//! repository (`method/MonoScene`) reads it: `data_2d_raw/SEQ/image_00/data_rect/FRAME.png`
//! (1408x376, the rectified perspective camera 00 with KITTI-360's fixed calibration),
//! `data_2d_raw/SEQ/voxels/FRAME.{bin,label,invalid}` (the SemanticKITTI voxel grid,
//! 256x256x32), and the preprocessed labels `preprocess/labels/SEQ/FRAME_1_1.npy` and
//! `FRAME_1_8.npy`. The network is SemanticKITTI's with 19 classes.

use crate::cache::{read_npy_labels, write_npy_labels, NpyLabelType};
use crate::camera::{invert4, Extrinsics, Intrinsics};
use crate::error::{read_bounded, DataError, Result};
use crate::grid::Grid;
use crate::image::RgbImage;
use crate::kitti::{
    build_sample as build_frame, frame_at, list_stems, read_label, remap_labels_with, FrameSpec,
    KittiFrame, KittiOptions, KittiTargets, DIMS, N_VOXELS,
};
use crate::labels::{remap_lut, KITTI360_LEARNING_MAP, UNKNOWN};
use crate::rng::Rng;
use crate::sample::Sample;
use std::path::{Path, PathBuf};

/// Image width of the rectified perspective camera.
pub const IMG_W: usize = 1408;
/// Image height.
pub const IMG_H: usize = 376;
/// Completion classes (empty included).
pub const N_CLASSES: usize = 19;

/// The sequence numbers of the training split (the port's; SSCBench: 00, 02-05, 07, 10).
pub const TRAIN_SEQUENCES: [u32; 7] = [0, 2, 3, 4, 5, 7, 10];
/// The validation split.
pub const VAL_SEQUENCES: [u32; 1] = [6];
/// The test split (labelled in SSCBench).
pub const TEST_SEQUENCES: [u32; 1] = [9];

/// The folder name of sequence `n`: `2013_05_28_drive_000N_sync`.
pub fn sequence_name(n: u32) -> String {
    format!("2013_05_28_drive_{n:04}_sync")
}

/// The sequence folders of a split: `"train"`, `"val"` or `"test"`.
pub fn split_sequences(split: &str) -> Result<Vec<String>> {
    let numbers: &[u32] = match split {
        "train" => &TRAIN_SEQUENCES,
        "val" => &VAL_SEQUENCES,
        "test" => &TEST_SEQUENCES,
        other => {
            return Err(DataError::Invalid(format!(
                "unknown SSCBench-KITTI-360 split {:?} (train, val or test)",
                other.chars().take(40).collect::<String>()
            )))
        }
    };
    Ok(numbers.iter().map(|&n| sequence_name(n)).collect())
}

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

/// Every frame's camera, crop (the port's `img[:376, :1408]`) and class count.
pub fn spec() -> FrameSpec {
    FrameSpec {
        intrinsics: intrinsics(),
        extrinsics: extrinsics(),
        img_w: IMG_W,
        img_h: IMG_H,
        n_classes: N_CLASSES,
    }
}

/// Builds an inference sample (projections at scales 1 and 2) from a KITTI-360 image of at
/// least 1408x376 (cropped to it).
pub fn build_sample(name: &str, image: RgbImage, image_path: &Path) -> Result<Sample> {
    let options = KittiOptions::eval();
    build_frame(
        name,
        &spec(),
        None,
        image,
        image_path,
        &options,
        &mut Rng::new(0),
    )
}

/// Reads a voxel `.invalid` mask. The port reads one byte per voxel (`np.fromfile(uint8)`,
/// invalid where it is 1); a bit-packed mask as SemanticKITTI's (one bit per voxel, most
/// significant first) is read as well: the file's size tells which.
pub fn read_invalid(path: &Path) -> Result<Vec<bool>> {
    let bytes = read_bounded(path, N_VOXELS as u64)?;
    if bytes.len() == N_VOXELS {
        Ok(bytes.iter().map(|&b| b == 1).collect())
    } else if bytes.len() == N_VOXELS / 8 {
        Ok(crate::labels::unpackbits(&bytes))
    } else {
        Err(DataError::format(
            path,
            format!(
                "a voxel .invalid mask holds {N_VOXELS} bytes (one per voxel of the 256x256x32 \
                 grid) or {} (one bit per voxel), this one {}",
                N_VOXELS / 8,
                bytes.len()
            ),
        ))
    }
}

/// The port's preprocessing of a frame: raw ids through the remap table of KITTI-360's
/// learning map, voxels with a non-zero raw id never invalid, the other invalid voxels 255;
/// the 1:8 labels by [`crate::labels::downsample_labels`].
pub fn read_targets(label_path: &Path, invalid_path: &Path) -> Result<KittiTargets> {
    let raw = read_label(label_path)?;
    let mut invalid = read_invalid(invalid_path)?;
    for (inv, &r) in invalid.iter_mut().zip(&raw) {
        *inv &= r == 0;
    }
    let lut = remap_lut(&KITTI360_LEARNING_MAP);
    let target_1_1 = remap_labels_with(&lut, &raw, &invalid, label_path)?;
    Ok(KittiTargets::from_1_1(target_1_1))
}

/// The preprocessed label files of a frame under `preprocess` (the folder holding `labels/`):
/// `labels/SEQ/FRAME_1_1.npy` and `labels/SEQ/FRAME_1_8.npy`.
pub fn preprocessed_paths(preprocess: &Path, sequence: &str, frame: &str) -> [PathBuf; 2] {
    let dir = preprocess.join("labels").join(sequence);
    [
        dir.join(format!("{frame}_1_1.npy")),
        dir.join(format!("{frame}_1_8.npy")),
    ]
}

/// Writes a frame's labels as the port's preprocessing does (1:1 as `float32`, 1:8 as
/// `uint8`).
pub fn write_preprocessed(
    preprocess: &Path,
    sequence: &str,
    frame: &str,
    t: &KittiTargets,
) -> Result<()> {
    let [p11, p18] = preprocessed_paths(preprocess, sequence, frame);
    write_npy_labels(&p11, &t.target_1_1, NpyLabelType::F32)?;
    write_npy_labels(&p18, &t.target_1_8, NpyLabelType::U8)
}

/// Reads a frame's preprocessed labels, checking their shapes and classes.
pub fn read_preprocessed(preprocess: &Path, sequence: &str, frame: &str) -> Result<KittiTargets> {
    let [p11, p18] = preprocessed_paths(preprocess, sequence, frame);
    let check = |path: &Path, dims: [usize; 3]| -> Result<Grid<u8>> {
        let g = read_npy_labels(path)?;
        if g.dims() != dims {
            return Err(DataError::format(
                path,
                format!("label grid of shape {:?}, expected {dims:?}", g.dims()),
            ));
        }
        if let Some((i, &v)) = g
            .as_slice()
            .iter()
            .enumerate()
            .find(|&(_, &v)| v as usize >= N_CLASSES && v != UNKNOWN)
        {
            return Err(DataError::format(
                path,
                format!("label {v} at voxel {i} is not one of the {N_CLASSES} classes or 255"),
            ));
        }
        Ok(g)
    };
    let d = DIMS;
    Ok(KittiTargets {
        target_1_1: check(&p11, d)?,
        target_1_8: check(&p18, [d[0] / 8, d[1] / 8, d[2] / 8])?,
    })
}

/// A split of SSCBench-KITTI-360 on disk: the labelled frames of its sequences.
#[derive(Debug, Clone)]
pub struct Kitti360Dataset {
    /// Frames, sorted by sequence and frame id (`label` and `invalid` always set).
    pub frames: Vec<KittiFrame>,
    /// The preprocess folder (holding `labels/`), when labels are read from (and written to)
    /// there.
    pub preprocess: Option<PathBuf>,
    /// Sample options.
    pub options: KittiOptions,
}

impl Kitti360Dataset {
    /// Lists the frames of `sequences` under `root` (the folder holding `data_2d_raw/`): the
    /// voxel grids `voxels/*.bin`, as the port lists them. A sequence folder that is missing or
    /// holds no voxel grid is an error, and so is a frame without its `.label` or `.invalid`.
    pub fn open(root: &Path, sequences: &[&str], options: KittiOptions) -> Result<Self> {
        let mut frames = Vec::new();
        for &seq in sequences {
            let dir = root.join("data_2d_raw").join(seq);
            if !dir.is_dir() {
                return Err(DataError::format(
                    &dir,
                    "KITTI-360 sequence folder not found",
                ));
            }
            let voxels = dir.join("voxels");
            let ids = list_stems(&voxels, "bin")?;
            if ids.is_empty() {
                return Err(DataError::format(
                    &voxels,
                    "no voxel grids (*.bin): not a labelled SSCBench-KITTI-360 sequence",
                ));
            }
            for id in ids {
                let label = voxels.join(format!("{id}.label"));
                let invalid = voxels.join(format!("{id}.invalid"));
                for p in [&label, &invalid] {
                    if !p.is_file() {
                        return Err(DataError::format(
                            p,
                            format!("missing: voxels/{id}.bin has no labels beside it"),
                        ));
                    }
                }
                frames.push(KittiFrame {
                    sequence: seq.to_string(),
                    image: dir.join("image_00/data_rect").join(format!("{id}.png")),
                    label: Some(label),
                    invalid: Some(invalid),
                    frame_id: id,
                });
            }
        }
        Ok(Kitti360Dataset {
            frames,
            preprocess: None,
            options,
        })
    }

    /// A split (`"train"`, `"val"`, `"test"`).
    pub fn open_split(root: &Path, split: &str, options: KittiOptions) -> Result<Self> {
        let seqs = split_sequences(split)?;
        let seqs: Vec<&str> = seqs.iter().map(String::as_str).collect();
        Self::open(root, &seqs, options)
    }

    /// Reads the labels from the preprocess folder `dir` (`dir/labels/SEQ/FRAME_1_*.npy`, as
    /// SSCBench ships them), writing those of a frame there on first use when absent.
    pub fn with_preprocess(mut self, dir: &Path) -> Self {
        self.preprocess = Some(dir.to_path_buf());
        self
    }

    /// Number of frames.
    pub fn len(&self) -> usize {
        self.frames.len()
    }

    /// True without frames.
    pub fn is_empty(&self) -> bool {
        self.frames.is_empty()
    }

    /// The labels of frame `index`: from the preprocess folder when configured and present,
    /// else from `.label` and `.invalid` (and then written to the preprocess folder).
    pub fn targets(&self, index: usize) -> Result<KittiTargets> {
        let f = frame_at(&self.frames, index)?;
        let (Some(label), Some(invalid)) = (&f.label, &f.invalid) else {
            return Err(DataError::Invalid(format!(
                "frame {} has no labels",
                f.frame_id
            )));
        };
        match &self.preprocess {
            Some(dir) => {
                let [p11, p18] = preprocessed_paths(dir, &f.sequence, &f.frame_id);
                if p11.is_file() && p18.is_file() {
                    return read_preprocessed(dir, &f.sequence, &f.frame_id);
                }
                let t = read_targets(label, invalid)?;
                write_preprocessed(dir, &f.sequence, &f.frame_id, &t)?;
                Ok(t)
            }
            None => read_targets(label, invalid),
        }
    }

    /// The sample of frame `index`, augmented with `rng`.
    pub fn sample(&self, index: usize, rng: &mut Rng) -> Result<Sample> {
        let f = frame_at(&self.frames, index)?;
        let targets = self.targets(index)?;
        let image = RgbImage::open(&f.image)?;
        build_frame(
            &format!("{}/{}", f.sequence, f.frame_id),
            &spec(),
            Some(&targets),
            image,
            &f.image,
            &self.options,
            rng,
        )
    }
}
