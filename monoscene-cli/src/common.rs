//! What the subcommands share: presets, devices, progress bars, model loading.

use anyhow::{bail, Context, Result};
use candle_core::Device;
use indicatif::{ProgressBar, ProgressStyle};
use monoscene::model::weights::WeightFile;
use monoscene::model::{Config, Dataset, MonoScene};
use std::path::Path;

/// Output settings.
pub struct Ui {
    /// No progress or informational output.
    pub quiet: bool,
}

impl Ui {
    /// A progress bar over `n` items (hidden when quiet).
    pub fn bar(&self, n: usize, what: &str) -> ProgressBar {
        if self.quiet {
            return ProgressBar::hidden();
        }
        let pb = ProgressBar::new(n as u64);
        pb.set_style(
            ProgressStyle::with_template(
                // The bar takes what the terminal's width leaves, so that a line never wraps.
                "{msg:>10} [{wide_bar}] {pos}/{len} {elapsed_precise} eta {eta}",
            )
            .unwrap_or_else(|_| ProgressStyle::default_bar())
            .progress_chars("=> "),
        );
        pb.set_message(what.to_string());
        pb
    }

    /// Prints a line unless quiet.
    pub fn info(&self, msg: impl AsRef<str>) {
        if !self.quiet {
            // A line may name a stranger's file, whose name a terminal could act on.
            eprintln!("{}", printable(msg.as_ref(), 2000));
        }
    }

    /// Prints a warning line on stderr, quiet or not.
    pub fn warn(&self, msg: impl AsRef<str>) {
        eprintln!("warning: {}", printable(msg.as_ref(), 2000));
    }
}

/// `text` as one printable line of at most `max` bytes (and three dots): control characters
/// (newlines, terminal escapes) and Unicode format characters (bidirectional overrides,
/// zero-width marks) become spaces.
pub fn printable(text: &str, max: usize) -> String {
    let mut out: String = text
        .chars()
        .map(|c| if hidden(c) { ' ' } else { c })
        .collect();
    if out.len() > max {
        let mut end = max;
        while !out.is_char_boundary(end) {
            end -= 1;
        }
        out.truncate(end);
        out.push_str("...");
    }
    out
}

/// Whether `c` is a control character, a Unicode format character (general categories Cc
/// and Cf) or a line or paragraph separator: what a terminal acts on, or shows as something
/// else than itself.
fn hidden(c: char) -> bool {
    c.is_control()
        || matches!(c,
            '\u{ad}' | '\u{600}'..='\u{605}' | '\u{61c}' | '\u{6dd}' | '\u{70f}'
            | '\u{890}'..='\u{891}' | '\u{8e2}' | '\u{180e}' | '\u{200b}'..='\u{200f}'
            | '\u{202a}'..='\u{202e}' | '\u{2060}'..='\u{2064}' | '\u{2066}'..='\u{206f}'
            | '\u{2028}'..='\u{2029}' | '\u{feff}' | '\u{fff9}'..='\u{fffb}' | '\u{110bd}' | '\u{110cd}'
            | '\u{13430}'..='\u{1343f}' | '\u{1bca0}'..='\u{1bca3}'
            | '\u{1d173}'..='\u{1d17a}' | '\u{e0001}' | '\u{e0020}'..='\u{e007f}')
}

/// Prints the path of a file written as a line of standard output, cleaned as [`printable`]
/// cleans a message: a file name cannot act on the terminal or print a second line.
pub fn print_path(path: &Path) {
    println!(
        "{}",
        printable(&path.display().to_string(), MAX_PRINTED_PATH)
    );
}

/// A path is printed whole up to this many bytes (Linux's PATH_MAX).
const MAX_PRINTED_PATH: usize = 4096;

/// The dataset preset of the command line.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Preset {
    /// NYUv2 (indoor, 60x36x60, 12 classes).
    Nyu,
    /// SemanticKITTI (outdoor, 256x256x32, 20 classes).
    Kitti,
    /// SSCBench-KITTI-360 (outdoor, 256x256x32, 19 classes).
    Kitti360,
}

