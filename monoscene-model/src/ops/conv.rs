//! 3-D convolution and transposed convolution (and 2-D ones as depth-1 3-D ones) as candle
//! custom ops with hand-written backward passes.

use super::geometry::Geometry;
use super::{depthwise, plan};
use candle_core::{bail, CpuStorage, CustomOp2, DType, Device, Layout, Result, Shape, Tensor};

/// Configuration of [`conv3d`]; fields follow `torch.nn.functional.conv3d`, per axis (D, H, W).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Conv3dConfig {
    /// Stride per axis.
    pub stride: [usize; 3],
    /// Zero padding on both sides, per axis.
    pub padding: [usize; 3],
    /// Dilation per axis.
    pub dilation: [usize; 3],
    /// Number of groups (in and out channels must be divisible by it).
    pub groups: usize,
}

impl Default for Conv3dConfig {
    fn default() -> Self {
        Self {
            stride: [1; 3],
            padding: [0; 3],
            dilation: [1; 3],
            groups: 1,
        }
    }
}

/// Configuration of [`conv_transpose3d`]; fields follow `torch.nn.functional.conv_transpose3d`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ConvTranspose3dConfig {
    /// Stride per axis.
    pub stride: [usize; 3],
    /// Padding removed from both sides of the output, per axis.
    pub padding: [usize; 3],
    /// Extra size added to one side of the output, per axis (< stride or < dilation).
    pub output_padding: [usize; 3],
    /// Dilation per axis.
    pub dilation: [usize; 3],
    /// Number of groups.
    pub groups: usize,
}

