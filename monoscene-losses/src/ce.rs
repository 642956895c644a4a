//! Weighted cross-entropy over voxels (`CE_ssc_loss` of the reference).

use candle_core::{DType, Tensor};

use crate::error::{Error, Result};
use crate::prep::{to_f64_vec, Labels, LogitDims};
use crate::softmax::working_dtype;
use crate::stats::Needs;
use crate::voxel::{voxel_stats, Backend};
use crate::zero_loss;

/// Weighted cross-entropy of the voxel logits, exactly PyTorch's
/// `CrossEntropyLoss(weight=class_weights, ignore_index=255, reduction="mean")`:
/// `sum_v w[y_v] * (-log softmax(logits)_v[y_v]) / sum_v w[y_v]` over the voxels whose label
/// is not 255.
///
/// - `logits`: `(B, C, X, Y, Z)` float (any `(B, C, spatial...)`), differentiable;
/// - `target`: `(B, X, Y, Z)` class ids in `0..C`, 255 = unknown, any integer dtype;
/// - `class_weights`: `(C,)` float, finite and non-negative.
///
/// Returns a scalar in the working dtype (`f64` for `f64` logits, else `f32`).
///
/// When no voxel carries weight (every voxel is 255, or the present classes all weigh 0) the
/// reference divides 0 by 0; this function returns a defined **0** (with a zero gradient).
pub fn ce_ssc(logits: &Tensor, target: &Tensor, class_weights: &Tensor) -> Result<Tensor> {
    let dims = LogitDims::of(logits)?;
    let labels = Labels::read(target, &dims)?;
    let weights = CeWeights::new(class_weights, &labels, working_dtype(logits.dtype()))?;
    let needs = Needs {
        confusion: false,
        frustums: None,
        ce_weights: Some(&weights.per_class),
    };
    let stats = voxel_stats(
        logits,
        &dims,
        Some(&labels),
        needs,
        Backend::for_device(logits.device()),
    )?;
    match &stats.ce_sum {
        Some(sum) => weights.loss(sum, &stats.anchor),
        None => Err(Error::Value {
            arg: "logits",
            msg: "internal: the weighted log-likelihood was not computed".into(),
        }),
    }
}

/// The class weights of the cross-entropy, as PyTorch uses them (cast to the working dtype),
/// and their total over the known voxels.
pub(crate) struct CeWeights {
    pub per_class: Vec<f64>,
    total: f64,
}

impl CeWeights {
    pub fn new(class_weights: &Tensor, labels: &Labels, work: DType) -> Result<Self> {
        let n_classes = labels.counts.len();
        if class_weights.dims() != [n_classes] {
            return Err(Error::Shape {
                arg: "class_weights",
                expected: format!("(C,) = ({n_classes},)"),
                got: class_weights.dims().to_vec(),
            });
        }
        if !class_weights.dtype().is_float() {
            return Err(Error::DType {
                arg: "class_weights",
                got: class_weights.dtype(),
                expected: "a float dtype",
            });
        }
        let w = to_f64_vec(class_weights)?;
        if let Some((c, x)) = w
            .iter()
            .enumerate()
            .find(|(_, x)| !x.is_finite() || **x < 0.0)
        {
            return Err(Error::Value {
                arg: "class_weights",
                msg: format!("weight of class {c} is {x}; weights must be finite and >= 0"),
            });
        }
        let per_class: Vec<f64> = match work {
            DType::F64 => w,
            _ => w.iter().map(|&x| x as f32 as f64).collect(),
        };
        let total = per_class
            .iter()
            .zip(&labels.counts)
            .map(|(w, &n)| w * n as f64)
            .sum();
        Ok(Self { per_class, total })
    }

    /// `-sum_v w log p / sum_v w` from the weighted log-likelihood `ce_sum`.
    pub fn loss(&self, ce_sum: &Tensor, anchor: &Tensor) -> Result<Tensor> {
        if self.total == 0.0 {
            return zero_loss(anchor);
        }
        Ok((ce_sum.neg()? / self.total)?.to_dtype(anchor.dtype())?)
    }
}
