//! `monoscene train`: trains on a dataset split, validating every epoch; `--resume` continues
//! a killed run exactly where its last checkpoint stopped.

use crate::common::{self, Preset, Ui};
use crate::curves::Curves;
use crate::output::write_json;
use anyhow::{bail, Context, Result};
use monoscene::classes::classes;
use monoscene::dataset::{SampleOptions, SceneDataset};
use monoscene::fit::{fit, FitOptions, RunDir, RunState};
use monoscene::losses::Losses;
use monoscene::model::{Backbone, Config, Dataset};
use monoscene::optim::AdamWConfig;
use monoscene::train::{TrainOptions, Trainer};
use serde_json::{json, Value};
use std::path::PathBuf;
use std::sync::Arc;

/// Arguments of `monoscene train` (flags override `--config`; `--resume` reads the run's own).
#[derive(clap::Args, Clone)]
pub struct Args {
    /// Dataset.
    #[arg(long, value_enum)]
    preset: Option<Preset>,
    /// Dataset root.
    #[arg(long)]
    data_root: Option<PathBuf>,
    /// Preprocess cache folder (filled on first use).
    #[arg(long)]
    preprocess_root: Option<PathBuf>,
    /// Run folder (checkpoints, metrics.jsonl, curves.png).
    #[arg(long)]
    out: Option<PathBuf>,
    /// A TOML file with any of these options (same names, `_` for `-`).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Continue the killed run in this folder.
    #[arg(long)]
    resume: Option<PathBuf>,
    /// Epochs.
    #[arg(long)]
    epochs: Option<usize>,
    /// Batch size.
    #[arg(long)]
    batch_size: Option<usize>,
    /// Learning rate (AdamW).
    #[arg(long)]
    lr: Option<f64>,
    /// Weight decay (AdamW).
    #[arg(long)]
    weight_decay: Option<f64>,
    /// Epochs at which the learning rate is multiplied by 0.1 (comma-separated; default 20,
    /// the reference's).
    #[arg(long, value_delimiter = ',')]
    milestones: Option<Vec<usize>>,
    /// Stop after this many steps.
    #[arg(long)]
    max_steps: Option<usize>,
    /// Seed.
    #[arg(long)]
    seed: Option<u64>,
    /// Initial weights (`.ckpt` / `.safetensors` with the same architecture).
    #[arg(long)]
    init: Option<PathBuf>,
    /// Backbone: b0 .. b7.
    #[arg(long)]
    backbone: Option<String>,
    /// Feature channels.
    #[arg(long)]
    feature: Option<usize>,
    /// Local frustums per image side.
    #[arg(long)]
    frustum_size: Option<usize>,
    /// Image downscaling factor (1 = full resolution).
    #[arg(long)]
    downscale: Option<usize>,
    /// Checkpoint every N steps.
    #[arg(long)]
    checkpoint_every: Option<usize>,
    /// Validation scenes per epoch.
    #[arg(long)]
    max_val_scenes: Option<usize>,
    /// Without the cross-entropy.
    #[arg(long)]
    no_ce_loss: bool,
    /// Without the semantic SCAL loss.
    #[arg(long)]
    no_sem_scal_loss: bool,
    /// Without the geometric SCAL loss.
    #[arg(long)]
    no_geo_scal_loss: bool,
    /// Without the frustum proportion loss.
    #[arg(long)]
    no_fp_loss: bool,
    /// Without the relation loss.
    #[arg(long)]
    no_relation_loss: bool,
    /// Without the 3D context relation prior (implies --no-relation-loss).
    #[arg(long)]
    no_context_prior: bool,
}

/// The options a `--config` file may set (the flags' names, `_` for `-`).
const OPTIONS: &[&str] = &[
    "preset",
    "data_root",
    "preprocess_root",
    "out",
    "epochs",
    "batch_size",
    "lr",
    "weight_decay",
    "milestones",
    "max_steps",
    "seed",
    "init",
    "backbone",
    "feature",
    "frustum_size",
    "downscale",
    "checkpoint_every",
    "max_val_scenes",
    "no_ce_loss",
    "no_sem_scal_loss",
    "no_geo_scal_loss",
    "no_fp_loss",
    "no_relation_loss",
    "no_context_prior",
];

