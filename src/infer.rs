//! Inference: images and cameras made ready for the network ([`prepare`]), the front door
//! [`Predictor`] (image file and camera to labels), the eval-mode forward and its labels, and
//! the SSC metrics over a dataset.

use crate::scene::{check_intrinsics, check_pose, custom_sample, default_pose, fit_image};
use candle_core::{DType, Device, Tensor};
use monoscene_data::camera::Intrinsics;
use monoscene_data::image::RgbImage;
use monoscene_data::kitti::{self, KittiCalib, KittiOptions};
use monoscene_data::nyu::{self, NyuOptions, NyuScan};
use monoscene_data::rng::Rng;
use monoscene_data::{kitti360, DataError, Grid, Sample};
use monoscene_losses::SscMetrics;
use monoscene_model::{Dataset, MonoScene};
use std::path::{Path, PathBuf};

/// Errors of inference.
#[derive(Debug, thiserror::Error)]
pub enum InferError {
    /// A tensor operation failed.
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
    /// Preparing the sample failed.
    #[error(transparent)]
    Data(#[from] monoscene_data::DataError),
    /// Scoring failed.
    #[error(transparent)]
    Loss(#[from] monoscene_losses::Error),
    /// Loading the network failed.
    #[error(transparent)]
    Model(#[from] monoscene_model::Error),
    /// The sample does not fit the model.
    #[error("{0}")]
    Invalid(String),
}

/// The prediction for one sample.
#[derive(Debug, Clone)]
pub struct Prediction {
    /// Predicted class per voxel of the output grid (row-major over `dims`), 0 = empty.
    pub labels: Vec<u8>,
    /// Output grid size.
    pub dims: [usize; 3],
    /// `(C, X, Y, Z)` logits.
    pub logits: Tensor,
}

/// Runs `model` in eval mode on `sample`.
pub fn predict(
    model: &MonoScene,
    sample: &Sample,
    device: &Device,
) -> Result<Prediction, InferError> {
    let cfg = model.config();
    let batch = sample.to_batch(device)?;
    let scale = cfg.project_scale;
    let missing = || {
        InferError::Invalid(format!(
            "sample {} has no voxel projection at scale {scale}",
            sample.name
        ))
    };
    let pix = batch.projected_pix(scale).ok_or_else(missing)?;
    let fov = batch.fov_mask(scale).ok_or_else(missing)?;
    let out = model.forward_t(&batch.img, pix, fov, false)?;
    let logits = out.ssc_logit.squeeze(0)?;
    let dims = cfg.full_scene_size;
    let labels: Vec<u8> = logits
        .argmax(0)?
        .flatten_all()?
        .to_dtype(DType::U8)?
        .to_vec1()?;
    Ok(Prediction {
        labels,
        dims,
        logits,
    })
}

/// Adds a prediction and the sample's labels to `metrics` (whole scene, and the in-FOV /
/// out-FOV scopes from the sample's projection at the output scale when it has one).
pub fn score(
    metrics: &mut SscMetrics,
    pred: &Prediction,
    sample: &Sample,
) -> Result<(), InferError> {
    let target = sample
        .target
        .as_ref()
        .ok_or_else(|| InferError::Invalid(format!("sample {} has no labels", sample.name)))?;
    let dev = Device::Cpu;
    let d = pred.dims;
    let p = Tensor::from_vec(pred.labels.clone(), (1, d[0], d[1], d[2]), &dev)?;
    let t = Tensor::from_vec(target.as_slice().to_vec(), (1, d[0], d[1], d[2]), &dev)?;
    let fov = output_fov(sample, d)?;
    let fov = match fov {
        Some(f) => Some(Tensor::from_vec(f, (1, d[0], d[1], d[2]), &dev)?),
        None => None,
    };
    metrics.add_batch(&p, &t, fov.as_ref())?;
    Ok(())
}

/// The FOV mask of the output grid in the label layout, from the sample's scale-1 projection
/// (whose voxel order is the projected volume's meshgrid order, mapped by `target_axes`).
pub fn output_fov(sample: &Sample, dims: [usize; 3]) -> Result<Option<Vec<u8>>, InferError> {
    let Some(proj) = sample.projection(1) else {
        return Ok(None);
    };
    let fov = Grid::from_vec(proj.dims, proj.fov_u8())?.permuted(sample.target_axes)?;
    Ok((fov.dims() == dims).then(|| fov.into_vec()))
}

/// Where an image's camera comes from.
#[derive(Debug, Clone)]
pub enum Camera {
    /// A NYUv2 `.bin` scan: the camera pose and the volume's origin.
    NyuScan(PathBuf),
    /// A SemanticKITTI calibration (`P2` and `Tr` of a sequence's `calib.txt`).
    Kitti(KittiCalib),
    /// KITTI-360's rectified perspective camera 00, with its fixed calibration.
    Kitti360,
    /// Any pinhole camera: the dataset's scene volume is placed in front of it.
    Pinhole {
        /// In pixels of the image as given (scaled with it when it is too large).
        intrinsics: Intrinsics,
        /// Camera-to-scene pose (rigid; scene z up, the camera looking along its z, image y
        /// down); `None` for [`default_pose`].
        pose: Option<[[f64; 4]; 4]>,
    },
}

/// An image made ready for the network: the sample, and where its output grid lies.
#[derive(Debug, Clone)]
pub struct Prepared {
    /// The network's inputs (image, projections) and camera.
    pub sample: Sample,
    /// Scene-frame corner of the output grid's voxel (0, 0, 0) volume.
    pub origin: [f64; 3],
    /// The image's size as read, when it was scaled down to fit the network.
    pub scaled_from: Option<(usize, usize)>,
}

/// Reads `image` and prepares it with `camera` for a model of `dataset`. Needs no model: a
/// program can check its inputs before it loads one.
pub fn prepare(dataset: Dataset, image: &Path, camera: &Camera) -> Result<Prepared, InferError> {
    let rgb = RgbImage::open(image)?;
    let name = image
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_else(|| "image".into());
    let kitti_only = |what: &str| {
        if dataset == Dataset::Kitti {
            Ok(())
        } else {
            Err(InferError::Invalid(format!(
                "{what} is a camera for a SemanticKITTI model, and this one is a NYUv2 model"
            )))
        }
    };
    let mut rng = Rng::new(0);
    match camera {
        Camera::NyuScan(scan) => {
            if dataset != Dataset::Nyu {
                return Err(InferError::Invalid(
                    "a NYUv2 scan is a camera for a NYUv2 model, and this one is a SemanticKITTI \
                     model"
                        .into(),
                ));
            }
            if !scan.is_file() {
                return Err(InferError::Invalid(format!(
                    "{}: no NYUv2 scan {}",
                    image.display(),
                    scan.display()
                )));
            }
            let targets = NyuScan::read(scan)?.targets();
            let o = targets.voxel_origin;
            let sample =
                nyu::build_sample(&name, &targets, rgb, image, &NyuOptions::eval(), &mut rng)?;
            Ok(Prepared {
                sample,
                origin: o.map(|v| v as f64),
                scaled_from: None,
            })
        }
        Camera::Kitti(calib) => {
            kitti_only("a SemanticKITTI calibration")?;
            let opts = KittiOptions::eval();
            let sample = kitti::build_sample(&name, calib, None, rgb, image, &opts, &mut rng)?;
            Ok(Prepared {
                sample,
                origin: kitti::VOX_ORIGIN,
                scaled_from: None,
            })
        }
        Camera::Kitti360 => {
            kitti_only("KITTI-360's camera")?;
            Ok(Prepared {
                sample: kitti360::build_sample(&name, rgb, image)?,
                origin: kitti::VOX_ORIGIN,
                scaled_from: None,
            })
        }
        Camera::Pinhole { intrinsics, pose } => {
            check_intrinsics(intrinsics).map_err(InferError::Invalid)?;
            let pose = pose.unwrap_or_else(|| default_pose(dataset));
            check_pose(&pose).map_err(InferError::Invalid)?;
            let size = (rgb.width, rgb.height);
            let (rgb, k) = fit_image(rgb, *intrinsics, dataset).map_err(|e| match e {
                DataError::Invalid(why) => {
                    InferError::Invalid(format!("{}: {why}", image.display()))
                }
                e => e.into(),
            })?;
            let scaled_from = ((rgb.width, rgb.height) != size).then_some(size);
            let (sample, volume) = custom_sample(dataset, &name, &rgb, k, pose)
                .ok_or_else(|| InferError::Invalid("the camera pose is not invertible".into()))?;
            if !sample
                .projections
                .iter()
                .any(|p| p.projection.fov_mask.contains(&true))
            {
                return Err(InferError::Invalid(
                    "no voxel of the scene volume is in view of this camera (the camera looks \
                     along its z axis, image y down)"
                        .into(),
                ));
            }
            Ok(Prepared {
                sample,
                origin: volume.origin,
                scaled_from,
            })
        }
    }
}

/// The front door: a loaded network and its device, from image file and camera to labels.
///
/// ```no_run
/// use monoscene::infer::{Camera, Predictor};
/// let predictor = Predictor::load("monoscene_nyu.ckpt", &candle_core::Device::Cpu)?;
/// let scan = Camera::NyuScan("NYU0001_0000.bin".into());
/// let pred = predictor.predict_image("NYU0001_0000_color.jpg", &scan)?;
/// println!("{} occupied voxels", pred.labels.iter().filter(|&&l| l != 0).count());
/// # Ok::<(), monoscene::infer::InferError>(())
/// ```
pub struct Predictor {
    model: MonoScene,
    device: Device,
}

impl Predictor {
    /// Loads a checkpoint (official Lightning `.ckpt` or our `.safetensors`) onto `device`.
    pub fn load(checkpoint: impl AsRef<Path>, device: &Device) -> Result<Self, InferError> {
        Ok(Self::new(
            MonoScene::load(checkpoint, device)?,
            device.clone(),
        ))
    }

    /// Wraps a built model.
    pub fn new(model: MonoScene, device: Device) -> Self {
        Self { model, device }
    }

    /// The network.
    pub fn model(&self) -> &MonoScene {
        &self.model
    }

    /// The dataset geometry the network was trained for.
    pub fn dataset(&self) -> Dataset {
        self.model.config().dataset
    }

    /// [`prepare`] for this network.
    pub fn prepare(
        &self,
        image: impl AsRef<Path>,
        camera: &Camera,
    ) -> Result<Prepared, InferError> {
        prepare(self.dataset(), image.as_ref(), camera)
    }

    /// The eval-mode prediction of a prepared sample.
    pub fn predict(&self, sample: &Sample) -> Result<Prediction, InferError> {
        predict(&self.model, sample, &self.device)
    }

    /// Reads, prepares and predicts one image.
    pub fn predict_image(
        &self,
        image: impl AsRef<Path>,
        camera: &Camera,
    ) -> Result<Prediction, InferError> {
        self.predict(&self.prepare(image, camera)?.sample)
    }
}
