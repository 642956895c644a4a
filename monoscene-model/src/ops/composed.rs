//! The convolutions as compositions of candle ops: the path of [`super::conv`]'s ops on
//! devices other than the CPU (and on the CPU where [`super::with_composed`] asks), which
//! candle runs and differentiates on any device.
//!
//! - A 3-D convolution is a sum of 2-D convolutions, one per depth tap, with the output depth
//!   folded into the batch.
//! - A 2-D convolution is candle's, on the input cut to the span its outputs read (so that
//!   candle's backward needs no output padding); strides or dilations that differ between H
//!   and W, which candle's takes one of, run as stride 1 plus a strided selection, or as one
//!   convolution per tap row.
//! - A depthwise convolution is a sum over its taps of per-channel products (candle would run
//!   one convolution per channel).
//! - A transposed convolution is the forward convolution of the stride-dilated input with the
//!   flipped kernel.

use super::strided;
use candle_core::{bail, Result, Tensor};

/// `x` along `axis` with `lo` zeros before and `hi` after; a negative count cuts as many.
fn pad_axis(x: &Tensor, axis: usize, lo: isize, hi: isize) -> Result<Tensor> {
    let len = x.dim(axis)? as isize;
    let (start, end) = ((-lo).max(0), len - (-hi).max(0));
    if end <= start {
        bail!("conv: padding ({lo}, {hi}) leaves nothing of {len} elements on axis {axis}")
    }
    let x = match start > 0 || end < len {
        true => x.narrow(axis, start as usize, (end - start) as usize)?,
        false => x.clone(),
    };
    match lo > 0 || hi > 0 {
        true => x.pad_with_zeros(axis, lo.max(0) as usize, hi.max(0) as usize),
        false => Ok(x),
    }
}

/// The sum of the tensors `terms` yields (a kernel's taps); `what` names an empty kernel.
fn tap_sum(what: &str, terms: impl Iterator<Item = Result<Tensor>>) -> Result<Tensor> {
    let mut acc: Option<Tensor> = None;
    for t in terms {
        let t = t?;
        acc = Some(match acc {
            Some(a) => (a + t)?,
            None => t,
        });
    }
    acc.ok_or_else(|| candle_core::Error::Msg(format!("{what}: empty kernel")))
}

/// A forward convolution per spatial axis (2 or 3 of them): stride, dilation, output size.
#[derive(Clone, Debug)]
pub(crate) struct Axes {
    pub s: Vec<usize>,
    pub d: Vec<usize>,
    pub o: Vec<usize>,
}

/// The convolution of `x` (N, C, spatial...) padded with `lo` before each spatial axis (a
/// negative value cuts) with `w` (Cout, C / groups, kernel...), giving `axes.o` outputs per axis
/// (the padding after is what they need).
pub(crate) fn conv_forward(
    x: &Tensor,
    w: &Tensor,
    lo: &[isize],
    axes: &Axes,
    groups: usize,
) -> Result<Tensor> {
    let sp = x.rank() - 2;
    let mut xp = x.clone();
    for (a, &before) in lo.iter().enumerate().take(sp) {
        let k = w.dim(2 + a)?;
        let span = (axes.o[a] - 1) * axes.s[a] + axes.d[a] * (k - 1) + 1;
        let hi = span as isize - x.dim(2 + a)? as isize - before;
        xp = pad_axis(&xp, 2 + a, before, hi)?;
    }
    let w = w.to_dtype(x.dtype())?;
    match sp {
        2 => conv2d_span(&xp, &w, axes, groups),
        3 => conv3d_span(&xp, &w, axes, groups),
        _ => bail!("conv: {sp} spatial axes"),
    }
}

