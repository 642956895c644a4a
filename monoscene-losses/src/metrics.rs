//! Semantic scene completion metrics (`SSCMetrics` of the reference).

use std::fmt;

use candle_core::{DType, Tensor};

use crate::error::{Error, Result};
use crate::prep::{for_each_int, UNKNOWN};

/// The class names, in class-id order (class 0 = empty): the data crate's lists.
pub use monoscene_data::labels::{KITTI_CLASS_NAMES, NYU_CLASS_NAMES};

/// The part of the scene a set of counts covers.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Scope {
    /// Every known voxel.
    Whole,
    /// Known voxels inside the camera field of view.
    InFov,
    /// Known voxels outside the camera field of view.
    OutFov,
}

impl Scope {
    /// All scopes, in display order.
    pub const ALL: [Scope; 3] = [Scope::Whole, Scope::InFov, Scope::OutFov];

    fn label(self) -> &'static str {
        match self {
            Scope::Whole => "whole",
            Scope::InFov => "in-FOV",
            Scope::OutFov => "out-FOV",
        }
    }
}

/// Confusion counts of one scope.
#[derive(Debug, Clone, PartialEq, Eq)]
struct Counts {
    completion_tp: u64,
    completion_fp: u64,
    completion_fn: u64,
    tp: Vec<u64>,
    fp: Vec<u64>,
    fn_: Vec<u64>,
}

impl Counts {
    fn new(n_classes: usize) -> Self {
        Self {
            completion_tp: 0,
            completion_fp: 0,
            completion_fn: 0,
            tp: vec![0; n_classes],
            fp: vec![0; n_classes],
            fn_: vec![0; n_classes],
        }
    }

    fn add(&mut self, pred: u32, truth: u32) {
        let (p, t) = (pred as usize, truth as usize);
        match (p > 0, t > 0) {
            (true, true) => self.completion_tp += 1,
            (true, false) => self.completion_fp += 1,
            (false, true) => self.completion_fn += 1,
            (false, false) => {}
        }
        if p == t {
            self.tp[t] += 1;
        } else {
            self.fp[p] += 1;
            self.fn_[t] += 1;
        }
    }

    fn stats(&self) -> SscStats {
        let (tp, fp, fn_) = (
            self.completion_tp as f64,
            self.completion_fp as f64,
            self.completion_fn as f64,
        );
        let (precision, recall, iou) = if self.completion_tp != 0 {
            (tp / (tp + fp), tp / (tp + fn_), tp / (tp + fp + fn_))
        } else {
            (0.0, 0.0, 0.0)
        };
        let iou_per_class: Vec<f64> = (0..self.tp.len())
            .map(|c| {
                let tp = self.tp[c] as f64;
                tp / (tp + self.fp[c] as f64 + self.fn_[c] as f64 + 1e-5)
            })
            .collect();
        let miou = if iou_per_class.len() > 1 {
            iou_per_class[1..].iter().sum::<f64>() / (iou_per_class.len() - 1) as f64
        } else {
            0.0
        };
        SscStats {
            precision,
            recall,
            iou,
            iou_per_class,
            miou,
            completion_tp: self.completion_tp,
            completion_fp: self.completion_fp,
            completion_fn: self.completion_fn,
        }
    }
}

/// Scores of one scope, as the reference's `SSCMetrics.get_stats` reports them.
#[derive(Debug, Clone, PartialEq)]
pub struct SscStats {
    /// Scene completion (occupied = any class but 0) precision, 0 when there is no true
    /// positive.
    pub precision: f64,
    /// Scene completion recall, 0 when there is no true positive.
    pub recall: f64,
    /// Scene completion IoU, 0 when there is no true positive.
    pub iou: f64,
    /// Semantic IoU of every class, `tp / (tp + fp + fn + 1e-5)` as the reference (so a class
    /// absent from both prediction and target scores 0).
    pub iou_per_class: Vec<f64>,
    /// Mean of `iou_per_class` over the classes `1..` (every class but empty).
    pub miou: f64,
    /// Scene completion true positives (voxels).
    pub completion_tp: u64,
    /// Scene completion false positives.
    pub completion_fp: u64,
    /// Scene completion false negatives.
    pub completion_fn: u64,
}

/// Accumulates semantic scene completion scores over batches, as the reference's
/// `SSCMetrics`: voxels whose target is 255 are ignored; scene completion counts occupied
/// (class > 0) against empty; semantic IoU is per class with mIoU over the classes `1..`.
/// When a field-of-view mask is given, in-FOV and out-FOV scores are kept besides the
/// whole-scene ones.
///
/// ```
/// use candle_core::{Device, Tensor};
/// use monoscene_losses::{SscMetrics, Scope};
///
/// let dev = Device::Cpu;
/// let target = Tensor::new(&[[0u8, 1, 2, 255]], &dev)?;
/// let pred = Tensor::new(&[[0u8, 1, 1, 2]], &dev)?;
/// let mut m = SscMetrics::with_class_names(["empty", "a", "b"]);
/// m.add_batch(&pred, &target, None)?;
/// let s = m.stats(Scope::Whole).expect("the whole scene is always scored");
/// assert_eq!(s.precision, 1.0); // both occupied predictions are occupied
/// assert!((s.iou_per_class[1] - 0.5).abs() < 1e-4);
/// println!("{m}");
/// # Ok::<(), monoscene_losses::Error>(())
/// ```
#[derive(Debug, Clone)]
pub struct SscMetrics {
    class_names: Vec<String>,
    whole: Counts,
    in_fov: Counts,
    out_fov: Counts,
    has_fov: bool,
    batches: usize,
}

