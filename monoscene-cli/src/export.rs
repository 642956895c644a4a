//! `monoscene export`: the network as an ONNX model (with a `.json` sidecar) for onnxruntime,
//! TensorRT or OpenVINO.

use crate::common::{self, ModelArgs, Ui};
use crate::output::{check_not_input, Inputs, OutDir};
use anyhow::{bail, Context, Result};
use monoscene::export::{export_opened, ExportOptions};
use std::path::PathBuf;

/// Arguments of `monoscene export`.
#[derive(clap::Args)]
pub struct Args {
    #[command(flatten)]
    model: ModelArgs,
    /// The `.onnx` file to write.
    #[arg(long)]
    out: PathBuf,
    /// ONNX opset, 13 to 21.
    #[arg(long, default_value_t = 17)]
    opset: i64,
    /// Float16 weights and activations (inputs and outputs stay float32).
    #[arg(long)]
    fp16: bool,
    /// Also output the CRP relation logits `p_logits`.
    #[arg(long)]
    with_relations: bool,
    /// Image size `H,W` the model takes (default: the preset's, 480,640, 370,1220 or
    /// 376,1408, divided by the checkpoint's training downscale), 32 to 16384 pixels a side.
    #[arg(long, value_delimiter = ',')]
    image_size: Option<Vec<usize>>,
}

/// Runs the command.
pub fn run(a: Args, ui: &Ui) -> Result<()> {
    let sidecar = a.out.with_extension("json");
    crate::output::check_file_arg("--out", &a.out)?;
    let read = Inputs::new([a.model.checkpoint.as_path()]);
    check_not_input(&a.out, &read)?;
    check_not_input(&sidecar, &read)?;
    // An export without external data removes a stale one at this path.
    check_not_input(&monoscene::export::external_data_path(&a.out), &read)?;
    crate::output::check_destination(&a.out)?;
    crate::output::check_destination(&sidecar)?;
    let (file, cfg) = a.model.open(ui)?;
    let mut opts = ExportOptions::for_config(&cfg);
    opts.opset = a.opset;
    opts.fp16 = a.fp16;
    opts.with_relations = a.with_relations;
    if let Some(s) = &a.image_size {
        if s.len() != 2 {
            bail!("--image-size takes H,W, got {s:?}");
        }
        opts.image_size = [s[0], s[1]];
    }
    // The folders created for the output go again if the export fails.
    let out_dir = OutDir::create(crate::output::parent(&a.out), &[&a.out, &sidecar])?;
    let report = export_opened(file, Some(&cfg), &opts, &a.out)
        .with_context(|| format!("exporting {}", a.model.checkpoint.display()))?;
    out_dir.keep();
    ui.info(format!(
        "wrote {} ({} nodes, {} parameters, opset {}, IR {}{})",
        report.model_path.display(),
        report.node_count,
        report.parameter_count,
        report.opset,
        report.ir_version,
        if report.fp16 { ", fp16" } else { "" }
    ));
    common::print_path(&report.model_path);
    if let Some((p, _)) = &report.external_data {
        common::print_path(p);
    }
    if let Some(p) = &report.sidecar_path {
        common::print_path(p);
    }
    Ok(())
}
