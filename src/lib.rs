//! MonoScene in Rust: the facade. It re-exports the workspace crates (the network, the data,
//! the losses, training from `monoscene-train`) and adds what joins them for a user: the
//! front door of inference ([`infer`]), the classes' names, colours and weights
//! ([`classes`]) and the demo as a library call ([`demo`]).
//!
//! From an image file and its camera to labels, through the front door
//! [`infer::Predictor`] (the README shows the same lines; a test keeps them equal):
//!
//! ```
//! # fn main() -> anyhow::Result<()> {
//! # // A small NYUv2 network with seeded weights, and the NYUv2 sample of the repository.
//! # use candle_nn::{VarBuilder, VarMap};
//! # let cfg = monoscene::model::Config {
//! #     backbone: monoscene::model::Backbone::B0,
//! #     feature: 8,
//! #     ..monoscene::model::Config::nyu()
//! # };
//! # let vm = VarMap::new();
//! # let vb = VarBuilder::from_varmap(&vm, candle_core::DType::F32, &candle_core::Device::Cpu);
//! # monoscene::model::MonoScene::new(&cfg, vb)?;
//! # monoscene::train::init_weights(&vm, 7)?;
//! # let checkpoint = std::env::temp_dir().join(format!("monoscene-doc-{}.safetensors", std::process::id()));
//! # monoscene::train::save_weights(&vm, &cfg, &checkpoint)?;
//! # let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("monoscene-data/tests/fixtures/NYUtest");
//! # let (image, scan) = (dir.join("NYU0001_0000_color.jpg"), dir.join("NYU0001_0000.bin"));
//! use candle_core::Device;
//! use monoscene::infer::{Camera, Predictor};
//!
//! // checkpoint: monoscene_nyu.ckpt (official) or a .safetensors of ours;
//! // image, scan: NYU0001_0000_color.jpg and its NYU0001_0000.bin
//! let predictor = Predictor::load(&checkpoint, &Device::Cpu)?;
//! let pred = predictor.predict_image(&image, &Camera::NyuScan(scan))?;
//! let names = monoscene::classes::classes(predictor.dataset()).names;
//! for (class, name) in names.iter().enumerate().skip(1) {
//!     let n = pred.labels.iter().filter(|&&l| l as usize == class).count();
//!     println!("{name}: {n} voxels");
//! }
//! # assert_eq!(pred.labels.len(), 60 * 36 * 60);
//! # std::fs::remove_file(&checkpoint)?;
//! # Ok(())
//! # }
//! ```
//!
//! Other cameras: `Camera::Kitti(KittiCalib::read(calib)?)`, `Camera::Kitti360`, or any
//! pinhole `Camera::Pinhole { intrinsics, pose }`; [`infer::prepare`] checks an input without
//! a model, [`infer::Predictor::predict`] runs a prepared one.

#![warn(missing_docs)]

pub use monoscene_data as data;
#[cfg(feature = "onnx")]
pub use monoscene_export as export;
pub use monoscene_losses as losses;
pub use monoscene_model as model;
/// The typed training settings (`monoscene-train`).
pub use monoscene_train::config;
/// The training loop (`monoscene-train`).
pub use monoscene_train::fit;
/// Data-parallel training over MPI (`monoscene-train`, feature `mpi`).
#[cfg(feature = "mpi")]
pub use monoscene_train::mpi;
/// Data-parallel training of GPU ranks through NCCL (`monoscene-train`, feature `nccl`).
#[cfg(feature = "nccl")]
pub use monoscene_train::nccl;
/// The optimizer and its schedule (`monoscene-train`).
pub use monoscene_train::optim;
/// The training step (`monoscene-train`).
pub use monoscene_train::train;

/// The datasets behind one interface (`monoscene-data`).
pub use monoscene_data::dataset;
/// Custom cameras and the model's image rules (`monoscene-data`).
pub use monoscene_data::scene;

pub mod classes;
pub mod demo;
pub mod infer;
pub mod view;
