//! The class softmax shared by the voxel losses, in a class-major `(C, B * V)` layout.

use candle_core::{DType, Tensor};

use crate::error::Result;
use crate::prep::LogitDims;

/// Softmax of the logits over the class dim, differentiable with respect to the logits.
pub(crate) struct ClassSoftmax {
    /// Logits in the working dtype, `(C, B * V)`, column `u = b * V + v`.
    pub z: Tensor,
    /// `log sum_c exp(z_c)` per voxel, `(1, B * V)`.
    pub lse: Tensor,
    /// Class probabilities, `(C, B * V)`.
    pub p: Tensor,
}

/// The dtype the losses compute in: `f64` logits stay `f64`, every other float type is
/// computed in `f32` (PyTorch's reference runs in `f32`).
pub(crate) fn working_dtype(dtype: DType) -> DType {
    if dtype == DType::F64 {
        DType::F64
    } else {
        DType::F32
    }
}

impl ClassSoftmax {
    pub fn new(logits: &Tensor) -> Result<Self> {
        let dims = LogitDims::of(logits)?;
        let (b, c, v) = (dims.b, dims.c, dims.v);
        let z = logits
            .to_dtype(working_dtype(logits.dtype()))?
            .reshape((b, c, v))?;
        // (B, C, V) -> (C, B * V); free for B = 1.
        let z = if b == 1 {
            z.reshape((c, v))?
        } else {
            z.transpose(0, 1)?.contiguous()?.reshape((c, b * v))?
        };
        // The stabilising max is a constant: the softmax does not depend on it.
        let m = z.detach().max_keepdim(0)?;
        let e = z.broadcast_sub(&m)?.exp()?;
        // Class sums as a (1, C) x (C, N) product: one pass, and a cheap backward.
        let ones = Tensor::ones((1, c), e.dtype(), e.device())?;
        let s = ones.matmul(&e)?;
        let p = e.broadcast_div(&s)?;
        let lse = (m + s.log()?)?;
        Ok(Self { z, lse, p })
    }

    /// Log-probability of the class `idx` of each voxel, `(1, B * V)` (`idx`: `(1, B * V)`
    /// `u32`, any valid class where the voxel is ignored).
    pub fn log_prob_at(&self, idx: &Tensor) -> Result<Tensor> {
        Ok((self.z.gather(idx, 0)? - &self.lse)?)
    }
}
