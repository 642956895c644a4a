//! The MonoScene network (Cao & de Charette, CVPR 2022) in candle, with the reference
//! implementation's structure and state-dict key names, for inference and training.
//!
//! * [`efficientnet`]: the `tf_efficientnet_b0_ns` .. `b7_ns` backbones (geffnet's definition).
//! * [`unet2d`]: the 2D UNet (`DecoderBN`) giving features at 1:1 .. 1:16.
//! * [`flosp`]: Features Line of Sight Projection.
//! * [`ddr`]: the DDR bottleneck and the `Process` / `Downsample` / `Upsample` stages.
//! * [`aspp`]: 3D ASPP and the completion head.
//! * [`crp`]: the 3D Context Relation Prior.
//! * [`unet3d`]: the NYUv2 and SemanticKITTI 3D UNets.
//! * [`monoscene`]: [`Config`] presets and the whole [`MonoScene`] network.
//! * [`predict`]: the network on one data sample, to labels.
//! * [`limits`]: the largest sizes a configuration may ask for.
//! * [`weights`]: safetensors and Lightning `.ckpt` loading, key checks, synthetic weights.
//! * [`ops`]: the differentiable 3D / TF-"same" / resize operators underneath.
//! * [`recompute`]: activation checkpointing for memory-lean training.
//! * [`dist`]: the collective operations of data-parallel training (synchronised batch norm).
//! * `onnx` (feature `onnx`): the built network as an ONNX graph, each block emitting its
//!   own nodes.
//!
//! ```
//! use candle_core::{DType, Device, Tensor};
//! use monoscene_model::{weights, Backbone, Config, MonoScene};
//!
//! // A small NYUv2-layout network with the reference's synthetic weights.
//! let cfg = Config {
//!     backbone: Backbone::B0,
//!     feature: 8,
//!     full_scene_size: [8, 8, 8],
//!     project_res: vec![1, 2],
//!     ..Config::nyu()
//! };
//! let dev = Device::Cpu;
//! let model = MonoScene::new(&cfg, weights::synthetic_var_builder(DType::F32, &dev))?;
//! let img = Tensor::zeros((1, 3, 32, 32), DType::F32, &dev)?;
//! let n = cfg.n_voxels();
//! let pix = Tensor::zeros((1, n, 2), DType::I64, &dev)?;
//! let fov = Tensor::ones((1, n), DType::U8, &dev)?;
//! let out = model.forward_t(&img, &pix, &fov, false)?;
//! assert_eq!(out.ssc_logit.dims(), &[1, 12, 8, 8, 8]);
//! # Ok::<(), candle_core::Error>(())
//! ```

#![warn(missing_docs)]

pub mod aspp;
pub mod crp;
pub mod ddr;
pub mod device;
pub mod dist;
pub mod draws;
pub mod efficientnet;
pub mod error;
pub mod flosp;
pub mod layers;
pub mod limits;
pub mod monoscene;
#[cfg(feature = "onnx")]
pub mod onnx;
pub mod ops;
pub mod predict;
pub mod recompute;
mod scope;
pub mod unet2d;
pub mod unet3d;
pub mod weights;

pub use efficientnet::Backbone;
pub use error::{Error, Result};
pub use monoscene::{Config, MonoScene, Output, BACKBONE_PREFIX};
/// The dataset a network is built for (defined beside the data it names).
pub use monoscene_data::Dataset;