impl Default for ConvTranspose3dConfig {
    fn default() -> Self {
        Self {
            stride: [1; 3],
            padding: [0; 3],
            output_padding: [0; 3],
            dilation: [1; 3],
            groups: 1,
        }
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Kind {
    /// (x, w) -> y; `size` is the output size.
    Forward,
    /// (gy, w) -> gx; `size` is the input size.
    BackwardData,
    /// (x, gy) -> gw; `size` is the kernel size.
    BackwardWeight,
}

/// One of the three linear maps of a convolution, with everything the shapes do not tell.
#[derive(Clone, Copy, Debug)]
struct ConvOp {
    kind: Kind,
    size: [usize; 3],
    s: [usize; 3],
    d: [usize; 3],
    p: [usize; 3],
    groups: usize,
}

/// The dims of a 5-D tensor, or of a 4-D one as a 5-D one of depth 1 (2-D convolutions run
/// through the same kernels without reshape nodes in the autograd graph).
fn dims5(t: &[usize], what: &str) -> Result<[usize; 5]> {
    match *t {
        [a, b, c, d, e] => Ok([a, b, c, d, e]),
        [a, b, d, e] => Ok([a, b, 1, d, e]),
        _ => bail!("conv: {what} must be 5-D (N, C, D, H, W) or 4-D, got shape {t:?}"),
    }
}

impl ConvOp {
    fn with(self, kind: Kind, size: [usize; 3]) -> Self {
        Self { kind, size, ..self }
    }

    /// The geometry from the shapes of the two arguments.
    fn geometry(&self, a: &[usize], b: &[usize]) -> Result<Geometry> {
        let (a, b) = (dims5(a, "first argument")?, dims5(b, "second argument")?);
        let g = self.groups.max(1);
        let geo = |n, cin, cout, i, o, k| Geometry {
            n,
            cin,
            cout,
            groups: g,
            i,
            o,
            k,
            s: self.s,
            d: self.d,
            p: self.p,
        };
        let sp = |t: [usize; 5]| [t[2], t[3], t[4]];
        let geo = match self.kind {
            Kind::Forward => geo(a[0], a[1], b[0], sp(a), self.size, sp(b)),
            Kind::BackwardData => geo(a[0], b[1] * g, b[0], self.size, sp(a), sp(b)),
            Kind::BackwardWeight => geo(a[0], a[1], b[1], sp(a), sp(b), self.size),
        };
        let wshape = match self.kind {
            Kind::Forward | Kind::BackwardData => b,
            Kind::BackwardWeight => [geo.cout, geo.cin / g, geo.k[0], geo.k[1], geo.k[2]],
        };
        let batch_ok = match self.kind {
            Kind::BackwardWeight => a[0] == b[0],
            _ => true,
        };
        if !geo.cin.is_multiple_of(g)
            || !geo.cout.is_multiple_of(g)
            || wshape[1] * g != geo.cin
            || wshape[0] != geo.cout
            || !batch_ok
        {
            bail!(
                "conv: incompatible shapes {a:?} and {b:?} for groups {g} ({:?})",
                self.kind
            )
        }
        Ok(geo)
    }

    fn depthwise(g: &Geometry) -> bool {
        g.groups > 1 && g.groups == g.cin && g.groups == g.cout
    }
}

impl CustomOp2 for ConvOp {
    fn name(&self) -> &'static str {
        match self.kind {
            Kind::Forward => "conv3d",
            Kind::BackwardData => "conv3d-backward-data",
            Kind::BackwardWeight => "conv3d-backward-weight",
        }
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let g = self.geometry(l1.dims(), l2.dims())?;
        if l1.dims().len() != l2.dims().len() {
            bail!(
                "conv: arguments {:?} and {:?} differ in rank",
                l1.dims(),
                l2.dims()
            )
        }
        let flat = l1.dims().len() == 4;
        let (a, b) = (
            super::cpu_f32(s1, l1, "conv: the first argument")?,
            super::cpu_f32(s2, l2, "conv: the second argument")?,
        );
        let dw = Self::depthwise(&g);
        let (out, shape) = match self.kind {
            Kind::Forward => {
                let y = if dw {
                    depthwise::forward(a, b, &g)
                } else {
                    plan::conv_forward(a, b, &g)
                };
                (y, vec![g.n, g.cout, g.o[0], g.o[1], g.o[2]])
            }
            Kind::BackwardData => {
                let gx = if dw {
                    depthwise::backward_data(a, b, &g)
                } else {
                    plan::conv_backward_data(a, b, &g)
                };
                (gx, vec![g.n, g.cin, g.i[0], g.i[1], g.i[2]])
            }
            Kind::BackwardWeight => {
                let gw = if dw {
                    depthwise::backward_weight(a, b, &g)
                } else {
                    plan::conv_backward_weight(a, b, &g)
                };
                let cpg = g.cin / g.groups;
                (gw, vec![g.cout, cpg, g.k[0], g.k[1], g.k[2]])
            }
        };
        let mut shape = shape;
        if flat {
            shape.remove(2);
        }
        Ok((CpuStorage::F32(out), Shape::from(shape)))
    }

    fn bwd(
        &self,
        a: &Tensor,
        b: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let sp = |t: &Tensor| -> Result<[usize; 3]> {
            let d = dims5(t.dims(), "tensor")?;
            Ok([d[2], d[3], d[4]])
        };
        let grad = grad.contiguous()?;
        let apply = |op: ConvOp, x: &Tensor, y: &Tensor| x.apply_op2_no_bwd(y, &op);
        let (ga, gb) = match self.kind {
            Kind::Forward => {
                // a = x, b = w
                let gx = apply(self.with(Kind::BackwardData, sp(a)?), &grad, b)?;
                let gw = apply(self.with(Kind::BackwardWeight, sp(b)?), a, &grad)?;
                (gx, gw)
            }
            Kind::BackwardData => {
                // a = gy, b = w, result gx
                let ggy = apply(self.with(Kind::Forward, sp(a)?), &grad, b)?;
                let gw = apply(self.with(Kind::BackwardWeight, sp(b)?), &grad, a)?;
                (ggy, gw)
            }
            Kind::BackwardWeight => {
                // a = x, b = gy, result gw
                let gx = apply(self.with(Kind::BackwardData, sp(a)?), b, &grad)?;
                let ggy = apply(self.with(Kind::Forward, sp(b)?), a, &grad)?;
                (gx, ggy)
            }
        };
        Ok((Some(ga), Some(gb)))
    }
}

/// Casts to f32, contiguous, on the CPU for the kernels (tensors of other devices make a
/// differentiable round trip: the kernels are CPU kernels).
fn f32c(t: &Tensor) -> Result<Tensor> {
    t.to_dtype(DType::F32)?
        .to_device(&Device::Cpu)?
        .contiguous()
}

/// Back to the input's dtype and device, plus the bias.
fn add_bias(y: Tensor, bias: Option<&Tensor>, like: &Tensor) -> Result<Tensor> {
    let dtype = like.dtype();
    let y = y.to_device(like.device())?.to_dtype(dtype)?;
    // In place where no gradient is tracked (eval mode).
    super::epilogue::bias_act(y, bias, super::epilogue::Act::Identity)
}

/// A forward convolution with explicit per-axis padding before (`lo`) and after (`hi`).
#[derive(Clone, Copy, Debug)]
pub(crate) struct Padded {
    pub stride: [usize; 3],
    pub dilation: [usize; 3],
    pub lo: [usize; 3],
    pub hi: [usize; 3],
    pub groups: usize,
}

/// Runs the forward map of `spec`.
pub(crate) fn conv3d_padded(
    x: &Tensor,
    w: &Tensor,
    bias: Option<&Tensor>,
    spec: Padded,
) -> Result<Tensor> {
    let Padded {
        stride,
        dilation,
        lo,
        hi,
        groups,
    } = spec;
    let (xd, wd) = (dims5(x.dims(), "input")?, dims5(w.dims(), "weight")?);
    if groups == 0 || stride.contains(&0) || dilation.contains(&0) || wd[2..].contains(&0) {
        bail!("conv3d: stride, dilation, groups and kernel size must be positive")
    }
    let mut o = [0; 3];
    for a in 0..3 {
        o[a] = Geometry::out_size(xd[a + 2], wd[a + 2], stride[a], dilation[a], lo[a], hi[a])
            .ok_or_else(|| {
                candle_core::Error::Msg(format!(
                    "conv3d: input {xd:?} is smaller than the dilated kernel {wd:?} on axis {a}"
                ))
            })?;
    }
    let op = ConvOp {
        kind: Kind::Forward,
        size: o,
        s: stride,
        d: dilation,
        p: lo,
        groups,
    };
    let y = f32c(x)?.apply_op2(&f32c(w)?, op)?;
    add_bias(y, bias, x)
}

/// 3-D convolution of `x` (N, Cin, D, H, W) with `w` (Cout, Cin / groups, kD, kH, kW), as
/// `torch.nn.functional.conv3d`. Differentiable in `x`, `w` and `bias`.
pub fn conv3d(x: &Tensor, w: &Tensor, bias: Option<&Tensor>, cfg: Conv3dConfig) -> Result<Tensor> {
    if x.rank() != 5 || w.rank() != 5 {
        bail!(
            "conv3d: expected 5-D input and weight, got {:?} and {:?}",
            x.dims(),
            w.dims()
        )
    }
    let spec = Padded {
        stride: cfg.stride,
        dilation: cfg.dilation,
        lo: cfg.padding,
        hi: cfg.padding,
        groups: cfg.groups,
    };
    conv3d_padded(x, w, bias, spec)
}

/// Transposed 3-D convolution of `x` (N, Cin, D, H, W) with `w` (Cin, Cout / groups, kD, kH, kW),
/// as `torch.nn.functional.conv_transpose3d`: output size per axis
/// `(i - 1) * stride - 2 * padding + dilation * (k - 1) + output_padding + 1`.
pub fn conv_transpose3d(
    x: &Tensor,
    w: &Tensor,
    bias: Option<&Tensor>,
    cfg: ConvTranspose3dConfig,
) -> Result<Tensor> {
    if x.rank() != 5 || w.rank() != 5 {
        bail!(
            "conv_transpose3d: expected 5-D input and weight, got {:?} and {:?}",
            x.dims(),
            w.dims()
        )
    }
    let (xd, wd) = (dims5(x.dims(), "input")?, dims5(w.dims(), "weight")?);
    let g = cfg.groups;
    if g == 0 || cfg.stride.contains(&0) || cfg.dilation.contains(&0) || wd[2..].contains(&0) {
        bail!("conv_transpose3d: stride, dilation, groups and kernel size must be positive")
    }
    if wd[0] != xd[1] {
        bail!("conv_transpose3d: weight {wd:?} does not match input channels of {xd:?}")
    }
    let mut size = [0; 3];
    for a in 0..3 {
        let (s, d, op) = (cfg.stride[a], cfg.dilation[a], cfg.output_padding[a]);
        if op >= s && op >= d {
            bail!("conv_transpose3d: output_padding must be smaller than stride or dilation")
        }
        let full = (xd[a + 2] - 1) * s + d * (wd[a + 2] - 1) + op + 1;
        size[a] = full
            .checked_sub(2 * cfg.padding[a])
            .filter(|v| *v > 0)
            .ok_or_else(|| {
                candle_core::Error::Msg(format!(
                    "conv_transpose3d: padding {:?} leaves no output for input {xd:?}",
                    cfg.padding
                ))
            })?;
    }
    let op = ConvOp {
        kind: Kind::BackwardData,
        size,
        s: cfg.stride,
        d: cfg.dilation,
        p: cfg.padding,
        groups: g,
    };
    let y = f32c(x)?.apply_op2(&f32c(w)?, op)?;
    add_bias(y, bias, x)
}
