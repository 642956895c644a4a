//! Data-parallel training with ranks as threads ([`ThreadGroup`]) against one process with the
//! same global batch, on generated rooms: the losses of every step, the validation metrics,
//! the final weights and batch-norm running statistics; validation sharded over the ranks;
//! only rank 0 writes. Drop-connect is on: its masks are keyed by the samples, so the ranks
//! draw those of one process (unkeyed draws move the first loss by 2e-3).
//!
//! Two ranks compute each scene's forward alone and sum in another order than one process
//! does, so their results differ from it by rounding, which this network amplifies (batch
//! norm over the few values of its deepest 2D features, and AdamW, which moves each weight by
//! about `lr * sign(g)`, whatever the size of `g`). The first step's losses, from equal
//! weights, agree to 1e-5; what follows is held to five times the distance between two of the
//! kernels' own instruction sets in one process (validation IoU, a count of voxels, to 0.1
//! points).

use candle_core::{Device, Tensor};
use monoscene::data::synthetic;
use monoscene::dataset::{SampleOptions, SceneDataset};
use monoscene::demo::{demo_config, sample_options, train_options};
use monoscene::fit::{fit, validate, FitData, FitOptions, RunDir, RunState, Silent};
use monoscene::model::dist::{with_group, Collective, ThreadGroup};
use monoscene::model::ops::{with_isa, Isa};
use monoscene::model::{Config, Dataset};
use monoscene::train::Trainer;
use std::collections::HashMap;
use std::path::Path;
use std::sync::Arc;

const DOWNSCALE: usize = 8;
const STEPS: usize = 3;

struct Data {
    train: Arc<SceneDataset>,
    val: SceneDataset,
    cfg: Config,
}

fn data(root: &Path) -> Data {
    synthetic::write_split(root, "train", 4, 21).unwrap();
    synthetic::write_split(root, "test", 3, 22).unwrap();
    let opts = sample_options(DOWNSCALE);
    let train = SceneDataset::open(Dataset::Nyu, root, "train", None, opts).unwrap();
    let eval = SampleOptions {
        train: false,
        ..opts
    };
    let val = SceneDataset::open(Dataset::Nyu, root, "test", None, eval).unwrap();
    // Drop-connect on: its masks are keyed by the samples, so both runs draw the same.
    let cfg = Config {
        image_downscale: DOWNSCALE,
        drop_connect_rate: 0.3,
        ..demo_config()
    };
    Data {
        train: Arc::new(train),
        val,
        cfg,
    }
}

fn trainer(d: &Data) -> Trainer {
    let mut options = train_options(5);
    options.adamw.lr = 1e-4;
    Trainer::new(&d.cfg, options, None, &Device::Cpu).unwrap()
}

/// [`STEPS`] steps of batch 2 into `out`, in `group` when given, on the kernels of `isa`.
fn run(d: &Data, out: &Path, group: Option<Arc<dyn Collective>>, isa: Isa) -> RunState {
    let body = || {
        let mut trainer = trainer(d);
        let fit_opts = FitOptions {
            epochs: 2,
            max_steps: Some(STEPS),
            max_seconds: None,
            batch_size: 2,
            accumulate: 1,
            seed: 9,
            checkpoint_every: 100,
            max_val_scenes: 3,
            memory_report: false,
        };
        let data = FitData {
            train: d.train.clone(),
            val: Some(&d.val),
            class_names: &monoscene::classes::classes(Dataset::Nyu).names,
        };
        let run = RunDir::create(out).unwrap();
        fit(
            &mut trainer,
            data,
            &fit_opts,
            &run,
            RunState::default(),
            &mut Silent,
        )
        .unwrap()
    };
    with_isa(isa, || match group {
        Some(g) => with_group(g, body),
        None => body(),
    })
    .unwrap()
}

/// Runs `f(rank handle)` on two thread ranks; their results in rank order.
fn on_two_ranks<R: Send>(f: impl Fn(Arc<dyn Collective>) -> R + Sync) -> Vec<R> {
    ThreadGroup::run(2, |g| f(Arc::new(g)))
}

fn records(dir: &Path, key: &str) -> Vec<f64> {
    std::fs::read_to_string(dir.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap())
        .filter_map(|r| r[key].as_f64())
        .collect()
}