/// A 3-D convolution of `x` cut to the span its outputs read.
fn conv3d_span(x: &Tensor, w: &Tensor, axes: &Axes, groups: usize) -> Result<Tensor> {
    let (n, _, _, hp, wp) = x.dims5()?;
    let (cout, _, kd, _, _) = w.dims5()?;
    let od = axes.o[0];
    let plane = Axes {
        s: axes.s[1..].to_vec(),
        d: axes.d[1..].to_vec(),
        o: axes.o[1..].to_vec(),
    };
    // The input of depth tap t at each output depth: (N, C, Do, Hp, Wp).
    let tap = |t: usize| strided(x, 2, t * axes.d[0], axes.s[0], od);
    // (N, C', Do, H, W) -> (N * Do, C', H, W).
    let fold = |t: &Tensor| -> Result<Tensor> {
        let ch = t.dim(1)?;
        t.permute((0, 2, 1, 3, 4))?
            .contiguous()?
            .reshape((n * od, ch, hp, wp))
    };
    // One 2-D convolution per depth tap, summed: the transient copies (and, without cuDNN,
    // candle's im2col matrix) are one tap's, not all of them at once.
    let y = tap_sum(
        "conv3d",
        (0..kd).map(|t| {
            let wt = w.narrow(2, t, 1)?.squeeze(2)?;
            conv2d_span(&fold(&tap(t)?)?, &wt, &plane, groups)
        }),
    )?;
    let (ho, wo) = (axes.o[1], axes.o[2]);
    y.reshape((n, od, cout, ho, wo))?
        .permute((0, 2, 1, 3, 4))?
        .contiguous()
}

/// A 2-D convolution of `x` (B, C, H, W) cut to the span its outputs read.
fn conv2d_span(x: &Tensor, w: &Tensor, axes: &Axes, groups: usize) -> Result<Tensor> {
    let c = x.dim(1)?;
    let (cout, cpg, kh, kw) = w.dims4()?;
    let (s, d, o) = (&axes.s, &axes.d, &axes.o);
    if groups > 1 && groups == c && groups == cout && cpg == 1 {
        return depthwise(x, w, axes);
    }
    // A dilation along an axis of one tap reads nothing: the other axis's is as good.
    let dh = if kh == 1 { d[1] } else { d[0] };
    let dw = if kw == 1 { dh } else { d[1] };
    if dh != dw {
        // One convolution per tap row, each one row high.
        let row = Axes {
            s: vec![1, s[1]],
            d: vec![1, d[1]],
            o: o.clone(),
        };
        return tap_sum(
            "conv2d",
            (0..kh).map(|t| {
                let xt = strided(x, 2, t * d[0], s[0], o[0])?;
                conv2d_span(&xt, &w.narrow(2, t, 1)?, &row, groups)
            }),
        );
    }
    if s[0] == s[1] {
        return x.conv2d(w, 0, s[0], dh, groups);
    }
    // Strides that differ: stride 1, then every s-th output.
    let y = x.conv2d(w, 0, 1, dh, groups)?;
    strided(&strided(&y, 2, 0, s[0], o[0])?, 3, 0, s[1], o[1])
}

/// A depthwise convolution (`w` (C, 1, kH, kW)) as a sum of per-channel products over its taps.
fn depthwise(x: &Tensor, w: &Tensor, axes: &Axes) -> Result<Tensor> {
    let (c, _, kh, kw) = w.dims4()?;
    let (s, d, o) = (&axes.s, &axes.d, &axes.o);
    let taps = (0..kh).flat_map(|i| (0..kw).map(move |j| (i, j)));
    tap_sum(
        "depthwise conv",
        taps.map(|(i, j)| {
            let xij = strided(
                &strided(x, 2, i * d[0], s[0], o[0])?,
                3,
                j * d[1],
                s[1],
                o[1],
            )?;
            let wij = w.narrow(2, i, 1)?.narrow(3, j, 1)?.reshape((1, c, 1, 1))?;
            xij.broadcast_mul(&wij)
        }),
    )
}

/// `x` with `s - 1` zeros after each element along `axis` but the last.
fn dilate_axis(x: &Tensor, axis: usize, s: usize) -> Result<Tensor> {
    let len = x.dim(axis)?;
    let zeros = x.zeros_like()?;
    let mut parts = vec![x.clone()];
    parts.extend(std::iter::repeat_n(zeros, s - 1));
    let stacked = Tensor::stack(&parts, axis + 1)?;
    let mut dims = x.dims().to_vec();
    dims[axis] = len * s;
    stacked.reshape(dims)?.narrow(axis, 0, (len - 1) * s + 1)
}

