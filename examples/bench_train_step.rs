//! One training step of the demo model (B0, feature 16, NYUv2 geometry, all losses, the demo's
//! 160x120 images) on a synthetic room, timed by phase:
//! `cargo run --release --example bench_train_step [-- --dump batch.safetensors]`.
//!
//! `DOWNSCALE` (default 4, the demo's) sets the image downscaling, `LOSSES=ce` keeps only the
//! cross-entropy. `--dump F` also writes the batch (image, projection, masks, targets, frustum
//! data, relation matrices, class weights) so that `benches/torch_train_step.py` times the
//! PyTorch reference on the very same inputs.

use candle_core::Device;
use monoscene::classes::classes;
use monoscene::data::rng::Rng;
use monoscene::data::synthetic;
use monoscene::dataset::{SampleOptions, SceneDataset};
use monoscene::losses::Losses;
use monoscene::model::{Backbone, Config, Dataset};
use monoscene::optim::AdamWConfig;
use monoscene::train::{TrainOptions, Trainer};
use std::time::Instant;

/// The global allocator: mimalloc, which keeps freed memory for reuse (see `keep_freed_memory`).
#[global_allocator]
static ALLOC: mimalloc::MiMalloc = mimalloc::MiMalloc;

/// Tells mimalloc never to return freed memory to the kernel (`mi_option_purge_delay`, 15 in
/// mimalloc.h v2, set to -1): the forward allocates and frees the same large buffers layer after
/// layer, and fresh pages cost a page fault each.
fn keep_freed_memory() {
    const MI_OPTION_PURGE_DELAY: i32 = 15;
    // SAFETY: sets an integer option of the allocator; valid at any time.
    unsafe { libmimalloc_sys::mi_option_set(MI_OPTION_PURGE_DELAY, -1) }
}

fn main() -> anyhow::Result<()> {
    keep_freed_memory();
    let dir = std::env::temp_dir().join(format!("monoscene-bench-step-{}", std::process::id()));
    synthetic::write_split(&dir, "train", 2, 0)?;
    let ds: usize = std::env::var("DOWNSCALE")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(4);
    let opts = SampleOptions {
        train: true,
        frustum_size: 8,
        n_relations: 4,
        downscale: ds,
    };
    let data = SceneDataset::open(Dataset::Nyu, &dir, "train", None, opts)?;
    let cfg = Config {
        backbone: Backbone::B0,
        feature: 16,
        ..Config::nyu()
    };
    let losses = match std::env::var("LOSSES").as_deref() {
        Ok("ce") => Losses {
            sem_scal: false,
            geo_scal: false,
            frustum: false,
            relation: false,
            ..Losses::ALL
        },
        _ => Losses::ALL,
    };
    let to = TrainOptions {
        adamw: AdamWConfig::default(),
        milestones: vec![],
        gamma: 0.1,
        losses,
        class_weights: classes(Dataset::Nyu).weights,
        seed: 0,
    };
    let dev = Device::Cpu;
    let mut trainer = Trainer::new(&cfg, to, None, &dev)?;
    let t = Instant::now();
    let sample = data.sample(0, &mut Rng::new(0))?;
    let batch = sample.to_batch(&dev)?;
    let args: Vec<String> = std::env::args().collect();
    if let Some(path) = args
        .iter()
        .position(|a| a == "--dump")
        .and_then(|i| args.get(i + 1))
    {
        let need = |t: &Option<candle_core::Tensor>, what: &str| {
            t.clone()
                .ok_or_else(|| anyhow::anyhow!("the training sample has no {what}"))
        };
        let mut m = std::collections::HashMap::new();
        m.insert("img".to_string(), batch.img.clone());
        m.insert(
            "projected_pix_1".into(),
            batch.projected_pix(1).expect("scale 1").clone(),
        );
        m.insert(
            "fov_mask_1".into(),
            batch.fov_mask(1).expect("scale 1").clone(),
        );
        m.insert("target".into(), need(&batch.target, "target")?);
        m.insert("frustum_ids".into(), need(&batch.frustum_ids, "frustums")?);
        m.insert(
            "frustums_class_dists".into(),
            need(&batch.frustums_class_dists, "frustum classes")?,
        );
        m.insert(
            "CP_mega_matrix".into(),
            need(&batch.cp_matrices, "relations")?,
        );
        m.insert(
            "class_weights".into(),
            candle_core::Tensor::new(classes(Dataset::Nyu).weights.as_slice(), &dev)?,
        );
        candle_core::safetensors::save(&m, path)?;
        println!(
            "{{\"dump\": \"{path}\", \"frustums\": {}}}",
            batch.n_frustums
        );
    }
    println!(
        "{{\"phase\": \"data\", \"ms\": {:.1}}}",
        t.elapsed().as_secs_f64() * 1e3
    );
    for _ in 0..3 {
        let t = Instant::now();
        let pix = batch.projected_pix(1).expect("scale 1");
        let fov = batch.fov_mask(1).expect("scale 1");
        let out = trainer.model().forward_t(&batch.img, pix, fov, true)?;
        let tm = t.elapsed().as_secs_f64();
        drop(out);
        println!(
            "{{\"phase\": \"model forward (train mode)\", \"ms\": {:.0}}}",
            tm * 1e3
        );
        let t = Instant::now();
        let (terms, _) = trainer.losses(&batch)?;
        let tf = t.elapsed().as_secs_f64();
        let t = Instant::now();
        let grads = terms.total.backward()?;
        let tb = t.elapsed().as_secs_f64();
        drop(grads);
        let t = Instant::now();
        trainer.step(&batch)?;
        let ts = t.elapsed().as_secs_f64();
        println!("{{\"phase\": \"forward+losses\", \"ms\": {:.0}}} {{\"phase\": \"backward\", \"ms\": {:.0}}} {{\"phase\": \"full step\", \"ms\": {:.0}}}", tf * 1e3, tb * 1e3, ts * 1e3);
    }
    let _ = std::fs::remove_dir_all(&dir);
    Ok(())
}