/// What the `--config` option `k` must be, when `x` is not that.
fn type_error(k: &str, x: &toml::Value) -> Option<&'static str> {
    use toml::Value as V;
    let count = |x: &V| matches!(x, V::Integer(i) if *i >= 0);
    let (ok, want) = match k {
        "preset" | "data_root" | "preprocess_root" | "out" | "init" | "backbone" => {
            (matches!(x, V::String(_)), "a string")
        }
        "lr" | "weight_decay" => (matches!(x, V::Float(_) | V::Integer(_)), "a number"),
        "milestones" => (
            matches!(x, V::Array(a) if a.iter().all(count)),
            "a list of epochs",
        ),
        k if k.starts_with("no_") => (matches!(x, V::Boolean(_)), "true or false"),
        _ => (count(x), "a whole number, 0 or more"),
    };
    (!ok).then_some(want)
}

/// Refuses the flags `--resume` would ignore: a resumed run keeps its settings and may only
/// be given a new budget (`--max-steps`, `--epochs`).
fn check_resume_flags(a: &Args) -> Result<()> {
    let mut given: Vec<String> = [("--config", a.config.is_some()), ("--out", a.out.is_some())]
        .iter()
        .filter(|g| g.1)
        .map(|g| g.0.to_string())
        .collect();
    if let Value::Object(f) = flags(a)? {
        given.extend(
            f.keys()
                .filter(|k| !["max_steps", "epochs"].contains(&k.as_str()))
                .map(|k| format!("--{}", k.replace('_', "-"))),
        );
    }
    if !given.is_empty() {
        bail!(
            "--resume continues a run with its own settings (RUN/train.json); only --max-steps \
             and --epochs may change, but {} given",
            given.join(", ")
        );
    }
    Ok(())
}

/// A path made absolute (against the working directory), so that `train.json` still names
/// the same files when the run is resumed from elsewhere.
fn absolute(p: &std::path::Path) -> Result<PathBuf> {
    std::path::absolute(p)
        .with_context(|| format!("{}: cannot make the path absolute", p.display()))
}

/// The resolved settings of a run (saved as `RUN/train.json`).
fn resolve(a: &Args) -> Result<Value> {
    let mut v = json!({});
    if let Some(p) = &a.config {
        let text =
            std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?;
        let t: toml::Table =
            toml::from_str(&text).with_context(|| format!("{}: not valid TOML", p.display()))?;
        for (k, x) in &t {
            if !OPTIONS.contains(&k.as_str()) {
                bail!(
                    "{}: unknown option {k} (the options are {})",
                    p.display(),
                    OPTIONS.join(", ")
                );
            }
            if matches!(x, toml::Value::Float(f) if !f.is_finite()) {
                bail!("{}: option {k} is not a finite number", p.display());
            }
            if let Some(want) = type_error(k, x) {
                bail!("{}: option {k} must be {want}, got {x}", p.display());
            }
        }
        v = serde_json::to_value(t)
            .with_context(|| format!("{}: unsupported values", p.display()))?;
    }
    if let Value::Object(f) = flags(a)? {
        for (k, x) in f {
            v[k] = x;
        }
    }
    // Paths relative to the working directory are stored absolute.
    for k in ["data_root", "preprocess_root", "init"] {
        if let Some(p) = get::<Option<PathBuf>>(&v, k, None)? {
            v[k] = json!(absolute(&p)?);
        }
    }
    Ok(v)
}