impl Preset {
    /// The name as typed on the command line.
    pub fn name(self) -> &'static str {
        match self {
            Preset::Nyu => "nyu",
            Preset::Kitti => "kitti",
            Preset::Kitti360 => "kitti360",
        }
    }
}

impl From<Preset> for Dataset {
    fn from(p: Preset) -> Self {
        match p {
            Preset::Nyu => Dataset::Nyu,
            Preset::Kitti => Dataset::Kitti,
            Preset::Kitti360 => Dataset::Kitti360,
        }
    }
}

/// The convolution precision of a `--bf16` flag; says once on stderr when this CPU (or the
/// forced kernel path) has no bf16 products, so the run is f32.
pub fn precision(bf16: bool) -> monoscene::model::ops::Precision {
    use monoscene::model::ops::{bf16_available, isa, Precision};
    if bf16 {
        if !bf16_available() {
            eprintln!(
                "note: --bf16 needs AVX512-BF16, which the {} kernel path of this CPU lacks: running in f32",
                isa()
            );
        }
        Precision::Bf16
    } else {
        Precision::F32
    }
}

/// The compute device of a `--device` name (`cpu`, `cuda`, `cuda:N`).
pub fn device(spec: &str) -> Result<Device> {
    Ok(monoscene::model::device::parse(spec)?)
}

/// `--device`: where the network runs.
#[derive(clap::Args, Clone, Debug)]
pub struct DeviceArg {
    /// The device: cpu, cuda (the first GPU) or cuda:N; CUDA needs a build with
    /// `--features cuda`.
    #[arg(long, default_value = "cpu")]
    pub device: String,
}

impl DeviceArg {
    /// The device, opened.
    pub fn open(&self) -> Result<Device> {
        device(&self.device)
    }
}

/// Opens a checkpoint (`.ckpt` or `.safetensors`) and reads its configuration, checking it
/// against `--preset` if given, without loading the weights (so that the other arguments can
/// be checked before the seconds that loading takes).
/// Says (unless quiet) which calls the file's pickle asked for that were read as inert data.
/// `project_res` given replaces the file's 2D scales; else a file that does not say them is
/// warned about.
pub fn open_checkpoint(
    path: &Path,
    preset: Option<Preset>,
    project_res: Option<&[usize]>,
    ui: &Ui,
) -> Result<(WeightFile, Config)> {
    if !path.exists() {
        bail!("{}: no such checkpoint", path.display());
    }
    // The library's errors name the file.
    let file = WeightFile::open(path)?;
    if !file.foreign_calls().is_empty() {
        ui.info(format!(
            "note: {}: its pickle asks to call {}; nothing was run (read as inert data)",
            path.display(),
            printable(&file.foreign_calls().join(", "), 400)
        ));
    }
    let mut cfg = MonoScene::config_of(&file)
        .with_context(|| format!("reading the configuration of {}", path.display()))?;
    if let Some(res) = project_res {
        cfg.project_res = res.to_vec();
        cfg.validate()
            .map_err(|e| anyhow::anyhow!("--project-res: {e}"))?;
    } else if MonoScene::project_res_from_preset(&file)? {
        ui.warn(format!(
            "{}: it does not say FLoSP's 2D scales (no hyper-parameters give project_res), so \
             the {} preset's project_res {:?} is used: a network trained with other scales \
             predicts wrong labels. `monoscene convert --project-res` writes a file that says \
             them",
            path.display(),
            cfg.dataset.name(),
            cfg.project_res
        ));
    }
    if let Some(p) = preset {
        let want: Dataset = p.into();
        if cfg.dataset != want {
            bail!(
                "{}: a {} checkpoint, but --preset {} was given",
                path.display(),
                cfg.dataset.name(),
                p.name()
            );
        }
    }
    Ok((file, cfg))
}

/// Refuses a network (read from `path`) whose scene is not its dataset's: `predict` and
/// `eval` build their cameras and grids from the dataset's geometry (`export` takes any).
pub fn check_dataset_scene(path: &Path, cfg: &Config) -> Result<()> {
    let scene = Config::preset(cfg.dataset).full_scene_size;
    if cfg.full_scene_size != scene {
        bail!(
            "{}: its configuration's scene is {:?} voxels, but {} scenes are {scene:?}",
            path.display(),
            cfg.full_scene_size,
            cfg.dataset.name()
        );
    }
    Ok(())
}

