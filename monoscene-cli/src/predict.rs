//! `monoscene predict`: one image to a voxel grid, its rendering and its point cloud.

use crate::common::{self, Preset, Stages, Ui};
use crate::output::{npy_f32, npy_u8, OutputSet};
use crate::render::{png, Frustum, VoxelScene};
use anyhow::{bail, Context, Result};
use monoscene::classes::classes;
use monoscene::data::camera::Intrinsics;
use monoscene::data::image::RgbImage;
use monoscene::data::kitti::{self, KittiCalib, KittiOptions};
use monoscene::data::nyu::{self, NyuOptions, NyuScan};
use monoscene::data::rng::Rng;
use monoscene::data::Sample;
use monoscene::infer::{output_fov, predict, Prediction};
use monoscene::model::ops::with_precision;
use monoscene::model::Dataset;
use monoscene::scene::{check_pose, custom_sample, default_pose, GridPlacement};
use std::path::{Path, PathBuf};

/// Arguments of `monoscene predict`.
#[derive(clap::Args)]
pub struct Args {
    /// Checkpoint (`.ckpt` or `.safetensors`).
    #[arg(long)]
    checkpoint: PathBuf,
    /// Dataset geometry; must match the checkpoint's (read from it when omitted).
    #[arg(long, value_enum)]
    preset: Option<Preset>,
    /// RGB image (PNG or JPEG).
    #[arg(long)]
    image: PathBuf,
    /// NYUv2 `.bin` scan giving the camera pose and volume origin.
    #[arg(long, conflicts_with_all = ["calib", "intrinsics"])]
    scan: Option<PathBuf>,
    /// SemanticKITTI `calib.txt` (P2 and Tr).
    #[arg(long, conflicts_with = "intrinsics")]
    calib: Option<PathBuf>,
    /// A custom pinhole camera `fx,fy,cx,cy`; the scene volume is placed in front of it. Images
    /// of more than 4x the dataset's pixels are scaled down with their intrinsics.
    #[arg(long, value_delimiter = ',')]
    intrinsics: Option<Vec<f64>>,
    /// Camera-to-scene pose for `--intrinsics`: a text file of 16 numbers (row-major 4x4, a
    /// rigid transform; scene z is up, the camera looks along its own z, image y down). The
    /// volume is placed along the camera's horizontal viewing direction.
    #[arg(long, requires = "intrinsics")]
    pose: Option<PathBuf>,
    /// Output folder.
    #[arg(long)]
    out: PathBuf,
    /// Also write the logits (`STEM.logits.npy`, f32, C x grid).
    #[arg(long)]
    save_logits: bool,
    /// Run the convolutions with bf16 products and f32 sums (about 1.5x faster on CPUs with
    /// AVX512-BF16; on the official NYUv2 network 99.6 % of the labels stay the same).
    #[arg(long)]
    bf16: bool,
    /// Print the seconds of each stage (checkpoint, image and camera, weights, forward,
    /// rendering, each output file).
    #[arg(long)]
    verbose: bool,
}

