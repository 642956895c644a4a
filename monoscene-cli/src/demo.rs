//! `monoscene demo`: the embedded default. Generates synthetic rooms in the NYUv2 format,
//! trains a small MonoScene from scratch on the CPU for a few minutes (validating on rooms of
//! its own after every epoch), evaluates the best validation checkpoint on held-out rooms
//! against two trivial baselines, predicts one held-out room and renders it beside its ground
//! truth.

use crate::common::{self, Ui};
use crate::curves::Curves;
use crate::output::write_json;
use crate::predict::{render_grid, write_outputs};
use crate::render::{save_png, side_by_side};
use anyhow::{bail, Context, Result};
use monoscene::classes::classes;
use monoscene::data::nyu::NyuDataset;
use monoscene::data::rng::Rng;
use monoscene::data::synthetic;
use monoscene::dataset::{SampleOptions, SceneDataset};
use monoscene::fit::{fit, FitOptions, RunDir, RunState};
use monoscene::infer::{predict, score, Prediction};
use monoscene::losses::{Losses, Scope, SscMetrics};
use monoscene::model::{Backbone, Config, Dataset, MonoScene};
use monoscene::optim::AdamWConfig;
use monoscene::train::{TrainOptions, Trainer};
use serde_json::json;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Instant;

/// Arguments of `monoscene demo`.
#[derive(clap::Args)]
pub struct Args {
    /// Output folder.
    #[arg(long, default_value = "monoscene-demo")]
    out: PathBuf,
    /// Training time budget in minutes.
    #[arg(long, default_value_t = 5.0)]
    minutes: f64,
    /// Synthetic training rooms.
    #[arg(long, default_value_t = 48)]
    train_scenes: usize,
    /// Synthetic held-out rooms.
    #[arg(long, default_value_t = 8)]
    test_scenes: usize,
    /// Image downscaling for speed (4: 160x120 instead of 640x480).
    #[arg(long, default_value_t = 4)]
    downscale: usize,
    /// Seed of the rooms, the initialisation and the data order.
    #[arg(long, default_value_t = 0)]
    seed: u64,
}

/// Synthetic validation rooms (checkpoint selection).
const VAL_SCENES: usize = 2;

/// The small model the demo trains: B0 backbone, 16 features, NYUv2 geometry, CRP on.
pub fn demo_config() -> Config {
    Config {
        backbone: Backbone::B0,
        feature: 16,
        ..Config::nyu()
    }
}

fn summary_of(m: &SscMetrics) -> serde_json::Value {
    match m.stats(Scope::Whole) {
        Some(s) => json!({"iou": s.iou, "miou": s.miou}),
        None => json!({"iou": 0.0, "miou": 0.0}),
    }
}

