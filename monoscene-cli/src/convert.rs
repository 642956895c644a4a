//! `monoscene convert`: an official Lightning checkpoint to safetensors.

use crate::common::Ui;
use crate::output::{check_not_input, Inputs, OutDir};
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
    /// FLoSP's 2D scales the network was trained with (`1,2,4,8`, a subset of them), for a
    /// file that does not say them (a state dict without hyper-parameters); replaces the
    /// file's own.
    #[arg(long, value_delimiter = ',')]
    project_res: Option<Vec<usize>>,
}

/// Runs the command.
pub fn run(a: Args, ui: &Ui) -> Result<()> {
    crate::output::check_file_arg("--out", &a.out)?;
    check_not_input(&a.out, &Inputs::new([a.checkpoint.as_path()]))?;
    crate::output::check_destination(&a.out)?;
    let (file, cfg) =
        crate::common::open_checkpoint(&a.checkpoint, None, a.project_res.as_deref(), ui)?;
    // Check every key and shape against the network before writing anything.
    let file = {
        let device = candle_core::Device::Cpu;
        let check = WeightFile::open(&a.checkpoint)?;
        MonoScene::load_with_config(check, &cfg, &device)
            .with_context(|| format!("checking {}", a.checkpoint.display()))?;
        file
    };
    let out_dir = OutDir::create(crate::output::parent(&a.out), &[&a.out])?;
    file.save_safetensors(&a.out, Some(&cfg))
        .with_context(|| format!("writing {}", a.out.display()))?;
    out_dir.keep();
    ui.info(format!(
        "wrote {} ({} tensors, {} preset, {:?} backbone, feature {}, project_res {:?})",
        a.out.display(),
        file.shapes().len(),
        cfg.dataset.name(),
        cfg.backbone,
        cfg.feature,
        cfg.project_res
    ));
    Ok(())
}
