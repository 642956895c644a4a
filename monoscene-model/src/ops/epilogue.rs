//! What follows a convolution, done in place where no gradient needs the intermediate: its
//! bias (a folded batch norm's shift) and activation in one pass over the output, and sums
//! accumulated into their first term.
//!
//! Out of place, a 32-channel 256x256x32 activation (SemanticKITTI's completion head) costs
//! a fresh 268 MB tensor and a pass over memory for the bias, another for the ReLU and one per
//! sum; in place, one pass. The values are those of the out-of-place ops, bit for bit (the
//! same operations in the same order). A tensor is changed in place only when nothing tracks
//! it for a gradient (eval mode, where the layers detach) and it is a contiguous f32 CPU
//! tensor; otherwise these are the ordinary differentiable ops. The caller hands over a tensor
//! it alone holds (a fresh layer output), which is then reused.

use candle_core::backend::BackendStorage;
use candle_core::{
    bail, CpuStorage, CustomOp1, CustomOp2, DType, InplaceOp1, InplaceOp2, Layout, Result, Shape,
    Tensor,
};
use rayon::prelude::*;

/// Elements per parallel chunk of an in-place pass.
const CHUNK: usize = 1 << 15;

/// The negative slope of [`Act::LeakyRelu`] (`nn.LeakyReLU()`'s default).
pub const LEAKY_SLOPE: f32 = 0.01;

/// An activation after a layer.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Act {
    /// None.
    Identity,
    /// `max(x, 0)`.
    Relu,
    /// `x * sigmoid(x)` (EfficientNet's swish).
    Silu,
    /// `max(x, 0.01 x)` (the 2D decoder's).
    LeakyRelu,
}

impl Act {
    /// On one value: the expressions of candle's CPU ops (`relu`, `silu`, `maximum`).
    #[inline(always)]
    pub(crate) fn value(self, v: f32) -> f32 {
        match self {
            Act::Identity => v,
            Act::Relu => v.max(0f32),
            Act::Silu => v / (1.0 + (-v).exp()),
            Act::LeakyRelu => {
                let w = v * LEAKY_SLOPE;
                if v < w {
                    w
                } else {
                    v
                }
            }
        }
    }

    /// The derivative's product with `g` at `x`, as PyTorch's backward computes it (ReLU's is
    /// 0 at 0, where it passes nothing).
    #[inline(always)]
    pub(crate) fn backward(self, x: f32, g: f32) -> f32 {
        match self {
            Act::Identity => g,
            Act::Relu => {
                if x > 0.0 {
                    g
                } else {
                    0.0
                }
            }
            Act::Silu => {
                let s = 1.0 / (1.0 + (-x).exp());
                g * (s * (1.0 + x * (1.0 - s)))
            }
            Act::LeakyRelu => {
                if x > 0.0 {
                    g
                } else {
                    g * LEAKY_SLOPE
                }
            }
        }
    }

    /// On a tensor, differentiably (out of place). On f32 CPU tensors one parallel pass each
    /// way ([`ActOp`]); candle's composed backward passes (for ReLU a zeros tensor, a
    /// comparison, a cast and a product) cost several.
    pub fn tensor(self, x: &Tensor) -> Result<Tensor> {
        if self == Act::Identity {
            return Ok(x.clone());
        }
        if super::path::kernels(x) && x.dtype() == DType::F32 {
            return x.apply_op1(ActOp(self));
        }
        self.composed(x)
    }

    /// [`Act::tensor`] composed of candle's ops.
    fn composed(self, x: &Tensor) -> Result<Tensor> {
        match self {
            Act::Identity => Ok(x.clone()),
            Act::Relu => x.relu(),
            Act::Silu => x.silu(),
            Act::LeakyRelu => x.maximum(&(x * LEAKY_SLOPE as f64)?),
        }
    }

