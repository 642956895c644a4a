//! `monoscene predict`: images to voxel grids, their renderings, point clouds and
//! interactive views; the model is loaded once for all the images.

use crate::common::{self, ModelArgs, RunArgs, Stages, Ui};
use crate::inputs::{self, Camera, Cameras, Input};
use crate::output::{npy_f32, npy_u8, OutDir, OutputSet, Staging};
use anyhow::{bail, Context, Result};
use monoscene::classes::classes;
use monoscene::data::camera::Intrinsics;
use monoscene::data::Sample;
use monoscene::infer::{self, predict, Prediction};
use monoscene::model::ops::with_precision;
use monoscene::model::Dataset;
use monoscene::scene::{check_intrinsics, check_pose, default_pose};
use monoscene::view::{class_counts, png, GridView, VoxelScene};
use std::path::{Path, PathBuf};

/// Arguments of `monoscene predict`.
#[derive(clap::Args)]
pub struct Args {
    #[command(flatten)]
    model: ModelArgs,
    /// RGB images (PNG or JPEG), or folders of them. A NYUv2 image `NAME_color.jpg` takes its
    /// camera from `NAME.bin` beside it unless `--scan` names one; from a folder of a NYUv2
    /// model only the `*_color` images are read. The model is loaded once for all of them.
    #[arg(long, num_args = 1.., required_unless_present = "sequence")]
    image: Vec<PathBuf>,
    /// A SemanticKITTI sequence folder (`image_2/*.png` and `calib.txt`) or a KITTI-360 one
    /// (`data_2d_raw/SEQ`, holding `image_00/data_rect/*.png`: the fixed KITTI-360
    /// calibration), for a SemanticKITTI model.
    #[arg(long, conflicts_with_all = ["image", "scan", "calib", "intrinsics"])]
    sequence: Option<PathBuf>,
    /// NYUv2 `.bin` scan giving the camera pose and volume origin of the one `--image`.
    #[arg(long, conflicts_with_all = ["calib", "intrinsics"])]
    scan: Option<PathBuf>,
    /// SemanticKITTI `calib.txt` (P2 and Tr), shared by the images.
    #[arg(long, conflicts_with = "intrinsics")]
    calib: Option<PathBuf>,
    /// A custom pinhole camera `fx,fy,cx,cy`, shared by the images; the scene volume is
    /// placed in front of it. Images of more than 4x the dataset's pixels are scaled down with
    /// their intrinsics.
    #[arg(long, value_delimiter = ',', allow_hyphen_values = true)]
    intrinsics: Option<Vec<f64>>,
    /// Camera-to-scene pose for `--intrinsics`: a text file of 16 numbers (row-major 4x4, a
    /// rigid transform; scene z is up, the camera looks along its own z, image y down). The
    /// volume is placed along the camera's horizontal viewing direction.
    #[arg(long, requires = "intrinsics")]
    pose: Option<PathBuf>,
    /// Output folder: one set of files per image, named after it.
    #[arg(long)]
    out: PathBuf,
    /// Also write the logits (`STEM.logits.npy`, f32, C x grid).
    #[arg(long)]
    save_logits: bool,
    /// Do not write the interactive 3D view (`STEM.html`).
    #[arg(long)]
    no_html: bool,
    /// Check every image and camera before the first forward, stop at the first image that
    /// cannot be predicted, and write the outputs of all images or of none. Without it such an
    /// image is reported and skipped, the others are predicted, and the exit code is 2.
    #[arg(long)]
    strict: bool,
    #[command(flatten)]
    run: RunArgs,
    /// Print the seconds of each stage (checkpoint, image and camera, weights, forward,
    /// rendering, each output file) of each image.
    #[arg(long)]
    verbose: bool,
}

