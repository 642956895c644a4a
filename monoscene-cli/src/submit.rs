//! `monoscene submit`: the SemanticKITTI completion benchmark's submission, the frames it
//! scores predicted by one loaded model and written as its server and the official
//! semantic-kitti-api read them (`OUT/sequences/NN/predictions/FRAME.label`, and `OUT.zip`).

use crate::common::{self, ModelArgs, RunArgs, Ui};
use crate::output::{check_destination, OutDir, Staging};
use anyhow::{bail, Context, Result};
use monoscene::data::error::open_atomic;
use monoscene::data::kitti::{encode_label, scored_frames, KittiCalib};
use monoscene::infer::{self, predict, Camera};
use monoscene::model::ops::with_precision;
use monoscene::model::Dataset;
use std::io::Write;
use std::path::{Path, PathBuf};

/// Arguments of `monoscene submit`.
#[derive(clap::Args)]
pub struct Args {
    #[command(flatten)]
    model: ModelArgs,
    /// The SemanticKITTI root: the folder holding `dataset/sequences/NN/` (`image_2/`,
    /// `calib.txt`, and `voxels/*.bin` naming the frames the benchmark scores).
    #[arg(long)]
    data_root: PathBuf,
    /// The sequences to predict, two digits each (default: the test split, 11 to 21).
    #[arg(long, value_delimiter = ',')]
    sequences: Option<Vec<String>>,
    /// The submission folder (must not hold files yet): `sequences/NN/predictions/FRAME.label`.
    #[arg(long)]
    out: PathBuf,
    /// Also pack it as `OUT.zip`, the archive the benchmark server takes.
    #[arg(long)]
    zip: bool,
    #[command(flatten)]
    run: RunArgs,
}

/// One sequence to predict: its name, folder, camera and the frames the benchmark scores.
struct Sequence {
    name: String,
    dir: PathBuf,
    calib: KittiCalib,
    frames: Vec<String>,
}

/// Every sequence's camera and frames, read before the model loads.
fn sequences(a: &Args) -> Result<Vec<Sequence>> {
    let names = a
        .sequences
        .clone()
        .unwrap_or_else(|| (11..=21).map(|s| format!("{s:02}")).collect());
    let mut out = Vec::with_capacity(names.len());
    for name in names {
        if name.len() != 2 || !name.bytes().all(|b| b.is_ascii_digit()) {
            bail!(
                "--sequences: {:?} is no SemanticKITTI sequence (two digits, as 08 or 11)",
                common::printable(&name, 32)
            );
        }
        if out.iter().any(|s: &Sequence| s.name == name) {
            bail!("--sequences: {name} is given twice");
        }
        let dir = a.data_root.join("dataset").join("sequences").join(&name);
        if !dir.is_dir() {
            bail!("{}: no such sequence folder", dir.display());
        }
        let calib_path = dir.join("calib.txt");
        let calib = KittiCalib::read(&calib_path)
            .with_context(|| format!("reading {}", calib_path.display()))?;
        let frames = scored_frames(&dir)?;
        out.push(Sequence {
            name,
            dir,
            calib,
            frames,
        });
    }
    Ok(out)
}

/// The archive of the staged submission at `zip` (written atomically): its folders as entries
/// of their own (the official validator looks for them), then every prediction, uncompressed.
fn write_zip(zip: &Path, staged: &Path, seqs: &[Sequence]) -> Result<()> {
    let context = || format!("writing {}", zip.display());
    let file = open_atomic(zip).with_context(context)?;
    let mut z = zip::ZipWriter::new(file);
    let opts =
        zip::write::SimpleFileOptions::default().compression_method(zip::CompressionMethod::Stored);
    z.add_directory("sequences/", opts).with_context(context)?;
    for s in seqs {
        let dir = format!("sequences/{}/predictions/", s.name);
        z.add_directory(format!("sequences/{}/", s.name), opts)
            .with_context(context)?;
        z.add_directory(dir.as_str(), opts).with_context(context)?;
        for id in &s.frames {
            let name = format!("{dir}{id}.label");
            let bytes = std::fs::read(staged.join(&name)).with_context(context)?;
            z.start_file(name.as_str(), opts).with_context(context)?;
            z.write_all(&bytes).with_context(context)?;
        }
    }
    let file = z.finish().with_context(context)?;
    monoscene::data::error::commit_all(vec![(file, zip.to_path_buf())])
        .map_err(|(_, e)| anyhow::Error::new(e).context(context()))
}

/// Runs the command.
pub fn run(a: Args, ui: &Ui) -> Result<()> {
    let device = a.run.device.open()?;
    if std::fs::read_dir(&a.out).is_ok_and(|mut d| d.next().is_some()) {
        bail!(
            "--out {}: holds files already; a submission goes into a new folder",
            a.out.display()
        );
    }
    let zip_path = a.zip.then(|| {
        let mut p = a.out.clone().into_os_string();
        p.push(".zip");
        PathBuf::from(p)
    });
    if let Some(z) = &zip_path {
        check_destination(z)?;
    }
    let (file, cfg) = a.model.open_for_images(ui)?;
    if cfg.dataset != Dataset::Kitti {
        bail!(
            "{}: a {} model; the submission is SemanticKITTI's",
            a.model.checkpoint.display(),
            cfg.dataset.title()
        );
    }
    let factor = a.run.factor(&cfg);
    let max = monoscene::data::dataset::max_downscale(cfg.dataset);
    if !(1..=max).contains(&factor) {
        bail!("--downscale {factor}: the factor is 1 to {max}");
    }
    let seqs = sequences(&a)?;
    let total: usize = seqs.iter().map(|s| s.frames.len()).sum();
    // Nothing is written in --out until every frame is predicted.
    let created = OutDir::create(&a.out, &[])?;
    let staging = Staging::new(&a.out)?;
    let model = common::load_weights(file, &cfg, &device)?;
    let bar = ui.bar(total, "submit");
    for s in &seqs {
        let camera = Camera::Kitti(s.calib);
        let dir = staging
            .dir()
            .join("sequences")
            .join(&s.name)
            .join("predictions");
        std::fs::create_dir_all(&dir).with_context(|| format!("writing in {}", dir.display()))?;
        for id in &s.frames {
            let image = s.dir.join("image_2").join(format!("{id}.png"));
            let p = infer::prepare_at(Dataset::Kitti, &image, &camera, factor)
                .with_context(|| format!("preparing {}", image.display()))?;
            let pred = with_precision(a.run.precision(), || predict(&model, &p.sample, &device))
                .with_context(|| format!("predicting {}", image.display()))?;
            let bytes = encode_label(&pred.labels)
                .with_context(|| format!("the prediction of {}", image.display()))?;
            let path = dir.join(format!("{id}.label"));
            std::fs::write(&path, bytes).with_context(|| format!("writing {}", path.display()))?;
            bar.inc(1);
        }
    }
    bar.finish_and_clear();
    if let Some(z) = &zip_path {
        write_zip(z, staging.dir(), &seqs)?;
    }
    let files = match staging.commit() {
        Ok(f) => f,
        Err(e) => {
            if let Some(z) = &zip_path {
                let _ = std::fs::remove_file(z);
            }
            return Err(e);
        }
    };
    created.keep();
    ui.info(format!(
        "predicted {} frames of {} sequences into {}",
        files.len(),
        seqs.len(),
        a.out.display()
    ));
    common::print_path(&a.out);
    if let Some(z) = &zip_path {
        common::print_path(z);
    }
    Ok(())
}
