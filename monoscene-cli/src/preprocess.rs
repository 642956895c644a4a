//! `monoscene preprocess`: caches the downsampled labels of every scene of a dataset, all of
//! them or (should one scene fail) none. For SSCBench-KITTI-360 the cache is the port's
//! preprocess folder: `labels/SEQ/FRAME_1_1.npy` and `FRAME_1_8.npy`.

use crate::common::{Preset, Ui};
use crate::output::{OutDir, Staging};
use anyhow::{bail, Context, Result};
use monoscene::data::cache::{kitti_cache_path, nyu_cache_path};
use monoscene::data::kitti::{KittiDataset, KittiOptions, KittiTargets};
use monoscene::data::kitti360::{self, Kitti360Dataset};
use monoscene::data::nyu::{NyuDataset, NyuOptions, NyuScan};
use std::path::{Path, PathBuf};

/// Arguments of `monoscene preprocess`.
#[derive(clap::Args)]
pub struct Args {
    /// Dataset.
    #[arg(long, value_enum)]
    preset: Preset,
    /// Dataset root (KITTI-360: the folder holding `data_2d_raw/`).
    #[arg(long)]
    data_root: PathBuf,
    /// Cache folder to write (KITTI-360: the preprocess folder, `labels/` is written in it).
    #[arg(long)]
    out: PathBuf,
}

/// The sequences of `seqs` with a folder under `root` (a partial download caches what it
/// has); the absent ones are named, and none at all is an error.
fn present_sequences<'a>(root: &Path, seqs: &[&'a str], ui: &Ui) -> Result<Vec<&'a str>> {
    let (present, absent): (Vec<&str>, Vec<&str>) =
        seqs.iter().partition(|s| root.join(s).is_dir());
    if present.is_empty() {
        bail!(
            "{}: none of the sequences {} is there",
            root.display(),
            seqs.join(", ")
        );
    }
    if !absent.is_empty() {
        ui.info(format!(
            "skipping the absent sequences {}",
            absent.join(", ")
        ));
    }
    Ok(present)
}

/// Runs the command.
pub fn run(a: Args, ui: &Ui) -> Result<()> {
    if !a.data_root.is_dir() {
        bail!("--data-root {}: no such folder", a.data_root.display());
    }
    let out_dir = OutDir::create(&a.out, &[])?;
    // Written under the staging folder as under --out, and moved there once all are written.
    let staging = Staging::new(&a.out)?;
    let to = staging.dir();
    let mut written = 0usize;
    match a.preset {
        Preset::Nyu => {
            for split in ["train", "test"] {
                let d = match NyuDataset::open(&a.data_root, split, NyuOptions::eval()) {
                    Ok(d) => d,
                    Err(e) if split == "train" => {
                        ui.info(format!("skipping NYUtrain: {e}"));
                        continue;
                    }
                    Err(e) => return Err(e).context(format!("opening {}", a.data_root.display())),
                };
                let pb = ui.bar(d.len(), split);
                for (name, bin, _) in &d.scans {
                    let t = NyuScan::read(bin)
                        .with_context(|| format!("reading {}", bin.display()))?
                        .targets();
                    t.write_cache(&nyu_cache_path(to, split, name))?;
                    written += 1;
                    pb.inc(1);
                }
                pb.finish_and_clear();
            }
        }
        Preset::Kitti => {
            let mut seqs: Vec<&str> = Vec::new();
            for split in ["train", "val"] {
                seqs.extend(
                    monoscene::data::kitti::split_sequences(split)?
                        .iter()
                        .copied(),
                );
            }
            let root = a.data_root.join("dataset").join("sequences");
            let present = present_sequences(&root, &seqs, ui)?;
            let d = KittiDataset::open(&a.data_root, &present, KittiOptions::eval())
                .with_context(|| format!("opening {}", a.data_root.display()))?;
            let pb = ui.bar(d.len(), "kitti");
            for f in &d.frames {
                if let (Some(l), Some(inv)) = (&f.label, &f.invalid) {
                    let t = KittiTargets::read(l, inv)?;
                    t.write_cache(&kitti_cache_path(to, &f.sequence, &f.frame_id))?;
                    written += 1;
                }
                pb.inc(1);
            }
            pb.finish_and_clear();
        }
        Preset::Kitti360 => {
            let mut seqs = Vec::new();
            for split in ["train", "val", "test"] {
                seqs.extend(kitti360::split_sequences(split)?);
            }
            let seqs: Vec<&str> = seqs.iter().map(String::as_str).collect();
            let present = present_sequences(&a.data_root.join("data_2d_raw"), &seqs, ui)?;
            let d = Kitti360Dataset::open(&a.data_root, &present, KittiOptions::eval())
                .with_context(|| format!("opening {}", a.data_root.display()))?;
            let pb = ui.bar(d.len(), "kitti360");
            for f in &d.frames {
                if let (Some(l), Some(inv)) = (&f.label, &f.invalid) {
                    let t = kitti360::read_targets(l, inv)?;
                    kitti360::write_preprocessed(to, &f.sequence, &f.frame_id, &t)?;
                    written += 1;
                }
                pb.inc(1);
            }
            pb.finish_and_clear();
        }
    }
    staging.commit()?;
    out_dir.keep();
    ui.info(format!(
        "cached the labels of {written} scenes in {}",
        a.out.display()
    ));
    Ok(())
}
