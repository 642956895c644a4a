//! PyTorch's `binary_cross_entropy(x, ones_like(x))` on small tensors of ratios.

use candle_core::Tensor;

use crate::error::Result;

/// Elementwise `F.binary_cross_entropy(x, 1)` with PyTorch's exact semantics: the value is
/// `-max(log x, -100)` and the gradient PyTorch's backward formula
/// `(x - 1) / max((1 - x) * x, 1e-12)` (so `x = 1` has a zero gradient and `x = 0` a finite
/// one). The value is computed on a detached copy and the gradient enters through the term
/// `g * (x - x.detach())`, which is exactly 0 in the forward pass.
pub(crate) fn bce_one(x: &Tensor) -> Result<Tensor> {
    let xd = x.detach();
    let value = xd.minimum(1.0)?.log()?.maximum(-100.0)?.neg()?;
    let denom = ((1.0 - &xd)? * &xd)?.maximum(1e-12)?;
    let g = ((&xd - 1.0)? / denom)?;
    let linear = ((x - &xd)? * g)?;
    Ok((value + linear)?)
}
