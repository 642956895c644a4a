//! `monoscene eval`: SC / SSC metrics of a checkpoint on a dataset split.

use crate::charts;
use crate::common::{self, ModelArgs, RunArgs, Ui};
use crate::output::{self, check_not_input, Inputs, OutDir, OutputSet};
use anyhow::{bail, Context, Result};
use monoscene::classes::{classes, paper_columns, Column};
use monoscene::data::rng::Rng;
use monoscene::dataset::{SampleOptions, SceneDataset};
use monoscene::infer::{predict, score};
use monoscene::losses::{Scope, SscMetrics, SscStats};
use monoscene::model::ops::{with_precision, Precision};
use monoscene::model::{Dataset, MonoScene};
use serde_json::{json, Value};
use std::path::{Path, PathBuf};

/// Arguments of `monoscene eval`.
#[derive(clap::Args)]
pub struct Args {
    #[command(flatten)]
    model: ModelArgs,
    /// Dataset root (NYUv2: the folder with `NYUtrain/`, `NYUtest/`; SemanticKITTI: the folder
    /// with `dataset/sequences`; KITTI-360: the folder with `data_2d_raw/`).
    #[arg(long)]
    data_root: PathBuf,
    /// Preprocess cache folder (`monoscene preprocess`; KITTI-360: SSCBench's `preprocess/`
    /// folder holding `labels/`); used when given, filled on first use.
    #[arg(long)]
    preprocess_root: Option<PathBuf>,
    /// Split: train, val or test (default: NYUv2's test; SemanticKITTI's and KITTI-360's val,
    /// as the reference and the port evaluate).
    #[arg(long)]
    split: Option<String>,
    /// Write the metrics as JSON here, and a bar chart of the per-class IoU beside it
    /// (`NAME.iou.png` for `NAME.json`).
    #[arg(long)]
    json: Option<PathBuf>,
    /// Write the results as a Markdown table here, in the column order of the papers' tables
    /// (also printed).
    #[arg(long)]
    markdown: Option<PathBuf>,
    /// Write the same table as CSV here.
    #[arg(long)]
    csv: Option<PathBuf>,
    /// Evaluate at most this many scenes.
    #[arg(long)]
    max_scenes: Option<usize>,
    #[command(flatten)]
    run: RunArgs,
}

/// The per-class IoU chart beside the JSON report: `NAME.iou.png` for `NAME.json`.
fn chart_path(json: &Path) -> PathBuf {
    json.with_extension("iou.png")
}

/// The metrics of one scope as JSON fractions.
pub fn stats_json(s: &SscStats, names: &[String]) -> Value {
    let per: serde_json::Map<String, Value> = names
        .iter()
        .zip(&s.iou_per_class)
        .skip(1)
        .map(|(n, v)| (n.clone(), json!(v)))
        .collect();
    json!({"precision": s.precision, "recall": s.recall, "iou": s.iou, "miou": s.miou, "iou_per_class": per})
}

/// The results as a table row of the papers (the columns of [`paper_columns`]): the header
/// and the values in percent.
pub fn paper_row(dataset: Dataset, s: &SscStats, names: &[String]) -> (Vec<String>, Vec<f64>) {
    paper_columns(dataset)
        .into_iter()
        .map(|c| match c {
            Column::Iou => ("IoU".to_string(), 100.0 * s.iou),
            Column::Miou => ("mIoU".to_string(), 100.0 * s.miou),
            Column::Class(k) => {
                let k = k as usize;
                let name = names
                    .get(k)
                    .cloned()
                    .unwrap_or_else(|| format!("class_{k}"));
                (
                    name,
                    100.0 * s.iou_per_class.get(k).copied().unwrap_or(f64::NAN),
                )
            }
        })
        .unzip()
}

/// A Markdown table of one row named `method`, values to two decimals as the papers print.
pub fn markdown_table(method: &str, header: &[String], values: &[f64]) -> String {
    let cell = |s: &str| s.replace('|', "\\|");
    let mut t = format!("| Method | {} |\n", header.join(" | "));
    t += &format!("|---|{}\n", "---:|".repeat(header.len()));
    let v: Vec<String> = values.iter().map(|v| format!("{v:.2}")).collect();
    t += &format!("| {} | {} |\n", cell(method), v.join(" | "));
    t
}