/// The relative L2 distances of the weights and of the running statistics of two checkpoints.
fn distances(a: &Path, b: &Path) -> (f64, f64) {
    let load = |p: &Path| -> HashMap<String, Vec<f32>> {
        candle_core::safetensors::load(p.join("checkpoint.safetensors"), &Device::Cpu)
            .unwrap()
            .into_iter()
            .map(|(k, t): (String, Tensor)| {
                let v = t.to_dtype(candle_core::DType::F32).unwrap();
                (k, v.flatten_all().unwrap().to_vec1().unwrap())
            })
            .collect()
    };
    let (x, y) = (load(a), load(b));
    assert_eq!(x.len(), y.len());
    // [weights, running statistics] of (squared difference, squared norm).
    let mut acc = [[0f64; 2]; 2];
    for (k, p) in &x {
        if k.starts_with("optimizer.") {
            continue;
        }
        let stats = k.ends_with("running_mean") || k.ends_with("running_var");
        let a = &mut acc[stats as usize];
        for (u, v) in p.iter().zip(&y[k]) {
            a[0] += ((u - v) as f64).powi(2);
            a[1] += (*u as f64).powi(2);
        }
    }
    let rel = |a: [f64; 2]| (a[0] / a[1]).sqrt();
    (rel(acc[0]), rel(acc[1]))
}

#[test]
fn two_thread_ranks_train_as_one_process() {
    let tmp = tempfile::tempdir().unwrap();
    let d = data(&tmp.path().join("rooms"));
    let best = Isa::detected();
    let (single, generic) = (tmp.path().join("single"), tmp.path().join("generic"));
    let one = run(&d, &single, None, best);
    run(&d, &generic, None, Isa::Generic);
    let dirs = [tmp.path().join("rank0"), tmp.path().join("rank1")];
    let states = on_two_ranks(|g| {
        let dir = &dirs[g.rank()];
        run(&d, dir, Some(g), best)
    });
    for st in &states {
        assert_eq!((st.step, st.epoch), (one.step, one.epoch));
    }
    // Rank 1 wrote nothing of the run.
    assert!(!dirs[1].join("metrics.jsonl").exists());
    assert!(!dirs[1].join("checkpoint.safetensors").exists());

    for key in ["loss", "iou", "miou"] {
        let (a, b, o) = (
            records(&single, key),
            records(&dirs[0], key),
            records(&generic, key),
        );
        assert_eq!((a.len(), b.len()), (o.len(), o.len()), "{key}");
        assert!(!a.is_empty(), "{key}");
        for (i, ((x, y), z)) in a.iter().zip(&b).zip(&o).enumerate() {
            // Validation scores are counts of voxels, a few of which a rounding flips: to
            // 0.1 points of IoU.
            let tol = match (key, i) {
                ("loss", 0) => 1e-5 * x.abs(),
                ("loss", _) => (5.0 * (z - x).abs()).max(1e-5 * x.abs()),
                _ => 1e-3,
            };
            assert!(
                (x - y).abs() <= tol,
                "{key} {i}: {x} alone, {y} on two ranks ({z} on the generic kernels)"
            );
        }
    }
    let (w, s) = distances(&single, &dirs[0]);
    let (wg, sg) = distances(&single, &generic);
    eprintln!(
        "relative L2 from one process: two ranks weights {w:.2e}, statistics {s:.2e}; \
         the generic kernels {wg:.2e}, {sg:.2e}"
    );
    assert!(
        w <= 5.0 * wg.max(1e-7),
        "weights {w:.2e}, the kernels' spread {wg:.2e}"
    );
    assert!(
        s <= 5.0 * sg.max(1e-7),
        "statistics {s:.2e}, the kernels' spread {sg:.2e}"
    );
}

/// Validation on two ranks scores each scene once, on one rank, and both hold the counts of
/// the whole set: the metrics of one process, exactly.
#[test]
fn sharded_validation_counts_every_scene_once() {
    let tmp = tempfile::tempdir().unwrap();
    let d = data(&tmp.path().join("rooms"));
    let names = monoscene::classes::classes(Dataset::Nyu).names;
    let one = validate(&trainer(&d), &d.val, usize::MAX, &names).unwrap();
    let ranks = on_two_ranks(|g| {
        with_group(g, || {
            validate(&trainer(&d), &d.val, usize::MAX, &names).unwrap()
        })
    });
    assert_eq!(one.batches(), 3);
    for m in &ranks {
        assert_eq!(m.counts(), one.counts());
    }
}
