//! The training loop: epochs of batches from the loader, a validation after each epoch,
//! checkpoints (`last`, `best` by validation mIoU, the optimizer, the loop state) written
//! atomically into a run folder, `metrics.jsonl`, and resumption exactly where a killed run
//! stopped.

use crate::eval::score;
use crate::train::{Result, StepLosses, TrainError, Trainer};
use monoscene_data::loader::{Loader, LoaderConfig};
use monoscene_data::rng::Rng;
use monoscene_data::SceneDataset;
use monoscene_losses::{Scope, SscMetrics};
use monoscene_model::predict::predict;
use monoscene_model::recompute::Saved;
use serde_json::{json, Value};
use std::io::Write;
use std::path::{Path, PathBuf};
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
    /// Batches per optimisation step (gradient accumulation; 1: none). The reference's
    /// effective batch is 4, over GPUs.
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

/// The largest step, epoch or batch count a `state.json` may hold (the optimiser's steps are
/// counted in an i32 as well).
const MAX_COUNT: u64 = i32::MAX as u64;

/// Where a run is; saved as `state.json` with every checkpoint.
#[derive(Clone, Debug, PartialEq)]
pub struct RunState {
    /// Optimisation steps done.
    pub step: usize,
    /// Current epoch.
    pub epoch: usize,
    /// Batches of the current epoch done.
    pub batch_in_epoch: usize,
    /// Best validation mIoU so far (-1 before the first validation).
    pub best_miou: f64,
    /// Seconds spent training (steps only).
    pub train_seconds: f64,
}

impl Default for RunState {
    fn default() -> Self {
        Self {
            step: 0,
            epoch: 0,
            batch_in_epoch: 0,
            best_miou: -1.0,
            train_seconds: 0.0,
        }
    }
}

impl RunState {
    fn to_json(&self) -> Value {
        json!({"step": self.step, "epoch": self.epoch, "batch_in_epoch": self.batch_in_epoch,
               "best_miou": self.best_miou, "train_seconds": self.train_seconds})
    }
    /// The state a file holds, with every number in the range a run can reach.
    fn from_json(v: &Value) -> Option<Self> {
        let count = |k: &str| {
            v[k].as_u64()
                .filter(|&n| n <= MAX_COUNT)
                .and_then(|n| usize::try_from(n).ok())
        };
        Some(Self {
            step: count("step")?,
            epoch: count("epoch")?,
            batch_in_epoch: count("batch_in_epoch")?,
            best_miou: v["best_miou"]
                .as_f64()
                .filter(|m| (-1.0..=1.0).contains(m))?,
            train_seconds: v["train_seconds"]
                .as_f64()
                .filter(|t| *t >= 0.0 && t.is_finite())?,
        })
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

/// The files of a run folder.
#[derive(Clone, Debug)]
pub struct RunDir {
    /// The folder.
    pub dir: PathBuf,
}

impl RunDir {
    /// The run folder `dir` (created).
    pub fn create(dir: &Path) -> Result<Self> {
        std::fs::create_dir_all(dir).map_err(|source| TrainError::Io {
            path: dir.display().to_string(),
            source,
        })?;
        Ok(Self::at(dir))
    }
    /// The run folder `dir`, as it is (nothing created).
    pub fn at(dir: &Path) -> Self {
        Self {
            dir: dir.to_path_buf(),
        }
    }
    /// Every file the run writes here (its checkpoint and its log).
    pub fn files(&self) -> [PathBuf; 5] {
        [
            self.last(),
            self.best(),
            self.optimizer(),
            self.state(),
            self.metrics(),
        ]
    }
    /// `last.safetensors`.
    pub fn last(&self) -> PathBuf {
        self.dir.join("last.safetensors")
    }
    /// `best.safetensors`.
    pub fn best(&self) -> PathBuf {
        self.dir.join("best.safetensors")
    }
    /// `optimizer.safetensors`.
    pub fn optimizer(&self) -> PathBuf {
        self.dir.join("optimizer.safetensors")
    }
    /// `state.json`.
    pub fn state(&self) -> PathBuf {
        self.dir.join("state.json")
    }
    /// `metrics.jsonl`.
    pub fn metrics(&self) -> PathBuf {
        self.dir.join("metrics.jsonl")
    }

    fn io(&self, path: &Path) -> impl FnOnce(std::io::Error) -> TrainError + '_ {
        let p = path.display().to_string();
        move |source| TrainError::Io { path: p, source }
    }

    fn append(&self, record: &Value) -> Result<()> {
        let p = self.metrics();
        // Opening a FIFO to write would wait for a reader.
        if std::fs::metadata(&p).is_ok_and(|m| !m.is_file()) {
            return Err(monoscene_data::DataError::format(&p, "not a regular file").into());
        }
        let mut f = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&p)
            .map_err(self.io(&p))?;
        writeln!(f, "{record}").map_err(self.io(&p))
    }

    /// Saves weights, optimizer and then the state (the state names a complete checkpoint).
    pub fn checkpoint(&self, trainer: &Trainer, state: &RunState) -> Result<()> {
        trainer.save(&self.last(), &self.optimizer())?;
        let p = self.state();
        Ok(monoscene_model::weights::write_atomic(
            &p,
            state.to_json().to_string().as_bytes(),
        )?)
    }

