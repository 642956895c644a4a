//! The network on one data sample: the eval-mode forward and its labels.

use crate::error::{Error, Result};
use crate::monoscene::MonoScene;
use candle_core::{DType, Device, Tensor};
use monoscene_data::Sample;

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
pub fn predict(model: &MonoScene, sample: &Sample, device: &Device) -> Result<Prediction> {
    let cfg = model.config();
    let batch = sample.to_batch(device)?;
    let scale = cfg.project_scale;
    let missing = || {
        Error::Input(format!(
            "sample {} has no voxel projection at scale {scale}",
            sample.name
        ))
    };
    let pix = batch.projected_pix(scale).ok_or_else(missing)?;
    let fov = batch.fov_mask(scale).ok_or_else(missing)?;
    let out = model.forward_t(&batch.img, pix, fov, false)?;
    let logits = out.ssc_logit.squeeze(0)?;
    let labels: Vec<u8> = logits
        .argmax(0)?
        .flatten_all()?
        .to_dtype(DType::U8)?
        .to_vec1()?;
    Ok(Prediction {
        labels,
        dims: cfg.full_scene_size,
        logits,
    })
}