fn read_pose(path: &Path) -> Result<[[f64; 4]; 4]> {
    // Sixteen numbers: a file of more than 64 KiB is no pose.
    let bytes = monoscene::data::error::read_bounded(path, 64 << 10)?;
    let text = String::from_utf8(bytes)
        .map_err(|_| anyhow::anyhow!("{}: not text, so no 4x4 pose", path.display()))?;
    let v: Vec<f64> = text
        .split(|c: char| c.is_whitespace() || c == ',')
        .filter(|s| !s.is_empty())
        .map(|s| s.parse::<f64>())
        .collect::<Result<_, _>>()
        .with_context(|| format!("{}: not a list of numbers", path.display()))?;
    if v.len() != 16 {
        bail!(
            "{}: expected 16 numbers (a 4x4 pose), found {}",
            path.display(),
            v.len()
        );
    }
    if v.iter().any(|x| !x.is_finite()) {
        bail!("{}: the pose has non-finite values", path.display());
    }
    let mut m = [[0.0; 4]; 4];
    for (i, x) in v.into_iter().enumerate() {
        m[i / 4][i % 4] = x;
    }
    check_pose(&m).map_err(|why| anyhow::anyhow!("{}: {why}", path.display()))?;
    Ok(m)
}

/// The checked `--intrinsics` and `--pose`, when given.
fn custom_camera(a: &Args, dataset: Dataset) -> Result<Option<(Intrinsics, [[f64; 4]; 4])>> {
    let Some(k) = &a.intrinsics else {
        return Ok(None);
    };
    if k.len() != 4 {
        bail!("--intrinsics: four values fx,fy,cx,cy, got {k:?}");
    }
    let intr = Intrinsics {
        fx: k[0],
        fy: k[1],
        cx: k[2],
        cy: k[3],
    };
    check_intrinsics(&intr).map_err(|why| anyhow::anyhow!("--intrinsics: {why}"))?;
    let pose = match &a.pose {
        Some(p) => read_pose(p)?,
        None => default_pose(dataset),
    };
    Ok(Some((intr, pose)))
}

/// The prepared sample of one input, the grid's scene-frame origin.
fn prepare(input: &Input, dataset: Dataset, factor: usize, ui: &Ui) -> Result<(Sample, [f64; 3])> {
    let path = &input.image;
    let p =
        infer::prepare_at(dataset, path, &input.camera, factor).with_context(|| {
            match &input.camera {
                Camera::NyuScan(scan) => format!(
                    "preparing {} with the camera of {}",
                    path.display(),
                    scan.display()
                ),
                _ => format!("preparing {}", path.display()),
            }
        })?;
    if let Some((w, h)) = p.scaled_from {
        let s = &p.sample;
        ui.info(format!(
            "scaled {} from {w}x{h} to {}x{} (and its intrinsics)",
            path.display(),
            s.img_w,
            s.img_h
        ));
    }
    Ok((p.sample, p.origin))
}

/// Which optional files `predict` writes.
#[derive(Clone, Copy, Debug)]
pub struct Extras {
    /// `STEM.logits.npy`.
    pub logits: bool,
    /// `STEM.html`.
    pub html: bool,
}