    /// `act(x)` on a storage of any backend, in candle's ops of [`Act::tensor`]'s composition
    /// (one launch; two for the leaky ReLU).
    pub(crate) fn on_storage<S: BackendStorage>(self, x: S, l: &Layout) -> Result<S> {
        use candle_core::op::{Maximum, Relu, Silu};
        match self {
            Act::Identity => Ok(x),
            Act::Relu => x.unary_impl::<Relu>(l),
            Act::Silu => x.unary_impl::<Silu>(l),
            Act::LeakyRelu => {
                let scaled = x.affine(l, LEAKY_SLOPE as f64, 0.0)?;
                x.binary_impl::<Maximum>(&scaled, l, &Layout::contiguous(l.shape()))
            }
        }
    }

    /// [`Act::backward`] on tensors of any device, composed of candle's ops: `g act'(x)`,
    /// nothing tracked.
    pub(crate) fn backward_tensor(self, x: &Tensor, g: &Tensor) -> Result<Tensor> {
        let (x, g) = (x.detach(), g.detach());
        match self {
            Act::Identity => Ok(g),
            Act::Relu => {
                let zero = Tensor::zeros((), g.dtype(), g.device())?.broadcast_as(g.shape())?;
                x.gt(0f64)?.where_cond(&g, &zero)
            }
            Act::Silu => {
                let s = candle_nn::ops::sigmoid(&x)?;
                let d = ((&x * s.affine(-1.0, 1.0)?)?.affine(1.0, 1.0)? * &s)?;
                g * d
            }
            Act::LeakyRelu => x.gt(0f64)?.where_cond(&g, &(&g * LEAKY_SLOPE as f64)?),
        }
    }
}

/// An activation as a custom op: `act(x)` forward, `g * act'(x)` backward ([`ActGrad`]).
struct ActOp(Act);

impl CustomOp1 for ActOp {
    fn name(&self) -> &'static str {
        "act"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = super::cpu_f32(s, l, "act: the input")?;
        let act = self.0;
        // Collected in place: no zeroing of a buffer that is overwritten.
        let mut y = Vec::new();
        x.par_iter()
            .with_min_len(CHUNK)
            .map(|&x| act.value(x))
            .collect_into_vec(&mut y);
        Ok((CpuStorage::F32(y), l.shape().clone()))
    }

    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        let gx = arg
            .contiguous()?
            .apply_op2_no_bwd(&grad.contiguous()?, &ActGrad(self.0))?;
        Ok(Some(gx))
    }
}

/// The backward map of [`ActOp`]: `(x, g) -> g * act'(x)`.
struct ActGrad(Act);

impl CustomOp2 for ActGrad {
    fn name(&self) -> &'static str {
        "act-backward"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = super::cpu_f32(s1, l1, "act-backward: the input")?;
        let g = super::cpu_f32(s2, l2, "act-backward: the gradient")?;
        if x.len() != g.len() {
            bail!("act-backward: {} inputs, {} gradients", x.len(), g.len())
        }
        let act = self.0;
        let mut gx = Vec::new();
        x.par_iter()
            .zip(g)
            .with_min_len(CHUNK)
            .map(|(&x, &g)| act.backward(x, g))
            .collect_into_vec(&mut gx);
        Ok((CpuStorage::F32(gx), l1.shape().clone()))
    }
}

/// Whether `t` may be changed in place: untracked, contiguous f32 on the CPU.
fn in_place(t: &Tensor) -> bool {
    !t.track_op() && super::path::kernels(t) && t.dtype() == DType::F32 && t.is_contiguous()
}

/// `act(y + bias)` per channel (dim 1), on contiguous `(n, c, ...)` data.
pub(crate) struct BiasAct<'a> {
    pub bias: Option<&'a [f32]>,
    pub channels: usize,
    pub act: Act,
}

