//! The datasets: which one a network is built for (it fixes the 3D UNet, the output grid and
//! the order in which FLoSP fills the projected voxels), and their splits on disk behind one
//! interface, so that training, evaluation and preprocessing do not care which one they read.

use crate::kitti::{KittiDataset, KittiOptions};
use crate::kitti360::Kitti360Dataset;
use crate::loader::SampleSource;
use crate::nyu::{NyuDataset, NyuOptions};
use crate::rng::Rng;
use crate::{DataError, Sample};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// The dataset a MonoScene network is built for (it picks the 3D UNet and the voxel layout).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum Dataset {
    /// NYUv2 (indoor, 60x36x60 output at 1:4).
    #[serde(rename = "NYU")]
    Nyu,
    /// SemanticKITTI (outdoor, 256x256x32 output at 1:1).
    #[serde(rename = "kitti")]
    Kitti,
    /// SSCBench-KITTI-360: SemanticKITTI's network and grid with 19 classes, its own camera,
    /// layout and splits (the reference's port in SSCBench, `method/MonoScene`).
    #[serde(rename = "kitti_360")]
    Kitti360,
}

impl Dataset {
    /// The reference's name (`"NYU"`, `"kitti"`, the port's `"kitti_360"`).
    pub fn name(self) -> &'static str {
        match self {
            Dataset::Nyu => "NYU",
            Dataset::Kitti => "kitti",
            Dataset::Kitti360 => "kitti_360",
        }
    }

    /// The dataset's name in messages: `NYUv2`, `SemanticKITTI`, `SSCBench-KITTI-360`.
    pub fn title(self) -> &'static str {
        match self {
            Dataset::Nyu => "NYUv2",
            Dataset::Kitti => "SemanticKITTI",
            Dataset::Kitti360 => "SSCBench-KITTI-360",
        }
    }

    /// Whether the network is SemanticKITTI's (its 3D UNet, FLoSP at 1:2, the x-y-z voxel
    /// order): SemanticKITTI and KITTI-360.
    pub fn outdoor(self) -> bool {
        !matches!(self, Dataset::Nyu)
    }
}

impl std::str::FromStr for Dataset {
    type Err = DataError;
    fn from_str(s: &str) -> Result<Self, DataError> {
        match s.to_ascii_lowercase().as_str() {
            "nyu" | "nyuv2" => Ok(Dataset::Nyu),
            "kitti" | "semantic_kitti" | "semantickitti" => Ok(Dataset::Kitti),
            "kitti360" | "kitti-360" | "kitti_360" | "sscbench-kitti360" => Ok(Dataset::Kitti360),
            _ => Err(DataError::UnknownDataset(
                s.chars().take(40).collect::<String>(),
            )),
        }
    }
}

/// A split of NYUv2, SemanticKITTI or SSCBench-KITTI-360 on disk.
#[derive(Debug, Clone)]
pub struct SceneDataset {
    inner: Inner,
    downscale: usize,
}

#[derive(Debug, Clone)]
enum Inner {
    Nyu(NyuDataset),
    Kitti(KittiDataset),
    Kitti360(Kitti360Dataset),
}

/// How samples are made.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SampleOptions {
    /// Augment (flip, colour jitter) as the reference's training set does.
    pub train: bool,
    /// Local frustums per image side.
    pub frustum_size: usize,
    /// CRP relations (2 or 4).
    pub n_relations: usize,
    /// Image downscaling factor (1 = the dataset's resolution); see [`downscale`].
    pub downscale: usize,
}

pub use crate::supervision::MAX_FRUSTUM_SIZE;
/// The smallest image side the network takes (its 2D UNet downsamples 32 times).
pub const MIN_IMAGE_SIDE: usize = 32;

