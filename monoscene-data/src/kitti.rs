//! SemanticKITTI in its release layout: `dataset/sequences/NN/{calib.txt, image_2/*.png,
//! voxels/*.label|.invalid|.bin|.occluded}`.

use crate::cache;
use crate::camera::{vox2pix, Extrinsics, Intrinsics, VoxelVolume};
use crate::error::{read_bounded, DataError, Result};
use crate::grid::Grid;
use crate::image::{ColorJitter, RgbImage, SizeRule};
use crate::labels::{
    downsample_labels, kitti_remap_lut, unpackbits, KITTI_LEARNING_MAP_INV, UNKNOWN,
};
use crate::rng::Rng;
use crate::sample::{Sample, ScaledProjection};
use crate::supervision::{local_frustums, RelationMatrix};
use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// Width of the image crop the network sees.
pub const IMG_W: usize = 1220;
/// Height of the image crop.
pub const IMG_H: usize = 370;
/// Voxel edge of the full-resolution grid, metres.
pub const VOXEL_SIZE: f64 = 0.2;
/// Scene extent (x forward, y left, z up), metres.
pub const SCENE_SIZE: [f64; 3] = [51.2, 51.2, 6.4];
/// Lidar-frame coordinates of the grid's minimum corner.
pub const VOX_ORIGIN: [f64; 3] = [0.0, -25.6, -2.0];
/// Full-resolution grid shape.
pub const DIMS: [usize; 3] = [256, 256, 32];
/// Number of classes.
pub const N_CLASSES: usize = 20;
/// Voxels in a full-resolution grid.
pub const N_VOXELS: usize = DIMS[0] * DIMS[1] * DIMS[2];

/// Official sequences of the training split.
pub const TRAIN_SEQUENCES: [&str; 10] =
    ["00", "01", "02", "03", "04", "05", "06", "07", "09", "10"];
/// Official sequence of the validation split.
pub const VAL_SEQUENCES: [&str; 1] = ["08"];
/// Official sequences of the test split (no labels released: inference only).
pub const TEST_SEQUENCES: [&str; 11] = [
    "11", "12", "13", "14", "15", "16", "17", "18", "19", "20", "21",
];

/// The sequences of an official split: `"train"`, `"val"` or `"test"`.
pub fn split_sequences(split: &str) -> Result<&'static [&'static str]> {
    match split {
        "train" => Ok(&TRAIN_SEQUENCES),
        "val" => Ok(&VAL_SEQUENCES),
        "test" => Ok(&TEST_SEQUENCES),
        other => Err(DataError::Invalid(format!(
            "unknown SemanticKITTI split {other:?} (train, val or test)"
        ))),
    }
}

/// The full-resolution volume, or a coarser one (`scale` 2 for the FLoSP projection).
pub fn volume(scale: usize) -> VoxelVolume {
    VoxelVolume {
        origin: VOX_ORIGIN,
        voxel_size: VOXEL_SIZE * scale as f64,
        scene_size: SCENE_SIZE,
    }
}

/// The calibration of a sequence: the left colour camera's projection `P2` and the
/// lidar-to-camera transform `Tr`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct KittiCalib {
    /// 3x4 projection matrix of camera 2.
    pub p2: [[f64; 4]; 3],
    /// 4x4 lidar (velodyne) to camera-0 transform.
    pub tr: [[f64; 4]; 4],
}

/// A 3x4 matrix, by rows.
type Rows3x4 = [[f64; 4]; 3];

impl KittiCalib {
    /// Reads a `calib.txt`.
    pub fn read(path: &Path) -> Result<Self> {
        // A calib.txt is five lines of twelve numbers.
        let bytes = read_bounded(path, 1 << 16)?;
        Self::parse(&bytes, path)
    }