/// The same row as CSV (RFC 4180 quoting), values to four decimals.
pub fn csv_table(method: &str, header: &[String], values: &[f64]) -> String {
    let field = |s: &str| {
        if s.contains([',', '"', '\n', '\r']) {
            format!("\"{}\"", s.replace('"', "\"\""))
        } else {
            s.to_string()
        }
    };
    let head: Vec<String> = std::iter::once("method")
        .chain(header.iter().map(String::as_str))
        .map(field)
        .collect();
    let v: Vec<String> = std::iter::once(field(method))
        .chain(values.iter().map(|v| format!("{v:.4}")))
        .collect();
    format!("{}\n{}\n", head.join(","), v.join(","))
}

/// The whole JSON report of `m` over `scenes` scenes.
pub fn metrics_json(m: &SscMetrics, scenes: usize) -> Value {
    let names = m.class_names().to_vec();
    let mut v = match m.stats(Scope::Whole) {
        Some(s) => stats_json(&s, &names),
        None => json!({}),
    };
    for (key, scope) in [("in_fov", Scope::InFov), ("out_fov", Scope::OutFov)] {
        if let Some(s) = m.stats(scope) {
            v[key] = stats_json(&s, &names);
        }
    }
    v["scenes"] = json!(scenes);
    v
}

/// Evaluates `model` on `data` (at most `max` scenes) at convolution precision `precision`,
/// with a progress bar.
pub fn evaluate(
    model: &MonoScene,
    data: &SceneDataset,
    max: usize,
    (precision, device): (Precision, &candle_core::Device),
    ui: &Ui,
) -> Result<(SscMetrics, usize)> {
    let info = classes(model.config().dataset);
    let mut metrics = SscMetrics::with_class_names(info.names.clone());
    let n = data.len().min(max);
    let pb = ui.bar(n, "eval");
    let mut rng = Rng::new(0);
    for i in 0..n {
        let name = data.name(i);
        let sample = data
            .sample(i, &mut rng)
            .with_context(|| format!("scene {name}"))?;
        if sample.target.is_none() {
            bail!("scene {name} has no labels (an inference-only split?)");
        }
        let pred = with_precision(precision, || predict(model, &sample, device))
            .with_context(|| format!("scene {name}"))?;
        score(&mut metrics, &pred, &sample)?;
        pb.inc(1);
    }
    pb.finish_and_clear();
    Ok((metrics, n))
}