/// The options given as flags, by their `--config` names (`--config` and `--out` aside).
fn flags(a: &Args) -> Result<Value> {
    for (flag, x) in [("--lr", a.lr), ("--weight-decay", a.weight_decay)] {
        // (JSON has no NaN: it would read as "not given".)
        if matches!(x, Some(x) if !x.is_finite()) {
            bail!("{flag} must be a finite number");
        }
    }
    let mut v = json!({});
    let mut set = |k: &str, x: Value| {
        if !x.is_null() {
            v[k] = x;
        }
    };
    set("preset", json!(a.preset.map(Preset::name)));
    set("data_root", json!(a.data_root));
    set("preprocess_root", json!(a.preprocess_root));
    set("init", json!(a.init));
    set("epochs", json!(a.epochs));
    set("batch_size", json!(a.batch_size));
    set("lr", json!(a.lr));
    set("weight_decay", json!(a.weight_decay));
    set("milestones", json!(a.milestones));
    set("max_steps", json!(a.max_steps));
    set("seed", json!(a.seed));
    set("backbone", json!(a.backbone));
    set("feature", json!(a.feature));
    set("frustum_size", json!(a.frustum_size));
    set("downscale", json!(a.downscale));
    set("checkpoint_every", json!(a.checkpoint_every));
    set("max_val_scenes", json!(a.max_val_scenes));
    for (k, on) in [
        ("no_ce_loss", a.no_ce_loss),
        ("no_sem_scal_loss", a.no_sem_scal_loss),
        ("no_geo_scal_loss", a.no_geo_scal_loss),
        ("no_fp_loss", a.no_fp_loss),
        ("no_relation_loss", a.no_relation_loss),
        ("no_context_prior", a.no_context_prior),
    ] {
        if on {
            v[k] = json!(true);
        }
    }
    Ok(v)
}

fn get<T: serde::de::DeserializeOwned>(v: &Value, k: &str, default: T) -> Result<T> {
    match v.get(k) {
        None | Some(Value::Null) => Ok(default),
        Some(x) => {
            serde_json::from_value(x.clone()).with_context(|| format!("option {k}: bad value {x}"))
        }
    }
}

fn backbone(name: &str) -> Result<Backbone> {
    Ok(
        match name
            .to_ascii_lowercase()
            .trim_start_matches("tf_efficientnet_")
            .trim_end_matches("_ns")
        {
            "b0" => Backbone::B0,
            "b1" => Backbone::B1,
            "b2" => Backbone::B2,
            "b3" => Backbone::B3,
            "b4" => Backbone::B4,
            "b5" => Backbone::B5,
            "b6" => Backbone::B6,
            "b7" => Backbone::B7,
            other => bail!("unknown backbone {other:?} (b0 .. b7)"),
        },
    )
}