    /// The `P2` or `Tr` entry on the calibration line `line` (number `lineno`), `None` for an
    /// empty line or another key.
    fn entry(line: &str, lineno: usize, path: &Path) -> Result<Option<(&'static str, Rows3x4)>> {
        if line.trim().is_empty() {
            return Ok(None);
        }
        let (key, values) = line.split_once(':').ok_or_else(|| {
            DataError::format(
                path,
                format!(
                    "line {lineno}: expected `KEY: values`, got {:?}",
                    line.chars().take(60).collect::<String>()
                ),
            )
        })?;
        let key = match key.trim() {
            "P2" => "P2",
            "Tr" => "Tr",
            _ => return Ok(None),
        };
        let nums: Vec<f64> = values
            .split_whitespace()
            .map(|v| {
                v.parse::<f64>().map_err(|_| {
                    DataError::format(
                        path,
                        format!(
                            "line {lineno} ({key}): {:?} is not a number",
                            v.chars().take(40).collect::<String>()
                        ),
                    )
                })
            })
            .collect::<Result<_>>()?;
        if nums.len() != 12 {
            return Err(DataError::format(
                path,
                format!(
                    "line {lineno} ({key}): expected 12 numbers (a 3x4 matrix), got {}",
                    nums.len()
                ),
            ));
        }
        // The projection runs in f32: a value finite only in f64 is not finite.
        if nums.iter().any(|v| !(*v as f32).is_finite()) {
            return Err(DataError::format(
                path,
                format!("line {lineno} ({key}): a value is not finite in single precision"),
            ));
        }
        let mut m = [[0f64; 4]; 3];
        for (i, v) in nums.iter().enumerate() {
            m[i / 4][i % 4] = *v;
        }
        Ok(Some((key, m)))
    }

    /// Parses the text of a `calib.txt` (`KEY: v1 v2 ...` lines, as the reference reads them up
    /// to the first empty line; after it, only an entry missing before); `P2` and `Tr` (12
    /// numbers each) are required.
    pub fn parse(bytes: &[u8], path: &Path) -> Result<Self> {
        let text = std::str::from_utf8(bytes)
            .map_err(|_| DataError::format(path, "calibration file is not UTF-8 text"))?;
        let mut p2 = None;
        let mut tr = None;
        // The reference stops at the first empty line. What follows one is read only for an
        // entry it lacks, and what is not an entry there is passed over: the file reads as the
        // reference reads it wherever the reference reads it.
        let mut past_empty = false;
        // The first line passed over there: its error, should an entry then be missing.
        let mut passed = None;
        for (lineno, raw) in text.split_inclusive('\n').enumerate() {
            if raw == "\n" || raw == "\r\n" {
                past_empty = true;
                continue;
            }
            let line = raw.trim_end_matches(['\n', '\r']);
            let found = match Self::entry(line, lineno + 1, path) {
                Ok(found) => found,
                Err(e) if past_empty => {
                    passed.get_or_insert(e);
                    continue;
                }
                Err(e) => return Err(e),
            };
            let Some((key, m)) = found else { continue };
            let slot = if key == "P2" { &mut p2 } else { &mut tr };
            if slot.is_some() {
                if past_empty {
                    continue;
                }
                return Err(DataError::format(
                    path,
                    format!("line {}: a second {key} entry", lineno + 1),
                ));
            }
            *slot = Some(m);
        }
        if let (true, Some(e)) = (p2.is_none() || tr.is_none(), passed) {
            return Err(e);
        }
        let p2 = p2.ok_or_else(|| {
            DataError::format(
                path,
                "no P2 entry (projection matrix of the left colour camera)",
            )
        })?;
        let tr3 =
            tr.ok_or_else(|| DataError::format(path, "no Tr entry (lidar-to-camera transform)"))?;
        let mut tr = [[0f64; 4]; 4];
        tr[..3].copy_from_slice(&tr3);
        tr[3] = [0.0, 0.0, 0.0, 1.0];
        let (fx, fy) = (p2[0][0], p2[1][1]);
        if fx <= 0.0 || fy <= 0.0 || p2[2][2] == 0.0 {
            return Err(DataError::format(
                path,
                format!(
                    "P2 is not a camera projection: fx {fx} and fy {fy} must be positive and \
                     its third row must end in a non-zero scale"
                ),
            ));
        }
        let max = crate::camera::MAX_INTRINSIC;
        if let Some(big) = p2.iter().flatten().find(|v| v.abs() > max) {
            return Err(DataError::format(
                path,
                format!("P2 holds {big}, beyond any camera's ({max:e} at most)"),
            ));
        }
        if let Some(big) = tr
            .iter()
            .flatten()
            .find(|v| v.abs() > crate::camera::MAX_TRANSLATION)
        {
            return Err(DataError::format(
                path,
                format!("Tr holds {big}, beyond any rigid transform's"),
            ));
        }
        if let Some(why) = crate::camera::rigid_pose_error(&tr) {
            return Err(DataError::format(
                path,
                format!("Tr is not a rigid transform: {why}"),
            ));
        }
        Ok(KittiCalib { p2, tr })
    }