fn read_pose(path: &Path) -> Result<[[f64; 4]; 4]> {
    // Sixteen numbers: a file of more than 64 KiB is no pose.
    let len = std::fs::metadata(path)
        .with_context(|| format!("reading {}", path.display()))?
        .len();
    if len > 64 << 10 {
        bail!("{}: {len} bytes is no 4x4 pose", path.display());
    }
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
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

/// Most pixels of a custom camera's image: 4x the dataset's own image (larger ones are
/// scaled down, with their intrinsics: the network's memory grows with the image).
fn max_pixels(dataset: Dataset) -> usize {
    4 * match dataset {
        Dataset::Nyu => nyu::IMG_W * nyu::IMG_H,
        Dataset::Kitti => kitti::IMG_W * kitti::IMG_H,
    }
}

/// Fewest pixels per side: the network's deepest features are 1:32.
const MIN_SIDE: usize = 32;

/// A custom camera's image and intrinsics, scaled down to [`max_pixels`] when larger.
fn fit_image(
    image: RgbImage,
    k: Intrinsics,
    dataset: Dataset,
    path: &Path,
) -> Result<(RgbImage, Intrinsics)> {
    let (w, h) = (image.width, image.height);
    if w < MIN_SIDE || h < MIN_SIDE {
        bail!(
            "{}: {w}x{h} is too small (at least {MIN_SIDE} pixels a side)",
            path.display()
        );
    }
    let max = max_pixels(dataset);
    if w * h <= max {
        return Ok((image, k));
    }
    let f = (max as f64 / (w * h) as f64).sqrt();
    let (nw, nh) = (
        ((w as f64 * f).floor() as usize).max(MIN_SIDE),
        ((h as f64 * f).floor() as usize).max(MIN_SIDE),
    );
    let (sx, sy) = (nw as f64 / w as f64, nh as f64 / h as f64);
    // Pixel centres: u' + 0.5 = (u + 0.5) s.
    let k = Intrinsics {
        fx: k.fx * sx,
        fy: k.fy * sy,
        cx: (k.cx + 0.5) * sx - 0.5,
        cy: (k.cy + 0.5) * sy - 0.5,
    };
    let image = image
        .resized(nw, nh)
        .with_context(|| format!("scaling {} down", path.display()))?;
    Ok((image, k))
}

/// The prepared sample, the grid's scene-frame origin.
fn prepare(a: &Args, dataset: Dataset, ui: &Ui) -> Result<(Sample, [f64; 3])> {
    if !a.image.exists() {
        bail!("{}: no such image", a.image.display());
    }
    let image =
        RgbImage::open(&a.image).with_context(|| format!("reading {}", a.image.display()))?;
    let name = common::stem(&a.image);
    let mut rng = Rng::new(0);
    if let Some(k) = &a.intrinsics {
        let max = monoscene::data::camera::MAX_INTRINSIC;
        if k.len() != 4
            || k.iter().any(|v| !v.is_finite() || v.abs() > max)
            || k[0] < 1.0
            || k[1] < 1.0
        {
            bail!(
                "--intrinsics: fx, fy must be at least 1 pixel and all values finite and at most \
                 {max:e} pixels, got {k:?}"
            );
        }
        let pose = match &a.pose {
            Some(p) => read_pose(p)?,
            None => default_pose(dataset),
        };
        let intr = Intrinsics {
            fx: k[0],
            fy: k[1],
            cx: k[2],
            cy: k[3],
        };
        let size = (image.width, image.height);
        let (image, intr) = fit_image(image, intr, dataset, &a.image)?;
        if (image.width, image.height) != size {
            ui.info(format!(
                "scaled {} from {}x{} to {}x{} (and its intrinsics)",
                a.image.display(),
                size.0,
                size.1,
                image.width,
                image.height
            ));
        }
        let (s, vol) = custom_sample(dataset, &name, &image, intr, pose)
            .context("--pose: the camera pose is not invertible")?;
        if !s
            .projections
            .iter()
            .any(|p| p.projection.fov_mask.contains(&true))
        {
            bail!(
                "no voxel of the scene volume is in view of this camera (check --intrinsics \
                 and --pose: the camera looks along its z axis, image y down)"
            );
        }
        return Ok((s, vol.origin));
    }
    match dataset {
        Dataset::Nyu => {
            let scan = a
                .scan
                .as_ref()
                .context("NYUv2 needs --scan NYU.bin (or --intrinsics)")?;
            let targets = NyuScan::read(scan)
                .with_context(|| format!("reading {}", scan.display()))?
                .targets();
            let o = targets.voxel_origin;
            let s = nyu::build_sample(
                &name,
                &targets,
                image,
                &a.image,
                &NyuOptions::eval(),
                &mut rng,
            )
            .with_context(|| {
                format!(
                    "preparing {} with the camera of {}",
                    a.image.display(),
                    scan.display()
                )
            })?;
            Ok((s, [o[0] as f64, o[1] as f64, o[2] as f64]))
        }
        Dataset::Kitti => {
            let calib = a
                .calib
                .as_ref()
                .context("SemanticKITTI needs --calib calib.txt (or --intrinsics)")?;
            let c =
                KittiCalib::read(calib).with_context(|| format!("reading {}", calib.display()))?;
            let s = kitti::build_sample(
                &name,
                &c,
                None,
                image,
                &a.image,
                &KittiOptions::eval(),
                &mut rng,
            )
            .with_context(|| format!("preparing {}", a.image.display()))?;
            Ok((s, kitti::VOX_ORIGIN))
        }
    }
}

/// Classes the renderings leave out: NYUv2's ceiling (it would cover the room, as in the
/// paper's figures).
fn hidden_classes(dataset: Dataset) -> &'static [u8] {
    match dataset {
        Dataset::Nyu => &[1],
        Dataset::Kitti => &[],
    }
}

/// Renders `labels` (the output grid of `sample`) with the dataset's colours and the camera.
pub fn render_grid(
    dataset: Dataset,
    sample: &Sample,
    origin: [f64; 3],
    labels: &[u8],
    dims: [usize; 3],
) -> Result<image::RgbImage> {
    let place =
        GridPlacement::of(dataset, sample, origin).context("the camera pose is not invertible")?;
    let info = classes(dataset);
    let fov: Option<Vec<bool>> =
        output_fov(sample, dims)?.map(|f| f.into_iter().map(|v| v != 0).collect());
    let k = &sample.intrinsics;
    let far = match dataset {
        Dataset::Nyu => 4.0,
        Dataset::Kitti => 35.0,
    };
    let frustum = Frustum::pinhole(
        [k.fx, k.fy, k.cx, k.cy],
        (sample.img_w as u32, sample.img_h as u32),
        &place.cam_pose,
        far,
    );
    let scene = VoxelScene {
        labels,
        dims,
        axes: place.axes,
        origin: place.origin,
        voxel_size: place.voxel_size,
        up: place.up,
        colors: &info.colors,
        fov: fov.as_deref(),
        frustum: Some(frustum),
        hidden: hidden_classes(dataset),
    };
    scene.render(960, 720)
}