/// Runs the command.
pub fn run(a: Args, ui: &Ui) -> Result<()> {
    let (settings, out, resuming) = match &a.resume {
        Some(dir) => {
            check_resume_flags(&a)?;
            let p = dir.join("train.json");
            let text =
                std::fs::read_to_string(&p).with_context(|| format!("reading {}", p.display()))?;
            let mut v: Value = serde_json::from_str(&text)
                .with_context(|| format!("{}: not JSON", p.display()))?;
            // A resumed run may be given a new budget.
            for (k, x) in [
                ("max_steps", json!(a.max_steps)),
                ("epochs", json!(a.epochs)),
            ] {
                if !x.is_null() {
                    v[k] = x;
                }
            }
            (v, dir.clone(), true)
        }
        None => {
            let v = resolve(&a)?;
            let out = a
                .out
                .clone()
                .or_else(|| get::<Option<PathBuf>>(&v, "out", None).ok().flatten());
            let out = out.context("--out RUN is required")?;
            if out.join("train.json").exists() {
                bail!(
                    "{} already holds a run; continue it with --resume {0} or choose another --out",
                    out.display()
                );
            }
            (v, out, false)
        }
    };
    let v = &settings;
    let preset: String = get(v, "preset", String::new())?;
    let dataset = match preset.as_str() {
        "nyu" => Dataset::Nyu,
        "kitti" => Dataset::Kitti,
        "" => bail!("--preset nyu|kitti is required"),
        p => bail!("unknown preset {p:?}"),
    };
    let root: PathBuf =
        get::<Option<PathBuf>>(v, "data_root", None)?.context("--data-root is required")?;
    let cache: Option<PathBuf> = get(v, "preprocess_root", None)?;
    let mut cfg = Config::preset(dataset);
    cfg.backbone = backbone(&get(v, "backbone", "b7".to_string())?)?;
    cfg.feature = get(v, "feature", cfg.feature)?;
    if get(v, "no_context_prior", false)? {
        cfg.context_prior = false;
    }
    let info = classes(dataset);
    let losses = Losses {
        ce: !get(v, "no_ce_loss", false)?,
        sem_scal: !get(v, "no_sem_scal_loss", false)?,
        geo_scal: !get(v, "no_geo_scal_loss", false)?,
        frustum: !get(v, "no_fp_loss", false)?,
        relation: !get(v, "no_relation_loss", false)? && cfg.context_prior,
    };
    let (lr, weight_decay): (f64, f64) = (get(v, "lr", 1e-4)?, get(v, "weight_decay", 1e-4)?);
    if lr.is_nan() || lr <= 0.0 {
        bail!("the learning rate must be positive, got {lr}");
    }
    if weight_decay.is_nan() || weight_decay < 0.0 {
        bail!("the weight decay must be zero or positive, got {weight_decay}");
    }
    let options = TrainOptions {
        adamw: AdamWConfig {
            lr,
            weight_decay,
            ..Default::default()
        },
        // The reference's MultiStepLR(milestones=[20], gamma=0.1).
        milestones: get(v, "milestones", vec![20])?,
        gamma: 0.1,
        losses,
        class_weights: info.weights.clone(),
        seed: get(v, "seed", 0)?,
    };
    let fit_opts = FitOptions {
        epochs: get(v, "epochs", 30)?,
        max_steps: get(v, "max_steps", None)?,
        max_seconds: None,
        batch_size: get(v, "batch_size", 1)?,
        seed: options.seed,
        checkpoint_every: get(v, "checkpoint_every", 100)?,
        max_val_scenes: get(v, "max_val_scenes", usize::MAX)?,
    };
    let sample_opts = SampleOptions {
        train: true,
        frustum_size: get(v, "frustum_size", 8)?,
        n_relations: cfg.n_relations,
        downscale: get(v, "downscale", 1)?,
    };
    // Every option is checked before anything is written (the run folder, train.json).
    sample_opts.validate(dataset)?;
    fit_opts.validate()?;
    cfg.validate()?;
    common::check_memory(&cfg, 16, "training")?;
    let train = Arc::new(
        SceneDataset::open(dataset, &root, "train", cache.as_deref(), sample_opts)
            .with_context(|| format!("opening the training split of {}", root.display()))?,
    );
    let val = SceneDataset::open(
        dataset,
        &root,
        "val",
        cache.as_deref(),
        SampleOptions {
            train: false,
            ..sample_opts
        },
    )
    .with_context(|| format!("opening the validation split of {}", root.display()))?;
    let device = common::device()?;
    let init: Option<PathBuf> = get(v, "init", None)?;
    let mut trainer = Trainer::new(&cfg, options, init.as_deref(), &device)?;
    let run = RunDir::create(&out)?;
    let state = if resuming {
        let s = run
            .resume(&mut trainer)
            .with_context(|| format!("resuming {}", out.display()))?;
        ui.info(format!(
            "resuming {} at step {} (epoch {})",
            out.display(),
            s.step,
            s.epoch
        ));
        s
    } else {
        write_json(&out.join("train.json"), v)?;
        RunState::default()
    };
    let total = fit_opts.max_steps.unwrap_or(usize::MAX).min(
        fit_opts
            .epochs
            .saturating_mul(train.len() / fit_opts.batch_size.max(1)),
    );
    let mut curves = Curves::new(out.clone(), ui, Some(total));
    let state = fit(
        &mut trainer,
        train,
        Some(&val),
        &info.names,
        &fit_opts,
        &run,
        state,
        &mut curves,
    )?;
    curves.finish();
    ui.info(format!(
        "the run is at step {} ({:.0} s of training); best validation mIoU {:.2} %; files in {}",
        state.step,
        state.train_seconds,
        100.0 * state.best_miou.max(0.0),
        out.display()
    ));
    Ok(())
}