    /// Intrinsics: the 3x3 part of `P2` (the reference ignores P2's last column).
    pub fn intrinsics(&self) -> Intrinsics {
        Intrinsics::from_matrix(&self.cam_k())
    }

    /// The 3x3 part of `P2`.
    pub fn cam_k(&self) -> [[f64; 3]; 3] {
        let p = &self.p2;
        [
            [p[0][0], p[0][1], p[0][2]],
            [p[1][0], p[1][1], p[1][2]],
            [p[2][0], p[2][1], p[2][2]],
        ]
    }

    /// Extrinsics: `Tr` (lidar -> camera), in `f64`.
    pub fn extrinsics(&self) -> Extrinsics {
        Extrinsics::F64(self.tr)
    }

    /// The frames of this sequence as SemanticKITTI's samples see them.
    pub fn spec(&self) -> FrameSpec {
        FrameSpec {
            intrinsics: self.intrinsics(),
            extrinsics: self.extrinsics(),
            img_w: IMG_W,
            img_h: IMG_H,
            n_classes: N_CLASSES,
        }
    }
}

/// What a sample of a frame in the SemanticKITTI voxel format depends on besides its image and
/// labels: the camera, the top-left image crop the network sees, and the class count of the
/// frustum supervision. SemanticKITTI's comes from a sequence's `calib.txt`
/// ([`KittiCalib::spec`]), KITTI-360's is fixed ([`crate::kitti360::spec`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FrameSpec {
    /// The camera's intrinsics.
    pub intrinsics: Intrinsics,
    /// Lidar -> camera.
    pub extrinsics: Extrinsics,
    /// Width of the crop.
    pub img_w: usize,
    /// Height of the crop.
    pub img_h: usize,
    /// Classes of the labels (empty included).
    pub n_classes: usize,
}

/// Reads a voxel `.label` file: one little-endian `u16` raw SemanticKITTI id per voxel of the
/// 256x256x32 grid.
pub fn read_label(path: &Path) -> Result<Vec<u16>> {
    let bytes = read_bounded(path, N_VOXELS as u64 * 2)?;
    if bytes.len() != N_VOXELS * 2 {
        return Err(DataError::format(
            path,
            format!(
                "a voxel .label file holds {} bytes ({} u16 labels of the 256x256x32 grid), \
                 this one {}",
                N_VOXELS * 2,
                N_VOXELS,
                bytes.len()
            ),
        ));
    }
    Ok(bytes
        .chunks_exact(2)
        .map(|c| u16::from_le_bytes([c[0], c[1]]))
        .collect())
}

/// A prediction as the benchmark's voxel `.label` file: each class of `classes` (one per voxel
/// of the 256x256x32 grid, in the grid's order, as [`read_label`] reads them) mapped back to
/// its raw SemanticKITTI id ([`KITTI_LEARNING_MAP_INV`]), one little-endian `u16` per voxel.
pub fn encode_label(classes: &[u8]) -> Result<Vec<u8>> {
    if classes.len() != N_VOXELS {
        return Err(DataError::Invalid(format!(
            "a voxel .label holds the {N_VOXELS} voxels of the 256x256x32 grid, not {}",
            classes.len()
        )));
    }
    let mut out = Vec::with_capacity(2 * N_VOXELS);
    for &c in classes {
        let raw = KITTI_LEARNING_MAP_INV.get(c as usize).ok_or_else(|| {
            DataError::Invalid(format!(
                "class {c} is not one of SemanticKITTI's {}",
                KITTI_LEARNING_MAP_INV.len()
            ))
        })?;
        out.extend_from_slice(&raw.to_le_bytes());
    }
    Ok(out)
}

