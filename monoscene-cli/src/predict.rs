//! `monoscene predict`: images to voxel grids, their renderings, point clouds and
//! interactive views; the model is loaded once for all the images.

use crate::common::{self, ModelArgs, RunArgs, Stages, Ui};
use crate::inputs::{self, Camera, Cameras, Input};
use crate::output::{npy_f32, npy_u8, OutDir, OutputSet, Staging};
use anyhow::{bail, Context, Result};
use candle_core::Device;
use monoscene::classes::classes;
use monoscene::data::camera::Intrinsics;
use monoscene::data::Sample;
use monoscene::infer::{self, predict, Prediction};
use monoscene::model::ops::with_precision;
use monoscene::model::weights::WeightFile;
use monoscene::model::{Config, Dataset, MonoScene};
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
    /// model only the `*_color` images are read, and from any folder no `NAME.png` beside a
    /// `NAME.labels.npy` (an earlier prediction's rendering). The model is loaded once for all
    /// of them.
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
    #[arg(long, value_delimiter = ',', allow_hyphen_values = true, value_parser = number)]
    intrinsics: Option<Vec<f64>>,
    /// Camera-to-scene pose for `--intrinsics`: a text file of 16 numbers (row-major 4x4, a
    /// rigid transform; scene z is up, the camera looks along its own z, image y down),
    /// separated by spaces, commas or brackets; `#` lines are comments. The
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

/// A number of a comma-separated list, spaces around it allowed ("518.86, 518.86, ...").
fn number(s: &str) -> std::result::Result<f64, String> {
    s.trim()
        .parse()
        .map_err(|_| format!("{:?} is not a number", s.trim()))
}

fn read_pose(path: &Path) -> Result<[[f64; 4]; 4]> {
    // Sixteen numbers: a file of more than 64 KiB is no pose.
    let bytes = monoscene::data::error::read_bounded(path, 64 << 10)?;
    let text = String::from_utf8(bytes)
        .map_err(|_| anyhow::anyhow!("{}: not text, so no 4x4 pose", path.display()))?;
    // As numpy writes a matrix: np.savetxt's `#` lines, or print's brackets; Notepad's BOM.
    let numbers = text
        .trim_start_matches('\u{feff}')
        .lines()
        .filter(|l| !l.trim_start().starts_with('#'))
        .flat_map(|l| l.split(|c: char| c.is_whitespace() || matches!(c, ',' | '[' | ']')))
        .filter(|s| !s.is_empty());
    let v: Vec<f64> = numbers
        .map(|s| {
            s.parse::<f64>().map_err(|_| {
                let shown: String = s.chars().take(40).collect();
                anyhow::anyhow!("{}: {shown:?} is not a number", path.display())
            })
        })
        .collect::<Result<_>>()?;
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
                Camera::NyuScan(scan) if !scan.exists() => format!(
                    "preparing {} (--scan names another scan; --intrinsics gives a camera of \
                     your own)",
                    path.display()
                ),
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

/// One input's prediction with what its pictures need: the sample and its grid's origin.
pub struct Predicted<'a> {
    /// The dataset of the model (class names and colours, the grid's frame).
    pub dataset: Dataset,
    /// The prepared input.
    pub sample: &'a Sample,
    /// The grid's scene-frame origin.
    pub origin: [f64; 3],
    /// The network's output.
    pub pred: &'a Prediction,
}