impl SampleOptions {
    /// Checks the options for `dataset`: frustums per side in 1..=[`MAX_FRUSTUM_SIZE`],
    /// 2 or 4 relations, and a downscaling that leaves at least [`MIN_IMAGE_SIDE`] pixels a
    /// side of the dataset's images.
    pub fn validate(&self, dataset: Dataset) -> Result<(), DataError> {
        let bad = |m: String| Err(DataError::Invalid(m));
        if !(1..=MAX_FRUSTUM_SIZE).contains(&self.frustum_size) {
            return bad(format!(
                "frustum size {} is not in 1..={MAX_FRUSTUM_SIZE}",
                self.frustum_size
            ));
        }
        if self.n_relations != 2 && self.n_relations != 4 {
            return bad(format!(
                "relation count must be 4 or 2, got {}",
                self.n_relations
            ));
        }
        let (w, h) = image_size(dataset);
        let max = max_downscale(dataset);
        if !(1..=max).contains(&self.downscale) {
            return bad(format!(
                "image downscaling factor {} is not in 1..={max} ({w}x{h} images, at least \
                 {MIN_IMAGE_SIDE} pixels a side)",
                self.downscale
            ));
        }
        Ok(())
    }
}

/// The reference's street-dataset options (SemanticKITTI's, KITTI-360's) for `opts`.
fn street_options(opts: &SampleOptions) -> KittiOptions {
    KittiOptions {
        frustum_size: opts.frustum_size,
        n_relations: opts.n_relations,
        ..if opts.train {
            KittiOptions::train()
        } else {
            KittiOptions::eval()
        }
    }
}

/// The size (width, height) of `dataset`'s images as the network takes them.
pub fn image_size(dataset: Dataset) -> (usize, usize) {
    match dataset {
        Dataset::Nyu => (crate::nyu::IMG_W, crate::nyu::IMG_H),
        Dataset::Kitti => (crate::kitti::IMG_W, crate::kitti::IMG_H),
        Dataset::Kitti360 => (crate::kitti360::IMG_W, crate::kitti360::IMG_H),
    }
}

/// The largest image downscaling of `dataset`: one that leaves [`MIN_IMAGE_SIDE`] pixels a
/// side (15 for NYUv2's 640x480, 11 for SemanticKITTI's 1220x370 and KITTI-360's 1408x376).
pub fn max_downscale(dataset: Dataset) -> usize {
    let (w, h) = image_size(dataset);
    w.min(h) / MIN_IMAGE_SIDE
}

/// A sample seen by a camera with `factor` times fewer pixels per side: the normalized image
/// averaged over `factor` x `factor` blocks, the intrinsics scaled with it
/// ([`Intrinsics::scaled`](crate::camera::Intrinsics::scaled): a block's centre is the
/// centre of its pixels) and the projected pixels divided by `factor` (floor, as FLoSP's
/// `pixel // scale`). For fast CPU training of small models.
pub fn downscale(sample: &mut Sample, factor: usize) {
    if factor <= 1 {
        return;
    }
    let (w, h) = (sample.img_w / factor, sample.img_h / factor);
    let (sw, sh) = (sample.img_w, sample.img_h);
    let mut img = vec![0f32; 3 * w * h];
    let norm = 1.0 / (factor * factor) as f32;
    for c in 0..3 {
        for y in 0..h {
            for x in 0..w {
                let mut acc = 0f32;
                for dy in 0..factor {
                    let row = (c * sh + y * factor + dy) * sw + x * factor;
                    acc += sample.image[row..row + factor].iter().sum::<f32>();
                }
                img[(c * h + y) * w + x] = acc * norm;
            }
        }
    }
    sample.image = img;
    sample.img_w = w;
    sample.img_h = h;
    let s = 1.0 / factor as f64;
    sample.intrinsics = sample.intrinsics.scaled(s, s);
    for p in &mut sample.projections {
        let pr = &mut p.projection;
        for (px, fov) in pr.pix.iter_mut().zip(pr.fov_mask.iter_mut()) {
            px[0] = px[0].div_euclid(factor as i64);
            px[1] = px[1].div_euclid(factor as i64);
            *fov = *fov && px[0] < w as i64 && px[1] < h as i64;
        }
        pr.img_w = w;
        pr.img_h = h;
    }
}

