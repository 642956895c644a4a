//! Bilinear resizing as two interpolation-matrix products: exact, and differentiable through
//! candle's matmul.

use candle_core::{bail, DType, Result, Tensor};

/// The (out x in) matrix of 1-D linear interpolation, as PyTorch's `upsample_bilinear2d`.
fn interp_matrix(input: usize, out: usize, align_corners: bool) -> Vec<f32> {
    let mut m = vec![0f32; out * input];
    for o in 0..out {
        let src = if align_corners {
            if out > 1 {
                o as f64 * (input as f64 - 1.0) / (out as f64 - 1.0)
            } else {
                0.0
            }
        } else {
            ((o as f64 + 0.5) * input as f64 / out as f64 - 0.5).max(0.0)
        };
        let i0 = (src.floor() as usize).min(input - 1);
        let i1 = (i0 + 1).min(input - 1);
        let t = (src - i0 as f64) as f32;
        m[o * input + i0] += 1.0 - t;
        m[o * input + i1] += t;
    }
    m
}

/// Resizes `x` (N, C, H, W) to (N, C, `h`, `w`) by bilinear interpolation, as
/// `torch.nn.functional.interpolate(mode="bilinear", align_corners=...)`.
pub fn resize_bilinear(x: &Tensor, h: usize, w: usize, align_corners: bool) -> Result<Tensor> {
    let (n, c, ih, iw) = x.dims4()?;
    if ih == 0 || iw == 0 || h == 0 || w == 0 {
        bail!("resize_bilinear: empty size {:?} -> ({h}, {w})", x.dims())
    }
    if (ih, iw) == (h, w) {
        return Ok(x.clone());
    }
    let dtype = x.dtype();
    let cd = if dtype == DType::F64 {
        DType::F64
    } else {
        DType::F32
    };
    let dev = x.device();
    let mh = Tensor::from_vec(interp_matrix(ih, h, align_corners), (h, ih), dev)?.to_dtype(cd)?;
    let mw = Tensor::from_vec(interp_matrix(iw, w, align_corners), (w, iw), dev)?.to_dtype(cd)?;
    let x = x.to_dtype(cd)?;
    // Along W: (N*C*H, W_in) x (W_in, W).
    let y = x.reshape((n * c * ih, iw))?.matmul(&mw.t()?)?;
    // Along H: (H, H_in) x (H_in, N*C*W), one product (a batched one would copy the (H, H_in)
    // matrix N*C times: gigabytes for a tall image).
    let y = y
        .reshape((n * c, ih, w))?
        .transpose(0, 1)?
        .contiguous()?
        .reshape((ih, n * c * w))?;
    let y = mh.matmul(&y)?.reshape((h, n * c, w))?.transpose(0, 1)?;
    y.contiguous()?.reshape((n, c, h, w))?.to_dtype(dtype)
}