/// Writes the labels, rendering, point cloud (and logits) of a prediction; returns the paths.
/// Each stage's time goes to `stages`.
#[allow(clippy::too_many_arguments)]
pub fn write_outputs(
    dataset: Dataset,
    sample: &Sample,
    origin: [f64; 3],
    pred: &Prediction,
    out: &Path,
    stem: &str,
    logits: bool,
    stages: &mut Stages,
) -> Result<Vec<PathBuf>> {
    let d = pred.dims;
    // Everything that can fail on the inputs comes before the first file is written.
    let rendering = render_grid(dataset, sample, origin, &pred.labels, d)?;
    let place =
        GridPlacement::of(dataset, sample, origin).context("the camera pose is not invertible")?;
    stages.mark("rendering");
    common::out_dir(out)?;
    // All of the outputs or none: each is staged, then all are renamed into place.
    let mut set = OutputSet::new();
    set.stage_bytes(
        &out.join(format!("{stem}.labels.npy")),
        &npy_u8(&d, &pred.labels),
    )?;
    stages.mark("labels.npy");
    set.stage_bytes(&out.join(format!("{stem}.png")), &png(&rendering)?)?;
    stages.mark("png");
    let info = classes(dataset);
    let ply = VoxelScene {
        labels: &pred.labels,
        dims: d,
        axes: place.axes,
        origin: place.origin,
        voxel_size: place.voxel_size,
        up: place.up,
        colors: &info.colors,
        fov: None,
        frustum: None,
        hidden: &[],
    }
    .ply()?;
    set.stage_bytes(&out.join(format!("{stem}.ply")), &ply)?;
    stages.mark("ply");
    if logits {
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
const OUTPUTS: [&str; 4] = ["labels.npy", "png", "ply", "logits.npy"];

/// Runs the command.
pub fn run(a: Args, ui: &Ui) -> Result<()> {
    let mut stages = Stages::default();
    let device = common::device()?;
    // The output folder, image and camera are checked before the weights are loaded.
    if a.out.exists() && !a.out.is_dir() {
        bail!("--out {}: exists and is not a folder", a.out.display());
    }
    // No output may replace an input (`--out` the image's folder, a PNG image).
    let stem = common::stem(&a.image);
    let inputs: Vec<PathBuf> = [Some(&a.image), a.scan.as_ref(), a.calib.as_ref()]
        .into_iter()
        .flatten()
        .chain([&a.checkpoint])
        .filter_map(|p| p.canonicalize().ok())
        .collect();
    for ext in OUTPUTS {
        let p = a.out.join(format!("{stem}.{ext}"));
        if p.canonicalize().is_ok_and(|c| inputs.contains(&c)) {
            bail!(
                "{}: an output of predict would replace this input; choose another --out",
                p.display()
            );
        }
    }
    let (file, cfg) = common::open_checkpoint(&a.checkpoint, a.preset, ui)?;
    stages.mark("checkpoint header");
    let dataset = cfg.dataset;
    let (sample, origin) = prepare(&a, dataset, ui)?;
    stages.mark("image and camera");
    let model = common::load_weights(file, &cfg, &device)?;
    stages.mark("weights");
    let pred = with_precision(common::precision(a.bf16), || {
        predict(&model, &sample, &device)
    })
    .context("running the network")?;
    stages.mark("forward");
    ui.info(format!("forward: {:.2} s", stages.seconds("forward")));
    let files = write_outputs(
        dataset,
        &sample,
        origin,
        &pred,
        &a.out,
        &stem,
        a.save_logits,
        &mut stages,
    )?;
    let info = classes(dataset);
    let mut counts = vec![0usize; info.names.len()];
    for &l in &pred.labels {
        if let Some(c) = counts.get_mut(l as usize) {
            *c += 1;
        }
    }
    let occupied: Vec<String> = counts
        .iter()
        .enumerate()
        .skip(1)
        .filter(|(_, c)| **c > 0)
        .map(|(i, c)| format!("{} {c}", info.names[i]))
        .collect();
    ui.info(format!("predicted voxels: {}", occupied.join(", ")));
    for f in files {
        println!("{}", f.display());
    }
    if a.verbose {
        eprintln!("{}", stages.line("forward"));
    }
    Ok(())
}