/// Runs the command.
pub fn run(a: Args, ui: &Ui) -> Result<()> {
    if a.max_scenes == Some(0) {
        bail!("--max-scenes must be at least 1");
    }
    // The outputs are checked before the evaluation, not after it. The dataset's files are
    // inputs too (a new file among them is not), and so is the cache, which the evaluation
    // fills.
    let read = Inputs::new([a.model.checkpoint.as_path()])
        .with_folders([a.data_root.as_path()])
        .with_cache(a.preprocess_root.as_deref());
    let mut outputs: Vec<PathBuf> = Vec::new();
    for (flag, p) in [
        ("--json", &a.json),
        ("--markdown", &a.markdown),
        ("--csv", &a.csv),
    ] {
        if let Some(p) = p {
            output::check_file_arg(flag, p)?;
            outputs.push(p.clone());
            if flag == "--json" {
                outputs.push(chart_path(p));
            }
        }
    }
    for (i, p) in outputs.iter().enumerate() {
        check_not_input(p, &read)?;
        if outputs[..i].contains(p) {
            bail!("{} is given for two outputs", p.display());
        }
    }
    // Each file's folder, made (and removed on failure) by the first that needs it.
    let out_dirs = outputs
        .iter()
        .map(|p| OutDir::create(output::parent(p), &[p.as_path()]))
        .collect::<Result<Vec<_>>>()?;
    // A cache folder this evaluation makes goes again should it fail.
    let cache_dir = match &a.preprocess_root {
        Some(d) => Some(OutDir::create(d, &[])?),
        None => None,
    };
    let device = a.run.device.open()?;
    // The dataset is opened and checked before the weights are loaded.
    let (file, cfg) = a.model.open_for_images(ui)?;
    let opts = SampleOptions {
        train: false,
        frustum_size: 8,
        n_relations: cfg.n_relations.max(2),
        downscale: a.run.factor(&cfg),
    };
    opts.validate(cfg.dataset)
        .with_context(|| format!("--downscale {}", opts.downscale))?;
    let split = match (cfg.dataset, a.split.as_deref()) {
        (Dataset::Kitti, Some("test")) => bail!(
            "--split test: SemanticKITTI's test sequences (11-21) have no public labels to score; \
             the reference evaluates on val (sequence 08)"
        ),
        (_, Some(s)) => s,
        (Dataset::Kitti | Dataset::Kitti360, None) => "val",
        (Dataset::Nyu, None) => "test",
    };
    let data = SceneDataset::open(
        cfg.dataset,
        &a.data_root,
        split,
        a.preprocess_root.as_deref(),
        opts,
    )
    .with_context(|| format!("opening {} split {split}", a.data_root.display()))?;
    if data.is_empty() {
        bail!("{}: split {split} has no scenes", a.data_root.display());
    }
    let model = common::load_weights(file, &cfg, &device)?;
    let (metrics, n) = evaluate(
        &model,
        &data,
        a.max_scenes.unwrap_or(usize::MAX),
        (a.run.precision(), &device),
        ui,
    )?;
    println!("{metrics}");
    let info = classes(cfg.dataset);
    let whole = metrics.stats(Scope::Whole);
    let method = common::stem(&a.model.checkpoint);
    let table = whole
        .as_ref()
        .map(|s| paper_row(cfg.dataset, s, &info.names));
    if let Some((header, values)) = &table {
        println!("{}", markdown_table(&method, header, values));
    }
    if !outputs.is_empty() {
        let (Some(s), Some((header, values))) = (&whole, &table) else {
            bail!(
                "no voxel was scored: nothing to write to {}",
                outputs[0].display()
            );
        };
        // Every file asked for, or none.
        let mut set = OutputSet::new();
        if let Some(p) = &a.json {
            let title = format!(
                "SSC IoU per class: mIoU {:.1} %, {n} scene{}",
                100.0 * s.miou,
                if n == 1 { "" } else { "s" }
            );
            let png = charts::class_iou_png(&title, &info.names, &s.iou_per_class, &info.colors)?;
            let text = serde_json::to_string_pretty(&metrics_json(&metrics, n))?;
            set.stage_bytes(p, text.as_bytes())?;
            set.stage_bytes(&chart_path(p), &monoscene::view::png(&png)?)?;
        }
        if let Some(p) = &a.markdown {
            set.stage_bytes(p, markdown_table(&method, header, values).as_bytes())?;
        }
        if let Some(p) = &a.csv {
            set.stage_bytes(p, csv_table(&method, header, values).as_bytes())?;
        }
        for f in set.commit()? {
            ui.info(format!("wrote {}", f.display()));
        }
    }
    for d in out_dirs {
        d.keep();
    }
    if let Some(d) = cache_dir {
        d.keep();
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tables_follow_the_papers_and_quote_what_needs_it() {
        let names = classes(Dataset::Nyu).names;
        let s = SscStats {
            precision: 0.5,
            recall: 0.5,
            iou: 0.4251,
            miou: 0.2694,
            iou_per_class: (0..12).map(|c| c as f64 / 100.0).collect(),
            completion_tp: 0,
            completion_fp: 0,
            completion_fn: 0,
        };
        let (header, values) = paper_row(Dataset::Nyu, &s, &names);
        assert_eq!(header.first().map(String::as_str), Some("IoU"));
        assert_eq!(header[1..3], ["ceiling", "floor"]);
        assert_eq!(header.last().map(String::as_str), Some("mIoU"));
        let md = markdown_table("a|b", &header, &values);
        let rows: Vec<&str> = md.lines().collect();
        assert_eq!(rows.len(), 3);
        assert!(rows[0].starts_with("| Method | IoU | ceiling |"), "{md}");
        assert_eq!(rows[1].matches("---:").count(), header.len());
        assert!(
            rows[2].starts_with("| a\\|b | 42.51 | 1.00 | 2.00 |"),
            "{md}"
        );
        assert!(rows[2].ends_with("| 11.00 | 26.94 |"), "{md}");
        let csv = csv_table("x,\"y\"", &header, &values);
        let line = csv.lines().nth(1).unwrap();
        assert!(line.starts_with("\"x,\"\"y\"\"\",42.5100,1.0000,"), "{csv}");
    }
}