/// Writes the labels, rendering, point cloud (and logits, interactive view) of a prediction
/// into `out` as `STEM.*`, all or none; returns the paths. Each stage's time goes to `stages`.
pub fn write_outputs(
    p: &Predicted,
    out: &Path,
    stem: &str,
    extras: Extras,
    stages: &mut Stages,
) -> Result<Vec<PathBuf>> {
    let (sample, pred) = (p.sample, p.pred);
    // Everything that can fail on the inputs comes before the first file is written.
    let view = GridView::new(p.dataset, sample, p.origin, pred.dims)?;
    let rendering = view.render(&pred.labels)?;
    stages.mark("rendering");
    common::out_dir(out)?;
    // All of the outputs or none: each is staged, then all are renamed into place.
    let mut set = OutputSet::new();
    set.stage_bytes(
        &out.join(format!("{stem}.{}", inputs::LABELS_EXTENSION)),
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
const OUTPUTS: [&str; 5] = [inputs::LABELS_EXTENSION, "png", "ply", "html", "logits.npy"];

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

/// What the command line asks for, checked: the inputs and how to predict and write them.
struct Plan {
    inputs: Vec<Input>,
    dataset: Dataset,
    factor: usize,
    extras: Extras,
    /// More than one input: a progress bar, a skipped image does not end the command.
    many: bool,
    /// Many inputs with --strict: all checked first, all outputs or none.
    all_or_none: bool,
}

impl Plan {
    /// Every input, checked before any forward (--strict over many images).
    fn check_all(&self) -> Result<()> {
        for input in &self.inputs {
            prepare(input, self.dataset, self.factor, &Ui { quiet: true })?;
        }
        Ok(())
    }
}

/// The model, loaded on the first input that is prepared (so that a bad first image is
/// reported before the seconds that loading takes).
struct LazyModel {
    file: Option<WeightFile>,
    cfg: Config,
    device: Device,
    model: Option<MonoScene>,
}

impl LazyModel {
    fn get(&mut self, stages: &mut Stages) -> Result<&MonoScene> {
        if let (None, Some(f)) = (&self.model, self.file.take()) {
            self.model = Some(common::load_weights(f, &self.cfg, &self.device)?);
            stages.mark("weights");
        }
        self.model
            .as_ref()
            .context("the model could not be loaded before")
    }
}

/// Predicts one input and writes its files into `out`.
fn predict_one(
    plan: &Plan,
    input: &Input,
    model: &mut LazyModel,
    a: &Args,
    out: &Path,
    ui: &Ui,
    stages: &mut Stages,
) -> Result<(Prediction, Vec<PathBuf>)> {
    let prepared = prepare(input, plan.dataset, plan.factor, ui);
    stages.mark("image and camera");
    // The model's loading is everyone's: its failure ends the command, not only this input.
    let device = model.device.clone();
    let model = match prepared {
        Err(e) if !plan.many || a.strict => return Err(e),
        _ => model.get(stages).map_err(Fatal::wrap)?,
    };
    let (sample, origin) = prepared?;
    let pred = with_precision(a.run.precision(), || predict(model, &sample, &device))
        .context("running the network")?;
    stages.mark("forward");
    let p = Predicted {
        dataset: plan.dataset,
        sample: &sample,
        origin,
        pred: &pred,
    };
    let files = write_outputs(&p, out, &input.stem, plan.extras, stages)?;
    Ok((pred, files))
}

/// An error that ends the command even where an input's own failure would only skip it.
#[derive(Debug)]
struct Fatal(anyhow::Error);

impl Fatal {
    fn wrap(e: anyhow::Error) -> anyhow::Error {
        anyhow::Error::new(Fatal(e))
    }
}

impl std::fmt::Display for Fatal {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{:#}", self.0)
    }
}

impl std::error::Error for Fatal {}

/// The checked plan and the model's header, before any weight is read.
fn plan(a: &Args, ui: &Ui, stages: &mut Stages) -> Result<(Plan, LazyModel)> {
    let device = a.run.device.open()?;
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
    let inputs = inputs(a, dataset)?;
    let many = inputs.len() > 1;
    let plan = Plan {
        inputs,
        dataset,
        factor,
        extras: Extras {
            logits: a.save_logits,
            html: !a.no_html,
        },
        many,
        all_or_none: many && a.strict,
    };
    let model = LazyModel {
        file: Some(file),
        cfg,
        device,
        model: None,
    };
    Ok((plan, model))
}

/// The error of a skipped input, as one line naming its image.
fn skip_line(input: &Input, e: &anyhow::Error) -> String {
    let why = common::one_line(e);
    let name = common::printable(&input.image.display().to_string(), 400);
    match why.contains(&name) {
        true => why,
        false => format!("{name}: {why}"),
    }
}

/// Runs the command.
pub fn run(a: Args, ui: &Ui) -> Result<()> {
    let started = std::time::Instant::now();
    let mut stages = Stages::default();
    let (plan, mut model) = plan(&a, ui, &mut stages)?;
    if plan.all_or_none {
        plan.check_all()?;
    }
    // A folder made here goes again unless a file is written into it.
    let mut created = Some(OutDir::create(&a.out, &[])?);
    let staged = match plan.all_or_none {
        true => Some(Staging::new(&a.out)?),
        false => None,
    };
    let out = staged.as_ref().map_or(a.out.as_path(), Staging::dir);
    let bar = match plan.many {
        true => ui.bar(plan.inputs.len(), "predict"),
        false => indicatif::ProgressBar::hidden(),
    };
    let mut skipped: Vec<String> = Vec::new();
    for input in &plan.inputs {
        match predict_one(&plan, input, &mut model, &a, out, ui, &mut stages) {
            Ok((pred, files)) => {
                if staged.is_none() {
                    // Written: the folder is the user's now.
                    created.take().into_iter().for_each(OutDir::keep);
                    bar.suspend(|| print_paths(&files));
                }
                if !plan.many {
                    ui.info(format!("forward: {:.2} s", stages.seconds("forward")));
                    ui.info(voxel_line(plan.dataset, &pred.labels));
                }
            }
            Err(e) if plan.many && !a.strict && e.downcast_ref::<Fatal>().is_none() => {
                let why = skip_line(input, &e);
                // Shown even with --quiet: it is no progress report.
                bar.suspend(|| eprintln!("warning: skipped {why}"));
                skipped.push(why);
            }
            Err(e) => return Err(e),
        }
        if a.verbose {
            let line = stages.line("forward");
            match plan.many {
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
    summary(&plan, &skipped, started, ui)
}

/// The closing line over many images, and the command's error when some were skipped.
fn summary(plan: &Plan, skipped: &[String], started: std::time::Instant, ui: &Ui) -> Result<()> {
    let n = plan.inputs.len();
    if plan.many {
        let done = n - skipped.len();
        let secs = started.elapsed().as_secs_f64();
        let tail = match skipped.len() {
            0 => String::new(),
            k => format!("; skipped {k}"),
        };
        ui.info(format!(
            "predicted {done} of {n} images in {secs:.1} s ({:.3} images/s){tail}",
            done as f64 / secs.max(1e-9),
        ));
    }
    if let Some(why) = skipped.first() {
        bail!(
            "{} of {n} images could not be predicted (the first: {why})",
            skipped.len()
        );
    }
    Ok(())
}
