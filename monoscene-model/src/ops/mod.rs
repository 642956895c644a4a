//! Differentiable operators that candle 0.11 lacks, with PyTorch's semantics: 3-D convolution,
//! transposed 3-D convolution, 3-D average pooling, batch norm on any rank, 2-D convolution with
//! TensorFlow "same" padding (and a one-call depthwise path), and bilinear resizing.
//!
//! The convolutions are candle custom ops on the CPU: a tiled im2col (bounded scratch memory)
//! feeding one GEMM per tile and group, or a direct kernel for depthwise ones, each with a
//! hand-written backward. Everything else is a composition of differentiable candle ops.
//!
//! ```
//! use candle_core::{Device, Tensor};
//! use monoscene_model::ops::{conv3d, Conv3dConfig};
//! let x = Tensor::ones((1, 2, 4, 4, 4), candle_core::DType::F32, &Device::Cpu)?;
//! let w = Tensor::ones((3, 2, 3, 3, 3), candle_core::DType::F32, &Device::Cpu)?;
//! let cfg = Conv3dConfig { padding: [1; 3], ..Default::default() };
//! let y = conv3d(&x, &w, None, cfg)?;
//! assert_eq!(y.dims(), &[1, 3, 4, 4, 4]);
//! # Ok::<(), candle_core::Error>(())
//! ```

mod batch_norm;
mod conv;
mod conv2d;
mod depthwise;
mod direct;
mod kernel;
mod pool;
mod precision;
mod resize;
mod subpixel;

pub use batch_norm::BatchNorm;
pub use conv::{conv3d, conv_transpose3d, Conv3dConfig, ConvTranspose3dConfig};
pub use conv2d::{conv2d, conv2d_same, same_padding, Conv2dConfig};
pub use pool::avg_pool3d;
pub use precision::{precision, with_precision, Precision};
pub use resize::resize_bilinear;
