//! The training loop: epochs of batches from the loader, a validation after each epoch,
//! checkpoints (weights, optimizer and loop state as one unit; `best` by validation mIoU)
//! written atomically into a run folder ([`RunDir`]), `metrics.jsonl`.

use crate::eval::score;
use crate::rundir::check_position;
pub use crate::rundir::{RunDir, RunState};
use crate::train::{Result, StepLosses, TrainError, Trainer};
use candle_core::Device;
use monoscene_data::loader::{Loader, LoaderConfig};
use monoscene_data::rng::Rng;
use monoscene_data::SceneDataset;
use monoscene_losses::{Scope, SscMetrics};
use monoscene_model::predict::predict;
use monoscene_model::recompute::Saved;
use serde_json::{json, Value};
use std::sync::Arc;
use std::time::Instant;

/// How long and how to train.
#[derive(Clone, Debug, PartialEq)]
pub struct FitOptions {
    /// Epochs.
    pub epochs: usize,
    /// Stop after this many optimisation steps in all (smoke runs, time-boxed demos).
    pub max_steps: Option<usize>,
    /// Stop (at a step boundary) once training has taken this many seconds.
    pub max_seconds: Option<f64>,
    /// Samples per batch.
    pub batch_size: usize,
    /// Batches per optimisation step (gradient accumulation; 1: none). Batch norm sees each
    /// batch alone: the paper's batch of 4 is `batch_size` 4.
    pub accumulate: usize,
    /// Seed of the data order and augmentation.
    pub seed: u64,
    /// Checkpoint every this many steps (and at every epoch end).
    pub checkpoint_every: usize,
    /// Validate on at most this many scenes after each epoch.
    pub max_val_scenes: usize,
    /// Before the first step, report what the training forward keeps by region
    /// ([`Observer::memory_report`]).
    pub memory_report: bool,
}

impl FitOptions {
    /// Checks that the options describe a run: at least one epoch, step, sample per batch
    /// and step between checkpoints.
    pub fn validate(&self) -> Result<()> {
        for (name, v) in [
            ("epochs", self.epochs),
            ("batch size", self.batch_size),
            ("number of batches per step", self.accumulate),
            ("checkpoint interval", self.checkpoint_every),
            ("maximum step count", self.max_steps.unwrap_or(1)),
        ] {
            if v == 0 {
                return Err(TrainError::Invalid(format!(
                    "the {name} must be at least 1"
                )));
            }
        }
        if self.max_seconds.is_some_and(|s| s.is_nan() || s <= 0.0) {
            return Err(TrainError::Invalid(
                "the time budget must be positive".into(),
            ));
        }
        Ok(())
    }
}

/// What the loop reports as it goes (progress bars, plots).
pub trait Observer {
    /// After each step.
    fn step(&mut self, _state: &RunState, _lr: f64, _losses: &StepLosses) {}
    /// After each validation, with the validated model's run folder.
    fn validated(&mut self, _state: &RunState, _metrics: &SscMetrics, _trainer: &Trainer) {}
    /// Once, before the first step, when [`FitOptions::memory_report`] is set.
    fn memory_report(&mut self, _saved: &[Saved]) {}
}

/// An observer that does nothing.
pub struct Silent;
impl Observer for Silent {}

/// Scores `trainer`'s model on at most `max` scenes of `data`. In a data-parallel group
/// ([`monoscene_model::dist`]) each rank scores every `size`-th scene from its rank on, and
/// the counts of all are summed: the whole set once, every rank with the same metrics.
pub fn validate(
    trainer: &Trainer,
    data: &SceneDataset,
    max: usize,
    names: &[String],
) -> Result<SscMetrics> {
    let mut metrics = SscMetrics::with_class_names(names.to_vec());
    let mut rng = Rng::new(0);
    let group = monoscene_model::dist::current();
    let (rank, size) = group.as_ref().map_or((0, 1), |g| (g.rank(), g.size()));
    for i in (rank..data.len().min(max)).step_by(size) {
        let sample = data.sample(i, &mut rng)?;
        let pred = predict(trainer.model(), &sample, trainer.device())?;
        score(&mut metrics, &pred, &sample)?;
    }
    if let Some(g) = group {
        let mut counts: Vec<f64> = metrics.counts().iter().map(|&c| c as f64).collect();
        g.all_reduce_f64(&mut counts)?;
        let counts: Vec<u64> = counts.iter().map(|&c| c as u64).collect();
        metrics.set_counts(&counts)?;
    }
    Ok(metrics)
}

/// The process's peak resident memory so far, in bytes (`VmHWM`; `None` where there is no
/// `/proc/self/status`).
pub fn peak_memory() -> Option<u64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let kib: u64 = status
        .lines()
        .find_map(|l| l.strip_prefix("VmHWM:"))?
        .trim()
        .trim_end_matches("kB")
        .trim()
        .parse()
        .ok()?;
    Some(kib * 1024)
}

