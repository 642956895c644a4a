//! The training objective: switchable loss terms and their sum.

use std::sync::Arc;

use candle_core::{DType, Tensor};

use crate::ce::CeWeights;
use crate::error::{Error, Result};
use crate::frustum::FrustumTargets;
use crate::prep::{Labels, LogitDims};
use crate::relation::relation_bce;
use crate::scal::{confusion_of, geo_scal_from_confusion, sem_scal_from_confusion};
use crate::softmax::working_dtype;
use crate::stats::{FrustumMembership, Needs};
use crate::voxel::{voxel_stats, Backend};

/// Which loss terms the training objective includes (the reference's `CE_ssc_loss`,
/// `sem_scal_loss`, `geo_scal_loss`, `fp_loss` and `relation_loss` switches), so that an
/// ablation is one flag. [`Default`] enables all five, as the reference configuration
/// (`monoscene.yaml`) does.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct Losses {
    /// Weighted cross-entropy, [`crate::ce_ssc`].
    pub ce: bool,
    /// Semantic scene-class affinity, [`crate::sem_scal`].
    pub sem_scal: bool,
    /// Geometric scene-class affinity, [`crate::geo_scal`].
    pub geo_scal: bool,
    /// Frustum proportion KL, [`crate::frustum_proportion`].
    pub frustum: bool,
    /// Context-relation BCE, [`crate::relation_bce`].
    pub relation: bool,
}

impl Default for Losses {
    fn default() -> Self {
        Self::ALL
    }
}

/// The tensors the loss terms read. `frustum_*` are needed only with [`Losses::frustum`],
/// `p_logits` / `cp_matrices` only with [`Losses::relation`], `class_weights` only with
/// [`Losses::ce`].
#[derive(Debug, Clone, Copy)]
pub struct LossInputs<'a> {
    /// `(B, C, X, Y, Z)` completion logits (`ssc_logit`).
    pub logits: &'a Tensor,
    /// `(B, X, Y, Z)` class ids, 255 = unknown, any integer dtype.
    pub target: &'a Tensor,
    /// `(C,)` class weights of the cross-entropy.
    pub class_weights: Option<&'a Tensor>,
    /// `(B, F, X, Y, Z)` frustum masks.
    pub frustum_masks: Option<&'a Tensor>,
    /// `(B, F, C)` class counts of the frustums.
    pub frustum_class_counts: Option<&'a Tensor>,
    /// `(B, R, S, N)` relation logits (`P_logits`).
    pub p_logits: Option<&'a Tensor>,
    /// `(B, R, N, S)` relation matrices (`CP_mega_matrices`).
    pub cp_matrices: Option<&'a Tensor>,
}

/// Each enabled term (scalar tensors, `None` for a disabled one) and their sum.
#[derive(Debug, Clone)]
pub struct LossTerms {
    /// Weighted cross-entropy.
    pub ce: Option<Tensor>,
    /// Semantic SCAL.
    pub sem_scal: Option<Tensor>,
    /// Geometric SCAL.
    pub geo_scal: Option<Tensor>,
    /// Frustum proportion.
    pub frustum: Option<Tensor>,
    /// Relation BCE.
    pub relation: Option<Tensor>,
    /// The sum of the enabled terms; call `backward()` on it.
    pub total: Tensor,
}

impl LossTerms {
    /// Every term divided by `n` (a sum over `n` scenes made their mean; `n` of 1 or 0 leaves
    /// them as they are).
    pub fn divided(self, n: usize) -> Result<LossTerms> {
        if n <= 1 {
            return Ok(self);
        }
        let div = |t: Option<Tensor>| t.map(|t| t / n as f64).transpose();
        Ok(LossTerms {
            ce: div(self.ce)?,
            sem_scal: div(self.sem_scal)?,
            geo_scal: div(self.geo_scal)?,
            frustum: div(self.frustum)?,
            relation: div(self.relation)?,
            total: (self.total / n as f64)?,
        })
    }

