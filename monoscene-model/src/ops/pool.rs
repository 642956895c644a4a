//! 3-D average pooling as a composition of differentiable candle ops.

use candle_core::{bail, Result, Tensor};

/// Every `stride`-th index of `len` along `dim`, starting at `start`, `count` of them.
fn strided(x: &Tensor, dim: usize, start: usize, stride: usize, count: usize) -> Result<Tensor> {
    if stride == 1 {
        return x.narrow(dim, start, count);
    }
    let idx: Vec<u32> = (0..count).map(|i| (start + i * stride) as u32).collect();
    let idx = Tensor::new(idx.as_slice(), x.device())?;
    x.index_select(&idx, dim)
}

/// `torch.nn.functional.avg_pool3d(x, kernel, stride)` without padding (floor mode): `x` is
/// (N, C, D, H, W). Windows that tile the input (kernel == stride) are a reshape and a mean;
/// other strides sum strided slices.
pub fn avg_pool3d(x: &Tensor, kernel: [usize; 3], stride: [usize; 3]) -> Result<Tensor> {
    let (n, c, d, h, w) = x.dims5()?;
    let i = [d, h, w];
    if kernel.contains(&0) || stride.contains(&0) {
        bail!("avg_pool3d: kernel {kernel:?} and stride {stride:?} must be positive")
    }
    let mut o = [0; 3];
    for a in 0..3 {
        if i[a] < kernel[a] {
            bail!(
                "avg_pool3d: input {:?} smaller than kernel {kernel:?}",
                x.dims()
            )
        }
        o[a] = (i[a] - kernel[a]) / stride[a] + 1;
    }
    if kernel == stride {
        let x = x
            .narrow(2, 0, o[0] * kernel[0])?
            .narrow(3, 0, o[1] * kernel[1])?
            .narrow(4, 0, o[2] * kernel[2])?;
        let x = x.reshape(&[n * c * o[0], kernel[0], o[1], kernel[1], o[2], kernel[2]][..])?;
        let x = x.sum_keepdim(5)?.sum_keepdim(3)?.sum_keepdim(1)?;
        let scale = 1.0 / (kernel.iter().product::<usize>() as f64);
        return (x.reshape((n, c, o[0], o[1], o[2]))? * scale)?.contiguous();
    }
    let mut acc: Option<Tensor> = None;
    for a in 0..kernel[0] {
        let xa = strided(x, 2, a, stride[0], o[0])?;
        for b in 0..kernel[1] {
            let xb = strided(&xa, 3, b, stride[1], o[1])?;
            for cc in 0..kernel[2] {
                let xc = strided(&xb, 4, cc, stride[2], o[2])?;
                acc = Some(match acc {
                    None => xc.contiguous()?,
                    Some(s) => (s + xc)?,
                });
            }
        }
    }
    let scale = 1.0 / (kernel.iter().product::<usize>() as f64);
    match acc {
        Some(s) => s * scale,
        None => bail!("avg_pool3d: empty kernel"),
    }
}
