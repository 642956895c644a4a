//! Training MonoScene: [`optim`] (AdamW as PyTorch's, MultiStepLR), [`train`] (the step:
//! the switchable losses, backward with activation checkpointing, gradient accumulation;
//! PyTorch-style initialisation; weights with their configuration), [`fit`] (the loop:
//! epochs, validation, checkpoints, `metrics.jsonl`), [`rundir`] (a run folder: its checkpoint
//! as one unit, its lock, exact resumption),
//! [`eval`] (the SSC metrics of predictions over labelled samples) and [`config`] (every
//! setting of a run as one typed struct). Data-parallel training: the step and the loop
//! reduce over the ranks of `monoscene_model::dist`'s group; `mpi` (feature `mpi`) is the
//! group of an MPI job, `nccl` (feature `nccl`) that of GPU ranks.
//!
//! ```
//! use candle_core::Device;
//! use monoscene_data::{synthetic, Dataset, SampleOptions, SceneDataset};
//! use monoscene_model::{Backbone, Config};
//! use monoscene_train::config::TrainConfig;
//! use monoscene_train::train::Trainer;
//! # fn main() -> Result<(), Box<dyn std::error::Error>> {
//! let root = std::env::temp_dir().join(format!("monoscene-train-doc-{}", std::process::id()));
//! synthetic::write_split(&root, "train", 1, 0)?;
//! // A small network on the demo's downscaled rooms, every loss, the reference's optimizer.
//! let settings = TrainConfig { preset: Some(Dataset::Nyu), downscale: 4, ..Default::default() };
//! let cfg = Config { backbone: Backbone::B0, feature: 8, ..Config::nyu() };
//! let data = SceneDataset::open(Dataset::Nyu, &root, "train", None, settings.sample_options(&cfg)?)?;
//! let class_weights = vec![1.0; cfg.n_classes];
//! let options = settings.train_options(class_weights)?;
//! let mut trainer = Trainer::new(&cfg, options, None, &Device::Cpu)?;
//! let batch = data.sample(0, &mut monoscene_data::rng::Rng::new(0))?.to_batch(&Device::Cpu)?;
//! let losses = trainer.step(&batch)?;
//! assert!(losses.total.is_finite());
//! # std::fs::remove_dir_all(&root)?;
//! # Ok(())
//! # }
//! ```

#![warn(missing_docs)]

pub mod config;
pub mod eval;
pub mod fit;
#[cfg(feature = "mpi")]
pub mod mpi;
#[cfg(feature = "nccl")]
pub mod nccl;
pub mod optim;
pub mod rundir;
pub mod train;
