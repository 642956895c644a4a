//! The SSC metrics of predictions against a sample's labels (validation during training, and
//! `monoscene eval`).

use crate::train::{Result, TrainError};
use candle_core::{Device, Tensor};
use monoscene_data::{Grid, Sample};
use monoscene_losses::SscMetrics;
use monoscene_model::predict::Prediction;

/// Adds a prediction and the sample's labels to `metrics` (whole scene, and the in-FOV /
/// out-FOV scopes from the sample's projection at the output scale when it has one).
pub fn score(metrics: &mut SscMetrics, pred: &Prediction, sample: &Sample) -> Result<()> {
    let target = sample
        .target
        .as_ref()
        .ok_or_else(|| TrainError::Invalid(format!("sample {} has no labels", sample.name)))?;
    let dev = Device::Cpu;
    let d = pred.dims;
    let p = Tensor::from_vec(pred.labels.clone(), (1, d[0], d[1], d[2]), &dev)?;
    let t = Tensor::from_vec(target.as_slice().to_vec(), (1, d[0], d[1], d[2]), &dev)?;
    let fov = match output_fov(sample, d)? {
        Some(f) => Some(Tensor::from_vec(f, (1, d[0], d[1], d[2]), &dev)?),
        None => None,
    };
    metrics.add_batch(&p, &t, fov.as_ref())?;
    Ok(())
}

/// The FOV mask of the output grid in the label layout, from the sample's scale-1 projection
/// (whose voxel order is the projected volume's meshgrid order, mapped by `target_axes`).
pub fn output_fov(sample: &Sample, dims: [usize; 3]) -> Result<Option<Vec<u8>>> {
    let Some(proj) = sample.projection(1) else {
        return Ok(None);
    };
    let fov = Grid::from_vec(proj.dims, proj.fov_u8())?.permuted(sample.target_axes)?;
    Ok((fov.dims() == dims).then(|| fov.into_vec()))
}
