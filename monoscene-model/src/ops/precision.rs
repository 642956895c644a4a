//! Compute precision of the convolutions: f32 (the default, PyTorch's results to rounding) or
//! bf16 products with f32 accumulation, as PyTorch's bf16 autocast does for convolutions, about
//! twice as fast on CPUs with AVX512-BF16. The setting is per thread and scoped, so that one
//! part of a program (say, inference) can run in bf16 while another keeps f32; a training step
//! run in a bf16 scope takes bf16 products in the forward and in both maps of the backward pass
//! (the adjoint in the input and the weight gradient), while its weights, gradients and
//! optimizer state stay f32.

use std::cell::Cell;

/// The precision of the convolutions run through the direct and Winograd kernels.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Precision {
    /// f32 products and sums.
    #[default]
    F32,
    /// Operands rounded to bf16 (nearest even), products summed in f32: the forward map, the
    /// adjoint in the input (the transposed convolution's forward) and the weight gradient.
    /// Where the CPU lacks AVX512-BF16 this runs as [`Precision::F32`], and so do the
    /// depthwise, box (the CRP's small grids) and im2col kernels, which are bound by memory
    /// rather than by products.
    Bf16,
}

thread_local! {
    static CURRENT: Cell<Precision> = const { Cell::new(Precision::F32) };
}

/// The precision in effect on this thread.
pub fn precision() -> Precision {
    CURRENT.with(Cell::get)
}

/// Runs `f` with the convolutions of this thread (their forward and, for a backward pass run
/// inside `f`, their backward maps) at precision `p`; the previous setting comes back
/// afterwards, also when `f` panics.
///
/// ```
/// use candle_core::{Device, Tensor};
/// use monoscene_model::ops::{conv3d, with_precision, Conv3dConfig, Precision};
/// let x = Tensor::randn(0f32, 1.0, (1, 32, 8, 8, 8), &Device::Cpu)?;
/// let w = Tensor::randn(0f32, 0.1, (32, 32, 3, 3, 3), &Device::Cpu)?;
/// let cfg = Conv3dConfig { padding: [1; 3], ..Default::default() };
/// let y = with_precision(Precision::Bf16, || conv3d(&x, &w, None, cfg))?;
/// let y32 = conv3d(&x, &w, None, cfg)?;
/// let err = (&y - &y32)?.abs()?.max_all()?.to_scalar::<f32>()?;
/// assert!(err < 0.05 * y32.abs()?.max_all()?.to_scalar::<f32>()?);
/// # Ok::<(), candle_core::Error>(())
/// ```
pub fn with_precision<R>(p: Precision, f: impl FnOnce() -> R) -> R {
    crate::scope::with(&CURRENT, p, f)
}

/// Whether this thread's convolutions use bf16 products.
pub(crate) fn bf16() -> bool {
    precision() == Precision::Bf16
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scoped_per_thread_and_restored() {
        assert_eq!(precision(), Precision::F32);
        with_precision(Precision::Bf16, || {
            assert_eq!(precision(), Precision::Bf16);
            // Another thread keeps its own (default) setting.
            let other = std::thread::spawn(precision).join().unwrap();
            assert_eq!(other, Precision::F32);
            with_precision(Precision::F32, || assert_eq!(precision(), Precision::F32));
            assert_eq!(precision(), Precision::Bf16);
        });
        assert_eq!(precision(), Precision::F32);
        let r = std::panic::catch_unwind(|| with_precision(Precision::Bf16, || panic!("boom")));
        assert!(r.is_err());
        assert_eq!(precision(), Precision::F32);
    }
}
