//! NYUv2 in the format of the MonoScene release of SSCNet's data (`NYUtrain/`, `NYUtest/`):
//! `NAME.bin` scan files (voxel origin, camera pose, run-length encoded 240x144x240 labels in
//! 37 class ids) and `NAME_color.jpg` 640x480 images.

use crate::cache;
use crate::camera::{vox2pix, Extrinsics, Intrinsics, VoxelVolume};
use crate::error::{read_bounded, DataError, Result};
use crate::grid::Grid;
use crate::image::{ColorJitter, RgbImage, SizeRule};
use crate::labels::{downsample_labels, NYU_37_TO_12, UNKNOWN};
use crate::rng::Rng;
use crate::sample::{Sample, ScaledProjection};
use crate::supervision::{local_frustums, RelationMatrix};
use candle_core::{Device, Tensor};
use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// Image width.
pub const IMG_W: usize = 640;
/// Image height.
pub const IMG_H: usize = 480;
/// Focal length (both axes), pixels.
pub const FOCAL: f64 = 518.8579;
/// Principal point x.
pub const CX: f64 = 320.0;
/// Principal point y.
pub const CY: f64 = 240.0;
/// Voxel edge of the 1:4 output grid, metres.
pub const VOXEL_SIZE: f64 = 0.08;
/// Scene extent (x, y, z with z up), metres.
pub const SCENE_SIZE: [f64; 3] = [4.8, 4.8, 2.88];
/// Shape of the full-resolution label grid in the `.bin` files (x, height, depth).
pub const FULL_DIMS: [usize; 3] = [240, 144, 240];
/// Number of classes.
pub const N_CLASSES: usize = 12;
/// Label-grid axes in terms of the projected volume's axes: labels are stored
/// `(x, z, y)` of the scene frame (height second), the volume is `(x, y, z)`.
pub const TARGET_AXES: [usize; 3] = [0, 2, 1];
/// Size in bytes of the `.bin` header: 3 `f32` origin + 16 `f32` pose.
pub const HEADER_BYTES: usize = 76;

/// NYUv2's camera intrinsics (Kinect colour camera as used by SSCNet).
pub fn intrinsics() -> Intrinsics {
    Intrinsics {
        fx: FOCAL,
        fy: FOCAL,
        cx: CX,
        cy: CY,
    }
}

/// The 1:4 output volume of a scan with voxel origin `origin`.
pub fn volume(origin: [f32; 3]) -> VoxelVolume {
    VoxelVolume {
        origin: [origin[0] as f64, origin[1] as f64, origin[2] as f64],
        voxel_size: VOXEL_SIZE,
        scene_size: SCENE_SIZE,
    }
}

/// One decoded `.bin` scan.
#[derive(Debug, Clone, PartialEq)]
pub struct NyuScan {
    /// World coordinates of the corner of voxel (0, 0, 0).
    pub voxel_origin: [f32; 3],
    /// Camera-to-world pose, row-major.
    pub cam_pose: [[f32; 4]; 4],
    /// The 240x144x240 labels in the 12 MonoScene classes (255 unknown).
    pub labels: Grid<u8>,
}

impl NyuScan {
    /// Reads and decodes a `.bin` file.
    pub fn read(path: &Path) -> Result<Self> {
        // The longest encoding: the header and one (value, count) pair of u32 per voxel.
        let voxels = (FULL_DIMS[0] * FULL_DIMS[1] * FULL_DIMS[2]) as u64;
        let bytes = read_bounded(path, HEADER_BYTES as u64 + 8 * voxels)?;
        Self::parse(&bytes, path)
    }