/// The frames of a sequence folder (`.../sequences/NN`) that the completion benchmark scores,
/// sorted: those with an input voxel grid (`voxels/FRAME.bin`, every fifth frame in the
/// official data), or, in a folder without voxels, every fifth image of `image_2/`.
pub fn scored_frames(sequence: &Path) -> Result<Vec<String>> {
    let voxels = list_stems(&sequence.join("voxels"), "bin")?;
    if !voxels.is_empty() {
        return Ok(voxels);
    }
    let images = list_stems(&sequence.join("image_2"), "png")?;
    if images.is_empty() {
        return Err(DataError::Invalid(format!(
            "{}: no voxels/*.bin and no image_2/*.png: not a SemanticKITTI sequence",
            sequence.display()
        )));
    }
    Ok(images
        .into_iter()
        .filter(|id| id.parse::<u64>().is_ok_and(|n| n % 5 == 0))
        .collect())
}

/// Reads a bit-packed voxel mask (`.invalid`, `.occluded`, `.bin` occupancy): one bit per
/// voxel, most significant bit first.
pub fn read_bits(path: &Path) -> Result<Vec<bool>> {
    let bytes = read_bounded(path, N_VOXELS as u64 / 8)?;
    if bytes.len() != N_VOXELS / 8 {
        return Err(DataError::format(
            path,
            format!(
                "a bit-packed voxel mask holds {} bytes (one bit per voxel of the 256x256x32 \
                 grid), this one {}",
                N_VOXELS / 8,
                bytes.len()
            ),
        ));
    }
    Ok(unpackbits(&bytes))
}

/// The 1:1 completion labels of a frame: raw ids through the completion remap table
/// ([`kitti_remap_lut`]), then invalid voxels set to 255 (the reference's preprocessing).
/// `label_path` names the `.label` file in errors.
pub fn remap_labels(raw: &[u16], invalid: &[bool], label_path: &Path) -> Result<Grid<u8>> {
    remap_labels_with(&kitti_remap_lut(), raw, invalid, label_path)
}

/// [`remap_labels`] through the remap table `lut` of a dataset's learning map
/// ([`crate::labels::remap_lut`]).
pub fn remap_labels_with(
    lut: &[u8],
    raw: &[u16],
    invalid: &[bool],
    label_path: &Path,
) -> Result<Grid<u8>> {
    if raw.len() != N_VOXELS || invalid.len() != N_VOXELS {
        return Err(DataError::Invalid(format!(
            "SemanticKITTI grids need {N_VOXELS} voxels, got {} labels and {} invalid flags",
            raw.len(),
            invalid.len()
        )));
    }
    let mut out = Vec::with_capacity(N_VOXELS);
    for (i, (&r, &inv)) in raw.iter().zip(invalid).enumerate() {
        let class = *lut.get(r as usize).ok_or_else(|| {
            DataError::format(
                label_path,
                format!(
                    "raw label id {r} at voxel {i} is beyond the dataset's label ids (0..{})",
                    lut.len()
                ),
            )
        })?;
        out.push(if inv { UNKNOWN } else { class });
    }
    Grid::from_vec(DIMS, out)
}

/// The labels of one frame at 1:1 (256x256x32) and 1:8 (32x32x4).
#[derive(Debug, Clone, PartialEq)]
pub struct KittiTargets {
    /// Full-resolution labels (the network's output resolution).
    pub target_1_1: Grid<u8>,
    /// 1:8 labels (the CRP relation supervision).
    pub target_1_8: Grid<u8>,
}

impl KittiTargets {
    /// Reads `voxels/FRAME.label` and `voxels/FRAME.invalid` and derives both resolutions.
    pub fn read(label_path: &Path, invalid_path: &Path) -> Result<Self> {
        let raw = read_label(label_path)?;
        let invalid = read_bits(invalid_path)?;
        let target_1_1 = remap_labels(&raw, &invalid, label_path)?;
        Ok(Self::from_1_1(target_1_1))
    }

    /// Derives the 1:8 labels from the 1:1 labels.
    pub fn from_1_1(target_1_1: Grid<u8>) -> Self {
        let target_1_8 = downsample_labels(&target_1_1, 8);
        KittiTargets {
            target_1_1,
            target_1_8,
        }
    }
}

