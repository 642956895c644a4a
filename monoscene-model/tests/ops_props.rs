//! Properties of `monoscene_model::ops` beyond the reference fixtures: agreement with a naive
//! direct convolution on many geometries (including ones split into several im2col tiles),
//! adjointness of the transposed convolution, groups, 1x1x1 kernels as matmuls, half precision,
//! and errors instead of panics on bad shapes.

use candle_core::{DType, Device, Tensor, Var};
use monoscene_model::ops::*;

fn rand(shape: &[usize], seed: u64) -> Tensor {
    let n: usize = shape.iter().product();
    let mut z = seed.wrapping_mul(0x9E3779B97F4A7C15) | 1;
    let v: Vec<f32> = (0..n)
        .map(|_| {
            z ^= z << 13;
            z ^= z >> 7;
            z ^= z << 17;
            ((z >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
        })
        .collect();
    Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
}

fn max_diff(a: &Tensor, b: &Tensor) -> f32 {
    assert_eq!(a.dims(), b.dims());
    let d = (a.to_dtype(DType::F32).unwrap() - b.to_dtype(DType::F32).unwrap()).unwrap();
    d.abs()
        .unwrap()
        .flatten_all()
        .unwrap()
        .max(0)
        .unwrap()
        .to_scalar()
        .unwrap()
}

/// Direct 3-D convolution by definition (PyTorch semantics).
fn naive_conv3d(x: &Tensor, w: &Tensor, cfg: Conv3dConfig) -> Tensor {
    let (n, cin, d, h, wd) = x.dims5().unwrap();
    let (cout, cpg, kd, kh, kw) = w.dims5().unwrap();
    let xv: Vec<f32> = x.flatten_all().unwrap().to_vec1().unwrap();
    let wv: Vec<f32> = w.flatten_all().unwrap().to_vec1().unwrap();
    let i = [d, h, wd];
    let k = [kd, kh, kw];
    let o: Vec<usize> = (0..3)
        .map(|a| (i[a] + 2 * cfg.padding[a] - cfg.dilation[a] * (k[a] - 1) - 1) / cfg.stride[a] + 1)
        .collect();
    let opg = cout / cfg.groups;
    let mut y = vec![0f32; n * cout * o[0] * o[1] * o[2]];
    for b in 0..n {
        for co in 0..cout {
            let gi = co / opg;
            for od in 0..o[0] {
                for oh in 0..o[1] {
                    for ow in 0..o[2] {
                        let mut acc = 0f64;
                        for cl in 0..cpg {
                            let ci = gi * cpg + cl;
                            for a in 0..kd {
                                for bb in 0..kh {
                                    for c in 0..kw {
                                        let pos = [(od, a), (oh, bb), (ow, c)];
                                        let mut idx = [0usize; 3];
                                        let mut inside = true;
                                        for ax in 0..3 {
                                            let (oo, kk) = pos[ax];
                                            let v = (oo * cfg.stride[ax] + kk * cfg.dilation[ax])
                                                as i64
                                                - cfg.padding[ax] as i64;
                                            if v < 0 || v >= i[ax] as i64 {
                                                inside = false;
                                            }
                                            idx[ax] = v.max(0) as usize;
                                        }
                                        if inside {
                                            let xi = (((b * cin + ci) * d + idx[0]) * h + idx[1])
                                                * wd
                                                + idx[2];
                                            let wi =
                                                (((co * cpg + cl) * kd + a) * kh + bb) * kw + c;
                                            acc += xv[xi] as f64 * wv[wi] as f64;
                                        }
                                    }
                                }
                            }
                        }
                        y[(((b * cout + co) * o[0] + od) * o[1] + oh) * o[2] + ow] = acc as f32;
                    }
                }
            }
        }
    }
    Tensor::from_vec(y, (n, cout, o[0], o[1], o[2]), &Device::Cpu).unwrap()
}

#[test]
fn conv3d_matches_direct_definition() {
    let cases: &[(&[usize], &[usize], Conv3dConfig)] = &[
        (
            &[2, 3, 5, 6, 7],
            &[4, 3, 3, 3, 3],
            Conv3dConfig {
                padding: [1, 0, 2],
                ..Default::default()
            },
        ),
        (
            &[1, 4, 9, 7, 8],
            &[6, 4, 3, 1, 3],
            Conv3dConfig {
                stride: [2, 1, 3],
                padding: [1, 0, 1],
                ..Default::default()
            },
        ),
        (
            &[1, 4, 8, 8, 8],
            &[4, 2, 3, 3, 3],
            Conv3dConfig {
                dilation: [2, 3, 1],
                padding: [2, 3, 1],
                groups: 2,
                ..Default::default()
            },
        ),
        (
            &[1, 6, 5, 5, 5],
            &[6, 1, 3, 3, 3],
            Conv3dConfig {
                padding: [1; 3],
                stride: [2; 3],
                groups: 6,
                ..Default::default()
            },
        ),
        // 13824 im2col rows: several tiles per image.
        (
            &[1, 512, 4, 8, 32],
            &[3, 512, 3, 3, 3],
            Conv3dConfig {
                padding: [1; 3],
                ..Default::default()
            },
        ),
    ];
    for (seed, (xs, ws, cfg)) in cases.iter().enumerate() {
        let x = rand(xs, seed as u64 + 1);
        let w = rand(ws, seed as u64 + 100);
        let y = conv3d(&x, &w, None, *cfg).unwrap();
        let r = naive_conv3d(&x, &w, *cfg);
        let d = max_diff(&y, &r);
        assert!(
            d < 1e-4 * (ws[1..].iter().product::<usize>() as f32).sqrt(),
            "case {seed}: {d}"
        );
    }
}

fn dot(a: &Tensor, b: &Tensor) -> f64 {
    (a * b)
        .unwrap()
        .sum_all()
        .unwrap()
        .to_dtype(DType::F64)
        .unwrap()
        .to_scalar()
        .unwrap()
}

#[test]
fn conv_transpose3d_is_the_adjoint_of_conv3d() {
    // <conv(x), y> == <x, conv_transpose(y)> with the same weight tensor.
    let geoms = [
        (
            [7usize, 6, 5],
            [3usize, 3, 3],
            [2usize, 2, 1],
            [1usize, 0, 1],
            [1usize, 1, 2],
        ),
        ([8, 8, 4], [3, 1, 3], [2, 1, 2], [1, 0, 1], [1, 1, 1]),
        ([9, 5, 6], [2, 2, 2], [3, 2, 1], [0, 1, 1], [2, 1, 1]),
    ];
    for (seed, (i, k, s, p, d)) in geoms.into_iter().enumerate() {
        let (cin, cout) = (3, 5);
        let x = rand(&[2, cin, i[0], i[1], i[2]], seed as u64 + 7);
        let w = rand(&[cout, cin, k[0], k[1], k[2]], seed as u64 + 8);
        let cfg = Conv3dConfig {
            stride: s,
            padding: p,
            dilation: d,
            groups: 1,
        };
        let y = conv3d(&x, &w, None, cfg).unwrap();
        let o = &y.dims()[2..];
        // Choose output_padding so that the transposed conv restores the input size.
        let mut op = [0; 3];
        for a in 0..3 {
            op[a] = i[a] + 2 * p[a] - ((o[a] - 1) * s[a] + d[a] * (k[a] - 1) + 1);
        }
        let g = rand(y.dims(), seed as u64 + 9);
        let tcfg = ConvTranspose3dConfig {
            stride: s,
            padding: p,
            output_padding: op,
            dilation: d,
            groups: 1,
        };
        let xt = conv_transpose3d(&g, &w, None, tcfg).unwrap();
        assert_eq!(xt.dims(), x.dims());
        let (l, r) = (dot(&y, &g), dot(&x, &xt));
        assert!(
            (l - r).abs() <= 1e-4 * l.abs().max(1.0),
            "case {seed}: {l} vs {r}"
        );
    }
}

#[test]
fn unit_kernel_is_a_channel_matmul() {
    let x = rand(&[2, 7, 3, 4, 5], 3);
    let w = rand(&[6, 7, 1, 1, 1], 4);
    let b = rand(&[6], 5);
    let y = conv3d(&x, &w, Some(&b), Conv3dConfig::default()).unwrap();
    let xm = x
        .permute((0, 2, 3, 4, 1))
        .unwrap()
        .reshape((2 * 60, 7))
        .unwrap();
    let ym = xm
        .matmul(&w.reshape((6, 7)).unwrap().t().unwrap())
        .unwrap()
        .broadcast_add(&b)
        .unwrap();
    let ym = ym
        .reshape((2, 3, 4, 5, 6))
        .unwrap()
        .permute((0, 4, 1, 2, 3))
        .unwrap();
    assert!(max_diff(&y, &ym) < 1e-5);
}

#[test]
fn grouped_conv_equals_split_convs_and_grads_flow() {
    let x = Var::from_tensor(&rand(&[1, 4, 5, 5, 5], 11)).unwrap();
    let w = Var::from_tensor(&rand(&[6, 2, 3, 3, 3], 12)).unwrap();
    let cfg = Conv3dConfig {
        padding: [1; 3],
        groups: 2,
        ..Default::default()
    };
    let y = conv3d(x.as_tensor(), w.as_tensor(), None, cfg).unwrap();
    let single = Conv3dConfig {
        padding: [1; 3],
        ..Default::default()
    };
    let y0 = conv3d(
        &x.narrow(1, 0, 2).unwrap(),
        &w.narrow(0, 0, 3).unwrap(),
        None,
        single,
    )
    .unwrap();
    let y1 = conv3d(
        &x.narrow(1, 2, 2).unwrap(),
        &w.narrow(0, 3, 3).unwrap(),
        None,
        single,
    )
    .unwrap();
    assert!(max_diff(&y, &Tensor::cat(&[y0, y1], 1).unwrap()) < 1e-5);
    let grads = y.sqr().unwrap().sum_all().unwrap().backward().unwrap();
    assert_eq!(grads.get(&x).unwrap().dims(), x.dims());
    assert_eq!(grads.get(&w).unwrap().dims(), w.dims());
}

#[test]
fn second_order_gradients_exist() {
    // d/dw of |d(sum y^2)/dx|^2 goes through the backward ops' own backward.
    let x = Var::from_tensor(&rand(&[1, 2, 4, 4, 4], 21)).unwrap();
    let w = Var::from_tensor(&rand(&[3, 2, 3, 3, 3], 22)).unwrap();
    let cfg = Conv3dConfig {
        padding: [1; 3],
        ..Default::default()
    };
    let y = conv3d(x.as_tensor(), w.as_tensor(), None, cfg).unwrap();
    let gx = y.sqr().unwrap().sum_all().unwrap().backward().unwrap();
    let gx = gx.get(&x).unwrap();
    // gx depends on w; building a loss on it and differentiating must succeed.
    let g2 = gx.sqr().unwrap().sum_all().unwrap().backward();
    assert!(g2.is_ok());
}

#[test]
fn half_precision_inputs_keep_their_dtype() {
    let x = rand(&[1, 3, 6, 6, 6], 31);
    let w = rand(&[4, 3, 3, 3, 3], 32);
    let cfg = Conv3dConfig {
        padding: [1; 3],
        ..Default::default()
    };
    let y = conv3d(&x, &w, None, cfg).unwrap();
    for dt in [DType::BF16, DType::F16] {
        let yh = conv3d(
            &x.to_dtype(dt).unwrap(),
            &w.to_dtype(dt).unwrap(),
            None,
            cfg,
        )
        .unwrap();
        assert_eq!(yh.dtype(), dt);
        assert!(max_diff(&y, &yh) < 0.1, "{dt:?}");
    }
    let img = rand(&[1, 4, 9, 9], 33);
    let dw = rand(&[4, 1, 3, 3], 34);
    let a = conv2d_same(&img, &dw, None, 2, 1, 4).unwrap();
    let b = conv2d_same(
        &img.to_dtype(DType::BF16).unwrap(),
        &dw.to_dtype(DType::BF16).unwrap(),
        None,
        2,
        1,
        4,
    )
    .unwrap();
    assert!(max_diff(&a, &b) < 0.05);
}

#[test]
fn same_padding_is_tensorflows() {
    // total = max((ceil(i/s)-1)*s + (k-1)*d + 1 - i, 0), odd pixel after.
    assert_eq!(same_padding(10, 3, 2, 1), (0, 1));
    assert_eq!(same_padding(11, 3, 2, 1), (1, 1));
    assert_eq!(same_padding(12, 5, 2, 1), (1, 2));
    assert_eq!(same_padding(9, 3, 1, 1), (1, 1));
    assert_eq!(same_padding(9, 3, 1, 2), (2, 2));
    assert_eq!(same_padding(8, 1, 2, 1), (0, 0));
    let x = rand(&[1, 2, 15, 16], 41);
    let w = rand(&[3, 2, 3, 3], 42);
    let y = conv2d_same(&x, &w, None, 2, 1, 1).unwrap();
    assert_eq!(y.dims(), &[1, 3, 8, 8]);
}

#[test]
fn bad_shapes_are_errors() {
    let x = rand(&[1, 3, 4, 4, 4], 51);
    assert!(conv3d(
        &x,
        &rand(&[2, 4, 3, 3, 3], 52),
        None,
        Conv3dConfig::default()
    )
    .is_err());
    assert!(conv3d(
        &x,
        &rand(&[2, 3, 5, 3, 3], 53),
        None,
        Conv3dConfig::default()
    )
    .is_err());
    assert!(conv3d(&x, &rand(&[2, 3, 3, 3], 54), None, Conv3dConfig::default()).is_err());
    assert!(conv3d(
        &x,
        &rand(&[2, 3, 1, 1, 1], 55),
        Some(&rand(&[3], 56)),
        Conv3dConfig::default()
    )
    .is_err());
    let bad_groups = Conv3dConfig {
        groups: 2,
        ..Default::default()
    };
    assert!(conv3d(&x, &rand(&[2, 1, 1, 1, 1], 57), None, bad_groups).is_err());
    let t = ConvTranspose3dConfig {
        stride: [2; 3],
        output_padding: [2; 3],
        ..Default::default()
    };
    assert!(conv_transpose3d(&x, &rand(&[3, 2, 3, 3, 3], 58), None, t).is_err());
    assert!(avg_pool3d(&x, [5, 1, 1], [5, 1, 1]).is_err());
    assert!(resize_bilinear(&rand(&[1, 1, 3], 59), 4, 4, true).is_err());
    let zero_stride = Conv3dConfig {
        stride: [0, 1, 1],
        ..Default::default()
    };
    assert!(conv3d(&x, &rand(&[2, 3, 1, 1, 1], 60), None, zero_stride).is_err());
}

#[test]
fn resize_without_align_corners_matches_pytorch_formula() {
    // PyTorch (align_corners=False) for 2 -> 4: src = (o + 0.5) / 2 - 0.5, clamped at 0.
    let x = Tensor::new(&[[[[0f32, 1.0]]]], &Device::Cpu).unwrap();
    let y = resize_bilinear(&x, 1, 4, false).unwrap();
    let v: Vec<f32> = y.flatten_all().unwrap().to_vec1().unwrap();
    assert_eq!(v, vec![0.0, 0.25, 0.75, 1.0]);
}

/// The f32 CPU op (two taps per axis, scattered back in the backward pass) against the f64
/// interpolation-matrix products, forward and input gradient: down- and upsampling, both
/// corner conventions, a batch of several channels and a non-contiguous input.
#[test]
fn resize_op_matches_interpolation_matrices() {
    let x = rand(&[2, 3, 5, 7], 61);
    let gy_for = |h: usize, w: usize| rand(&[2, 3, h, w], 62);
    for (h, w, ac) in [(9, 15, true), (9, 15, false), (3, 4, true), (4, 11, false)] {
        let gy = gy_for(h, w);
        let run = |dtype: DType| {
            let v = Var::from_tensor(&x.to_dtype(dtype).unwrap()).unwrap();
            let y = resize_bilinear(v.as_tensor(), h, w, ac).unwrap();
            let loss = (&y * gy.to_dtype(dtype).unwrap())
                .unwrap()
                .sum_all()
                .unwrap();
            let g = loss.backward().unwrap().get(v.as_tensor()).unwrap().clone();
            let f = |t: &Tensor| -> Vec<f64> {
                t.to_dtype(DType::F64)
                    .unwrap()
                    .flatten_all()
                    .unwrap()
                    .to_vec1()
                    .unwrap()
            };
            (f(&y), f(&g))
        };
        let ((y32, g32), (y64, g64)) = (run(DType::F32), run(DType::F64));
        let diff = |a: &[f64], b: &[f64]| {
            a.iter()
                .zip(b)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0, f64::max)
        };
        assert_eq!((y32.len(), g32.len()), (y64.len(), g64.len()));
        assert!(
            diff(&y32, &y64) < 1e-5,
            "{h}x{w} {ac}: forward {}",
            diff(&y32, &y64)
        );
        assert!(
            diff(&g32, &g64) < 1e-5,
            "{h}x{w} {ac}: gradient {}",
            diff(&g32, &g64)
        );
    }
    // A transposed (non-contiguous) input resizes as its contiguous copy.
    let xt = rand(&[2, 3, 7, 5], 63).transpose(2, 3).unwrap();
    let a = resize_bilinear(&xt, 6, 8, true).unwrap();
    let b = resize_bilinear(&xt.contiguous().unwrap(), 6, 8, true).unwrap();
    let d = (a - b)
        .unwrap()
        .abs()
        .unwrap()
        .max_all()
        .unwrap()
        .to_scalar::<f32>()
        .unwrap();
    assert_eq!(d, 0.0);
}

/// Every kernel path this CPU runs gives the same convolutions, forward and both gradients,
/// through the public ops: the direct tiles, Winograd, the valid-tap boxes (a small grid with
/// many channels) and a strided and a transposed convolution, against the generic path
/// (im2col + GEMM).
#[test]
fn every_kernel_path_agrees_with_the_generic_one() {
    let cases: [(&[usize], &[usize], Conv3dConfig); 4] = [
        (
            &[1, 16, 6, 12, 16],
            &[24, 16, 3, 3, 3],
            Conv3dConfig {
                padding: [1; 3],
                ..Default::default()
            },
        ),
        (
            &[1, 64, 5, 4, 6],
            &[72, 64, 3, 3, 3],
            Conv3dConfig {
                padding: [2; 3],
                dilation: [2; 3],
                ..Default::default()
            },
        ),
        (
            &[2, 12, 7, 8, 9],
            &[16, 12, 3, 3, 3],
            Conv3dConfig {
                padding: [1; 3],
                stride: [2; 3],
                ..Default::default()
            },
        ),
        (
            &[1, 40, 4, 5, 6],
            &[16, 40, 1, 1, 1],
            Conv3dConfig::default(),
        ),
    ];
    let run = |x: &Tensor, w: &Tensor, cfg: Conv3dConfig| {
        let (xv, wv) = (Var::from_tensor(x).unwrap(), Var::from_tensor(w).unwrap());
        let y = conv3d(xv.as_tensor(), wv.as_tensor(), None, cfg).unwrap();
        let g = (y.sqr().unwrap().sum_all().unwrap()).backward().unwrap();
        let t = conv_transpose3d(
            &y,
            wv.as_tensor(),
            None,
            ConvTranspose3dConfig {
                padding: cfg.padding,
                stride: cfg.stride,
                dilation: cfg.dilation,
                ..Default::default()
            },
        );
        (
            y.clone(),
            g.get(xv.as_tensor()).unwrap().clone(),
            g.get(wv.as_tensor()).unwrap().clone(),
            t.unwrap(),
        )
    };
    for (case, (xs, ws, cfg)) in cases.iter().enumerate() {
        let (x, w) = (rand(xs, 1 + case as u64), rand(ws, 20 + case as u64));
        let want = with_isa(Isa::Generic, || run(&x, &w, *cfg)).unwrap();
        for isa in Isa::available() {
            let got = with_isa(isa, || run(&x, &w, *cfg)).unwrap();
            let scale = |t: &Tensor| 1e-5 * (1.0 + max_diff(t, &t.zeros_like().unwrap()));
            for (what, a, b) in [
                ("y", &got.0, &want.0),
                ("grad x", &got.1, &want.1),
                ("grad w", &got.2, &want.2),
            ] {
                let d = max_diff(a, b);
                assert!(d <= scale(b) * 10.0, "{isa} case {case} {what}: {d}");
            }
            let d = max_diff(&got.3, &want.3);
            assert!(
                d <= scale(&want.3) * 10.0,
                "{isa} case {case} transposed: {d}"
            );
        }
    }
}