    /// Decodes the bytes of a `.bin` file; `path` names the source in errors.
    pub fn parse(bytes: &[u8], path: &Path) -> Result<Self> {
        let (voxel_origin, cam_pose) = parse_header(bytes, path)?;
        let body = &bytes[HEADER_BYTES..];
        if !body.len().is_multiple_of(8) {
            return Err(DataError::format(
                path,
                format!(
                    "truncated: the {} bytes of run-length data after the header are not whole \
                     (value, count) pairs of u32",
                    body.len()
                ),
            ));
        }
        let total = FULL_DIMS[0] * FULL_DIMS[1] * FULL_DIMS[2];
        let mut labels = vec![0u8; total];
        let mut pos = 0usize;
        for (run, pair) in body.chunks_exact(8).enumerate() {
            let value = u32::from_le_bytes([pair[0], pair[1], pair[2], pair[3]]);
            let count = u32::from_le_bytes([pair[4], pair[5], pair[6], pair[7]]) as usize;
            let class = if value == 255 {
                UNKNOWN
            } else if (value as usize) < NYU_37_TO_12.len() {
                NYU_37_TO_12[value as usize]
            } else {
                return Err(DataError::format(
                    path,
                    format!("unknown class id {value} in run {run} (valid ids: 0..=36 and 255)"),
                ));
            };
            let end = pos
                .checked_add(count)
                .filter(|&e| e <= total)
                .ok_or_else(|| {
                    DataError::format(
                        path,
                        format!(
                            "run-length data overruns the 240x144x240 grid: run {run} of {count} \
                         voxels starts at voxel {pos} of {total}"
                        ),
                    )
                })?;
            labels[pos..end].fill(class);
            pos = end;
        }
        if pos != total {
            return Err(DataError::format(
                path,
                format!(
                    "run-length data underfills the 240x144x240 grid: it covers {pos} of \
                     {total} voxels"
                ),
            ));
        }
        Ok(NyuScan {
            voxel_origin,
            cam_pose,
            labels: Grid::from_vec(FULL_DIMS, labels)?,
        })
    }

    /// The preprocessed targets of this scan (1:4 and 1:16 labels).
    pub fn targets(&self) -> NyuTargets {
        NyuTargets {
            voxel_origin: self.voxel_origin,
            cam_pose: self.cam_pose,
            target_1_4: downsample_labels(&self.labels, 4),
            target_1_16: downsample_labels(&self.labels, 16),
        }
    }
}

fn parse_header(bytes: &[u8], path: &Path) -> Result<([f32; 3], [[f32; 4]; 4])> {
    if bytes.len() < HEADER_BYTES {
        return Err(DataError::format(
            path,
            format!(
                "truncated: {} bytes, but the header (voxel origin and camera pose) needs {}",
                bytes.len(),
                HEADER_BYTES
            ),
        ));
    }
    let f = |i: usize| {
        f32::from_le_bytes([
            bytes[4 * i],
            bytes[4 * i + 1],
            bytes[4 * i + 2],
            bytes[4 * i + 3],
        ])
    };
    let origin = [f(0), f(1), f(2)];
    let mut pose = [[0f32; 4]; 4];
    for (r, row) in pose.iter_mut().enumerate() {
        for (c, v) in row.iter_mut().enumerate() {
            *v = f(3 + r * 4 + c);
        }
    }
    check_placement(path, origin, &pose)?;
    Ok((origin, pose))
}

/// Refuses a scan's placement (read from `path`, a `.bin` or its cache) that places no scene:
/// an origin not finite or farther than any scene, a camera pose that is no rigid motion.
fn check_placement(path: &Path, origin: [f32; 3], pose: &[[f32; 4]; 4]) -> Result<()> {
    if origin.iter().any(|v| !v.is_finite()) {
        return Err(DataError::format(
            path,
            format!("voxel origin {origin:?} is not finite"),
        ));
    }
    let pose64 = pose.map(|row| row.map(f64::from));
    if let Some(why) = crate::camera::rigid_pose_error(&pose64) {
        return Err(DataError::format(path, format!("camera pose: {why}")));
    }
    if origin
        .iter()
        .any(|v| v.abs() as f64 > crate::camera::MAX_TRANSLATION)
    {
        return Err(DataError::format(
            path,
            format!(
                "voxel origin {origin:?} is beyond {} m",
                crate::camera::MAX_TRANSLATION
            ),
        ));
    }
    Ok(())
}

