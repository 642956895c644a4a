//! Scene-Class Affinity losses (`sem_scal_loss`, `geo_scal_loss` of the reference).

use candle_core::{DType, Tensor};

use crate::bce::bce_one;
use crate::error::{Error, Result};
use crate::prep::{Labels, LogitDims};
use crate::stats::Needs;
use crate::voxel::{voxel_stats, Backend, VoxelStats};
use crate::zero_loss;

/// Semantic Scene-Class Affinity loss: for every class `c` present in the target (label `c`
/// on at least one known voxel), with `p_c` the softmax probability over the known voxels,
/// `BCE(precision_c, 1) + BCE(recall_c, 1) + BCE(specificity_c, 1)` where
/// `precision_c = sum(p_c [y = c]) / sum(p_c)`, `recall_c = sum(p_c [y = c]) / #[y = c]`,
/// `specificity_c = sum((1 - p_c) [y != c]) / #[y != c]`; averaged over the present classes.
/// BCE is PyTorch's (log clamped at -100). As in the reference, the precision term is left out
/// when `sum(p_c) = 0` and the specificity term when every known voxel is of class `c`.
///
/// `logits`: `(B, C, X, Y, Z)` float, differentiable; `target`: `(B, X, Y, Z)`, any integer
/// dtype, 255 = unknown. A batch with no known voxel (all 255) has no present class, where the
/// reference divides by zero; this returns a defined **0** with a zero gradient.
pub fn sem_scal(logits: &Tensor, target: &Tensor) -> Result<Tensor> {
    let (stats, labels) = confusion_stats(logits, target)?;
    sem_scal_from_confusion(&confusion_of(&stats)?, &labels, &stats.anchor)
}

/// Geometric Scene-Class Affinity loss: the same three BCE terms for "occupied" (any class but
/// 0) against empty (class 0), with `1 - p_0` as the occupancy probability, summed
/// (`BCE(precision) + BCE(recall) + BCE(specificity)`), over the known voxels.
///
/// The reference divides by zero when the known voxels have no occupied voxel (recall) or no
/// empty one (specificity); here, as `sem_scal` does for an absent class, the terms of an
/// absent side are left out: no occupied voxel drops precision and recall, no empty voxel
/// drops specificity, and `sum(1 - p_0) = 0` drops precision. With no known voxel at all the
/// loss is a defined **0** with a zero gradient.
pub fn geo_scal(logits: &Tensor, target: &Tensor) -> Result<Tensor> {
    let (stats, labels) = confusion_stats(logits, target)?;
    geo_scal_from_confusion(&confusion_of(&stats)?, &labels, &stats.anchor)
}

fn confusion_stats(logits: &Tensor, target: &Tensor) -> Result<(VoxelStats, Labels)> {
    let dims = LogitDims::of(logits)?;
    let labels = Labels::read(target, &dims)?;
    let needs = Needs {
        confusion: true,
        frustums: None,
        ce_weights: None,
    };
    let backend = Backend::for_device(logits.device());
    let stats = voxel_stats(logits, &dims, Some(&labels), needs, backend)?;
    Ok((stats, labels))
}

/// The soft confusion of statistics computed with `Needs::confusion`.
pub(crate) fn confusion_of(stats: &VoxelStats) -> Result<Tensor> {
    stats.confusion.clone().ok_or_else(|| Error::Value {
        arg: "logits",
        msg: "internal: the soft class confusion was not computed".into(),
    })
}

fn f64_vec(v: Vec<f64>, device: &candle_core::Device) -> Result<Tensor> {
    let n = v.len();
    Ok(Tensor::from_vec(v, n, device)?)
}

fn u32_vec(v: Vec<u32>, device: &candle_core::Device) -> Result<Tensor> {
    let n = v.len();
    Ok(Tensor::from_vec(v, n, device)?)
}