    /// The enabled terms with their names (`ce`, `sem_scal`, `geo_scal`, `frustum`,
    /// `relation`), for logging.
    pub fn named(&self) -> Vec<(&'static str, &Tensor)> {
        [
            ("ce", &self.ce),
            ("sem_scal", &self.sem_scal),
            ("geo_scal", &self.geo_scal),
            ("frustum", &self.frustum),
            ("relation", &self.relation),
        ]
        .into_iter()
        .filter_map(|(name, t)| t.as_ref().map(|t| (name, t)))
        .collect()
    }
}

impl Losses {
    /// Every term enabled.
    pub const ALL: Self = Self {
        ce: true,
        sem_scal: true,
        geo_scal: true,
        frustum: true,
        relation: true,
    };

    /// Every term disabled (enable the wanted ones with struct update syntax).
    pub const NONE: Self = Self {
        ce: false,
        sem_scal: false,
        geo_scal: false,
        frustum: false,
        relation: false,
    };

    /// The mean over the batch's scenes of each scene's [`Losses::total`]: the loss of the
    /// reference's multi-GPU training (one scene per GPU, the gradients averaged), which a
    /// batch of any size trains with, in one process or shared by data-parallel ranks. A batch
    /// of one scene is [`Losses::total`] itself.
    pub fn mean_over_scenes(&self, inputs: &LossInputs<'_>) -> Result<LossTerms> {
        self.sum_over_scenes(inputs)?.divided(inputs.logits.dim(0)?)
    }

    /// The sum over the batch's scenes of each scene's [`Losses::total`], term by term, added
    /// in scene order. A trainer that backpropagates this sum and divides the gradients by the
    /// number of scenes gets the bits that data-parallel ranks of one scene each get when they
    /// add their gradients and divide (dividing the loss first would scale every gradient in a
    /// rounding of its own, unless the count is a power of two).
    pub fn sum_over_scenes(&self, inputs: &LossInputs<'_>) -> Result<LossTerms> {
        let b = inputs.logits.dim(0)?;
        if b <= 1 {
            return self.total(inputs);
        }
        let one = |t: Option<&Tensor>, i: usize| t.map(|t| t.narrow(0, i, 1)).transpose();
        let mut parts = Vec::with_capacity(b);
        for i in 0..b {
            let (logits, target) = (
                inputs.logits.narrow(0, i, 1)?,
                inputs.target.narrow(0, i, 1)?,
            );
            let (masks, counts) = (
                one(inputs.frustum_masks, i)?,
                one(inputs.frustum_class_counts, i)?,
            );
            let (p, cp) = (one(inputs.p_logits, i)?, one(inputs.cp_matrices, i)?);
            parts.push(self.total(&LossInputs {
                logits: &logits,
                target: &target,
                class_weights: inputs.class_weights,
                frustum_masks: masks.as_ref(),
                frustum_class_counts: counts.as_ref(),
                p_logits: p.as_ref(),
                cp_matrices: cp.as_ref(),
            })?);
        }
        let sum = |pick: fn(&LossTerms) -> Option<&Tensor>| -> Result<Option<Tensor>> {
            let mut sum: Option<Tensor> = None;
            for p in &parts {
                if let Some(t) = pick(p) {
                    sum = Some(match sum {
                        None => t.clone(),
                        Some(s) => (s + t)?,
                    });
                }
            }
            Ok(sum)
        };
        let total = sum(|p| Some(&p.total))?.ok_or(Error::NoTermEnabled)?;
        Ok(LossTerms {
            ce: sum(|p| p.ce.as_ref())?,
            sem_scal: sum(|p| p.sem_scal.as_ref())?,
            geo_scal: sum(|p| p.geo_scal.as_ref())?,
            frustum: sum(|p| p.frustum.as_ref())?,
            relation: sum(|p| p.relation.as_ref())?,
            total,
        })
    }