/// The transposed convolution of `x` (N, Cin, spatial...) with `w` (Cin, Cout / groups,
/// kernel...): stride `s`, dilation `d`, padding `p` removed from both sides, `size` outputs
/// per axis (the output padding is what remains).
pub(crate) fn conv_transpose(
    x: &Tensor,
    w: &Tensor,
    (s, d, p): (&[usize], &[usize], &[usize]),
    size: &[usize],
    groups: usize,
) -> Result<Tensor> {
    let sp = x.rank() - 2;
    let mut xu = x.clone();
    for (a, &sa) in s.iter().enumerate().take(sp) {
        if sa > 1 {
            xu = dilate_axis(&xu, 2 + a, sa)?;
        }
    }
    // (Cin, Cout / g, k...) -> (Cout, Cin / g, k...), flipped along every spatial axis.
    let dims = w.dims().to_vec();
    let (cin, cpg_out, k) = (dims[0], dims[1], &dims[2..]);
    let cin_g = cin / groups.max(1);
    let mut grouped = vec![groups, cin_g, cpg_out];
    grouped.extend_from_slice(k);
    let mut flat = vec![groups * cpg_out, cin_g];
    flat.extend_from_slice(k);
    let spatial: Vec<usize> = (2..2 + sp).collect();
    let wt = w
        .reshape(grouped)?
        .transpose(1, 2)?
        .contiguous()?
        .reshape(flat)?
        .flip(&spatial)?;
    let lo: Vec<isize> = (0..sp)
        .map(|a| (d[a] * (k[a] - 1)) as isize - p[a] as isize)
        .collect();
    let axes = Axes {
        s: vec![1; sp],
        d: d[..sp].to_vec(),
        o: size[..sp].to_vec(),
    };
    conv_forward(&xu, &wt, &lo, &axes, groups)
}

#[cfg(test)]
mod tests {
    use super::super::testutil::{close, rand};
    use super::super::{
        avg_pool3d, conv2d, conv2d_same, conv3d, conv_transpose3d, resize_bilinear, with_composed,
        BatchNorm, Conv2dConfig, Conv3dConfig, ConvTranspose3dConfig,
    };
    use crate::ops::epilogue::{add_act, bias_act, Act};
    use candle_core::{Device, Result, Tensor, Var};
    use candle_nn::ModuleT;

    type Op<'a> = &'a dyn Fn(&[Tensor]) -> Result<Tensor>;

    /// The output of `f` on seeded variables of `shapes` and the gradients of
    /// `sum(f(..) * r)` in each, on the path `composed`.
    fn run(shapes: &[Vec<usize>], f: Op, composed: bool) -> Vec<Vec<f32>> {
        with_composed(composed, || {
            let vars: Vec<Var> = shapes
                .iter()
                .enumerate()
                .map(|(i, s)| {
                    let n = s.iter().product();
                    let t = Tensor::from_vec(rand(n, 7 + i as u64), s.as_slice(), &Device::Cpu);
                    Var::from_tensor(&t.unwrap()).unwrap()
                })
                .collect();
            let ts: Vec<Tensor> = vars.iter().map(|v| v.as_tensor().clone()).collect();
            let y = f(&ts).unwrap();
            let r = Tensor::from_vec(rand(y.elem_count(), 99), y.shape(), &Device::Cpu).unwrap();
            let grads = (&y * &r).unwrap().sum_all().unwrap().backward().unwrap();
            let values = |t: &Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            let mut out = vec![values(&y)];
            for v in &vars {
                let g = grads
                    .get(v.as_tensor())
                    .expect("every argument has a gradient");
                out.push(values(g));
            }
            out
        })
    }

    /// The composition equals the kernels, value and every gradient, to 1e-5 of the largest
    /// magnitude.
    fn same(name: &str, shapes: &[Vec<usize>], f: Op) {
        let (kernels, composed) = (run(shapes, f, false), run(shapes, f, true));
        for (i, (c, k)) in composed.iter().zip(&kernels).enumerate() {
            let what = match i {
                0 => format!("{name}: output"),
                i => format!("{name}: gradient of argument {}", i - 1),
            };
            close(c, k, &what);
        }
    }

    fn c3(s: [usize; 3], p: [usize; 3], d: [usize; 3], groups: usize) -> Conv3dConfig {
        Conv3dConfig {
            stride: s,
            padding: p,
            dilation: d,
            groups,
        }
    }