/// Encodes a `.bin` file: header, then (value, count) runs of `labels37` (37 class ids or
/// 255, in the 240x144x240 row-major order). The inverse of [`NyuScan::parse`] up to the
/// 37 -> 12 class map.
pub fn encode_bin(
    voxel_origin: [f32; 3],
    cam_pose: &[[f32; 4]; 4],
    labels37: &[u8],
) -> Result<Vec<u8>> {
    let total = FULL_DIMS[0] * FULL_DIMS[1] * FULL_DIMS[2];
    if labels37.len() != total {
        return Err(DataError::Invalid(format!(
            "NYU label grid needs {total} values, got {}",
            labels37.len()
        )));
    }
    if let Some(&bad) = labels37.iter().find(|&&v| v >= 37 && v != 255) {
        return Err(DataError::Invalid(format!(
            "class id {bad} is not a NYU 37-class id"
        )));
    }
    let mut out = Vec::with_capacity(HEADER_BYTES + (1 << 16));
    for v in voxel_origin {
        out.extend_from_slice(&v.to_le_bytes());
    }
    for v in cam_pose.iter().flatten() {
        out.extend_from_slice(&v.to_le_bytes());
    }
    let mut i = 0;
    while i < labels37.len() {
        let v = labels37[i];
        let mut j = i + 1;
        while j < labels37.len() && labels37[j] == v {
            j += 1;
        }
        out.extend_from_slice(&(v as u32).to_le_bytes());
        out.extend_from_slice(&((j - i) as u32).to_le_bytes());
        i = j;
    }
    Ok(out)
}

/// What the reference's preprocessing keeps of a scan (its `.pkl`): pose, origin and the
/// 1:4 / 1:16 labels.
#[derive(Debug, Clone, PartialEq)]
pub struct NyuTargets {
    /// World coordinates of the corner of voxel (0, 0, 0).
    pub voxel_origin: [f32; 3],
    /// Camera-to-world pose.
    pub cam_pose: [[f32; 4]; 4],
    /// 60x36x60 labels: the network's output resolution.
    pub target_1_4: Grid<u8>,
    /// 15x9x15 labels: the CRP relation supervision.
    pub target_1_16: Grid<u8>,
}

/// Options of a NYUv2 sample (the reference's dataset arguments).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NyuOptions {
    /// CRP relations: 4 or 2.
    pub n_relations: usize,
    /// Local frustums per image side (the reference trains with 8).
    pub frustum_size: usize,
    /// Probability of a horizontal flip (0.5 in training, 0 in evaluation).
    pub fliplr: f64,
    /// Colour jitter (training: [`ColorJitter::REFERENCE`]).
    pub color_jitter: Option<ColorJitter>,
}

impl NyuOptions {
    /// Evaluation: no augmentation, 4 relations, 8x8 frustums.
    pub fn eval() -> Self {
        NyuOptions {
            n_relations: 4,
            frustum_size: 8,
            fliplr: 0.0,
            color_jitter: None,
        }
    }

    /// Training as the reference: flip with probability 0.5 and colour jitter (0.4, 0.4, 0.4).
    pub fn train() -> Self {
        NyuOptions {
            fliplr: 0.5,
            color_jitter: Some(ColorJitter::REFERENCE),
            ..Self::eval()
        }
    }
}

/// Builds the training / evaluation sample of a scan from its targets and image, as the
/// reference's `NYUDataset.__getitem__`. `image_path` only names the image in errors.
pub fn build_sample(
    name: &str,
    targets: &NyuTargets,
    mut image: RgbImage,
    image_path: &Path,
    options: &NyuOptions,
    rng: &mut Rng,
) -> Result<Sample> {
    image.check_size(image_path, SizeRule::Exact(IMG_W, IMG_H))?;
    let extrinsics = Extrinsics::from_f32_pose(&targets.cam_pose)
        .map_err(|_| DataError::Invalid(format!("{name}: camera pose is singular")))?;
    let k = intrinsics();
    let mut projection = vox2pix(&extrinsics, &k, &volume(targets.voxel_origin), IMG_W, IMG_H);
    let relations = RelationMatrix::compute(&targets.target_1_16, options.n_relations)?;
    let frustums = local_frustums(
        &projection,
        &targets.target_1_4,
        TARGET_AXES,
        N_CLASSES,
        options.frustum_size,
    )?;
    if let Some(j) = options.color_jitter {
        j.apply(&mut image, rng);
    }
    let flipped = options.fliplr > 0.0 && rng.chance(options.fliplr);
    if flipped {
        image.flip_horizontal();
        projection.flip_horizontal();
    }
    Ok(Sample {
        name: name.to_string(),
        img_w: image.width,
        img_h: image.height,
        image: image.normalized(),
        projections: vec![ScaledProjection {
            scale: 1,
            projection,
        }],
        target_axes: TARGET_AXES,
        target: Some(targets.target_1_4.clone()),
        relations: Some(relations),
        frustums: Some(frustums),
        intrinsics: k,
        extrinsics: extrinsics.matrix_f64(),
        flipped,
        draw_key: None,
    })
}