/// `BCE(num / den, 1)` where `den > 0`, 0 elsewhere (the guard keeps the gradient finite).
fn guarded_bce(num: &Tensor, den: &Tensor) -> Result<Tensor> {
    let pos = den.gt(0.0)?;
    let safe = pos.where_cond(den, &den.ones_like()?)?;
    let ratio = (num / safe)?;
    Ok((bce_one(&ratio)? * pos.to_dtype(DType::F64)?)?)
}

/// Semantic SCAL from the soft confusion `T` (`(C, C)` `f64`).
pub(crate) fn sem_scal_from_confusion(
    confusion: &Tensor,
    labels: &Labels,
    anchor: &Tensor,
) -> Result<Tensor> {
    let c = labels.counts.len();
    let device = confusion.device();
    let present: Vec<usize> = (0..c).filter(|&i| labels.counts[i] > 0).collect();
    if present.is_empty() {
        return zero_loss(anchor);
    }
    let n_valid = labels.n_valid as f64;
    let known = confusion;
    let sum_p = known.sum(1)?.index_select(
        &u32_vec(present.iter().map(|&i| i as u32).collect(), device)?,
        0,
    )?;
    let nom = known.flatten_all()?.index_select(
        &u32_vec(
            present.iter().map(|&i| (i * c + i) as u32).collect(),
            device,
        )?,
        0,
    )?;
    let count = f64_vec(
        present.iter().map(|&i| labels.counts[i] as f64).collect(),
        device,
    )?;
    let negatives = f64_vec(
        present
            .iter()
            .map(|&i| n_valid - labels.counts[i] as f64)
            .collect(),
        device,
    )?;
    let precision = guarded_bce(&nom, &sum_p)?;
    let recall = bce_one(&(&nom / &count)?)?;
    // sum((1 - p_c)[y != c]) = #[y != c] - (sum(p_c) - sum(p_c [y = c]))
    let true_negative = (&negatives - (&sum_p - &nom)?)?;
    let specificity = guarded_bce(&true_negative, &negatives)?;
    let per_class = ((precision + recall)? + specificity)?;
    let loss = (per_class.sum_all()? / present.len() as f64)?;
    Ok(loss.to_dtype(anchor.dtype())?)
}

/// Geometric SCAL from the soft confusion `T` (`(C, C)` `f64`).
pub(crate) fn geo_scal_from_confusion(
    confusion: &Tensor,
    labels: &Labels,
    anchor: &Tensor,
) -> Result<Tensor> {
    let c = labels.counts.len();
    let n_valid = labels.n_valid as f64;
    let n_empty = labels.counts[0] as f64;
    let n_occupied = n_valid - n_empty;
    if labels.n_valid == 0 {
        return zero_loss(anchor);
    }
    let row0 = confusion.get(0)?; // (C,): sums of p_0 per true label
    let p0_empty = row0.get(0)?; // sum of p_0 over empty voxels
    let mut loss = Tensor::zeros((), DType::F64, confusion.device())?;
    if n_occupied > 0.0 {
        // Some label is in 1..C, so C >= 2. Sum of p_0 over the occupied voxels:
        let p0_occupied = row0.narrow(0, 1, c - 1)?.sum_all()?;
        // intersection = sum((1 - p_0)[occupied]); sum(1 - p_0) over every known voxel.
        let intersection = p0_occupied.affine(-1.0, n_occupied)?;
        let nonempty_prob = (&p0_empty + &p0_occupied)?.affine(-1.0, n_valid)?;
        let precision = guarded_bce(&intersection, &nonempty_prob)?;
        let recall = bce_one(&(&intersection / n_occupied)?)?;
        loss = ((loss + precision)? + recall)?;
    }
    if n_empty > 0.0 {
        let specificity = bce_one(&(&p0_empty / n_empty)?)?;
        loss = (loss + specificity)?;
    }
    Ok(loss.to_dtype(anchor.dtype())?)
}