/// Options of a SemanticKITTI sample (the reference's dataset arguments).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct KittiOptions {
    /// The FLoSP projection scale (2 in the reference); the output scale is 1.
    pub project_scale: usize,
    /// Local frustums per image side (8 in the reference's training).
    pub frustum_size: usize,
    /// CRP relations (the reference uses 4 for SemanticKITTI).
    pub n_relations: usize,
    /// Probability of a horizontal flip.
    pub fliplr: f64,
    /// Colour jitter.
    pub color_jitter: Option<ColorJitter>,
}

impl KittiOptions {
    /// Evaluation: no augmentation.
    pub fn eval() -> Self {
        KittiOptions {
            project_scale: 2,
            frustum_size: 8,
            n_relations: 4,
            fliplr: 0.0,
            color_jitter: None,
        }
    }

    /// Training as the reference: flip with probability 0.5, colour jitter (0.4, 0.4, 0.4).
    pub fn train() -> Self {
        KittiOptions {
            fliplr: 0.5,
            color_jitter: Some(ColorJitter::REFERENCE),
            ..Self::eval()
        }
    }
}

/// Builds a sample as the reference's `KittiDataset.__getitem__` (and the KITTI-360 port's):
/// projections at scale 1 and `project_scale`, and, with targets, relation matrices from the
/// 1:8 labels and local frustums of the 1:1 labels. `image` is the uncropped camera image.
pub fn build_sample(
    name: &str,
    spec: &FrameSpec,
    targets: Option<&KittiTargets>,
    image: RgbImage,
    image_path: &Path,
    options: &KittiOptions,
    rng: &mut Rng,
) -> Result<Sample> {
    let (w, h) = (spec.img_w, spec.img_h);
    image.check_size(image_path, SizeRule::AtLeast(w, h))?;
    if options.project_scale == 0 {
        return Err(DataError::Invalid(
            "project scale must be at least 1".into(),
        ));
    }
    let k = spec.intrinsics;
    let e = spec.extrinsics;
    let mut scales = vec![1usize];
    if options.project_scale != 1 {
        scales.push(options.project_scale);
    }
    let mut projections: Vec<ScaledProjection> = scales
        .iter()
        .map(|&scale| ScaledProjection {
            scale,
            projection: vox2pix(&e, &k, &volume(scale), w, h),
        })
        .collect();
    let (target, relations, frustums) = match targets {
        Some(t) => {
            let relations = RelationMatrix::compute(&t.target_1_8, options.n_relations)?;
            let frustums = local_frustums(
                &projections[0].projection,
                &t.target_1_1,
                [0, 1, 2],
                spec.n_classes,
                options.frustum_size,
            )?;
            (Some(t.target_1_1.clone()), Some(relations), Some(frustums))
        }
        None => (None, None, None),
    };
    let mut image = image;
    if let Some(j) = options.color_jitter {
        j.apply(&mut image, rng);
    }
    let mut image = image.crop(w, h)?;
    let flipped = options.fliplr > 0.0 && rng.chance(options.fliplr);
    if flipped {
        image.flip_horizontal();
        for p in &mut projections {
            p.projection.flip_horizontal();
        }
    }
    Ok(Sample {
        name: name.to_string(),
        img_w: image.width,
        img_h: image.height,
        image: image.normalized(),
        projections,
        target_axes: [0, 1, 2],
        target,
        relations,
        frustums,
        intrinsics: k,
        extrinsics: e.matrix_f64(),
        flipped,
        draw_key: None,
    })
}

/// One frame of a sequence on disk (SemanticKITTI or KITTI-360).
#[derive(Debug, Clone, PartialEq)]
pub struct KittiFrame {
    /// Sequence, e.g. `"08"`.
    pub sequence: String,
    /// Frame id, e.g. `"000000"`.
    pub frame_id: String,
    /// `image_2/FRAME.png` (KITTI-360: `image_00/data_rect/FRAME.png`).
    pub image: PathBuf,
    /// `voxels/FRAME.label`, when the sequence has labels.
    pub label: Option<PathBuf>,
    /// `voxels/FRAME.invalid`, when the sequence has labels.
    pub invalid: Option<PathBuf>,
}

