//! Inference on prepared samples: the network's eval-mode forward, its labels, and the SSC
//! metrics over a dataset.

use candle_core::{DType, Device, Tensor};
use monoscene_data::{Grid, Sample};
use monoscene_losses::SscMetrics;
use monoscene_model::MonoScene;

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
