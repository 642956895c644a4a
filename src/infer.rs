//! Inference: images and cameras made ready for the network ([`prepare`]) and the front door
//! [`Predictor`] (image file and camera to labels); with the eval-mode forward of a sample
//! ([`predict`], from the model crate) and its scoring ([`score`], from the training crate).

use crate::scene::{check_intrinsics, check_pose, custom_sample, default_pose, fit_image};
use candle_core::Device;
use monoscene_data::camera::Intrinsics;
use monoscene_data::image::RgbImage;
use monoscene_data::kitti::{self, KittiCalib, KittiOptions};
use monoscene_data::nyu::{self, NyuOptions, NyuScan};
use monoscene_data::rng::Rng;
use monoscene_data::{kitti360, DataError, Sample};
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
    /// Loading the network failed.
    #[error(transparent)]
    Model(#[from] monoscene_model::Error),
    /// The sample does not fit the model.
    #[error("{0}")]
    Invalid(String),
}

pub use monoscene_model::predict::{predict, Prediction};
pub use monoscene_train::eval::{output_fov, score};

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
    // A NYUv2 scan's camera is the dataset's 640x480 one: another size is refused from the
    // image's header, before it is decoded.
    let rgb = match camera {
        Camera::NyuScan(_) if dataset == Dataset::Nyu => {
            RgbImage::open_exact(image, nyu::IMG_W, nyu::IMG_H)?
        }
        _ => RgbImage::open(image)?,
    };
    prepare_rgb(dataset, rgb, image, camera)
}

/// [`prepare`] of an image already in memory; `image` names it in messages and its stem
/// names the sample.
pub fn prepare_rgb(
    dataset: Dataset,
    rgb: RgbImage,
    image: &Path,
    camera: &Camera,
) -> Result<Prepared, InferError> {
    let name = image
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_else(|| "image".into());
    let kitti_only = |what: &str| {
        if dataset.outdoor() {
            Ok(())
        } else {
            Err(InferError::Invalid(format!(
                "{what} is a camera for a SemanticKITTI or KITTI-360 model, and this one is a \
                 NYUv2 model"
            )))
        }
    };
    let mut rng = Rng::new(0);
    match camera {
        Camera::NyuScan(scan) => {
            if dataset != Dataset::Nyu {
                return Err(InferError::Invalid(format!(
                    "a NYUv2 scan is a camera for a NYUv2 model, and this one is a {} model",
                    dataset.title()
                )));
            }
            if !scan.exists() {
                return Err(InferError::Invalid(format!(
                    "{}: no such NYUv2 scan, the camera of {}",
                    scan.display(),
                    image.display()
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
            let sample =
                kitti::build_sample(&name, &calib.spec(), None, rgb, image, &opts, &mut rng)?;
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

/// [`prepare`], then the image scaled down `factor` times (with its intrinsics and projected
/// pixels: [`downscale`](monoscene_data::dataset::downscale)): the scale a network was
/// trained at, [`Config::image_downscale`](monoscene_model::Config::image_downscale).
pub fn prepare_at(
    dataset: Dataset,
    image: &Path,
    camera: &Camera,
    factor: usize,
) -> Result<Prepared, InferError> {
    downscaled(prepare(dataset, image, camera)?, image, factor)
}

/// `p` scaled down `factor` times (see [`prepare_at`]); `image` names it in messages.
fn downscaled(mut p: Prepared, image: &Path, factor: usize) -> Result<Prepared, InferError> {
    if factor > 1 {
        let (w, h) = (p.sample.img_w, p.sample.img_h);
        let min = monoscene_data::dataset::MIN_IMAGE_SIDE;
        if w / factor < min || h / factor < min {
            let read = match p.scaled_from {
                Some((rw, rh)) => format!(" (the {rw}x{rh} image scaled to fit the network)"),
                None => String::new(),
            };
            return Err(InferError::Invalid(format!(
                "{}: {w}x{h} pixels{read}, which a downscaling by {factor} would leave under \
                 {min} a side",
                image.display()
            )));
        }
        monoscene_data::dataset::downscale(&mut p.sample, factor);
    }
    Ok(p)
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

    /// [`prepare_at`] for this network, at the image scale it was trained at.
    pub fn prepare(
        &self,
        image: impl AsRef<Path>,
        camera: &Camera,
    ) -> Result<Prepared, InferError> {
        let cfg = self.model.config();
        prepare_at(self.dataset(), image.as_ref(), camera, cfg.image_downscale)
    }

    /// [`prepare_rgb`] for this network, at the image scale it was trained at.
    pub fn prepare_rgb(
        &self,
        rgb: RgbImage,
        image: &Path,
        camera: &Camera,
    ) -> Result<Prepared, InferError> {
        let p = prepare_rgb(self.dataset(), rgb, image, camera)?;
        downscaled(p, image, self.model.config().image_downscale)
    }

    /// The eval-mode prediction of a prepared sample.
    pub fn predict(&self, sample: &Sample) -> Result<Prediction, InferError> {
        Ok(predict(&self.model, sample, &self.device)?)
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
