//! Data-parallel training with ranks as threads ([`ThreadGroup`]) against one process with the
//! same global batch, on generated rooms: the losses of every step, the validation metrics and
//! every tensor of the last checkpoint (weights, batch-norm running statistics, optimizer
//! moments); validation sharded over the ranks; only rank 0 writes. Drop-connect is on: its
//! masks are keyed by the samples, so the ranks draw those of one process.
//!
//! With one scene per rank the two are equal to the bit (on the CPU's best kernel path here;
//! `ops::conv`'s unit tests take every path): each kernel computes a sample as in a batch of
//! one, every sum over a batch adds the samples' parts in sample order, and the ranks add
//! theirs in rank order. Anything less would not
//! do: AdamW moves each weight by about `lr * sign(g)` however small `g`, so a last-bit
//! difference in a near-zero gradient moves the weights by 1e-3 (relative L2) in three steps.

use candle_core::Device;
use monoscene::data::synthetic;
use monoscene::dataset::{SampleOptions, SceneDataset};
use monoscene::demo::{demo_config, sample_options, train_options};
use monoscene::fit::{fit, validate, FitData, FitOptions, RunDir, RunState, Silent};
use monoscene::model::dist::{with_group, Collective, ThreadGroup};
use monoscene::model::ops::{with_isa, Isa};
use monoscene::model::{Config, Dataset};
use monoscene::train::Trainer;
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

/// [`STEPS`] steps of global batch `batch` into `out`, in `group` when given, on the kernels of
/// `isa`.
fn run(
    d: &Data,
    out: &Path,
    batch: usize,
    group: Option<Arc<dyn Collective>>,
    isa: Isa,
) -> RunState {
    let body = || {
        let mut trainer = trainer(d);
        let fit_opts = FitOptions {
            epochs: STEPS,
            max_steps: Some(STEPS),
            max_seconds: None,
            batch_size: batch,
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

/// Every tensor of the checkpoint in `dir`, by name, as its bytes.
fn checkpoint(dir: &Path) -> Vec<(String, Vec<u8>)> {
    let mut all: Vec<(String, Vec<u8>)> =
        candle_core::safetensors::load(dir.join("checkpoint.safetensors"), &Device::Cpu)
            .unwrap()
            .into_iter()
            .map(|(k, t)| {
                let bytes = t
                    .flatten_all()
                    .unwrap()
                    .to_dtype(candle_core::DType::F32)
                    .unwrap()
                    .to_vec1::<f32>()
                    .unwrap()
                    .iter()
                    .flat_map(|v| v.to_le_bytes())
                    .collect();
                (k, bytes)
            })
            .collect();
    all.sort();
    all
}

/// `ranks` thread ranks with one scene each against one process with their global batch.
fn ranks_equal_one_process(d: &Data, tmp: &Path, ranks: usize, isa: Isa) {
    let single = tmp.join(format!("single-{ranks}-{isa:?}"));
    let one = run(d, &single, ranks, None, isa);
    let dirs: Vec<_> = (0..ranks)
        .map(|r| tmp.join(format!("rank{r}-of-{ranks}-{isa:?}")))
        .collect();
    let states = ThreadGroup::run(ranks, |g| {
        let dir = &dirs[g.rank()];
        run(d, dir, ranks, Some(Arc::new(g)), isa)
    });
    for st in &states {
        assert_eq!((st.step, st.epoch), (one.step, one.epoch));
    }
    assert_eq!(one.step, STEPS);
    // The other ranks wrote nothing of the run.
    for dir in &dirs[1..] {
        assert!(!dir.join("metrics.jsonl").exists());
        assert!(!dir.join("checkpoint.safetensors").exists());
    }
    for key in ["loss", "iou", "miou"] {
        let (a, b) = (records(&single, key), records(&dirs[0], key));
        assert!(!a.is_empty(), "{key}");
        assert_eq!(a, b, "{key} on {ranks} ranks, {isa:?} kernels");
    }
    let (a, b) = (checkpoint(&single), checkpoint(&dirs[0]));
    assert!(a.iter().any(|(k, _)| k.ends_with("running_var")));
    assert!(a.iter().any(|(k, _)| k.starts_with("optimizer.")));
    assert_eq!(a.len(), b.len());
    for ((k, x), (l, y)) in a.iter().zip(&b) {
        assert_eq!(k, l);
        assert!(x == y, "{k} differs on {ranks} ranks, {isa:?} kernels");
    }
    eprintln!(
        "{ranks} ranks, {isa:?} kernels: {STEPS} steps, {} tensors equal to the bit",
        a.len()
    );
}

#[test]
fn thread_ranks_train_as_one_process_to_the_bit() {
    let tmp = tempfile::tempdir().unwrap();
    let d = data(&tmp.path().join("rooms"));
    for ranks in [2, 3] {
        ranks_equal_one_process(&d, tmp.path(), ranks, Isa::detected());
    }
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