    #[test]
    fn conv3d_compositions_equal_the_kernels() {
        let cases: [(&str, [usize; 5], [usize; 5], Conv3dConfig); 9] = [
            (
                "3x3x3",
                [2, 3, 5, 4, 6],
                [4, 3, 3, 3, 3],
                c3([1; 3], [1; 3], [1; 3], 1),
            ),
            (
                "stride 2, odd sizes",
                [2, 3, 7, 6, 5],
                [4, 3, 3, 3, 3],
                c3([2; 3], [1; 3], [1; 3], 1),
            ),
            (
                "DDR (1,1,3) dilated",
                [2, 4, 4, 5, 9],
                [4, 4, 1, 1, 3],
                c3([1; 3], [0, 0, 2], [1, 1, 2], 1),
            ),
            (
                "DDR (3,1,1) dilated",
                [2, 4, 9, 5, 4],
                [4, 4, 3, 1, 1],
                c3([1; 3], [3, 0, 0], [3, 1, 1], 1),
            ),
            (
                "stride (1,1,2)",
                [2, 4, 4, 5, 8],
                [6, 4, 1, 1, 3],
                c3([1, 1, 2], [0, 0, 1], [1; 3], 1),
            ),
            (
                "stride (1,2,1)",
                [2, 4, 4, 7, 5],
                [6, 4, 1, 3, 1],
                c3([1, 2, 1], [0, 1, 0], [1; 3], 1),
            ),
            (
                "ASPP dilation 2",
                [2, 3, 6, 6, 6],
                [2, 3, 3, 3, 3],
                c3([1; 3], [2; 3], [2; 3], 1),
            ),
            (
                "groups 2",
                [2, 4, 5, 5, 5],
                [6, 2, 3, 3, 3],
                c3([1; 3], [1; 3], [1; 3], 2),
            ),
            (
                "dilations that differ",
                [2, 2, 7, 8, 9],
                [3, 2, 3, 3, 3],
                c3([1, 2, 1], [1, 2, 3], [1, 2, 3], 1),
            ),
        ];
        for (name, xs, ws, cfg) in cases {
            let f = move |t: &[Tensor]| conv3d(&t[0], &t[1], Some(&t[2]), cfg);
            same(name, &[xs.to_vec(), ws.to_vec(), vec![ws[0]]], &f);
        }
        let dw = c3([2; 3], [1; 3], [1; 3], 5);
        let f = move |t: &[Tensor]| conv3d(&t[0], &t[1], None, dw);
        same(
            "depthwise 3-D",
            &[vec![1, 5, 6, 5, 7], vec![5, 1, 3, 3, 3]],
            &f,
        );
    }