/// Writes the labels, rendering, point cloud (and logits, interactive view) of a prediction,
/// all or none; returns the paths. Each stage's time goes to `stages`.
#[allow(clippy::too_many_arguments)]
pub fn write_outputs(
    dataset: Dataset,
    sample: &Sample,
    origin: [f64; 3],
    pred: &Prediction,
    out: &Path,
    stem: &str,
    extras: Extras,
    stages: &mut Stages,
) -> Result<Vec<PathBuf>> {
    // Everything that can fail on the inputs comes before the first file is written.
    let view = GridView::new(dataset, sample, origin, pred.dims)?;
    let rendering = view.render(&pred.labels)?;
    stages.mark("rendering");
    common::out_dir(out)?;
    // All of the outputs or none: each is staged, then all are renamed into place.
    let mut set = OutputSet::new();
    set.stage_bytes(
        &out.join(format!("{stem}.labels.npy")),
        &npy_u8(&pred.dims, &pred.labels),
    )?;
    stages.mark("labels.npy");
    set.stage_bytes(&out.join(format!("{stem}.png")), &png(&rendering)?)?;
    stages.mark("png");
    // The point cloud holds every class, in view or not.
    let ply = VoxelScene {
        fov: None,
        frustum: None,
        hidden: &[],
        ..view.scene(&pred.labels)
    }
    .ply()?;
    set.stage_bytes(&out.join(format!("{stem}.ply")), &ply)?;
    stages.mark("ply");
    if extras.html {
        let title = format!("{stem}: MonoScene prediction");
        let page = view.page(&title, &[("prediction", &pred.labels)], sample)?;
        set.stage_bytes(&out.join(format!("{stem}.html")), page.as_bytes())?;
        stages.mark("html");
    }
    if extras.logits {
        let v: Vec<f32> = pred.logits.flatten_all()?.to_vec1()?;
        set.stage_bytes(
            &out.join(format!("{stem}.logits.npy")),
            &npy_f32(pred.logits.dims(), &v),
        )?;
        stages.mark("logits.npy");
    }
    set.commit()
}

/// The extensions of the files predict writes, after the image's stem.
const OUTPUTS: [&str; 5] = ["labels.npy", "png", "ply", "html", "logits.npy"];

/// The inputs of the command line, checked, with no output replacing an input file.
fn inputs(a: &Args, dataset: Dataset) -> Result<Vec<Input>> {
    let inputs = match &a.sequence {
        Some(dir) => inputs::from_sequence(dir, dataset)?,
        None => {
            let cams = Cameras {
                scan: a.scan.as_deref(),
                calib: a.calib.as_deref(),
                custom: custom_camera(a, dataset)?,
            };
            inputs::from_images(&a.image, dataset, &cams)?
        }
    };
    // No output may replace an input (`--out` the image's folder, a PNG image).
    let read = crate::output::Inputs::new(
        inputs
            .iter()
            .flat_map(|i| i.files())
            .chain([a.model.checkpoint.as_path()])
            .chain(a.calib.as_deref())
            .chain(a.pose.as_deref()),
    );
    for i in &inputs {
        for ext in OUTPUTS {
            crate::output::check_not_input(&a.out.join(format!("{}.{ext}", i.stem)), &read)?;
        }
    }
    Ok(inputs)
}

/// The predicted voxels per class, as a line.
fn voxel_line(dataset: Dataset, labels: &[u8]) -> String {
    let info = classes(dataset);
    let counts = class_counts(labels, info.names.len());
    let occupied: Vec<String> = counts
        .iter()
        .enumerate()
        .skip(1)
        .filter(|(_, c)| **c > 0)
        .map(|(i, c)| format!("{} {c}", info.names[i]))
        .collect();
    format!("predicted voxels: {}", occupied.join(", "))
}

/// Prints the paths of the files written, one per line (the command's standard output).
fn print_paths(files: &[PathBuf]) {
    for f in files {
        common::print_path(f);
    }
}