    /// Computes the enabled terms and their sum. The voxel sums every voxel term needs are
    /// computed once, in one pass over the logits, and shared by the terms.
    ///
    /// Errors with [`Error::MissingInput`] when an enabled term lacks its input and with
    /// [`Error::NoTermEnabled`] when no term is enabled.
    pub fn total(&self, inputs: &LossInputs<'_>) -> Result<LossTerms> {
        let voxel_terms = self.ce || self.sem_scal || self.geo_scal || self.frustum;
        if !voxel_terms && !self.relation {
            return Err(Error::NoTermEnabled);
        }
        let class_weights = match (self.ce, inputs.class_weights) {
            (true, None) => return Err(missing("ce", "class_weights")),
            (_, w) => w,
        };
        let frustum_inputs = match (
            self.frustum,
            inputs.frustum_masks,
            inputs.frustum_class_counts,
        ) {
            (true, None, _) => return Err(missing("frustum", "frustum_masks")),
            (true, _, None) => return Err(missing("frustum", "frustum_class_counts")),
            (true, Some(m), Some(c)) => Some((m, c)),
            _ => None,
        };
        let relation_inputs = match (self.relation, inputs.p_logits, inputs.cp_matrices) {
            (true, None, _) => return Err(missing("relation", "p_logits")),
            (true, _, None) => return Err(missing("relation", "cp_matrices")),
            (true, Some(p), Some(c)) => Some((p, c)),
            _ => None,
        };

        let mut relation = None;
        if let Some((p, c)) = relation_inputs {
            relation = Some(relation_bce(p, c)?);
        }
        let (mut ce, mut sem_scal, mut geo_scal, mut frustum) = (None, None, None, None);
        if voxel_terms {
            let logits = inputs.logits;
            let dims = LogitDims::of(logits)?;
            let needs_labels = self.ce || self.sem_scal || self.geo_scal;
            let labels = match needs_labels {
                true => Some(Labels::read(inputs.target, &dims)?),
                false => None,
            };
            let weights = match (class_weights, &labels) {
                (Some(w), Some(l)) => Some(CeWeights::new(w, l, working_dtype(logits.dtype()))?),
                _ => None,
            };
            let frustums = match frustum_inputs {
                Some((masks, counts)) => {
                    let fm = Arc::new(FrustumMembership::read(masks, &dims)?);
                    let targets = FrustumTargets::new(counts, &dims, &fm, logits.dtype())?;
                    Some((fm, targets))
                }
                None => None,
            };
            let needs = Needs {
                confusion: self.sem_scal || self.geo_scal,
                frustums: frustums.as_ref().map(|(fm, _)| fm),
                ce_weights: weights.as_ref().map(|w| w.per_class.as_slice()),
            };
            let backend = Backend::for_device(logits.device());
            let stats = voxel_stats(logits, &dims, labels.as_ref(), needs, backend)?;
            if let (Some(w), Some(sum)) = (&weights, &stats.ce_sum) {
                ce = Some(w.loss(sum, &stats.anchor)?);
            }
            if let (Some(labels), true) = (&labels, needs.confusion) {
                let confusion = confusion_of(&stats)?;
                if self.sem_scal {
                    sem_scal = Some(sem_scal_from_confusion(&confusion, labels, &stats.anchor)?);
                }
                if self.geo_scal {
                    geo_scal = Some(geo_scal_from_confusion(&confusion, labels, &stats.anchor)?);
                }
            }
            if let (Some((_, targets)), Some(sums)) = (&frustums, &stats.frustum_sums) {
                frustum = Some(targets.loss(sums, &stats.anchor)?);
            }
        }
        // The reference's order of summation: relation, CE, sem, geo, frustum; in f64 if any
        // term is f64.
        let ordered = [&relation, &ce, &sem_scal, &geo_scal, &frustum];
        let dtype = if ordered
            .iter()
            .copied()
            .flatten()
            .any(|t| t.dtype() == DType::F64)
        {
            DType::F64
        } else {
            DType::F32
        };
        let mut total: Option<Tensor> = None;
        for t in ordered.into_iter().flatten() {
            let t = t.to_dtype(dtype)?;
            total = Some(match total {
                None => t,
                Some(acc) => (acc + t)?,
            });
        }
        let total = total.ok_or(Error::NoTermEnabled)?;
        let terms = LossTerms {
            ce,
            sem_scal,
            geo_scal,
            frustum,
            relation,
            total,
        };
        Ok(terms)
    }
}

fn missing(term: &'static str, input: &'static str) -> Error {
    Error::MissingInput { term, input }
}