    #[test]
    fn conv2d_compositions_equal_the_kernels() {
        // TF "same" padding (EfficientNet): the stem, depthwise 3x3 and 5x5 at stride 1 and 2
        // on odd and even sizes, a pointwise one.
        type Same = (&'static str, [usize; 4], [usize; 4], usize, usize);
        let same_cases: [Same; 6] = [
            ("stem 3x3 stride 2", [2, 3, 9, 12], [8, 3, 3, 3], 2, 1),
            ("depthwise 3x3", [2, 6, 7, 8], [6, 1, 3, 3], 1, 6),
            ("depthwise 3x3 stride 2", [2, 6, 9, 7], [6, 1, 3, 3], 2, 6),
            ("depthwise 5x5 stride 2", [2, 6, 10, 11], [6, 1, 5, 5], 2, 6),
            ("pointwise", [2, 6, 5, 7], [9, 6, 1, 1], 1, 1),
            ("grouped 3x3", [2, 6, 6, 6], [4, 3, 3, 3], 1, 2),
        ];
        for (name, xs, ws, stride, groups) in same_cases {
            let f = move |t: &[Tensor]| conv2d_same(&t[0], &t[1], None, stride, 1, groups);
            same(name, &[xs.to_vec(), ws.to_vec()], &f);
        }
        let cfg = Conv2dConfig {
            stride: [1, 2],
            padding: [1, 0],
            dilation: [2, 1],
            groups: 1,
        };
        let f = move |t: &[Tensor]| conv2d(&t[0], &t[1], Some(&t[2]), cfg);
        same(
            "asymmetric 2-D",
            &[vec![2, 3, 8, 9], vec![4, 3, 3, 3], vec![4]],
            &f,
        );
    }

    #[test]
    fn conv_transpose3d_compositions_equal_the_kernels() {
        let t3 = |s, p, op, d, groups| ConvTranspose3dConfig {
            stride: s,
            padding: p,
            output_padding: op,
            dilation: d,
            groups,
        };
        let cases: [(&str, [usize; 5], [usize; 5], ConvTranspose3dConfig); 5] = [
            // The 3D UNet's upsampling.
            (
                "k3 s2 p1 op1",
                [2, 4, 3, 4, 5],
                [4, 3, 3, 3, 3],
                t3([2; 3], [1; 3], [1; 3], [1; 3], 1),
            ),
            (
                "k2 s2",
                [2, 3, 3, 2, 4],
                [3, 4, 2, 2, 2],
                t3([2; 3], [0; 3], [0; 3], [1; 3], 1),
            ),
            (
                "groups 2",
                [2, 4, 3, 3, 3],
                [4, 3, 3, 3, 3],
                t3([2; 3], [1; 3], [0; 3], [1; 3], 2),
            ),
            (
                "dilation 2",
                [2, 3, 4, 3, 5],
                [3, 2, 3, 3, 3],
                t3([1; 3], [1; 3], [0; 3], [2; 3], 1),
            ),
            (
                "padding beyond the kernel",
                [2, 2, 5, 5, 5],
                [2, 3, 3, 3, 3],
                t3([2; 3], [3; 3], [1; 3], [1; 3], 1),
            ),
        ];
        for (name, xs, ws, cfg) in cases {
            let cout = ws[1] * cfg.groups;
            let f = move |t: &[Tensor]| conv_transpose3d(&t[0], &t[1], Some(&t[2]), cfg);
            same(name, &[xs.to_vec(), ws.to_vec(), vec![cout]], &f);
        }
    }

    #[test]
    fn pooling_resizing_and_epilogues_equal_the_kernels() {
        let f = |t: &[Tensor]| avg_pool3d(&t[0], [2; 3], [2; 3]);
        same("avg_pool3d tiling", &[vec![1, 3, 6, 4, 9]], &f);
        for align in [false, true] {
            let f = move |t: &[Tensor]| resize_bilinear(&t[0], 13, 7, align);
            same("resize_bilinear", &[vec![2, 3, 5, 4]], &f);
        }
        for act in [Act::Relu, Act::Silu, Act::LeakyRelu] {
            let f = move |t: &[Tensor]| act.tensor(&t[0]);
            same("activation", &[vec![2, 3, 4, 5]], &f);
            let f = move |t: &[Tensor]| {
                let z = bias_act((&t[0] * 2.0)?, Some(&t[1]), act)?;
                add_act(z, &[&t[0]], act)
            };
            same("bias and sum epilogues", &[vec![2, 3, 4, 5], vec![3]], &f);
        }
    }

    #[test]
    fn batch_norm_compositions_equal_the_kernels() {
        let acts = [Act::Identity, Act::Relu, Act::Silu, Act::LeakyRelu];
        let train = acts.map(|a| (true, a));
        for (train, act) in train.into_iter().chain([(false, Act::Relu)]) {
            let stats = std::cell::RefCell::new(Vec::new());
            let f = |t: &[Tensor]| {
                let vm = candle_nn::VarMap::new();
                let vb =
                    candle_nn::VarBuilder::from_varmap(&vm, candle_core::DType::F32, &Device::Cpu);
                let bn = BatchNorm::new(3, 1e-5, 0.1, vb)?;
                let y = bn.forward_act_t(&t[0], train, act)?;
                let once = bn.forward_t(&t[0], train)?;
                let values = |t: &Tensor| t.to_vec1::<f32>();
                stats
                    .borrow_mut()
                    .push([values(bn.running_mean())?, values(bn.running_var())?]);
                y + once
            };
            same("batch norm", &[vec![2, 3, 4, 3, 5]], &f);
            let s = stats.borrow();
            // Runs: kernels then composed; the first forward of each updated the statistics.
            let (k, c) = (&s[0], &s[s.len() / 2]);
            close(&c[0], &k[0], "running mean");
            close(&c[1], &k[1], "running variance");
        }
    }
}