/// A SemanticKITTI split on disk (`ROOT/dataset/sequences/NN/...`).
#[derive(Debug, Clone)]
pub struct KittiDataset {
    /// Frames, sorted by sequence and frame id.
    pub frames: Vec<KittiFrame>,
    /// Calibration per sequence, in the order of `frames`' sequences.
    pub calibs: Vec<(String, KittiCalib)>,
    /// Folder of cached targets, if any.
    pub cache_dir: Option<PathBuf>,
    /// Sample options.
    pub options: KittiOptions,
}

impl KittiDataset {
    /// Lists the frames of `sequences` under `root` (the folder holding `dataset/`). Frames are
    /// the voxel `.bin` files of a sequence, as the reference lists them; a sequence without
    /// voxels (the test split) lists its images for inference.
    pub fn open(root: &Path, sequences: &[&str], options: KittiOptions) -> Result<Self> {
        let mut frames = Vec::new();
        let mut calibs = Vec::new();
        for &seq in sequences {
            let dir = root.join("dataset").join("sequences").join(seq);
            let calib = KittiCalib::read(&dir.join("calib.txt"))?;
            calibs.push((seq.to_string(), calib));
            let voxels = dir.join("voxels");
            let mut ids = list_stems(&voxels, "bin")?;
            let labelled = !ids.is_empty();
            if !labelled {
                ids = list_stems(&dir.join("image_2"), "png")?;
            }
            for id in ids {
                frames.push(KittiFrame {
                    sequence: seq.to_string(),
                    image: dir.join("image_2").join(format!("{id}.png")),
                    label: labelled.then(|| voxels.join(format!("{id}.label"))),
                    invalid: labelled.then(|| voxels.join(format!("{id}.invalid"))),
                    frame_id: id,
                });
            }
        }
        Ok(KittiDataset {
            frames,
            calibs,
            cache_dir: None,
            options,
        })
    }

    /// An official split (`"train"`, `"val"`, `"test"`).
    pub fn open_split(root: &Path, split: &str, options: KittiOptions) -> Result<Self> {
        Self::open(root, split_sequences(split)?, options)
    }

    /// Uses `dir` as the preprocess cache.
    pub fn with_cache(mut self, dir: &Path) -> Self {
        self.cache_dir = Some(dir.to_path_buf());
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

    fn frame(&self, index: usize) -> Result<&KittiFrame> {
        frame_at(&self.frames, index)
    }

    /// The calibration of a sequence.
    pub fn calib(&self, sequence: &str) -> Result<&KittiCalib> {
        self.calibs
            .iter()
            .find(|(s, _)| s == sequence)
            .map(|(_, c)| c)
            .ok_or_else(|| DataError::Invalid(format!("no calibration for sequence {sequence}")))
    }

    /// The targets of frame `index` (`None` for unlabelled frames), from the cache when
    /// configured.
    pub fn targets(&self, index: usize) -> Result<Option<KittiTargets>> {
        let f = self.frame(index)?;
        let (Some(label), Some(invalid)) = (&f.label, &f.invalid) else {
            return Ok(None);
        };
        match &self.cache_dir {
            Some(dir) => {
                KittiTargets::cached(dir, &f.sequence, &f.frame_id, label, invalid).map(Some)
            }
            None => KittiTargets::read(label, invalid).map(Some),
        }
    }

    /// The sample of frame `index`, augmented with `rng`.
    pub fn sample(&self, index: usize, rng: &mut Rng) -> Result<Sample> {
        let f = self.frame(index)?;
        let calib = self.calib(&f.sequence)?;
        let targets = self.targets(index)?;
        let image = RgbImage::open(&f.image)?;
        build_sample(
            &format!("{}/{}", f.sequence, f.frame_id),
            &calib.spec(),
            targets.as_ref(),
            image,
            &f.image,
            &self.options,
            rng,
        )
    }
}

/// Frame `index` of `frames`, or an error naming the count.
pub(crate) fn frame_at(frames: &[KittiFrame], index: usize) -> Result<&KittiFrame> {
    frames.get(index).ok_or_else(|| {
        DataError::Invalid(format!(
            "frame index {index} out of range ({} frames)",
            frames.len()
        ))
    })
}

/// File stems with extension `ext` in `dir`, sorted (empty when `dir` does not exist).
pub(crate) fn list_stems(dir: &Path, ext: &str) -> Result<Vec<String>> {
    let entries = match std::fs::read_dir(dir) {
        Ok(e) => e,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(e) => return Err(DataError::io(dir, e)),
    };
    let mut out = Vec::new();
    for entry in entries {
        let entry = entry.map_err(|e| DataError::io(dir, e))?;
        let p = entry.path();
        if p.extension().and_then(|e| e.to_str()) == Some(ext) {
            if let Some(s) = p.file_stem().and_then(|s| s.to_str()) {
                out.push(s.to_string());
            }
        }
    }
    out.sort();
    Ok(out)
}

/// The preprocess cache of SemanticKITTI targets (see [`crate::cache`]).
impl KittiTargets {
    /// Writes the targets to the cache file `path` (atomically).
    pub fn write_cache(&self, path: &Path) -> Result<()> {
        let mut m = HashMap::new();
        m.insert(
            "target_1_1".to_string(),
            cache::grid_tensor(&self.target_1_1)?,
        );
        m.insert(
            "target_1_8".to_string(),
            cache::grid_tensor(&self.target_1_8)?,
        );
        cache::save(path, m)
    }