/// The network a command runs (predict, eval, export): `--checkpoint` and the `--preset` it
/// must be for.
#[derive(clap::Args)]
pub struct ModelArgs {
    /// Checkpoint (`.ckpt` or `.safetensors`).
    #[arg(long)]
    pub checkpoint: std::path::PathBuf,
    /// Dataset; must match the checkpoint's (read from it when omitted).
    #[arg(long, value_enum)]
    pub preset: Option<Preset>,
}

impl ModelArgs {
    /// [`open_checkpoint`] of these arguments.
    pub fn open(&self, ui: &Ui) -> Result<(WeightFile, Config)> {
        open_checkpoint(&self.checkpoint, self.preset, None, ui)
    }

    /// [`ModelArgs::open`], for a command that builds the dataset's cameras and grids
    /// ([`check_dataset_scene`]).
    pub fn open_for_images(&self, ui: &Ui) -> Result<(WeightFile, Config)> {
        let (file, cfg) = self.open(ui)?;
        check_dataset_scene(&self.checkpoint, &cfg)?;
        Ok((file, cfg))
    }
}

/// How a command runs the network on images (predict, eval): `--bf16` and `--downscale`.
#[derive(clap::Args)]
pub struct RunArgs {
    /// Run the convolutions with bf16 products and f32 sums (about 1.5x faster on CPUs with
    /// AVX512-BF16; on the official NYUv2 network 99.6 % of the labels stay the same).
    #[arg(long)]
    pub bf16: bool,
    /// Scale the images down by this factor after reading them; by default the checkpoint's
    /// training scale (`train --downscale`, the demo's 4), 1 for official checkpoints.
    #[arg(long)]
    pub downscale: Option<usize>,
    #[command(flatten)]
    pub device: DeviceArg,
}

impl RunArgs {
    /// The image scale: `--downscale`, else the one `cfg` was trained at.
    pub fn factor(&self, cfg: &Config) -> usize {
        self.downscale.unwrap_or(cfg.image_downscale)
    }

    /// The convolution precision of `--bf16` ([`precision`]).
    pub fn precision(&self) -> monoscene::model::ops::Precision {
        precision(self.bf16)
    }
}

/// Refuses a network whose parameters alone, at `bytes_per_parameter` each (4 to run it, 16
/// to train it: weights, gradients and two optimizer moments), need more memory than the
/// machine has available (`MemAvailable`; no check where it cannot be read). A lower bound:
/// the activations come on top.
pub fn check_memory(cfg: &Config, bytes_per_parameter: u64, what: &str) -> Result<()> {
    let shapes = monoscene::model::weights::expected_shapes(|vb| MonoScene::new(cfg, vb))?;
    let params: u64 = shapes
        .values()
        .map(|s| s.iter().product::<usize>() as u64)
        .sum();
    let need = params.saturating_mul(bytes_per_parameter);
    let available = std::fs::read_to_string("/proc/meminfo").ok().and_then(|m| {
        m.lines()
            .find_map(|l| l.strip_prefix("MemAvailable:"))
            .and_then(|v| v.trim().trim_end_matches("kB").trim().parse::<u64>().ok())
            .map(|kib| kib * 1024)
    });
    if let Some(avail) = available.filter(|&a| need > a) {
        bail!(
            "{what} this network (feature {}, {:.2} G parameters) needs at least {:.1} GiB, \
             and this machine has {:.1} GiB available",
            cfg.feature,
            params as f64 / 1e9,
            need as f64 / (1u64 << 30) as f64,
            avail as f64 / (1u64 << 30) as f64
        );
    }
    Ok(())
}

/// Loads the weights of a checkpoint opened by [`open_checkpoint`] onto `device`.
pub fn load_weights(file: WeightFile, cfg: &Config, device: &Device) -> Result<MonoScene> {
    check_memory(cfg, 4, "running")?;
    let path = file.path().to_path_buf();
    MonoScene::load_with_config(file, cfg, device)
        .with_context(|| format!("loading {}", path.display()))
}