impl SscMetrics {
    /// Metrics for `n_classes` classes named `class 0`, `class 1`, ...
    pub fn new(n_classes: usize) -> Self {
        Self::with_class_names((0..n_classes).map(|c| format!("class {c}")))
    }

    /// Metrics for the given classes (their count is the number of classes).
    pub fn with_class_names<S: Into<String>>(names: impl IntoIterator<Item = S>) -> Self {
        let class_names: Vec<String> = names.into_iter().map(Into::into).collect();
        let n = class_names.len();
        Self {
            class_names,
            whole: Counts::new(n),
            in_fov: Counts::new(n),
            out_fov: Counts::new(n),
            has_fov: false,
            batches: 0,
        }
    }

    /// Metrics for NYUv2 ([`NYU_CLASS_NAMES`]).
    pub fn nyu() -> Self {
        Self::with_class_names(NYU_CLASS_NAMES)
    }

    /// Metrics for SemanticKITTI ([`KITTI_CLASS_NAMES`]).
    pub fn kitti() -> Self {
        Self::with_class_names(KITTI_CLASS_NAMES)
    }

    /// Number of classes.
    pub fn n_classes(&self) -> usize {
        self.class_names.len()
    }

    /// Class names.
    pub fn class_names(&self) -> &[String] {
        &self.class_names
    }

    /// Batches added since creation or the last [`reset`](Self::reset).
    pub fn batches(&self) -> usize {
        self.batches
    }

    /// Every count as one list (the three scopes' confusion counts, whether the view was
    /// known, the batches), to be summed with other processes' lists of the same classes
    /// (data-parallel validation) and read back by [`SscMetrics::set_counts`].
    pub fn counts(&self) -> Vec<u64> {
        let mut v = Vec::new();
        for c in [&self.whole, &self.in_fov, &self.out_fov] {
            v.extend([c.completion_tp, c.completion_fp, c.completion_fn]);
            v.extend(c.tp.iter().chain(&c.fp).chain(&c.fn_));
        }
        v.extend([self.has_fov as u64, self.batches as u64]);
        v
    }

    /// Replaces the counts by `counts` (from [`SscMetrics::counts`] of metrics of as many
    /// classes, or a sum of such lists: a view known to one of them counts as known).
    pub fn set_counts(&mut self, counts: &[u64]) -> Result<()> {
        let n = self.n_classes();
        let per = 3 + 3 * n;
        if counts.len() != 3 * per + 2 {
            return Err(crate::Error::Value {
                arg: "counts",
                msg: format!(
                    "{} counts for metrics of {n} classes, expected {}",
                    counts.len(),
                    3 * per + 2
                ),
            });
        }
        for (c, v) in [&mut self.whole, &mut self.in_fov, &mut self.out_fov]
            .into_iter()
            .zip(counts.chunks(per))
        {
            (c.completion_tp, c.completion_fp, c.completion_fn) = (v[0], v[1], v[2]);
            c.tp = v[3..3 + n].to_vec();
            c.fp = v[3 + n..3 + 2 * n].to_vec();
            c.fn_ = v[3 + 2 * n..].to_vec();
        }
        self.has_fov = counts[3 * per] > 0;
        self.batches = counts[3 * per + 1] as usize;
        Ok(())
    }

    /// Forgets every added batch.
    pub fn reset(&mut self) {
        let n = self.n_classes();
        self.whole = Counts::new(n);
        self.in_fov = Counts::new(n);
        self.out_fov = Counts::new(n);
        self.has_fov = false;
        self.batches = 0;
    }