    /// Restores a killed run of `batches_per_epoch` batches an epoch: weights, optimizer, loop
    /// state; `metrics.jsonl` is cut back to the records of the steps the checkpoint includes,
    /// once everything else is checked.
    pub fn resume(&self, trainer: &mut Trainer, batches_per_epoch: usize) -> Result<RunState> {
        let p = self.state();
        // Five numbers.
        let bytes = monoscene_data::error::read_bounded(&p, 64 << 10)?;
        let mut state = serde_json::from_slice::<Value>(&bytes)
            .ok()
            .and_then(|v| RunState::from_json(&v))
            .ok_or_else(|| TrainError::Invalid(format!("{}: not a run state", p.display())))?;
        check_position(&state, batches_per_epoch, &p)?;
        trainer.restore(&self.last(), &self.optimizer())?;
        let m = self.metrics();
        // A record of a few hundred bytes a step: a million steps and more.
        let text = match monoscene_data::error::read_bounded(&m, 1 << 28) {
            Ok(bytes) => Some(match String::from_utf8(bytes) {
                Ok(text) => text,
                Err(e) => String::from_utf8_lossy(e.as_bytes()).into_owned(),
            }),
            Err(monoscene_data::DataError::Io { source, .. })
                if source.kind() == std::io::ErrorKind::NotFound =>
            {
                None
            }
            Err(e) => return Err(e.into()),
        };
        if let Some(text) = text {
            let mut kept: Vec<&str> = Vec::new();
            for l in text.lines() {
                let Ok(v) = serde_json::from_str::<Value>(l) else {
                    continue;
                };
                let step = v["step"].as_u64().map_or(usize::MAX, |s| s as usize);
                if v["kind"] != "validation" {
                    if step <= state.step {
                        kept.push(l);
                    }
                    continue;
                }
                // A validation ran where the state stands (at an epoch's end or where the
                // budget stopped the run) when it names the state's step and epoch; one after
                // the checkpoint will run again. A kept one counts for the best mIoU even if
                // the process ended before the state that followed it was written.
                let epoch = v["epoch"].as_u64().map_or(usize::MAX, |e| e as usize);
                if step < state.step || (step == state.step && epoch == state.epoch) {
                    kept.push(l);
                    if let Some(m) = v["miou"]
                        .as_f64()
                        .filter(|m| m.is_finite() && m.abs() <= 1.0)
                    {
                        state.best_miou = state.best_miou.max(m);
                    }
                }
            }
            let mut body = kept.join("\n");
            if !body.is_empty() {
                body.push('\n');
            }
            monoscene_model::weights::write_atomic(&m, body.as_bytes())?;
        }
        Ok(state)
    }
}

/// Scores `trainer`'s model on at most `max` scenes of `data`.
pub fn validate(
    trainer: &Trainer,
    data: &SceneDataset,
    max: usize,
    names: &[String],
) -> Result<SscMetrics> {
    let mut metrics = SscMetrics::with_class_names(names.to_vec());
    let mut rng = Rng::new(0);
    for i in 0..data.len().min(max) {
        let sample = data.sample(i, &mut rng)?;
        let pred = predict(trainer.model(), &sample, trainer.device())?;
        score(&mut metrics, &pred, &sample)?;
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

fn step_record(state: &RunState, lr: f64, l: &StepLosses) -> Value {
    let mut v = json!({"step": state.step, "epoch": state.epoch, "lr": lr, "loss": l.total,
                       "peak_rss_mb": peak_memory().map(|b| b >> 20)});
    for name in ["ce", "sem_scal", "geo_scal", "frustum", "relation"] {
        v[name] = l.terms.get(name).map_or(Value::Null, |x| json!(x));
    }
    v
}

/// Refuses a state (read from `path`) past the end of an epoch of `batches` batches.
fn check_position(state: &RunState, batches: usize, path: &Path) -> Result<()> {
    if state.batch_in_epoch > batches {
        return Err(TrainError::Invalid(format!(
            "{}: batch {} of an epoch of {batches} batches",
            path.display(),
            state.batch_in_epoch,
        )));
    }
    Ok(())
}

/// Trains from `state` on: epochs of `train`, validation on `val` after each epoch, the
/// run's files in `run`. Returns the final state.
#[allow(clippy::too_many_arguments)]
pub fn fit(
    trainer: &mut Trainer,
    train: Arc<SceneDataset>,
    val: Option<&SceneDataset>,
    class_names: &[String],
    opts: &FitOptions,
    run: &RunDir,
    mut state: RunState,
    observer: &mut dyn Observer,
) -> Result<RunState> {
    opts.validate()?;
    let loader = Loader::from_arc(
        train,
        LoaderConfig::train(opts.batch_size, opts.seed),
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
        check_position(&state, loader.len(), &run.state())?;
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
            run.append(&step_record(&state, lr, &losses))?;
            observer.step(&state, lr, &losses);
            if state.step.is_multiple_of(opts.checkpoint_every.max(1)) {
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
                    crate::train::save_weights_of(trainer, &run.best())?;
                }
                run.append(&rec)?;
            }
            observer.validated(&state, &m, trainer);
        }
        run.checkpoint(trainer, &state)?;
    }
    Ok(state)
}
