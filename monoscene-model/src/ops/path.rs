//! Which implementation an op runs: this crate's CPU kernels (custom ops with hand-written
//! backward passes) or a composition of candle ops, which candle runs on every device (CUDA,
//! Metal, the CPU) and differentiates itself.
//!
//! Tensors on the CPU take the kernels, unless [`COMPOSED_ENV`] is set (to anything but `0`) or
//! a [`with_composed`] scope on this thread asks for the compositions: the tests run both on
//! the CPU and compare them. Tensors on any other device take the compositions, so no op
//! copies its operands to the host; the convolutions of a `cudnn` build take cuDNN there, and
//! train-mode batch norm its op's CUDA method (a device without one is refused by the op).

use candle_core::{Device, Tensor};
use std::cell::Cell;
use std::sync::OnceLock;

/// The environment variable that forces the compositions on the CPU (tests, benchmarks).
pub const COMPOSED_ENV: &str = "MONOSCENE_COMPOSED";

thread_local! {
    static FORCED: Cell<Option<bool>> = const { Cell::new(None) };
    static KERNEL_CONVS: Cell<bool> = const { Cell::new(false) };
}

/// Whether [`COMPOSED_ENV`] asks for the compositions (read once).
fn env_forced() -> bool {
    static ENV: OnceLock<bool> = OnceLock::new();
    *ENV.get_or_init(|| std::env::var(COMPOSED_ENV).is_ok_and(|v| !v.is_empty() && v != "0"))
}

/// Whether this thread's ops on CPU tensors run as compositions of candle ops.
pub fn composed_forced() -> bool {
    FORCED.with(Cell::get).unwrap_or_else(env_forced)
}

/// Runs `f` with this thread's ops on CPU tensors composed of candle ops (`true`) or on the
/// kernels (`false`), whatever [`COMPOSED_ENV`] says; the previous setting comes back
/// afterwards, also when `f` panics. A backward pass run inside `f` takes the same paths.
///
/// ```
/// use candle_core::{Device, Tensor};
/// use monoscene_model::ops::{conv3d, with_composed, Conv3dConfig};
/// let x = Tensor::randn(0f32, 1.0, (1, 4, 6, 6, 6), &Device::Cpu)?;
/// let w = Tensor::randn(0f32, 0.2, (5, 4, 3, 3, 3), &Device::Cpu)?;
/// let cfg = Conv3dConfig { padding: [1; 3], ..Default::default() };
/// let kernels = with_composed(false, || conv3d(&x, &w, None, cfg))?;
/// let composed = with_composed(true, || conv3d(&x, &w, None, cfg))?;
/// let err = (kernels - composed)?.abs()?.max_all()?.to_scalar::<f32>()?;
/// assert!(err < 1e-4);
/// # Ok::<(), candle_core::Error>(())
/// ```
pub fn with_composed<R>(on: bool, f: impl FnOnce() -> R) -> R {
    crate::scope::with(&FORCED, Some(on), f)
}

/// The environment variable that, set to `0`, keeps the convolutions on CUDA devices off
/// cuDNN (in a `cudnn` build): they run as compositions there too (the GPU check compares both).
pub const CUDNN_ENV: &str = "MONOSCENE_CUDNN";

/// Whether the convolutions on `t` run through cuDNN: a CUDA tensor of f32, bf16 or f16 in a
/// `cudnn` build, unless [`CUDNN_ENV`] is `0`.
pub(crate) fn cudnn(t: &Tensor) -> bool {
    use candle_core::DType;
    static OFF: OnceLock<bool> = OnceLock::new();
    cfg!(feature = "cudnn")
        && t.device().is_cuda()
        && matches!(t.dtype(), DType::F32 | DType::BF16 | DType::F16)
        && !*OFF.get_or_init(|| std::env::var(CUDNN_ENV).is_ok_and(|v| v == "0"))
}

/// Whether an op on tensors of `device` runs this crate's CPU kernels.
pub fn kernels_on(device: &Device) -> bool {
    device.is_cpu() && !composed_forced()
}

/// Whether an op on `t` runs this crate's CPU kernels (else a composition of candle ops).
pub(crate) fn kernels(t: &Tensor) -> bool {
    kernels_on(t.device())
}

/// Runs `f` with the convolutions on CPU tensors kept on the kernels (`true`) even where the
/// other ops are composed ([`with_composed`]): each convolution one op with its own backward,
/// as a `cudnn` build runs them on a GPU, so that what the other ops' compositions cost there
/// (the memory their graphs keep) is measured on the CPU. Restored afterwards, as
/// [`with_composed`].
pub fn with_kernel_convolutions<R>(on: bool, f: impl FnOnce() -> R) -> R {
    crate::scope::with(&KERNEL_CONVS, on, f)
}

/// Whether a convolution of `t` runs the CPU kernels: [`kernels`], or a CPU tensor inside
/// [`with_kernel_convolutions`].
pub(crate) fn conv_kernels(t: &Tensor) -> bool {
    kernels(t) || (t.device().is_cpu() && KERNEL_CONVS.with(Cell::get))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scoped_per_thread_and_restored() {
        let outside = composed_forced();
        with_composed(true, || {
            assert!(!kernels_on(&Device::Cpu));
            let other = std::thread::spawn(composed_forced).join().unwrap();
            assert_eq!(other, env_forced());
            with_composed(false, || assert!(kernels_on(&Device::Cpu)));
            assert!(composed_forced());
        });
        assert_eq!(composed_forced(), outside);
        let r = std::panic::catch_unwind(|| with_composed(true, || panic!("boom")));
        assert!(r.is_err());
        assert_eq!(composed_forced(), outside);
    }

    #[test]
    fn kernel_convolutions_inside_compositions() {
        let t = Tensor::zeros(2, candle_core::DType::F32, &Device::Cpu).unwrap();
        with_composed(true, || {
            assert!(!conv_kernels(&t));
            with_kernel_convolutions(true, || {
                assert!(conv_kernels(&t) && !kernels(&t));
            });
            assert!(!conv_kernels(&t));
        });
    }
}