/// Runs the command.
pub fn run(a: Args, ui: &Ui) -> Result<()> {
    if !(a.minutes.is_finite() && a.minutes > 0.0) {
        bail!("--minutes must be a positive number, got {}", a.minutes);
    }
    if a.train_scenes == 0 || a.test_scenes == 0 {
        bail!("--train-scenes and --test-scenes must be at least 1");
    }
    if a.downscale == 0 {
        bail!("--downscale must be 1 (full resolution) or more, got 0");
    }
    let device = common::device()?;
    common::out_dir(&a.out)?;
    // The rooms and their caches are regenerated: a previous demo's (more, or other) rooms
    // must not stay in the splits.
    for d in ["data", "data-val", "cache", "cache-val"] {
        let p = a.out.join(d);
        if p.exists() {
            std::fs::remove_dir_all(&p).with_context(|| format!("removing {}", p.display()))?;
        }
    }
    let data_root = a.out.join("data");
    let t = Instant::now();
    synthetic::write_split(&data_root, "train", a.train_scenes, a.seed)
        .with_context(|| format!("writing synthetic rooms into {}", data_root.display()))?;
    synthetic::write_split(
        &data_root,
        "test",
        a.test_scenes,
        a.seed.wrapping_add(1_000_003),
    )
    .with_context(|| format!("writing synthetic rooms into {}", data_root.display()))?;
    // Validation rooms of their own: they pick the checkpoint that is evaluated, so they are
    // neither trained on nor part of the held-out score.
    let val_root = a.out.join("data-val");
    synthetic::write_split(
        &val_root,
        "test",
        VAL_SCENES,
        a.seed.wrapping_add(2_000_003),
    )
    .with_context(|| format!("writing synthetic rooms into {}", val_root.display()))?;
    ui.info(format!(
        "generated {} training, {VAL_SCENES} validation and {} held-out rooms in {} ({:.1} s)",
        a.train_scenes,
        a.test_scenes,
        data_root.display(),
        t.elapsed().as_secs_f64()
    ));

    let cfg = demo_config();
    let info = classes(Dataset::Nyu);
    let opts = SampleOptions {
        train: true,
        frustum_size: 8,
        n_relations: cfg.n_relations,
        downscale: a.downscale,
    };
    let cache = a.out.join("cache");
    let train = Arc::new(SceneDataset::open(
        Dataset::Nyu,
        &data_root,
        "train",
        Some(&cache),
        opts,
    )?);
    let test = SceneDataset::open(
        Dataset::Nyu,
        &data_root,
        "test",
        Some(&cache),
        SampleOptions {
            train: false,
            ..opts
        },
    )?;
    let val = SceneDataset::open(
        Dataset::Nyu,
        &val_root,
        "test",
        Some(&a.out.join("cache-val")),
        SampleOptions {
            train: false,
            ..opts
        },
    )?;
    let options = TrainOptions {
        adamw: AdamWConfig {
            lr: 2e-3,
            ..Default::default()
        },
        // A high rate for the first epoch, then a tenth of it (a constant 2e-3 degrades after
        // the first epoch on these rooms).
        milestones: vec![1],
        gamma: 0.1,
        losses: Losses::ALL,
        class_weights: info.weights.clone(),
        seed: a.seed,
    };
    let mut trainer = Trainer::new(&cfg, options, None, &device)?;
    let run = RunDir::create(&a.out.join("run"))?;
    let fit_opts = FitOptions {
        epochs: usize::MAX,
        max_steps: None,
        max_seconds: Some(a.minutes * 60.0),
        batch_size: 1,
        seed: a.seed,
        checkpoint_every: 50,
        max_val_scenes: VAL_SCENES,
    };
    ui.info(format!(
        "training a {:?} / feature {} MonoScene for {:.1} min on the CPU...",
        cfg.backbone, cfg.feature, a.minutes
    ));
    let mut curves = Curves::new(run.dir.clone(), ui, None);
    let state = fit(
        &mut trainer,
        train.clone(),
        Some(&val),
        &info.names,
        &fit_opts,
        &run,
        RunState::default(),
        &mut curves,
    )?;
    curves.finish();

    // Held-out evaluation against the baselines, of the checkpoint with the best validation
    // mIoU (the last weights when no validation ran).
    let best;
    let model = if run.best().exists() {
        best = MonoScene::load(run.best(), &device)
            .with_context(|| format!("loading {}", run.best().display()))?;
        ui.info(format!(
            "evaluating {} (validation mIoU {:.3})",
            run.best().display(),
            state.best_miou
        ));
        &best
    } else {
        trainer.model()
    };
    let pb = ui.bar(test.len(), "eval");
    let mut model_m = SscMetrics::with_class_names(info.names.clone());
    let mut empty_m = SscMetrics::with_class_names(info.names.clone());
    let mut major_m = SscMetrics::with_class_names(info.names.clone());
    let majority = majority_grid(&train, cfg.n_classes)?;
    let mut rng = Rng::new(0);
    let mut first: Option<(monoscene::data::Sample, Prediction)> = None;
    for i in 0..test.len() {
        let sample = test.sample(i, &mut rng)?;
        let pred = predict(model, &sample, &device)?;
        score(&mut model_m, &pred, &sample)?;
        let n = pred.labels.len();
        let empty = Prediction {
            labels: vec![0; n],
            ..pred.clone()
        };
        score(&mut empty_m, &empty, &sample)?;
        let major = Prediction {
            labels: majority.clone(),
            ..pred.clone()
        };
        score(&mut major_m, &major, &sample)?;
        if first.is_none() {
            first = Some((sample, pred));
        }
        pb.inc(1);
    }
    pb.finish_and_clear();
    let mut files = vec![
        run.last(),
        run.best(),
        run.metrics(),
        run.dir.join("curves.png"),
    ];
    if let Some((sample, pred)) = &first {
        let origin = test.grid_origin(0)?;
        let stem = test.name(0);
        files.extend(write_outputs(
            Dataset::Nyu,
            sample,
            origin,
            pred,
            &a.out,
            &stem,
            false,
        )?);
        if let Some(gt) = &sample.target {
            let p = render_grid(Dataset::Nyu, sample, origin, &pred.labels, pred.dims)?;
            let g = render_grid(Dataset::Nyu, sample, origin, gt.as_slice(), pred.dims)?;
            let both = a.out.join(format!("{stem}.prediction_vs_truth.png"));
            save_png(&side_by_side(&p, &g), &both)?;
            files.push(both);
        }
    }
    println!("{model_m}");
    let summary = json!({
        "model": summary_of(&model_m),
        "baseline_empty": summary_of(&empty_m),
        "baseline_majority": summary_of(&major_m),
        "train_seconds": state.train_seconds,
        "steps": state.step,
        "files": files.iter().map(|f| f.display().to_string()).collect::<Vec<_>>(),
    });
    let sp = a.out.join("summary.json");
    write_json(&sp, &summary)?;
    println!(
        "model IoU {:.3} mIoU {:.3} | all-empty IoU {:.3} mIoU {:.3} | per-voxel majority IoU {:.3} mIoU {:.3} ({} steps, {:.0} s)",
        summary["model"]["iou"].as_f64().unwrap_or(0.0),
        summary["model"]["miou"].as_f64().unwrap_or(0.0),
        summary["baseline_empty"]["iou"].as_f64().unwrap_or(0.0),
        summary["baseline_empty"]["miou"].as_f64().unwrap_or(0.0),
        summary["baseline_majority"]["iou"].as_f64().unwrap_or(0.0),
        summary["baseline_majority"]["miou"].as_f64().unwrap_or(0.0),
        state.step,
        state.train_seconds
    );
    println!("summary: {}", sp.display());
    for f in &files {
        println!("{}", f.display());
    }
    Ok(())
}

/// The most frequent known class of each voxel over the training rooms (0 where none is known).
fn majority_grid(train: &SceneDataset, n_classes: usize) -> Result<Vec<u8>> {
    let d: &NyuDataset = train
        .nyu()
        .context("the demo trains on NYUv2-format rooms")?;
    let mut counts: Vec<u32> = Vec::new();
    for i in 0..d.len() {
        let t = d.targets(i)?.target_1_4;
        let s = t.as_slice();
        if counts.is_empty() {
            counts = vec![0; s.len() * n_classes];
        }
        for (v, &l) in s.iter().enumerate() {
            if (l as usize) < n_classes {
                counts[v * n_classes + l as usize] += 1;
            }
        }
    }
    Ok(counts
        .chunks(n_classes.max(1))
        .map(|c| {
            c.iter()
                .enumerate()
                .max_by_key(|(k, n)| (**n, std::cmp::Reverse(*k)))
                .map_or(0, |(k, _)| k as u8)
        })
        .collect())
}