/// Runs the command.
pub fn run(a: Args, ui: &Ui) -> Result<()> {
    let started = std::time::Instant::now();
    let mut stages = Stages::default();
    let device = common::device()?;
    // The output folder, images and cameras are checked before the weights are loaded.
    if a.out.exists() && !a.out.is_dir() {
        bail!("--out {}: exists and is not a folder", a.out.display());
    }
    let (file, cfg) = a.model.open_for_images(ui)?;
    stages.mark("checkpoint header");
    let dataset = cfg.dataset;
    // The scale the network was trained at, unless told otherwise.
    let factor = a.run.factor(&cfg);
    let max = monoscene::data::dataset::max_downscale(dataset);
    if !(1..=max).contains(&factor) {
        bail!("--downscale {factor}: the factor is 1 to {max}");
    }
    let inputs = inputs(&a, dataset)?;
    let extras = Extras {
        logits: a.save_logits,
        html: !a.no_html,
    };
    let many = inputs.len() > 1;
    // --strict over many images: every image and camera is checked before the first forward,
    // and the outputs are staged until the last image is done: all of them or none.
    if many && a.strict {
        for input in &inputs {
            prepare(input, dataset, factor, &Ui { quiet: true })?;
        }
    }
    // A folder made here goes again unless a file is written into it.
    let mut created = Some(OutDir::create(&a.out, &[])?);
    let staged = match many && a.strict {
        true => Some(Staging::new(&a.out)?),
        false => None,
    };
    let out = staged.as_ref().map_or(a.out.as_path(), Staging::dir);
    let bar = if many {
        ui.bar(inputs.len(), "predict")
    } else {
        indicatif::ProgressBar::hidden()
    };
    let mut file = Some(file);
    let mut model = None;
    let mut skipped: Vec<String> = Vec::new();
    for input in &inputs {
        // An input's own failure skips it (or, with --strict or alone, ends the command);
        // the model's loading is everyone's and ends it.
        let prepared = match prepare(input, dataset, factor, ui) {
            Err(e) if !many || a.strict => return Err(e),
            p => p,
        };
        stages.mark("image and camera");
        if let (None, Some(f)) = (&model, file.take()) {
            model = Some(common::load_weights(f, &cfg, &device)?);
            stages.mark("weights");
        }
        let Some(model) = &model else { break };
        let result = prepared.and_then(|(sample, origin)| {
            let pred = with_precision(a.run.precision(), || predict(model, &sample, &device))
                .context("running the network")?;
            stages.mark("forward");
            let files = write_outputs(
                dataset,
                &sample,
                origin,
                &pred,
                out,
                &input.stem,
                extras,
                &mut stages,
            )?;
            Ok((pred, files))
        });
        match result {
            Ok((pred, files)) => {
                if staged.is_none() {
                    // Written: the folder is the user's now.
                    created.take().into_iter().for_each(OutDir::keep);
                }
                if !many {
                    ui.info(format!("forward: {:.2} s", stages.seconds("forward")));
                    ui.info(voxel_line(dataset, &pred.labels));
                }
                if staged.is_none() {
                    bar.suspend(|| print_paths(&files));
                }
            }
            Err(e) if many && !a.strict => {
                let mut why = common::one_line(&e);
                let name = common::printable(&input.image.display().to_string(), 400);
                if !why.contains(&name) {
                    why = format!("{name}: {why}");
                }
                // Shown even with --quiet: it is no progress report.
                bar.suspend(|| eprintln!("warning: skipped {why}"));
                skipped.push(why);
            }
            Err(e) => return Err(e),
        }
        if a.verbose {
            let line = stages.line("forward");
            match many {
                true => bar.suspend(|| {
                    let name = common::printable(&input.image.display().to_string(), 400);
                    eprintln!("{name}: {line}")
                }),
                false => eprintln!("{line}"),
            }
        }
        stages = Stages::default();
        bar.inc(1);
    }
    bar.finish_and_clear();
    if let Some(staging) = staged {
        print_paths(&staging.commit()?);
        created.take().into_iter().for_each(OutDir::keep);
    }
    if many {
        let n = inputs.len();
        let done = n - skipped.len();
        let secs = started.elapsed().as_secs_f64();
        ui.info(format!(
            "predicted {done} of {n} images in {secs:.1} s ({:.3} images/s){}",
            done as f64 / secs.max(1e-9),
            if skipped.is_empty() {
                String::new()
            } else {
                format!("; skipped {}", skipped.len())
            }
        ));
    }
    if let Some(why) = skipped.first() {
        bail!(
            "{} of {} images could not be predicted (the first: {why})",
            skipped.len(),
            inputs.len(),
        );
    }
    Ok(())
}
