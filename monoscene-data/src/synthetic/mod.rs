//! Synthetic indoor scenes in the NYUv2 file format: procedural rooms (floor, walls, ceiling,
//! windows, beds, tables, chairs, sofas, TVs, cabinets, small objects; random sizes, positions,
//! camera pitch, yaw and height), rendered by ray casting with NYUv2's camera, with their exact
//! ground truth written as SSCNet `.bin` files next to a `_color.jpg`, so that the demo and the
//! tests read them through the same [`crate::nyu`] reader as the real data.
//!
//! Every scene is a deterministic function of its seed. Geometry is a set of axis-aligned
//! boxes; a voxel takes the class of the box containing its centre, so the labels and the image
//! come from the same geometry. Space inside the room is empty (0) or the class of what fills
//! it, including the occluded space behind surfaces; space outside the room's walls, floor and
//! ceiling is unknown (255).
//!
//! Synthetic streets ([`write_street_sequence`]) do the same for SSCBench-KITTI-360's layout.

mod render;
mod rooms;
mod street;

pub use render::{render, render_classes, render_hits, SurfaceHit};
pub use rooms::{generate, Material, MaterialKind, Part, RoomStructure, SyntheticScene};
pub use street::{street_image, street_labels, write_street_frame, write_street_sequence};

use crate::error::{write_atomic, DataError, Result};
use rayon::prelude::*;
use std::path::{Path, PathBuf};

/// JPEG quality of the written `_color.jpg` images.
pub const JPEG_QUALITY: u8 = 95;

/// The name of scene `index` of a synthetic split: `SYN{index:05}_0000` (the `NAME_0000`
/// pattern of the NYUv2 release).
pub fn scene_name(index: usize) -> String {
    format!("SYN{index:05}_0000")
}

/// The seed of scene `index` of a split seeded `seed`.
pub fn scene_seed(seed: u64, index: usize) -> u64 {
    crate::rng::Rng::derive(seed, index as u64).next_u64()
}

impl SyntheticScene {
    /// Encodes the rendered image as JPEG bytes.
    pub fn jpeg(&self) -> Result<Vec<u8>> {
        let img = render(self);
        let mut out = Vec::new();
        let mut enc = image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, JPEG_QUALITY);
        enc.encode(
            &img.data,
            img.width as u32,
            img.height as u32,
            image::ExtendedColorType::Rgb8,
        )
        .map_err(|e| DataError::Invalid(format!("JPEG encoding failed: {e}")))?;
        Ok(out)
    }

    /// Writes `dir/NAME.bin` and `dir/NAME_color.jpg` (atomically); returns both paths.
    pub fn write(&self, dir: &Path, name: &str) -> Result<(PathBuf, PathBuf)> {
        let bin = dir.join(format!("{name}.bin"));
        let jpg = dir.join(format!("{name}_color.jpg"));
        let bytes = crate::nyu::encode_bin(self.voxel_origin, &self.cam_pose, &self.labels37)?;
        write_atomic(&bin, &bytes)?;
        write_atomic(&jpg, &self.jpeg()?)?;
        Ok((bin, jpg))
    }
}

/// Writes `count` scenes into `root/NYU{split}/` (the layout [`crate::nyu::NyuDataset::open`]
/// reads), scene `i` generated from [`scene_seed`]`(seed, i)`, in parallel. Returns the
/// `.bin` paths.
pub fn write_split(root: &Path, split: &str, count: usize, seed: u64) -> Result<Vec<PathBuf>> {
    let dir = root.join(format!("NYU{split}"));
    std::fs::create_dir_all(&dir).map_err(|e| DataError::io(&dir, e))?;
    (0..count)
        .into_par_iter()
        .map(|i| {
            let scene = generate(scene_seed(seed, i));
            scene.write(&dir, &scene_name(i)).map(|(bin, _)| bin)
        })
        .collect()
}