fn step_record(state: &RunState, lr: f64, l: &StepLosses, device: &Device) -> Value {
    let mut v = json!({"step": state.step, "epoch": state.epoch, "lr": lr, "loss": l.total,
                       "peak_rss_mb": peak_memory().map(|b| b >> 20)});
    if let Some(b) = monoscene_model::device::peak_memory(device) {
        v["peak_device_mb"] = json!(b >> 20);
    }
    for name in ["ce", "sem_scal", "geo_scal", "frustum", "relation"] {
        v[name] = l.terms.get(name).map_or(Value::Null, |x| json!(x));
    }
    v
}

/// The scenes of a run.
#[derive(Clone)]
pub struct FitData<'a> {
    /// The training scenes (shared with the loader's threads).
    pub train: Arc<SceneDataset>,
    /// The scenes validated after each epoch, if any.
    pub val: Option<&'a SceneDataset>,
    /// The class names of the validation metrics.
    pub class_names: &'a [String],
}

/// Trains from `state` on: epochs of `data.train`, validation on `data.val` after each
/// epoch, the run's files in `run`. Returns the final state.
pub fn fit(
    trainer: &mut Trainer,
    data: FitData,
    opts: &FitOptions,
    run: &RunDir,
    mut state: RunState,
    observer: &mut dyn Observer,
) -> Result<RunState> {
    opts.validate()?;
    let FitData {
        train,
        val,
        class_names,
    } = data;
    // Data parallel: every rank starts from rank 0's weights, takes its share of each batch
    // of the one seeded order, and only rank 0 writes the run's files.
    let group = monoscene_model::dist::current();
    let (rank, ranks) = group.as_ref().map_or((0, 1), |g| (g.rank(), g.size()));
    let writes = rank == 0;
    // A fresh run records its rank count; a resumed one was checked against it
    // (`RunDir::restore`).
    if state.step == 0 {
        state.ranks = ranks;
    }
    trainer.broadcast_weights()?;
    let loader = Loader::from_arc(
        train,
        LoaderConfig {
            share: (rank, ranks),
            ..LoaderConfig::train(opts.batch_size, opts.seed)
        },
        trainer.device().clone(),
    )?;
    if loader.is_empty() {
        return Err(TrainError::Invalid(format!(
            "the training split has fewer scenes than one batch of {}",
            opts.batch_size
        )));
    }
    let out_of_budget = |s: &RunState| {
        opts.max_steps.is_some_and(|m| s.step >= m)
            || opts.max_seconds.is_some_and(|m| s.train_seconds >= m)
    };
    let mut report_memory = opts.memory_report;
    while state.epoch < opts.epochs && !out_of_budget(&state) {
        trainer.start_epoch(state.epoch);
        let mut batches = loader.epoch(state.epoch as u64);
        // A resumed epoch skips the batches it already trained on (same order, same augmentation).
        check_position(&state, loader.len(), &run.checkpoint_file())?;
        for _ in 0..state.batch_in_epoch {
            batches.next();
        }
        let mut stopped = false;
        let mut batches = batches.peekable();
        while batches.peek().is_some() {
            // `accumulate` batches per step (fewer at the end of an epoch).
            let group = batches
                .by_ref()
                .take(opts.accumulate.max(1))
                .collect::<std::result::Result<Vec<_>, _>>()?;
            if std::mem::take(&mut report_memory) {
                if let Some(first) = group.first() {
                    observer.memory_report(&trainer.memory_report(first)?);
                }
            }
            let lr = trainer.lr();
            let t = Instant::now();
            let losses = trainer.step_accumulated(&group)?;
            state.train_seconds += t.elapsed().as_secs_f64();
            state.step += 1;
            state.batch_in_epoch += group.len();
            if writes {
                run.append(&step_record(&state, lr, &losses, trainer.device()))?;
            }
            observer.step(&state, lr, &losses);
            if writes && state.step.is_multiple_of(opts.checkpoint_every.max(1)) {
                run.checkpoint(trainer, &state)?;
            }
            if out_of_budget(&state) {
                // Out of budget on an epoch's last batch, the epoch is complete all the same.
                stopped = batches.peek().is_some();
                break;
            }
        }
        if !stopped {
            state.epoch += 1;
            state.batch_in_epoch = 0;
        }
        if let Some(val) = val {
            let m = validate(trainer, val, opts.max_val_scenes, class_names)?;
            if let Some(s) = m.stats(Scope::Whole) {
                let mut rec = json!({"step": state.step, "epoch": state.epoch, "kind": "validation",
                                     "iou": s.iou, "miou": s.miou, "precision": s.precision, "recall": s.recall});
                for (key, scope) in [("in_fov", Scope::InFov), ("out_fov", Scope::OutFov)] {
                    if let Some(x) = m.stats(scope) {
                        rec[key] = json!({"iou": x.iou, "miou": x.miou});
                    }
                }
                // The best weights before the record that names them: a record in the log
                // is a validation whose weights were kept.
                if s.miou > state.best_miou {
                    state.best_miou = s.miou;
                    if writes {
                        crate::train::save_weights_of(trainer, &run.best())?;
                    }
                }
                if writes {
                    run.append(&rec)?;
                }
            }
            observer.validated(&state, &m, trainer);
        }
        if writes {
            run.checkpoint(trainer, &state)?;
        }
    }
    Ok(state)
}
