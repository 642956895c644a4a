//! Dataset readers (NYUv2, SemanticKITTI, KITTI-360), camera geometry, supervision targets and
//! synthetic scenes for MonoScene, with the numbers of the reference pipeline
//! (astra-vision/MonoScene).
//!
//! * [`nyu`]: the SSCNet `.bin` scans (voxel origin, camera pose, run-length encoded
//!   240x144x240 labels in 37 classes mapped to 12) and `_color.jpg` images; 1:4 and 1:16
//!   labels ([`labels::downsample_labels`]).
//! * [`kitti`]: `calib.txt` (P2, Tr), voxel `.label` / `.invalid` / `.bin` / `.occluded`,
//!   the learning map, 1:8 labels, the 1220x370 crop, the official splits.
//! * [`kitti360`]: SSCBench-KITTI-360 (its layout, camera, classes and preprocessed labels).
//! * [`camera`]: [`camera::vox2pix`], the projection of voxel centroids to pixels with the
//!   reference's rounding, in the voxel order FLoSP expects (the meshgrid order of the
//!   projected volume: NYUv2 60x60x36 in x, y, z; the labels are 60x36x60 and
//!   [`nyu::TARGET_AXES`] relates the two).
//! * [`supervision`]: local frustums and the CRP relation matrices.
//! * [`image`]: decoding, crop, flip, colour jitter, ImageNet normalization.
//! * [`cache`]: the preprocess cache (safetensors, atomic writes) and `.npy` label reading.
//! * [`loader`]: batches with parallel preparation and bounded prefetch.
//! * [`synthetic`]: procedural rooms written in the NYUv2 format.
//! * [`dataset`]: [`Dataset`] (which one a network is built for) and [`SceneDataset`], a split
//!   of either on disk behind one interface.
//! * [`scene`]: where a dataset's voxel grid sits, samples for a custom camera, and the
//!   model's image rules (the 32-pixel minimum, the largest image).
//!
//! Samples are plain Rust arrays ([`Sample`]); [`Batch::collate`] stacks them into the candle
//! tensors the network (`img` `(B,3,H,W)` f32, `projected_pix` `(B,N,2)` i64, `fov_mask`
//! `(B,N)` u8) and the losses (`target` `(B,X,Y,Z)` u8, frustum masks `(B,F,X,Y,Z)` u8 and
//! class counts `(B,F,C)` f32, relation matrices `(B,R,N,S)` u8) take.
//!
//! ```
//! use monoscene_data::nyu::{NyuDataset, NyuOptions};
//! use monoscene_data::{rng::Rng, synthetic, Batch};
//! # fn main() -> monoscene_data::Result<()> {
//! // Two synthetic scenes in the NYUv2 layout (`NYUtrain/NAME.bin` + `NAME_color.jpg`) ...
//! let root = std::env::temp_dir().join(format!("monoscene-doc-{}", std::process::id()));
//! synthetic::write_split(&root, "train", 2, 7)?;
//! // ... read back through the NYUv2 reader, as real data would be.
//! let ds = NyuDataset::open(&root, "train", NyuOptions::eval())?;
//! let sample = ds.sample(0, &mut Rng::new(0))?;
//! let projection = sample.projection(1).expect("NYUv2 projects at scale 1");
//! assert_eq!(projection.dims, [60, 60, 36]);
//! assert_eq!(sample.target.as_ref().map(|t| t.dims()), Some([60, 36, 60]));
//!
//! let batch = Batch::collate(&[sample], &candle_core::Device::Cpu)?;
//! assert_eq!(batch.img.dims(), &[1, 3, 480, 640]);
//! assert_eq!(batch.cp_matrices.as_ref().map(|t| t.dims().to_vec()), Some(vec![1, 4, 2025, 196]));
//! std::fs::remove_dir_all(&root).ok();
//! # Ok(())
//! # }
//! ```

#![warn(missing_docs)]

pub mod cache;
pub mod camera;
pub mod dataset;
pub mod error;
pub mod grid;
pub mod image;
pub mod kitti;
pub mod kitti360;
pub mod labels;
pub mod loader;
pub mod nyu;
pub mod rng;
pub mod sample;
pub mod scene;
pub mod supervision;
pub mod synthetic;

pub use dataset::{Dataset, SampleOptions, SceneDataset};
pub use error::{DataError, Result};
pub use grid::Grid;
pub use sample::{Batch, Sample};
