//! What `predict` runs on: images (files or folders) or a sequence folder, each with its
//! camera, resolved and checked before the network is loaded.

use anyhow::{bail, Context, Result};
use monoscene::data::camera::Intrinsics;
use monoscene::data::kitti::KittiCalib;
pub use monoscene::infer::Camera;
use monoscene::model::Dataset;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// One image to predict.
#[derive(Clone)]
pub struct Input {
    /// The image file.
    pub image: PathBuf,
    /// Its camera.
    pub camera: Camera,
    /// The outputs' file-name stem (`STEM.labels.npy`, ...).
    pub stem: String,
}

impl Input {
    /// The files this input reads (none of the outputs may replace one).
    pub fn files(&self) -> Vec<&Path> {
        match &self.camera {
            Camera::NyuScan(s) => vec![self.image.as_path(), s.as_path()],
            _ => vec![self.image.as_path()],
        }
    }
}

/// The extension of the labels `predict` writes after an image's stem.
pub const LABELS_EXTENSION: &str = "labels.npy";

/// Image file extensions `predict` reads from folders.
const IMAGE_EXTENSIONS: [&str; 3] = ["png", "jpg", "jpeg"];

fn is_image(p: &Path) -> bool {
    p.is_file()
        && p.extension()
            .and_then(|e| e.to_str())
            .is_some_and(|e| IMAGE_EXTENSIONS.contains(&e.to_ascii_lowercase().as_str()))
}

/// The images in `dir`, sorted by name; with `nyu_colour`, only NYUv2's `NAME_color.*`. A
/// `NAME.png` beside `NAME.labels.npy` is the rendering an earlier `predict` wrote there, not
/// an input.
fn images_in(dir: &Path, nyu_colour: bool) -> Result<Vec<PathBuf>> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(dir).with_context(|| format!("reading {}", dir.display()))? {
        let p = e
            .with_context(|| format!("reading {}", dir.display()))?
            .path();
        let rendering = p.extension().is_some_and(|e| e == "png")
            && p.with_extension(LABELS_EXTENSION).is_file();
        if is_image(&p)
            && !rendering
            && (!nyu_colour || crate::common::stem(&p).ends_with("_color"))
        {
            out.push(p);
        }
    }
    out.sort();
    if out.is_empty() {
        let what = if nyu_colour {
            "no NYUv2 images (NAME_color.jpg beside NAME.bin)"
        } else {
            "no PNG or JPEG images"
        };
        bail!("{}: {what}", dir.display());
    }
    Ok(out)
}

/// The NYUv2 scan beside an image: `NAME.bin` for `NAME_color.jpg` (whether it exists is the
/// input's own matter: one image without its scan is skipped, not the whole folder).
fn scan_beside(image: &Path) -> PathBuf {
    // From the name's bytes, not its text: a name that is not UTF-8 finds its scan too.
    #[cfg(unix)]
    {
        use std::os::unix::ffi::{OsStrExt, OsStringExt};
        let stem = image.file_stem().unwrap_or_default().as_bytes();
        let mut name = stem.strip_suffix(b"_color").unwrap_or(stem).to_vec();
        name.extend_from_slice(b".bin");
        image.with_file_name(std::ffi::OsString::from_vec(name))
    }
    #[cfg(not(unix))]
    {
        let stem = crate::common::stem(image);
        let name = stem.strip_suffix("_color").unwrap_or(&stem);
        image.with_file_name(format!("{name}.bin"))
    }
}

/// The cameras given on the command line.
pub struct Cameras<'a> {
    /// `--scan`.
    pub scan: Option<&'a Path>,
    /// `--calib`.
    pub calib: Option<&'a Path>,
    /// `--intrinsics` (checked) and `--pose` (read).
    pub custom: Option<(Intrinsics, [[f64; 4]; 4])>,
}

/// The inputs of `--image` paths (files or folders) for a model of `dataset`.
pub fn from_images(paths: &[PathBuf], dataset: Dataset, cams: &Cameras) -> Result<Vec<Input>> {
    let calib = match cams.calib {
        Some(c) if cams.custom.is_none() => {
            Some(KittiCalib::read(c).with_context(|| format!("reading {}", c.display()))?)
        }
        _ => None,
    };
    if dataset == Dataset::Kitti && calib.is_none() && cams.custom.is_none() {
        bail!("SemanticKITTI needs --calib calib.txt (or --intrinsics)");
    }
    let nyu_scans = dataset == Dataset::Nyu && cams.custom.is_none();
    let mut images = Vec::new();
    for p in paths {
        if p.is_dir() {
            images.extend(images_in(p, nyu_scans)?);
        } else if p.exists() {
            images.push(p.clone());
        } else {
            bail!("{}: no such image", p.display());
        }
    }
    if cams.scan.is_some() && images.len() > 1 {
        bail!(
            "--scan gives the camera of one image, and {} were given: leave it out to read each \
             NAME_color.jpg's NAME.bin beside it",
            images.len()
        );
    }
    let inputs: Vec<Input> = images
        .into_iter()
        .map(|image| {
            let camera = if let Some((intrinsics, pose)) = cams.custom {
                Camera::Pinhole {
                    intrinsics,
                    pose: Some(pose),
                }
            } else if let Some(c) = calib {
                Camera::Kitti(c)
            } else if dataset == Dataset::Kitti360 {
                Camera::Kitti360
            } else if let Some(s) = cams.scan {
                Camera::NyuScan(s.to_path_buf())
            } else {
                Camera::NyuScan(scan_beside(&image))
            };
            let stem = crate::common::stem(&image);
            Input {
                image,
                camera,
                stem,
            }
        })
        .collect();
    distinct_stems(&inputs)?;
    Ok(inputs)
}

/// The inputs of a sequence folder: SemanticKITTI's (`image_2/*.png` with `calib.txt`) or
/// KITTI-360's (`data_2d_raw/SEQ`, holding `image_00/data_rect/*.png`).
pub fn from_sequence(dir: &Path, dataset: Dataset) -> Result<Vec<Input>> {
    if !dataset.outdoor() {
        bail!(
            "--sequence {}: sequences are SemanticKITTI's or KITTI-360's, and this checkpoint is \
             a NYUv2 model",
            dir.display()
        );
    }
    let (images, camera) = if dir.join("image_2").is_dir() {
        let calib = dir.join("calib.txt");
        let c = KittiCalib::read(&calib).with_context(|| format!("reading {}", calib.display()))?;
        (dir.join("image_2"), Camera::Kitti(c))
    } else if dir.join("image_00/data_rect").is_dir() {
        (dir.join("image_00/data_rect"), Camera::Kitti360)
    } else {
        bail!(
            "--sequence {}: neither a SemanticKITTI sequence (image_2/ and calib.txt) nor a \
             KITTI-360 one (image_00/data_rect/)",
            dir.display()
        );
    };
    let inputs: Vec<Input> = images_in(&images, false)?
        .into_iter()
        .map(|image| Input {
            stem: crate::common::stem(&image),
            image,
            camera: camera.clone(),
        })
        .collect();
    distinct_stems(&inputs)?;
    Ok(inputs)
}

/// Refuses two inputs whose outputs would have the same names.
fn distinct_stems(inputs: &[Input]) -> Result<()> {
    let mut seen: BTreeMap<&str, &Path> = BTreeMap::new();
    for i in inputs {
        if let Some(other) = seen.insert(&i.stem, &i.image) {
            bail!(
                "{} and {} would both write {}.*: predict them into different --out folders",
                other.display(),
                i.image.display(),
                i.stem
            );
        }
    }
    Ok(())
}