impl SceneDataset {
    /// Opens `split` ("train", "val", "test") of `dataset` under `root`, with the preprocess
    /// cache `cache` when given (it is written on first use).
    pub fn open(
        dataset: Dataset,
        root: &Path,
        split: &str,
        cache: Option<&Path>,
        opts: SampleOptions,
    ) -> Result<Self, DataError> {
        opts.validate(dataset)?;
        let inner = match dataset {
            Dataset::Nyu => {
                let mut o = if opts.train {
                    NyuOptions::train()
                } else {
                    NyuOptions::eval()
                };
                o.frustum_size = opts.frustum_size;
                o.n_relations = opts.n_relations;
                // NYUv2 has no validation split: the reference validates on the test split.
                let split = match split {
                    "val" => "test",
                    "train" | "test" | "" => split,
                    other => {
                        return Err(DataError::Invalid(format!(
                            "unknown NYUv2 split {other:?} (train, val or test)"
                        )))
                    }
                };
                let d = NyuDataset::open(root, split, o)?;
                Inner::Nyu(match cache {
                    Some(c) => d.with_cache(c),
                    None => d,
                })
            }
            Dataset::Kitti => {
                let d = KittiDataset::open_split(root, split, street_options(&opts))?;
                Inner::Kitti(match cache {
                    Some(c) => d.with_cache(c),
                    None => d,
                })
            }
            Dataset::Kitti360 => {
                let d = Kitti360Dataset::open_split(root, split, street_options(&opts))?;
                Inner::Kitti360(match cache {
                    Some(c) => d.with_preprocess(c),
                    None => d,
                })
            }
        };
        Ok(Self {
            inner,
            downscale: opts.downscale,
        })
    }

    /// The NYUv2 split, if this is one.
    pub fn nyu(&self) -> Option<&NyuDataset> {
        match &self.inner {
            Inner::Nyu(d) => Some(d),
            Inner::Kitti(_) | Inner::Kitti360(_) => None,
        }
    }

    /// Number of scenes.
    pub fn len(&self) -> usize {
        match &self.inner {
            Inner::Nyu(d) => d.len(),
            Inner::Kitti(d) => d.len(),
            Inner::Kitti360(d) => d.len(),
        }
    }

    /// Whether the split is empty.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The name of scene `i` (NYUv2 scan name, SemanticKITTI `SEQ_FRAME`).
    pub fn name(&self, i: usize) -> String {
        match &self.inner {
            Inner::Nyu(d) => d.scans.get(i).map(|s| s.0.clone()).unwrap_or_default(),
            Inner::Kitti(KittiDataset { frames, .. })
            | Inner::Kitti360(Kitti360Dataset { frames, .. }) => frames
                .get(i)
                .map(|f| format!("{}_{}", f.sequence, f.frame_id))
                .unwrap_or_default(),
        }
    }

    /// The sample of scene `i` (augmentation drawn from `rng`).
    pub fn sample(&self, i: usize, rng: &mut Rng) -> Result<Sample, DataError> {
        let mut s = match &self.inner {
            Inner::Nyu(d) => d.sample(i, rng)?,
            Inner::Kitti(d) => d.sample(i, rng)?,
            Inner::Kitti360(d) => d.sample(i, rng)?,
        };
        downscale(&mut s, self.downscale);
        Ok(s)
    }

    /// The scene-frame corner of the output grid of scene `i`.
    pub fn grid_origin(&self, i: usize) -> Result<[f64; 3], DataError> {
        match &self.inner {
            Inner::Nyu(d) => {
                let o = d.targets(i)?.voxel_origin;
                Ok([o[0] as f64, o[1] as f64, o[2] as f64])
            }
            Inner::Kitti(_) | Inner::Kitti360(_) => Ok(crate::kitti::VOX_ORIGIN),
        }
    }
}

/// The loader's view of a split.
impl SampleSource for SceneDataset {
    fn len(&self) -> usize {
        SceneDataset::len(self)
    }
    fn sample(&self, index: usize, rng: &mut Rng) -> crate::Result<Sample> {
        SceneDataset::sample(self, index, rng)
    }
}