impl InplaceOp1 for BiasAct<'_> {
    fn name(&self) -> &'static str {
        "bias-act"
    }

    fn cpu_fwd(&self, s: &mut CpuStorage, l: &Layout) -> Result<()> {
        let v = super::cpu_f32_mut(s, l, "bias-act: the output")?;
        let dims = l.dims();
        let plane: usize = dims.iter().skip(2).product();
        let (act, c) = (self.act, self.channels.max(1));
        match self.bias {
            Some(bias) => {
                // Whole channel planes per chunk, about CHUNK elements.
                let plane = plane.max(1);
                let per = (CHUNK / plane).max(1);
                v.par_chunks_mut(per * plane)
                    .enumerate()
                    .for_each(|(k, chunk)| {
                        for (j, p) in chunk.chunks_mut(plane).enumerate() {
                            let b = bias[(k * per + j) % c];
                            p.iter_mut().for_each(|x| *x = act.value(*x + b));
                        }
                    })
            }
            None => v
                .par_chunks_mut(CHUNK)
                .for_each(|p| p.iter_mut().for_each(|x| *x = act.value(*x))),
        }
        Ok(())
    }
}

/// The gradient of a per-channel bias: the sum of a contiguous `(n, c, ...)` gradient over
/// everything but dim 1 ([`super::channel_grad`]: f64 per sample, then the samples' f32 sums),
/// in parallel over the channels.
pub(crate) struct ChannelSum;

impl CustomOp1 for ChannelSum {
    fn name(&self) -> &'static str {
        "channel-sum"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let g = super::cpu_f32(s, l, "channel-sum: the gradient")?;
        let dims = l.dims();
        let (n, c) = match dims {
            [n, c, ..] => (*n, *c),
            _ => bail!("channel-sum: expected (n, c, ...), got {dims:?}"),
        };
        let plane: usize = dims[2..].iter().product();
        let sums: Vec<f32> = (0..c)
            .into_par_iter()
            .map(|ch| super::channel_grad(g, (n, c, plane), ch))
            .collect();
        Ok((CpuStorage::F32(sums), Shape::from(c)))
    }
}

/// `act(a + b)` into `a`.
struct AddAct(Act);

impl InplaceOp2 for AddAct {
    fn name(&self) -> &'static str {
        "add-act"
    }

    fn cpu_fwd(
        &self,
        s1: &mut CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<()> {
        let a = super::cpu_f32_mut(s1, l1, "add-act: the sum")?;
        let b = super::cpu_f32(s2, l2, "add-act: the term")?;
        if a.len() != b.len() {
            bail!("add-act: {} and {} elements", a.len(), b.len())
        }
        let act = self.0;
        a.par_chunks_mut(CHUNK)
            .zip(b.par_chunks(CHUNK))
            .for_each(|(a, b)| {
                a.iter_mut()
                    .zip(b)
                    .for_each(|(x, y)| *x = act.value(*x + *y))
            });
        Ok(())
    }
}

/// `act(y + bias)`, the bias per channel of dim 1 (`None`: the activation alone).
pub fn bias_act(y: Tensor, bias: Option<&Tensor>, act: Act) -> Result<Tensor> {
    if bias.is_none() && act == Act::Identity {
        return Ok(y);
    }
    let c = if y.rank() >= 2 { y.dim(1)? } else { 0 };
    if let Some(b) = bias {
        if b.dims() != [c] {
            bail!("bias has shape {:?}, expected [{c}]", b.dims())
        }
    }
    let fits = |b: &Tensor| !b.track_op() && super::path::kernels(b) && b.dtype() == DType::F32;
    if in_place(&y) && bias.is_none_or(fits) {
        let values = bias.map(|b| b.to_vec1::<f32>()).transpose()?;
        y.inplace_op1(&BiasAct {
            bias: values.as_deref(),
            channels: c,
            act,
        })?;
        return Ok(y);
    }
    let y = match bias {
        Some(b) => {
            let mut shape = vec![1usize; y.rank()];
            shape[1] = c;
            y.broadcast_add(&b.to_dtype(y.dtype())?.reshape(shape)?)?
        }
        None => y,
    };
    act.tensor(&y)
}

