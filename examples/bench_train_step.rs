//! One training step of the demo model (B0, feature 16, NYUv2 geometry, all losses) on a
//! synthetic room, timed by phase: `cargo run --release --example bench_train_step`.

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

fn main() -> anyhow::Result<()> {
    let dir = std::env::temp_dir().join(format!("monoscene-bench-step-{}", std::process::id()));
    synthetic::write_split(&dir, "train", 2, 0)?;
    let ds: usize = std::env::var("DOWNSCALE")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(2);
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
