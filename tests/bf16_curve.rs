//! Mixed-precision training against f32 on the demo: the first 100 steps of the demo's training
//! (its 48 synthetic rooms, its model, options and data order), once with f32 convolutions and
//! once with bf16 products (`TrainOptions::precision`), and the two loss curves compared (with,
//! for scale, f32 once more with recomputation, whose gradients differ by rounding only).
//!
//! Minutes of work, so ignored by default:
//! `cargo test --release --test bf16_curve -- --ignored --nocapture`
//! (on a CPU without AVX512-BF16 it says so and passes: bf16 runs as f32 there).

use candle_core::Device;
use monoscene::dataset::SceneDataset;
use monoscene::demo::{demo_config, sample_options, train_options};
use monoscene::fit::{fit, FitOptions, Observer, RunDir, RunState};
use monoscene::model::ops::{bf16_available, Precision};
use monoscene::model::recompute::Checkpointing;
use monoscene::model::Dataset;
use monoscene::train::{StepLosses, Trainer};
use std::sync::Arc;

const STEPS: usize = 100;
/// Steps per point of the compared curves. A single step's loss follows the room drawn and,
/// from the second step on, the sign of AdamW's first updates of near-zero gradients, which
/// rounding flips: f32 with recomputation (gradients equal to rounding) leaves f32's steps
/// by as much as bf16 does. So the curves are compared as means over windows of steps.
const WINDOW: usize = 25;

/// The losses of every step.
struct Record(Vec<f64>);
impl Observer for Record {
    fn step(&mut self, _: &RunState, _: f64, losses: &StepLosses) {
        self.0.push(losses.total);
    }
}

fn curve(
    train: &Arc<SceneDataset>,
    names: &[String],
    run: &RunDir,
    p: Precision,
    checkpointing: Checkpointing,
) -> Vec<f64> {
    let options = monoscene::train::TrainOptions {
        precision: p,
        checkpointing,
        ..train_options(0)
    };
    let mut trainer = Trainer::new(&demo_config(), options, None, &Device::Cpu).unwrap();
    let opts = FitOptions {
        epochs: usize::MAX,
        max_steps: Some(STEPS),
        max_seconds: None,
        batch_size: 1,
        accumulate: 1,
        seed: 0,
        checkpoint_every: STEPS,
        max_val_scenes: 0,
        memory_report: false,
    };
    let mut rec = Record(Vec::new());
    let t = std::time::Instant::now();
    fit(
        &mut trainer,
        train.clone(),
        None,
        names,
        &opts,
        run,
        RunState::default(),
        &mut rec,
    )
    .unwrap();
    let secs = t.elapsed().as_secs_f64();
    eprintln!("{p:?}, checkpointing {checkpointing}: {STEPS} steps in {secs:.1} s");
    rec.0
}

#[test]
#[ignore = "minutes: 3 x 100 demo training steps; see the file's docs"]
fn bf16_training_follows_the_f32_loss_curve() {
    if !bf16_available() {
        eprintln!("SKIPPED: this CPU (or MONOSCENE_ISA) has no AVX512-BF16; bf16 runs as f32");
        return;
    }
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("data");
    // The demo's training rooms (`monoscene demo`'s defaults: 48 rooms, seed 0, downscale 4).
    monoscene::data::synthetic::write_split(&root, "train", 48, 0).unwrap();
    let train = Arc::new(
        SceneDataset::open(
            Dataset::Nyu,
            &root,
            "train",
            Some(&tmp.path().join("cache")),
            sample_options(4),
        )
        .unwrap(),
    );
    let names = monoscene::classes::classes(Dataset::Nyu).names;
    let run = |name: &str| RunDir::create(&tmp.path().join(name)).unwrap();
    let off = Checkpointing::Off;
    let f32 = curve(&train, &names, &run("f32"), Precision::F32, off);
    let bf16 = curve(&train, &names, &run("bf16"), Precision::Bf16, off);
    // A reference for the spread: f32 again, its gradients changed by rounding only.
    let again = curve(
        &train,
        &names,
        &run("again"),
        Precision::F32,
        Checkpointing::Blocks,
    );
    assert_eq!((f32.len(), bf16.len()), (STEPS, STEPS));
    assert_ne!(f32, bf16, "bf16 gave f32's losses to the bit");
    for (i, ((a, b), c)) in f32.iter().zip(&bf16).zip(&again).enumerate() {
        eprintln!(
            "step {:3}: f32 {a:.4}  bf16 {b:.4}  f32 recomputed {c:.4}",
            i + 1
        );
    }
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    let (mut worst, mut spread) = (0f64, 0f64);
    for (i, a) in f32.chunks(WINDOW).enumerate() {
        let at = |v: &[f64]| mean(&v[i * WINDOW..(i * WINDOW + WINDOW).min(v.len())]);
        let (a, b, c) = (mean(a), at(&bf16), at(&again));
        worst = worst.max((b - a).abs() / a);
        spread = spread.max((c - a).abs() / a);
        eprintln!(
            "steps {:3}-{:3}: f32 {a:.4}  bf16 {b:.4} ({:+.2} %)  f32 recomputed {c:.4} ({:+.2} %)",
            i * WINDOW + 1,
            (i + 1) * WINDOW,
            100.0 * (b - a) / a,
            100.0 * (c - a) / a
        );
    }
    eprintln!(
        "largest difference of the {WINDOW}-step means: bf16 {:.2} %, f32 recomputed {:.2} %",
        100.0 * worst,
        100.0 * spread
    );
    assert!(
        worst <= 0.02,
        "the bf16 loss curve leaves f32's by {:.2} %",
        100.0 * worst
    );
}