    /// Adds a batch.
    ///
    /// - `prediction`: either class ids with the target's shape `(B, X, Y, Z)` (any integer
    ///   dtype, values in `0..C`), or float scores `(B, C, X, Y, Z)` (logits or probabilities;
    ///   their argmax over the class dim is used, ties to the lowest class as numpy);
    /// - `target`: `(B, X, Y, Z)` class ids, 255 = unknown (ignored), any integer dtype;
    /// - `fov_mask`: optional, the target's shape, integer, non-zero = inside the field of
    ///   view; with it the in-FOV and out-FOV scopes are accumulated too.
    ///
    /// Nothing is accumulated when an input is invalid.
    pub fn add_batch(
        &mut self,
        prediction: &Tensor,
        target: &Tensor,
        fov_mask: Option<&Tensor>,
    ) -> Result<()> {
        let n_classes = self.n_classes();
        let tdims = target.dims().to_vec();
        let pred = if prediction.dtype().is_float() {
            let pd = prediction.dims();
            let ok = pd.len() == tdims.len() + 1
                && pd[0] == tdims[0]
                && pd[1] == n_classes
                && pd[2..] == tdims[1..];
            if !ok {
                return Err(Error::Shape {
                    arg: "prediction",
                    expected: format!(
                        "float scores (B, C, spatial...) with C = {n_classes} and the target's \
                         B and spatial dims {tdims:?}"
                    ),
                    got: pd.to_vec(),
                });
            }
            prediction.argmax(1)?.to_dtype(DType::U32)?
        } else {
            if prediction.dims() != tdims.as_slice() {
                return Err(Error::Shape {
                    arg: "prediction",
                    expected: format!("class ids with the target's shape {tdims:?}"),
                    got: prediction.dims().to_vec(),
                });
            }
            prediction.clone()
        };
        let mut pred_ids = Vec::with_capacity(target.elem_count());
        for_each_int(&pred, "prediction", |i, value| {
            if value < 0 || value as usize >= n_classes {
                return Err(Error::Label {
                    arg: "prediction",
                    value,
                    index: i,
                    n_classes,
                    unknown_allowed: false,
                });
            }
            pred_ids.push(value as u32);
            Ok(())
        })?;
        let mut truth = Vec::with_capacity(target.elem_count());
        for_each_int(target, "target", |i, value| {
            if value == UNKNOWN as i64 {
                truth.push(u32::MAX);
            } else if value >= 0 && (value as usize) < n_classes {
                truth.push(value as u32);
            } else {
                return Err(Error::Label {
                    arg: "target",
                    value,
                    index: i,
                    n_classes,
                    unknown_allowed: true,
                });
            }
            Ok(())
        })?;
        let fov = match fov_mask {
            None => None,
            Some(m) => {
                if m.dims() != tdims.as_slice() {
                    return Err(Error::Shape {
                        arg: "fov_mask",
                        expected: format!("the target's shape {tdims:?}"),
                        got: m.dims().to_vec(),
                    });
                }
                let mut flags = Vec::with_capacity(m.elem_count());
                for_each_int(m, "fov_mask", |_, v| {
                    flags.push(v != 0);
                    Ok(())
                })?;
                Some(flags)
            }
        };
        for (i, (&p, &t)) in pred_ids.iter().zip(&truth).enumerate() {
            if t == u32::MAX {
                continue;
            }
            self.whole.add(p, t);
            if let Some(fov) = &fov {
                if fov[i] {
                    self.in_fov.add(p, t);
                } else {
                    self.out_fov.add(p, t);
                }
            }
        }
        self.has_fov |= fov.is_some();
        self.batches += 1;
        Ok(())
    }

    /// Scores of a scope; `None` for the in-/out-FOV scopes when no batch had a FOV mask.
    pub fn stats(&self, scope: Scope) -> Option<SscStats> {
        match scope {
            Scope::Whole => Some(self.whole.stats()),
            Scope::InFov if self.has_fov => Some(self.in_fov.stats()),
            Scope::OutFov if self.has_fov => Some(self.out_fov.stats()),
            _ => None,
        }
    }
}

impl fmt::Display for SscMetrics {
    /// A table in percent: scene completion precision / recall / IoU, per-class IoU with class
    /// names, and mIoU, one column per available scope.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let scopes: Vec<(Scope, SscStats)> = Scope::ALL
            .iter()
            .filter_map(|&s| self.stats(s).map(|st| (s, st)))
            .collect();
        let name_w = self
            .class_names
            .iter()
            .map(|n| n.chars().count())
            .max()
            .unwrap_or(0)
            .max("IoU (completion)".len());
        let plural = if self.batches == 1 { "" } else { "es" };
        writeln!(f, "SSC metrics over {} batch{plural}, in %", self.batches)?;
        write!(f, "{:<name_w$}", "")?;
        for (s, _) in &scopes {
            write!(f, " {:>9}", s.label())?;
        }
        writeln!(f)?;
        let row = |f: &mut fmt::Formatter<'_>, name: &str, get: &dyn Fn(&SscStats) -> f64| {
            write!(f, "{name:<name_w$}")?;
            for (_, st) in &scopes {
                write!(f, " {:>9.2}", 100.0 * get(st))?;
            }
            writeln!(f)
        };
        row(f, "precision", &|s| s.precision)?;
        row(f, "recall", &|s| s.recall)?;
        row(f, "IoU (completion)", &|s| s.iou)?;
        writeln!(f, "semantic IoU per class:")?;
        for (c, name) in self.class_names.iter().enumerate() {
            row(f, name, &|s| s.iou_per_class[c])?;
        }
        row(f, "mIoU", &|s| s.miou)
    }
}