/// An inference sample (no labels): a 640x480 image seen from `cam_pose` (camera-to-world)
/// with the output volume at `voxel_origin`, e.g. a NYUv2 test image without its `.bin`
/// labels or a custom image taken with a Kinect-like camera.
pub fn inference_sample(
    name: &str,
    image: RgbImage,
    image_path: &Path,
    cam_pose: &[[f32; 4]; 4],
    voxel_origin: [f32; 3],
) -> Result<Sample> {
    image.check_size(image_path, SizeRule::Exact(IMG_W, IMG_H))?;
    let extrinsics = Extrinsics::from_f32_pose(cam_pose)
        .map_err(|_| DataError::Invalid(format!("{name}: camera pose is singular")))?;
    let k = intrinsics();
    let projection = vox2pix(&extrinsics, &k, &volume(voxel_origin), IMG_W, IMG_H);
    Ok(Sample {
        name: name.to_string(),
        img_w: IMG_W,
        img_h: IMG_H,
        image: image.normalized(),
        projections: vec![ScaledProjection {
            scale: 1,
            projection,
        }],
        target_axes: TARGET_AXES,
        target: None,
        relations: None,
        frustums: None,
        intrinsics: k,
        extrinsics: extrinsics.matrix_f64(),
        flipped: false,
        draw_key: None,
    })
}

/// A NYUv2 split on disk: `ROOT/NYU{train,test}/*.bin` with their `_color.jpg`, optionally
/// with a preprocess cache folder (see [`crate::cache`]).
#[derive(Debug, Clone)]
pub struct NyuDataset {
    /// Scans, sorted by name: (name, `.bin` path, `_color.jpg` path).
    pub scans: Vec<(String, PathBuf, PathBuf)>,
    /// The split it was opened as (`""` for a folder of scans).
    pub split: String,
    /// Folder of cached targets (see [`crate::cache::nyu_cache_path`]), if any.
    pub cache_dir: Option<PathBuf>,
    /// Sample options.
    pub options: NyuOptions,
}

impl NyuDataset {
    /// Lists the scans of `split` (`"train"` or `"test"`) under `root` (the folder holding
    /// `NYUtrain/` and `NYUtest/`), or of `root` itself when it directly holds `.bin` files.
    pub fn open(root: &Path, split: &str, options: NyuOptions) -> Result<Self> {
        let dir = if split.is_empty() {
            root.to_path_buf()
        } else {
            root.join(format!("NYU{split}"))
        };
        let scans = list_scans(&dir)?;
        Ok(NyuDataset {
            scans,
            split: split.to_string(),
            cache_dir: None,
            options,
        })
    }

    /// Uses `dir` as the preprocess cache (created on demand).
    pub fn with_cache(mut self, dir: &Path) -> Self {
        self.cache_dir = Some(dir.to_path_buf());
        self
    }

    /// Number of scans.
    pub fn len(&self) -> usize {
        self.scans.len()
    }

    /// True when the split has no scans.
    pub fn is_empty(&self) -> bool {
        self.scans.is_empty()
    }

    /// The targets of scan `index`: from the cache when present, else decoded from the
    /// `.bin` (and written to the cache when one is configured).
    pub fn targets(&self, index: usize) -> Result<NyuTargets> {
        let (name, bin, _) = self.scan(index)?;
        match &self.cache_dir {
            Some(dir) => NyuTargets::cached(dir, &self.split, name, bin),
            None => Ok(NyuScan::read(bin)?.targets()),
        }
    }

