//! MonoScene in Rust: facade crate re-exporting the workspace crates, plus the pipeline that
//! joins them: training (optimizer, learning-rate schedule, step, fit loop, checkpoints and
//! resume), inference and its scoring, the datasets behind one interface, custom scenes.
//!
//! ```
//! use monoscene::optim::MultiStepLr;
//! let sched = MultiStepLr { base_lr: 1e-4, milestones: vec![20], gamma: 0.1 };
//! assert!((sched.lr_at(21) - 1e-5).abs() < 1e-15);
//! ```

pub use monoscene_data as data;
#[cfg(feature = "onnx")]
pub use monoscene_export as export;
pub use monoscene_losses as losses;
pub use monoscene_model as model;

pub mod classes;
pub mod dataset;
pub mod fit;
pub mod infer;
pub mod optim;
pub mod scene;
pub mod train;
