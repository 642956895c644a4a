//! `monoscene convert`: an official Lightning checkpoint to safetensors.

use crate::common::Ui;
use anyhow::{Context, Result};
use monoscene::model::weights::WeightFile;
use monoscene::model::MonoScene;
use std::path::PathBuf;

/// Arguments of `monoscene convert`.
#[derive(clap::Args)]
pub struct Args {
    /// The checkpoint (`.ckpt`, or `.safetensors` to re-stamp its config).
    #[arg(long)]
    checkpoint: PathBuf,
    /// The safetensors file to write.
    #[arg(long)]
    out: PathBuf,
}

/// Runs the command.
pub fn run(a: Args, ui: &Ui) -> Result<()> {
    crate::output::check_destination(&a.out)?;
    let (file, cfg) = crate::common::open_checkpoint(&a.checkpoint, None, ui)?;
    // Check every key and shape against the network before writing anything.
    let file = {
        let device = candle_core::Device::Cpu;
        let check = WeightFile::open(&a.checkpoint)?;
        MonoScene::load_with_config(check, &cfg, &device)
            .with_context(|| format!("checking {}", a.checkpoint.display()))?;
        file
    };
    if let Some(dir) = a.out.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    file.save_safetensors(&a.out, Some(&cfg))
        .with_context(|| format!("writing {}", a.out.display()))?;
    ui.info(format!(
        "wrote {} ({} tensors, {} preset, {:?} backbone, feature {})",
        a.out.display(),
        file.shapes().len(),
        cfg.dataset.name(),
        cfg.backbone,
        cfg.feature
    ));
    Ok(())
}