/// `act(((acc + t0) + t1) + ...)`: into `acc` where nothing tracks the tensors.
pub fn add_act(acc: Tensor, terms: &[&Tensor], act: Act) -> Result<Tensor> {
    let same = terms.iter().all(|t| in_place(t) && t.dims() == acc.dims());
    if in_place(&acc) && same {
        for (k, t) in terms.iter().enumerate() {
            let a = if k + 1 == terms.len() {
                act
            } else {
                Act::Identity
            };
            acc.inplace_op2(t, &AddAct(a))?;
        }
        if terms.is_empty() {
            return bias_act(acc, None, act);
        }
        return Ok(acc);
    }
    let mut y = acc;
    for t in terms {
        y = (y + *t)?;
    }
    act.tensor(&y)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    fn sample(seed: u32, shape: (usize, usize, usize, usize)) -> Tensor {
        let n = shape.0 * shape.1 * shape.2 * shape.3;
        let v: Vec<f32> = (0..n)
            .map(|i| {
                (((i as u32).wrapping_mul(2654435761).wrapping_add(seed) >> 8) as f32 / 65536.0
                    - 128.0)
                    / 32.0
            })
            .collect();
        Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
    }

    fn bits(t: &Tensor) -> Vec<u32> {
        t.flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap()
            .into_iter()
            .map(f32::to_bits)
            .collect()
    }

    #[test]
    fn in_place_equals_out_of_place_bit_for_bit() {
        let shape = (2, 3, 5, 7);
        let bias = Tensor::new(&[0.5f32, -1.0, 2.0], &Device::Cpu).unwrap();
        for act in [Act::Identity, Act::Relu, Act::Silu, Act::LeakyRelu] {
            let y = sample(1, shape);
            let want = act
                .tensor(
                    &y.broadcast_add(&bias.reshape((1, 3, 1, 1)).unwrap())
                        .unwrap(),
                )
                .unwrap();
            let got = bias_act(y.copy().unwrap(), Some(&bias), act).unwrap();
            assert_eq!(bits(&got), bits(&want), "{act:?}");
            let (a, b, c) = (sample(2, shape), sample(3, shape), sample(4, shape));
            let want = act.tensor(&((&a + &b).unwrap() + &c).unwrap()).unwrap();
            let got = add_act(a.copy().unwrap(), &[&b, &c], act).unwrap();
            assert_eq!(bits(&got), bits(&want), "{act:?}");
        }
    }

    /// The custom activation op against candle's composed ops: the same values bit for bit,
    /// and the same gradients (1e-6; ReLU's at 0 is PyTorch's 0, kept off the samples).
    #[test]
    fn activation_op_matches_candle_s_ops() {
        for act in [Act::Relu, Act::Silu, Act::LeakyRelu] {
            let x = Var::from_tensor(&sample(6, (2, 3, 5, 7))).unwrap();
            let w = sample(7, (2, 3, 5, 7));
            let y = act.tensor(x.as_tensor()).unwrap();
            let want = act.composed(x.as_tensor()).unwrap();
            assert_eq!(bits(&y), bits(&want), "{act:?}");
            let grad = |y: &Tensor| {
                let g = (y * &w).unwrap().sum_all().unwrap().backward().unwrap();
                g.get(x.as_tensor())
                    .unwrap()
                    .flatten_all()
                    .unwrap()
                    .to_vec1::<f32>()
                    .unwrap()
            };
            let (got, want) = (grad(&y), grad(&want));
            let err = got
                .iter()
                .zip(&want)
                .fold(0f32, |m, (a, b)| m.max((a - b).abs()));
            assert!(err <= 1e-6, "{act:?}: gradient error {err}");
        }
    }

    #[test]
    fn tracked_tensors_keep_their_gradients() {
        // A variable is never changed in place, and the result backpropagates.
        let v = Var::from_tensor(&sample(5, (1, 2, 2, 2))).unwrap();
        let before = bits(v.as_tensor());
        let bias = Tensor::new(&[1f32, -1.0], &Device::Cpu).unwrap();
        let y = bias_act(v.as_tensor().clone(), Some(&bias), Act::Relu).unwrap();
        assert_eq!(bits(v.as_tensor()), before);
        let g = y.sum_all().unwrap().backward().unwrap();
        assert!(g.get(v.as_tensor()).is_some());
        let z = add_act(v.as_tensor().clone(), &[&y], Act::Identity).unwrap();
        assert_eq!(bits(v.as_tensor()), before);
        assert!(z.track_op());
    }
}