    /// Reads targets written by [`KittiTargets::write_cache`], checking every label.
    pub fn read_cache(path: &Path) -> Result<Self> {
        let m = cache::load(path)?;
        Ok(KittiTargets {
            target_1_1: cache::grid_from(&m, "target_1_1", DIMS, N_CLASSES, path)?,
            target_1_8: cache::grid_from(&m, "target_1_8", [32, 32, 4], N_CLASSES, path)?,
        })
    }

    /// The targets of frame `sequence/frame_id` through the cache in `dir`: read when cached
    /// (and not older than its label files), else read from them and written.
    pub fn cached(
        dir: &Path,
        sequence: &str,
        frame_id: &str,
        label: &Path,
        invalid: &Path,
    ) -> Result<Self> {
        let path = cache::kitti_cache_path(dir, sequence, frame_id);
        if cache::fresh(&path, label) && cache::fresh(&path, invalid) {
            return Self::read_cache(&path);
        }
        let t = KittiTargets::read(label, invalid)?;
        t.write_cache(&path)?;
        Ok(t)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn encoded_predictions_read_back_as_their_raw_ids() {
        let classes: Vec<u8> = (0..N_VOXELS).map(|i| (i % 20) as u8).collect();
        let bytes = encode_label(&classes).unwrap();
        assert_eq!(bytes.len(), 2 * N_VOXELS);
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("000000.label");
        std::fs::write(&path, &bytes).unwrap();
        let raw = read_label(&path).unwrap();
        let lut = kitti_remap_lut();
        for (i, (&r, &c)) in raw.iter().zip(&classes).enumerate().take(40) {
            assert_eq!(r, KITTI_LEARNING_MAP_INV[c as usize], "voxel {i}");
            assert_eq!(lut[r as usize], c, "voxel {i}: learning_map of the raw id");
        }
        assert!(encode_label(&classes[1..]).is_err());
        let mut bad = classes.clone();
        bad[7] = 20;
        let e = encode_label(&bad).unwrap_err().to_string();
        assert!(e.contains("class 20"), "{e}");
    }

    #[test]
    fn the_scored_frames_are_those_with_voxels_else_every_fifth() {
        let dir = tempfile::tempdir().unwrap();
        let seq = dir.path().join("11");
        std::fs::create_dir_all(seq.join("image_2")).unwrap();
        for i in 0..12 {
            std::fs::write(seq.join(format!("image_2/{i:06}.png")), b"").unwrap();
        }
        assert_eq!(scored_frames(&seq).unwrap(), ["000000", "000005", "000010"]);
        std::fs::create_dir_all(seq.join("voxels")).unwrap();
        for i in [3, 8] {
            std::fs::write(seq.join(format!("voxels/{i:06}.bin")), b"").unwrap();
        }
        assert_eq!(scored_frames(&seq).unwrap(), ["000003", "000008"]);
        assert!(scored_frames(&dir.path().join("none")).is_err());
    }
}