/// Creates the output folder.
pub fn out_dir(dir: &Path) -> Result<()> {
    if dir.exists() && !dir.is_dir() {
        bail!("{}: exists and is not a folder", dir.display());
    }
    if let (Ok(to), false) = (std::fs::read_link(dir), dir.exists()) {
        bail!(
            "{}: a link to {}, which does not exist",
            dir.display(),
            to.display()
        );
    }
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))
}

/// The file stem of `path` as a string.
pub fn stem(path: &Path) -> String {
    path.file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_else(|| "scene".into())
}

/// Wall-clock seconds of a command's stages, for `--verbose`.
pub struct Stages {
    /// Where the current stage began.
    last: std::time::Instant,
    done: Vec<(&'static str, f64)>,
}

impl Default for Stages {
    fn default() -> Self {
        Self {
            last: std::time::Instant::now(),
            done: Vec::new(),
        }
    }
}

impl Stages {
    /// Ends the stage `name` (it began where the previous one ended).
    pub fn mark(&mut self, name: &'static str) {
        let now = std::time::Instant::now();
        self.done.push((name, (now - self.last).as_secs_f64()));
        self.last = now;
    }

    /// Seconds of the stage `name` (0 when it did not run).
    pub fn seconds(&self, name: &str) -> f64 {
        self.done
            .iter()
            .filter(|(n, _)| *n == name)
            .map(|(_, t)| t)
            .sum()
    }

    /// One line: every stage, the total, and the total outside the stage `main`.
    pub fn line(&self, main: &str) -> String {
        let total: f64 = self.done.iter().map(|(_, t)| t).sum();
        let parts: Vec<String> = self
            .done
            .iter()
            .map(|(n, t)| format!("{n} {t:.3} s"))
            .collect();
        format!(
            "times: {}; total {total:.2} s, {:.2} s outside the {main}",
            parts.join(", "),
            total - self.seconds(main)
        )
    }
}

/// The error and its causes on one line, each cause once (an I/O error's message often
/// already ends in its source's).
pub fn one_line(e: &anyhow::Error) -> String {
    // Each cause once (contexts often repeat their source's text), each cut to a printable
    // prefix: a message can quote what a stranger's file holds.
    let mut seen = String::new();
    let mut parts: Vec<String> = Vec::new();
    for cause in e.chain() {
        let msg = cause.to_string();
        if seen.contains(&msg) {
            continue;
        }
        seen.push_str(&msg);
        // "reading F" then "F: what is wrong" reads "reading F: what is wrong".
        let msg = match (parts.last(), msg.split_once(": ")) {
            (Some(prev), Some((named, rest)))
                if !named.is_empty()
                    && prev
                        .strip_suffix(named)
                        .is_some_and(|head| head.is_empty() || head.ends_with([' ', '/'])) =>
            {
                rest.to_string()
            }
            _ => msg,
        };
        parts.push(printable(&msg, 400));
    }
    printable(&parts.join(": "), 1200)
}

#[cfg(test)]
mod tests {
    use super::{one_line, printable};
    use anyhow::Context;

    #[test]
    fn one_line_names_a_file_once() {
        let e = Err::<(), _>(anyhow::anyhow!("run1: a folder, a file was expected"))
            .context("opening run1")
            .context("resuming")
            .unwrap_err();
        assert_eq!(
            one_line(&e),
            "resuming: opening run1: a folder, a file was expected"
        );
        let e = Err::<(), _>(anyhow::anyhow!("x.bin: truncated"))
            .context("scene y")
            .unwrap_err();
        assert_eq!(one_line(&e), "scene y: x.bin: truncated");
        let e = Err::<(), _>(anyhow::anyhow!("run1: a folder"))
            .context("opening my_run1")
            .unwrap_err();
        assert_eq!(one_line(&e), "opening my_run1: run1: a folder");
    }

    #[test]
    fn printable_hides_what_a_terminal_acts_on() {
        let name = "a\u{1b}]0;title\u{7}b\nc\u{202e}d\u{200b}e\u{2066}f\u{feff}g\u{2028}h";
        assert_eq!(printable(name, 100), "a ]0;title b c d e f g h");
        assert_eq!(printable("ñandú 🦤 ü", 100), "ñandú 🦤 ü");
        assert_eq!(printable("ééé", 3), "é...");
    }
}
