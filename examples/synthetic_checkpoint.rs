//! Writes the official NYUv2, SemanticKITTI or KITTI-360 network (B7) with the reference's synthetic
//! weights as a safetensors checkpoint, e.g. to time `monoscene predict` end to end:
//! `cargo run --release --example synthetic_checkpoint -- nyu /tmp/nyu_synth.safetensors`.
//! `nyu-small` is the NYUv2 network on B0 with 8 features, for quick tests.

use candle_core::{DType, Device};
use candle_nn::{VarBuilder, VarMap};
use monoscene::model::weights::synthetic_tensor;
use monoscene::model::{Config, MonoScene};
use monoscene::train::save_weights;

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let cfg = match args.get(1).map(String::as_str) {
        Some("nyu") => Config::nyu(),
        Some("kitti") => Config::kitti(),
        Some("kitti360") => Config::kitti360(),
        Some("nyu-small") => Config {
            backbone: monoscene::model::Backbone::B0,
            feature: 8,
            ..Config::nyu()
        },
        _ => anyhow::bail!(
            "usage: synthetic_checkpoint nyu|kitti|kitti360|nyu-small OUT.safetensors"
        ),
    };
    let out = args
        .get(2)
        .ok_or_else(|| anyhow::anyhow!("missing OUT.safetensors"))?;
    let dev = Device::Cpu;
    let vm = VarMap::new();
    MonoScene::new(&cfg, VarBuilder::from_varmap(&vm, DType::F32, &dev))?;
    {
        let data = vm.data().lock().map_err(|_| anyhow::anyhow!("poisoned"))?;
        for (k, v) in data.iter() {
            v.set(&synthetic_tensor(k, v.shape().clone(), DType::F32, &dev)?)?;
        }
    }
    save_weights(&vm, &cfg, std::path::Path::new(out))?;
    println!("{out}");
    Ok(())
}
