//! Frustum proportion loss (the local-frustum KL of the paper, `fp_loss` of the reference).

use std::sync::Arc;

use candle_core::{DType, Tensor};

use crate::error::{Error, Result};
use crate::prep::{to_f64_vec, LogitDims};
use crate::softmax::working_dtype;
use crate::stats::{FrustumMembership, Needs};
use crate::voxel::{voxel_stats, Backend};
use crate::zero_loss;

/// Frustum proportion loss, as the reference training step computes it: for each frustum `f`
/// the predicted class distribution `q_f = sum_{v in f} p(v) / sum_{v in f} sum_c p_c(v)`
/// (softmax probabilities summed over the frustum's voxels of every batch item) is compared
/// with the target proportions `t_f = n_f / sum_c n_f,c`, where `n_f` are the class counts
/// summed over the batch, by `KL(t_f || q_f) = sum_{c : t_f,c > 0} t_f,c (ln t_f,c - ln q_f,c)`;
/// the loss is the mean over the frustums that have at least one voxel and a non-zero count.
///
/// - `logits`: `(B, C, X, Y, Z)` float, differentiable;
/// - `frustum_masks`: `(B, F, X, Y, Z)` integer (normally `u8`), non-zero = the voxel belongs
///   to the frustum (the data pipeline already excludes unknown voxels); masks may overlap;
/// - `frustum_class_counts`: `(B, F, C)`, the class counts of each frustum (float or
///   integer), finite and non-negative.
///
/// When no frustum qualifies (e.g. every voxel unknown) the reference divides by zero; this
/// returns a defined **0** with a zero gradient.
pub fn frustum_proportion(
    logits: &Tensor,
    frustum_masks: &Tensor,
    frustum_class_counts: &Tensor,
) -> Result<Tensor> {
    let dims = LogitDims::of(logits)?;
    let frustums = Arc::new(FrustumMembership::read(frustum_masks, &dims)?);
    let targets = FrustumTargets::new(frustum_class_counts, &dims, &frustums, logits.dtype())?;
    let needs = Needs {
        confusion: false,
        frustums: Some(&frustums),
        ce_weights: None,
    };
    let backend = Backend::for_device(logits.device());
    let stats = voxel_stats(logits, &dims, None, needs, backend)?;
    match &stats.frustum_sums {
        Some(sums) => targets.loss(sums, &stats.anchor),
        None => Err(Error::Value {
            arg: "frustum_masks",
            msg: "internal: the frustum sums were not computed".into(),
        }),
    }
}

/// The target class proportions of the qualifying frustums (at least one voxel and a
/// non-zero count over the batch).
pub(crate) struct FrustumTargets {
    n_classes: usize,
    /// The qualifying frustums.
    selected: Vec<u32>,
    /// `slot * C + c` of every (qualifying frustum, class with a non-zero count).
    pairs: Vec<u32>,
    /// The target proportion of each pair.
    proportions: Vec<f64>,
}

impl FrustumTargets {
    /// Validates the `(B, F, C)` counts and derives the targets (counts summed over the batch,
    /// divided by their total in the working precision, as the reference).
    pub fn new(
        counts: &Tensor,
        dims: &LogitDims,
        frustums: &FrustumMembership,
        logits_dtype: DType,
    ) -> Result<Self> {
        let (c, f) = (dims.c, frustums.n_frustums);
        if counts.dims() != [dims.b, f, c] {
            return Err(Error::Shape {
                arg: "frustum_class_counts",
                expected: format!("(B, F, C) = ({}, {f}, {c})", dims.b),
                got: counts.dims().to_vec(),
            });
        }
        let values = to_f64_vec(counts)?;
        if let Some((i, x)) = values
            .iter()
            .enumerate()
            .find(|(_, x)| !x.is_finite() || **x < 0.0)
        {
            return Err(Error::Value {
                arg: "frustum_class_counts",
                msg: format!("count {x} at flat index {i}; counts must be finite and >= 0"),
            });
        }
        let mut batch = vec![0f64; f * c];
        for (i, x) in values.iter().enumerate() {
            batch[i % (f * c)] += x;
        }
        let f32_work = working_dtype(logits_dtype) != DType::F64;
        let mut selected = Vec::new();
        let mut pairs = Vec::new();
        let mut proportions = Vec::new();
        for fi in 0..f {
            let row = &batch[fi * c..(fi + 1) * c];
            let total: f64 = row.iter().sum();
            if frustums.sizes[fi] == 0 || total <= 0.0 {
                continue;
            }
            let slot = selected.len();
            selected.push(fi as u32);
            for (ci, &n) in row.iter().enumerate() {
                if n > 0.0 {
                    // The reference divides the f32 counts in f32.
                    let t = if f32_work {
                        (n as f32 / total as f32) as f64
                    } else {
                        n / total
                    };
                    pairs.push((slot * c + ci) as u32);
                    proportions.push(t);
                }
            }
        }
        Ok(Self {
            n_classes: c,
            selected,
            pairs,
            proportions,
        })
    }

    /// The loss from the `(F, C)` `f64` class sums of the frustums.
    pub fn loss(&self, sums: &Tensor, anchor: &Tensor) -> Result<Tensor> {
        if self.selected.is_empty() {
            return zero_loss(anchor);
        }
        let device = sums.device();
        let n_selected = self.selected.len();
        let selected = Tensor::from_slice(&self.selected, n_selected, device)?;
        let sums = sums.index_select(&selected, 0)?; // (S, C)
        let total_prob = sums.sum_keepdim(1)?;
        let q = sums
            .broadcast_div(&total_prob)?
            .reshape(n_selected * self.n_classes)?;
        let n_pairs = self.pairs.len();
        let q = q.index_select(&Tensor::from_slice(&self.pairs, n_pairs, device)?, 0)?;
        let t_log_t: f64 = self.proportions.iter().map(|t| t * t.ln()).sum();
        let t = Tensor::from_slice(&self.proportions, n_pairs, device)?;
        let cross = (t * q.log()?)?.sum_all()?;
        let kl = cross.affine(-1.0, t_log_t)?;
        Ok((kl / n_selected as f64)?.to_dtype(anchor.dtype())?)
    }
}
