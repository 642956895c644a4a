//! 2-D convolutions (symmetric padding as PyTorch, and TensorFlow "same" padding), run by the
//! 3-D kernels with a depth of one; depthwise ones go to the direct depthwise kernel.

use super::conv::{conv3d_padded, Padded};
use candle_core::{bail, Result, Tensor};

/// Configuration of [`conv2d`]; fields follow `torch.nn.functional.conv2d`, per axis (H, W).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Conv2dConfig {
    /// Stride per axis.
    pub stride: [usize; 2],
    /// Zero padding on both sides, per axis.
    pub padding: [usize; 2],
    /// Dilation per axis.
    pub dilation: [usize; 2],
    /// Number of groups.
    pub groups: usize,
}

impl Default for Conv2dConfig {
    fn default() -> Self {
        Self {
            stride: [1; 2],
            padding: [0; 2],
            dilation: [1; 2],
            groups: 1,
        }
    }
}

/// TensorFlow "same" padding along one axis: `(before, after)` with
/// `total = max((ceil(i / s) - 1) * s + (k - 1) * d + 1 - i, 0)` and the odd pixel after.
pub fn same_padding(input: usize, kernel: usize, stride: usize, dilation: usize) -> (usize, usize) {
    let s = stride.max(1);
    let need = (input.div_ceil(s).max(1) - 1) * s + (kernel.max(1) - 1) * dilation + 1;
    let total = need.saturating_sub(input);
    (total / 2, total - total / 2)
}

/// Per-axis (H, W) padding before and after.
type Pads = ([usize; 2], [usize; 2]);

fn conv2d_raw(
    x: &Tensor,
    w: &Tensor,
    bias: Option<&Tensor>,
    cfg: Conv2dConfig,
    (lo, hi): Pads,
) -> Result<Tensor> {
    let (stride, dilation) = (cfg.stride, cfg.dilation);
    if x.rank() != 4 || w.rank() != 4 {
        bail!(
            "conv2d: expected 4-D input and weight, got {:?} and {:?}",
            x.dims(),
            w.dims()
        )
    }
    // 4-D tensors go to the 3-D kernels as depth-1 volumes.
    conv3d_padded(
        x,
        w,
        bias,
        Padded {
            stride: [1, stride[0], stride[1]],
            dilation: [1, dilation[0], dilation[1]],
            lo: [0, lo[0], lo[1]],
            hi: [0, hi[0], hi[1]],
            groups: cfg.groups,
        },
    )
}

/// 2-D convolution of `x` (N, Cin, H, W) with `w` (Cout, Cin / groups, kH, kW), as
/// `torch.nn.functional.conv2d`. Differentiable in all arguments.
pub fn conv2d(x: &Tensor, w: &Tensor, bias: Option<&Tensor>, cfg: Conv2dConfig) -> Result<Tensor> {
    conv2d_raw(x, w, bias, cfg, (cfg.padding, cfg.padding))
}

/// 2-D convolution with TensorFlow "same" padding (geffnet's `Conv2dSame`): the input is padded
/// by [`same_padding`] on each axis, so the output is `ceil(i / stride)`. A depthwise
/// convolution (`groups` == in channels == out channels) runs as one direct kernel call.
pub fn conv2d_same(
    x: &Tensor,
    w: &Tensor,
    bias: Option<&Tensor>,
    stride: usize,
    dilation: usize,
    groups: usize,
) -> Result<Tensor> {
    let (_, _, h, wd) = x.dims4()?;
    let (_, _, kh, kw) = w.dims4()?;
    let ph = same_padding(h, kh, stride, dilation);
    let pw = same_padding(wd, kw, stride, dilation);
    let cfg = Conv2dConfig {
        stride: [stride; 2],
        padding: [0; 2],
        dilation: [dilation; 2],
        groups,
    };
    conv2d_raw(x, w, bias, cfg, ([ph.0, pw.0], [ph.1, pw.1]))
}