    /// The sample of scan `index`, augmented with `rng`.
    pub fn sample(&self, index: usize, rng: &mut Rng) -> Result<Sample> {
        let (name, _, jpg) = self.scan(index)?;
        let targets = self.targets(index)?;
        let image = RgbImage::open_exact(jpg, IMG_W, IMG_H)?;
        build_sample(name, &targets, image, jpg, &self.options, rng)
    }

    fn scan(&self, index: usize) -> Result<(&String, &PathBuf, &PathBuf)> {
        self.scans
            .get(index)
            .map(|(n, b, j)| (n, b, j))
            .ok_or_else(|| {
                DataError::Invalid(format!(
                    "scan index {index} out of range ({} scans)",
                    self.scans.len()
                ))
            })
    }
}

/// The `.bin` scans of a folder, sorted, with their image paths.
pub fn list_scans(dir: &Path) -> Result<Vec<(String, PathBuf, PathBuf)>> {
    let entries = std::fs::read_dir(dir).map_err(|e| DataError::io(dir, e))?;
    let mut scans = Vec::new();
    for entry in entries {
        let entry = entry.map_err(|e| DataError::io(dir, e))?;
        let path = entry.path();
        if path.extension().and_then(|e| e.to_str()) == Some("bin") {
            if let Some(stem) = path.file_stem().and_then(|s| s.to_str()) {
                let jpg = dir.join(format!("{stem}_color.jpg"));
                scans.push((stem.to_string(), path.clone(), jpg));
            }
        }
    }
    scans.sort();
    Ok(scans)
}

/// The preprocess cache of NYUv2 targets (see [`crate::cache`]).
impl NyuTargets {
    /// Writes the targets to the cache file `path` (atomically).
    pub fn write_cache(&self, path: &Path) -> Result<()> {
        let mut m = HashMap::new();
        m.insert(
            "voxel_origin".to_string(),
            Tensor::from_vec(self.voxel_origin.to_vec(), 3, &Device::Cpu)?,
        );
        let pose: Vec<f32> = self.cam_pose.iter().flatten().copied().collect();
        m.insert(
            "cam_pose".to_string(),
            Tensor::from_vec(pose, (4, 4), &Device::Cpu)?,
        );
        m.insert(
            "target_1_4".to_string(),
            cache::grid_tensor(&self.target_1_4)?,
        );
        m.insert(
            "target_1_16".to_string(),
            cache::grid_tensor(&self.target_1_16)?,
        );
        cache::save(path, m)
    }

    /// Reads targets written by [`NyuTargets::write_cache`], checking every value.
    pub fn read_cache(path: &Path) -> Result<Self> {
        let m = cache::load(path)?;
        let o = cache::f32s(&m, "voxel_origin", 3, path)?;
        let p = cache::f32s(&m, "cam_pose", 16, path)?;
        let mut cam_pose = [[0f32; 4]; 4];
        for (i, v) in p.iter().enumerate() {
            cam_pose[i / 4][i % 4] = *v;
        }
        let voxel_origin = [o[0], o[1], o[2]];
        check_placement(path, voxel_origin, &cam_pose)?;
        Ok(NyuTargets {
            voxel_origin,
            cam_pose,
            target_1_4: cache::grid_from(&m, "target_1_4", [60, 36, 60], N_CLASSES, path)?,
            target_1_16: cache::grid_from(&m, "target_1_16", [15, 9, 15], N_CLASSES, path)?,
        })
    }

    /// The targets of scan `name` of `split` through the cache in `dir`: read when cached
    /// (and not older than `bin`), else decoded from `bin` and written.
    pub fn cached(dir: &Path, split: &str, name: &str, bin: &Path) -> Result<Self> {
        let path = cache::nyu_cache_path(dir, split, name);
        if cache::fresh(&path, bin) {
            return Self::read_cache(&path);
        }
        let t = NyuScan::read(bin)?.targets();
        t.write_cache(&path)?;
        Ok(t)
    }
}
