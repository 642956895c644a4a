//! Synthetic SSCBench-KITTI-360 frames for tests and fixtures: a street (road with lane
//! markings, sidewalks, terrain, buildings, cars, poles, vegetation) drawn into the 256x256x32
//! grid in raw SemanticKITTI-style ids, with an `.invalid` mask (one byte per voxel, as the
//! port reads it) that also covers some labelled voxels, an occupancy `.bin`, and a 1408x376
//! PNG. Every frame is a deterministic function of its seed; the image is a texture, not a
//! rendering of the grid.

use crate::error::{write_atomic, DataError, Result};
use crate::kitti::{DIMS, N_VOXELS};
use crate::labels::packbits;
use crate::rng::Rng;
use std::path::Path;

/// Raw ids the generator draws objects from (some map to 255 in KITTI-360's learning map).
const OBJECT_IDS: [u16; 8] = [10, 18, 20, 30, 52, 71, 99, 252];

/// One frame's raw label ids (x, y, z order, z fastest) and invalid flags.
pub fn street_labels(seed: u64) -> (Vec<u16>, Vec<u8>) {
    let mut rng = Rng::new(seed);
    let [nx, ny, nz] = DIMS;
    let idx = |x: usize, y: usize, z: usize| (x * ny + y) * nz + z;
    let mut raw = vec![0u16; N_VOXELS];
    let ground = 8 + rng.below(3);
    let road_half = 20 + rng.below(12);
    for x in 0..nx {
        for y in 0..ny {
            let dy = y.abs_diff(ny / 2);
            let surface = if dy < road_half {
                if dy < 2 && x % 10 < 5 {
                    60
                } else {
                    40
                }
            } else if dy < road_half + 12 {
                48
            } else if dy < road_half + 20 {
                72
            } else {
                50
            };
            let top = if surface == 50 {
                ground + 14 + (x / 37) % 6
            } else {
                ground
            };
            for z in 0..top.min(nz) {
                raw[idx(x, y, z)] = surface;
            }
        }
    }
    // Boxes: cars and other objects on the road, poles and trees beside it.
    for _ in 0..40 {
        let id = *rng.choose(&OBJECT_IDS).unwrap_or(&10);
        let (sx, sy, sz) = (4 + rng.below(18), 3 + rng.below(9), 3 + rng.below(8));
        let x0 = rng.below(nx - sx);
        let y0 = ny / 2 - road_half + rng.below(2 * road_half - sy.min(2 * road_half - 1));
        for x in x0..x0 + sx {
            for y in y0..(y0 + sy).min(ny) {
                for z in ground..(ground + sz).min(nz) {
                    raw[idx(x, y, z)] = id;
                }
            }
        }
    }
    for _ in 0..30 {
        let (id, r, h) = if rng.chance(0.5) {
            (80, 1, 18)
        } else {
            (70, 4, 12)
        };
        let x0 = r + rng.below(nx - 2 * r);
        let side = if rng.chance(0.5) { 1i64 } else { -1 };
        let y0 = (ny as i64 / 2 + side * (road_half as i64 + 6 + rng.below(8) as i64)) as usize;
        for x in x0 - r..=x0 + r {
            for y in y0.saturating_sub(r)..=(y0 + r).min(ny - 1) {
                for z in ground..(ground + h).min(nz) {
                    raw[idx(x, y, z)] = id;
                }
            }
        }
    }
    // Unobserved space: far away, below the ground, and a scatter that also hits labels.
    let mut invalid = vec![0u8; N_VOXELS];
    for x in 0..nx {
        for y in 0..ny {
            for z in 0..nz {
                let far = x > 200 && (y + z) % 3 == 0;
                let under = z + 3 < ground;
                if far || under || rng.chance(0.03) {
                    invalid[idx(x, y, z)] = 1;
                }
            }
        }
    }
    (raw, invalid)
}

/// A 1408x376 RGB texture (sky above, ground below, seeded noise).
pub fn street_image(seed: u64) -> Vec<u8> {
    let (w, h) = (crate::kitti360::IMG_W, crate::kitti360::IMG_H);
    let mut rng = Rng::new(seed ^ 0x5eed);
    let mut data = Vec::with_capacity(w * h * 3);
    for v in 0..h {
        for u in 0..w {
            let n = rng.below(24) as u8;
            let px = if v < h / 3 {
                [120 + n, 160 + n, 220 + (n / 2)]
            } else {
                let g = ((u / 16 + v / 8) % 7) as u8 * 10;
                [70 + g + n, 70 + g + n, 75 + g]
            };
            data.extend_from_slice(&px);
        }
    }
    data
}

/// Writes frame `frame` of `root/data_2d_raw/SEQUENCE/`: `image_00/data_rect/FRAME.png`,
/// `voxels/FRAME.{bin,label,invalid}`.
pub fn write_street_frame(root: &Path, sequence: &str, frame: &str, seed: u64) -> Result<()> {
    let dir = root.join("data_2d_raw").join(sequence);
    let (raw, invalid) = street_labels(seed);
    let label: Vec<u8> = raw.iter().flat_map(|r| r.to_le_bytes()).collect();
    let occupied: Vec<bool> = raw.iter().map(|&r| r != 0).collect();
    let voxels = dir.join("voxels");
    write_atomic(&voxels.join(format!("{frame}.label")), &label)?;
    write_atomic(&voxels.join(format!("{frame}.invalid")), &invalid)?;
    write_atomic(&voxels.join(format!("{frame}.bin")), &packbits(&occupied))?;
    let (w, h) = (crate::kitti360::IMG_W as u32, crate::kitti360::IMG_H as u32);
    let img = image::RgbImage::from_raw(w, h, street_image(seed))
        .ok_or_else(|| DataError::Invalid("street image of the wrong size".into()))?;
    let mut png = Vec::new();
    img.write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)
        .map_err(|e| DataError::Invalid(format!("PNG encoding failed: {e}")))?;
    write_atomic(
        &dir.join("image_00/data_rect").join(format!("{frame}.png")),
        &png,
    )
}

/// Writes `count` frames (`000000`, `000005`, ...: every fifth, as SSCBench samples them) of
/// `sequence` under `root`, frame `i` seeded by [`super::scene_seed`]`(seed, i)`. Returns the
/// frame ids.
pub fn write_street_sequence(
    root: &Path,
    sequence: &str,
    count: usize,
    seed: u64,
) -> Result<Vec<String>> {
    (0..count)
        .map(|i| {
            let id = format!("{:06}", 5 * i);
            write_street_frame(root, sequence, &id, super::scene_seed(seed, i))?;
            Ok(id)
        })
        .collect()
}
