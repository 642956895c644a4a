//! The MonoScene network as ONNX nodes, block by block as the reference (and
//! `monoscene-model`) builds it: the EfficientNet encoder and `DecoderBN` of the 2D UNet,
//! FLoSP over the graph inputs, and the NYUv2 / SemanticKITTI 3D UNets with the CRP.
//! Parameters are read by their state-dict keys; every BatchNorm is folded into the
//! convolution before it.

use crate::error::{ExportError, Result};
use crate::graph::{Bn, ConvGeom, GraphBuilder, Value};
use crate::onnx::tensor_proto::DataType;
use monoscene_model::efficientnet::{BlockKind, Config as EfficientNetConfig};
use monoscene_model::ops::same_padding;
use monoscene_model::{Config, Dataset};

/// BatchNorm epsilon of PyTorch's default (decoder, 3D UNets).
const BN_EPS: f64 = 1e-5;
/// LeakyReLU slope of the 2D decoder (`nn.LeakyReLU()`).
const LEAKY_SLOPE: f32 = 0.01;

/// The network's outputs in the graph.
pub(crate) struct NetOutputs {
    pub ssc_logit: Value,
    pub p_logits: Option<Value>,
}

/// TF "same" padding of a 2D convolution with kernel `k`, stride `s` on `x`.
fn same_geom(x: &Value, k: usize, s: usize) -> ConvGeom {
    let (h, w) = (x.shape[2], x.shape[3]);
    let ph = same_padding(h, k, s, 1);
    let pw = same_padding(w, k, s, 1);
    ConvGeom {
        stride: vec![s, s],
        dilation: vec![1, 1],
        lo: vec![ph.0, pw.0],
        hi: vec![ph.1, pw.1],
    }
}

/// The kernel size (square) of the 2D convolution `{key}.weight`.
fn kernel2d(g: &GraphBuilder, key: &str) -> Result<usize> {
    let s = g.shape_of(&format!("{key}.weight"))?;
    match s.as_slice() {
        [_, _, kh, kw] if kh == kw => Ok(*kh),
        _ => Err(ExportError::graph(format!(
            "{key}.weight: expected a square 2D kernel, got {s:?}"
        ))),
    }
}

/// The EfficientNet's feature taps the decoder uses.
struct EncoderFeatures {
    /// Stage outputs 0..=6 (the reference's features 4..=10).
    stages: Vec<Value>,
    /// `conv_head`'s output (feature 11, before `bn2`).
    head: Value,
}

/// geffnet's `make_divisible(v, divisor)` (with `min_value = divisor`).
fn make_divisible(v: f64, divisor: usize) -> usize {
    let d = divisor as f64;
    let mut new_v = (((v + d / 2.0) as usize) / divisor * divisor).max(divisor);
    if (new_v as f64) < 0.9 * v {
        new_v += divisor;
    }
    new_v
}

fn efficientnet(
    g: &mut GraphBuilder,
    x: &Value,
    cfg: &EfficientNetConfig,
    p: &str,
) -> Result<EncoderFeatures> {
    let eps = cfg.bn_eps;
    let stem_key = format!("{p}.conv_stem");
    let k = kernel2d(g, &stem_key)?;
    let bn1 = format!("{p}.bn1");
    let geom = same_geom(x, k, 2);
    let h = g.conv(x, &stem_key, false, Some(Bn { prefix: &bn1, eps }), &geom)?;
    let mut h = g.silu(&h, &format!("{p}.act1"));
    let mut stages = Vec::new();
    for (si, spec) in cfg.stages().iter().enumerate() {
        for bi in 0..spec.repeats {
            let stride = if bi == 0 { spec.stride } else { 1 };
            let bp = format!("{p}.blocks.{si}.{bi}");
            h = block(
                g,
                &h,
                spec.kind,
                spec.out_chs,
                spec.kernel,
                stride,
                eps,
                &bp,
            )?;
        }
        stages.push(h.clone());
    }
    let head = g.conv(
        &h,
        &format!("{p}.conv_head"),
        false,
        None,
        &ConvGeom::pointwise(2),
    )?;
    // bn2 / act2 follow conv_head in the encoder, but the decoder taps conv_head's output.
    for t in ["weight", "bias", "running_mean", "running_var"] {
        g.touch(&format!("{p}.bn2.{t}"))?;
    }
    Ok(EncoderFeatures { stages, head })
}

/// One block (`ds` or `ir`) of an EfficientNet stage.
#[allow(clippy::too_many_arguments)]
fn block(
    g: &mut GraphBuilder,
    x: &Value,
    kind: BlockKind,
    out_chs: usize,
    kernel: usize,
    stride: usize,
    eps: f64,
    p: &str,
) -> Result<Value> {
    let in_chs = x.channels();
    let pw = ConvGeom::pointwise(2);
    let (mut h, dw_bn, out_conv, out_bn) = match kind {
        BlockKind::DepthwiseSeparable => (x.clone(), "bn1", "conv_pw", "bn2"),
        BlockKind::InvertedResidual => {
            let bn = format!("{p}.bn1");
            let h = g.conv(
                x,
                &format!("{p}.conv_pw"),
                false,
                Some(Bn { prefix: &bn, eps }),
                &pw,
            )?;
            (g.silu(&h, &format!("{p}.act1")), "bn2", "conv_pwl", "bn3")
        }
    };
    let dw_key = format!("{p}.conv_dw");
    if kernel2d(g, &dw_key)? != kernel {
        return Err(ExportError::graph(format!(
            "{dw_key}: kernel differs from the architecture's {kernel}"
        )));
    }
    let bn = format!("{p}.{dw_bn}");
    let geom = same_geom(&h, kernel, stride);
    h = g.conv(&h, &dw_key, false, Some(Bn { prefix: &bn, eps }), &geom)?;
    h = g.silu(&h, &format!("{p}.act2"));
    // Squeeze-excitation: global mean, 1x1 reduce + SiLU, 1x1 expand, sigmoid gate.
    let s = g.global_avg_pool(&h, &format!("{p}.se"));
    let s = g.conv(&s, &format!("{p}.se.conv_reduce"), true, None, &pw)?;
    let reduced = make_divisible(in_chs as f64 * 0.25, 1);
    if s.channels() != reduced {
        return Err(ExportError::graph(format!(
            "{p}.se.conv_reduce: {} channels, geffnet reduces {in_chs} to {reduced}",
            s.channels()
        )));
    }
    let s = g.silu(&s, &format!("{p}.se.act1"));
    let s = g.conv(&s, &format!("{p}.se.conv_expand"), true, None, &pw)?;
    let gate = g.unary("Sigmoid", &s, &format!("{p}.se.gate"));
    h = g.binary("Mul", &h, &gate, &format!("{p}.se"));
    let bn = format!("{p}.{out_bn}");
    h = g.conv(
        &h,
        &format!("{p}.{out_conv}"),
        false,
        Some(Bn { prefix: &bn, eps }),
        &pw,
    )?;
    if h.channels() != out_chs {
        return Err(ExportError::graph(format!(
            "{p}: {} output channels, expected {out_chs}",
            h.channels()
        )));
    }
    if stride == 1 && in_chs == out_chs {
        h = g.add(&h, x, &format!("{p}.residual"))?;
    }
    Ok(h)
}

/// `UpSampleBN`: resize to the skip's size (align_corners), concatenate, then (3x3 conv, BN,
/// LeakyReLU) twice.
fn upsample_bn(g: &mut GraphBuilder, x: &Value, skip: &Value, p: &str) -> Result<Value> {
    let (h, w) = (skip.shape[2], skip.shape[3]);
    let up = if x.shape[2..] == [h, w] {
        x.clone()
    } else {
        g.resize_bilinear_ac(x, h, w, &format!("{p}.up"))
    };
    let f = g.concat(&[&up, skip], 1, &format!("{p}.cat"))?;
    let geom = ConvGeom::symmetric(&[1, 1]);
    let bn = format!("{p}._net.1");
    let f = g.conv(
        &f,
        &format!("{p}._net.0"),
        true,
        Some(Bn {
            prefix: &bn,
            eps: BN_EPS,
        }),
        &geom,
    )?;
    let f = g.leaky_relu(&f, LEAKY_SLOPE, &format!("{p}._net.2"));
    let bn = format!("{p}._net.4");
    let f = g.conv(
        &f,
        &format!("{p}._net.3"),
        true,
        Some(Bn {
            prefix: &bn,
            eps: BN_EPS,
        }),
        &geom,
    )?;
    Ok(g.leaky_relu(&f, LEAKY_SLOPE, &format!("{p}._net.5")))
}

/// The 2D UNet (`net_rgb`): the decoder's outputs at the 2D scales of `scales` (subset of
/// 1, 2, 4, 8), in that order. Decoder levels finer than the finest requested scale are
/// not built.
fn unet2d(g: &mut GraphBuilder, img: &Value, cfg: &Config, scales: &[usize]) -> Result<Vec<Value>> {
    let enc_cfg = EfficientNetConfig::from_backbone(cfg.backbone);
    let enc = efficientnet(g, img, &enc_cfg, "net_rgb.encoder.original_model")?;
    let p = "net_rgb.decoder";
    // The reference's 1x1 convolution with padding 1.
    let x_d0 = g.conv(
        &enc.head,
        &format!("{p}.conv2"),
        true,
        None,
        &ConvGeom::symmetric(&[1, 1]),
    )?;
    let finest = scales.iter().copied().min().unwrap_or(1);
    // (scale, skip tap, block name): features 8, 6, 5, 4 are stages 4, 2, 1, 0; the image
    // is the skip of the last level.
    let levels: [(usize, Option<usize>, &str); 5] = [
        (16, Some(4), "up16"),
        (8, Some(2), "up8"),
        (4, Some(1), "up4"),
        (2, Some(0), "up2"),
        (1, None, "up1"),
    ];
    let mut x = x_d0;
    let mut by_scale: Vec<(usize, Value)> = Vec::new();
    for (scale, tap, name) in levels {
        if scale < finest {
            break;
        }
        let skip = match tap {
            Some(t) => enc
                .stages
                .get(t)
                .cloned()
                .ok_or_else(|| ExportError::graph(format!("the encoder has no stage {t}")))?,
            None => img.clone(),
        };
        x = upsample_bn(g, &x, &skip, &format!("{p}.{name}"))?;
        by_scale.push((scale, x.clone()));
    }
    let mut outs = Vec::with_capacity(scales.len());
    for &s in scales {
        let feat = by_scale
            .iter()
            .find(|(sc, _)| *sc == s)
            .map(|(_, v)| v.clone())
            .ok_or_else(|| ExportError::graph(format!("no 2D decoder output at scale 1:{s}")))?;
        let key = format!("{p}.resize_output_1_{s}");
        outs.push(g.conv(&feat, &key, true, None, &ConvGeom::pointwise(2))?);
    }
    Ok(outs)
}

/// FLoSP at every scale of `cfg.project_res`, summed: (1, feature, X, Y, Z).
fn flosp(
    g: &mut GraphBuilder,
    feats: &[Value],
    pix: &Value,
    fov: &Value,
    cfg: &Config,
) -> Result<Value> {
    let [gx, gy, gz] = cfg.projected_grid();
    let n = gx * gy * gz;
    // Reorder the voxels from the projection's flattening to the output's (X, Y, Z) order:
    // NYUv2 projects an (X, Z, Y) grid (the reference permutes its features).
    let (pix, fov) = match cfg.dataset {
        Dataset::Kitti => (pix.clone(), fov.clone()),
        Dataset::Nyu => {
            let p = g.reshape(pix, &[gx, gz, gy, 2], "flosp.pix")?;
            let p = g.transpose(&p, &[0, 2, 1, 3], "flosp.pix");
            let p = g.reshape(&p, &[n, 2], "flosp.pix")?;
            let m = g.reshape(fov, &[gx, gz, gy], "flosp.fov")?;
            let m = g.transpose(&m, &[0, 2, 1], "flosp.fov");
            let m = g.reshape(&m, &[n], "flosp.fov")?;
            (p, m)
        }
    };
    let ix = g.const_i64(&[], &[0]);
    let iy = g.const_i64(&[], &[1]);
    let mut acc: Option<Value> = None;
    for (feat, &s) in feats.iter().zip(&cfg.project_res) {
        let hint = format!("flosp.1_{s}");
        let (c, h, w) = (feat.shape[1], feat.shape[2], feat.shape[3]);
        let q = if s == 1 {
            pix.clone()
        } else {
            g.floor_div_i64(&pix, s as i64, &hint)
        };
        let px = g.gather(&q, &ix, &[], 1, &hint);
        let py = g.gather(&q, &iy, &[], 1, &hint);
        let wc = g.const_i64(&[], &[w as i64]);
        let row = g.node("Mul", &hint, &[&py.name, &wc], vec![], vec![n]);
        let flat = g.binary("Add", &row, &px, &hint);
        // Voxels outside the view read the zero column at index H * W.
        let sentinel = g.const_i64(&[], &[(h * w) as i64]);
        let idx = g.where_(&fov, &flat.name, &sentinel, &hint);
        let src = g.reshape(feat, &[c, h * w], &hint)?;
        let zeros = g.zeros(&format!("{hint}/zero_column"), &[c, 1])?;
        let zeros = Value {
            name: zeros,
            shape: vec![c, 1],
        };
        let src = g.concat(&[&src, &zeros], 1, &hint)?;
        let x3d = g.gather(&src, &idx.name, &[n], 1, &hint);
        let x3d = g.reshape(&x3d, &[1, c, gx, gy, gz], &hint)?;
        acc = Some(match acc {
            None => x3d,
            Some(a) => g.add(&a, &x3d, "flosp.sum")?,
        });
    }
    acc.ok_or_else(|| ExportError::graph("project_res is empty"))
}

/// `Sequential(AvgPool3d(k, k), Conv3d 1x1x1, BatchNorm3d)` at `p` (keys `p.1`, `p.2`).
fn pool_conv_bn(g: &mut GraphBuilder, x: &Value, kernel: [usize; 3], p: &str) -> Result<Value> {
    let x = if kernel == [1; 3] {
        x.clone()
    } else {
        g.avg_pool(x, &kernel, &format!("{p}.0"))?
    };
    let bn = format!("{p}.2");
    g.conv(
        &x,
        &format!("{p}.1"),
        false,
        Some(Bn {
            prefix: &bn,
            eps: BN_EPS,
        }),
        &ConvGeom::pointwise(3),
    )
}

/// Reads (without emitting) the unused `Sequential(pool, conv, BN)` branch at `p`.
fn touch_pool_conv_bn(g: &mut GraphBuilder, p: &str) -> Result<()> {
    g.touch(&format!("{p}.1.weight"))?;
    for t in ["weight", "bias", "running_mean", "running_var"] {
        g.touch(&format!("{p}.2.{t}"))?;
    }
    Ok(())
}

/// DDR's `Bottleneck3D` at `p` with `stride` (1 or 2), dilation `d` of the three factorised
/// convolutions, and the residual `downsample` branch when `downsample`.
fn bottleneck(
    g: &mut GraphBuilder,
    x: &Value,
    stride: usize,
    d: usize,
    downsample: bool,
    p: &str,
) -> Result<Value> {
    let s = stride;
    let bn = |i: usize| format!("{p}.bn{i}");
    let pw = ConvGeom::pointwise(3);
    // A factorised conv with kernel 3 on axis `a`: stride s, dilation d, padding d there.
    let fact = |a: usize| {
        let mut gm = ConvGeom::pointwise(3);
        gm.stride[a] = s;
        gm.dilation[a] = d;
        gm.lo[a] = d;
        gm.hi[a] = d;
        gm
    };
    let b1 = bn(1);
    let out1 = g.conv(
        x,
        &format!("{p}.conv1"),
        false,
        Some(Bn {
            prefix: &b1,
            eps: BN_EPS,
        }),
        &pw,
    )?;
    let out1 = g.relu(&out1, &format!("{p}.relu1"));
    let b2 = bn(2);
    let mut out2 = g.conv(
        &out1,
        &format!("{p}.conv2"),
        false,
        Some(Bn {
            prefix: &b2,
            eps: BN_EPS,
        }),
        &fact(2),
    )?;
    let out2_relu = g.relu(&out2, &format!("{p}.relu2"));
    let b3 = bn(3);
    let mut out3 = g.conv(
        &out2_relu,
        &format!("{p}.conv3"),
        false,
        Some(Bn {
            prefix: &b3,
            eps: BN_EPS,
        }),
        &fact(1),
    )?;
    if s != 1 {
        out2 = pool_conv_bn(g, &out2, [1, s, 1], &format!("{p}.downsample2"))?;
    }
    out3 = g.add(&out3, &out2, &format!("{p}.add3"))?;
    let out3_relu = g.relu(&out3, &format!("{p}.relu3"));
    let b4 = bn(4);
    let out4 = g.conv(
        &out3_relu,
        &format!("{p}.conv4"),
        false,
        Some(Bn {
            prefix: &b4,
            eps: BN_EPS,
        }),
        &fact(0),
    )?;
    if s != 1 {
        out2 = pool_conv_bn(g, &out2, [s, 1, 1], &format!("{p}.downsample3"))?;
        out3 = pool_conv_bn(g, &out3, [s, 1, 1], &format!("{p}.downsample4"))?;
    } else {
        // Built for every stride, used only when striding.
        for b in ["downsample2", "downsample3", "downsample4"] {
            touch_pool_conv_bn(g, &format!("{p}.{b}"))?;
        }
    }
    let out4 = g.add(&out4, &out2, &format!("{p}.add4"))?;
    let out4 = g.add(&out4, &out3, &format!("{p}.add4"))?;
    let out4 = g.relu(&out4, &format!("{p}.relu4"));
    let b5 = bn(5);
    let out5 = g.conv(
        &out4,
        &format!("{p}.conv5"),
        false,
        Some(Bn {
            prefix: &b5,
            eps: BN_EPS,
        }),
        &pw,
    )?;
    let residual = if downsample {
        pool_conv_bn(g, x, [2, 2, 2], &format!("{p}.downsample"))?
    } else {
        x.clone()
    };
    let y = g.add(&out5, &residual, &format!("{p}.residual"))?;
    Ok(g.relu(&y, &format!("{p}.relu")))
}

/// `Process(feature, dilations)` at `p` (bottlenecks `p.main.i`).
fn process(g: &mut GraphBuilder, x: &Value, dilations: &[usize], p: &str) -> Result<Value> {
    let mut h = x.clone();
    for (i, &d) in dilations.iter().enumerate() {
        h = bottleneck(g, &h, 1, d, false, &format!("{p}.main.{i}"))?;
    }
    Ok(h)
}

/// `Downsample(feature)` at `p` (bottleneck `p.main`, stride 2).
fn downsample(g: &mut GraphBuilder, x: &Value, p: &str) -> Result<Value> {
    if x.spatial().iter().any(|s| !s.is_multiple_of(2)) {
        return Err(ExportError::graph(format!(
            "{p}: spatial sizes {:?} must be even",
            x.spatial()
        )));
    }
    bottleneck(g, x, 2, 1, true, &format!("{p}.main"))
}

/// `Sequential(Process(f, [1, 2, 3]), Downsample(f))` at `p`.
fn process_down(g: &mut GraphBuilder, x: &Value, p: &str) -> Result<Value> {
    let h = process(g, x, &[1, 2, 3], &format!("{p}.0"))?;
    downsample(g, &h, &format!("{p}.1"))
}

/// `Upsample` at `p`: transposed conv (`p.main.0`), BN (`p.main.1`), ReLU.
fn upsample(g: &mut GraphBuilder, x: &Value, p: &str) -> Result<Value> {
    let bn = format!("{p}.main.1");
    let h = g.conv_transpose_up2(
        x,
        &format!("{p}.main.0"),
        Bn {
            prefix: &bn,
            eps: BN_EPS,
        },
    )?;
    Ok(g.relu(&h, &format!("{p}.main.2")))
}

/// `ASPP` with its keys at `p` (`p.conv1.i`, `p.bn1.i`, `p.conv2.i`, `p.bn2.i`).
fn aspp(g: &mut GraphBuilder, x: &Value, dilations: &[usize], p: &str) -> Result<Value> {
    let mut y: Option<Value> = None;
    for (i, &d) in dilations.iter().enumerate() {
        let geom = ConvGeom {
            stride: vec![1; 3],
            dilation: vec![d; 3],
            lo: vec![d; 3],
            hi: vec![d; 3],
        };
        let b1 = format!("{p}.bn1.{i}");
        let h = g.conv(
            x,
            &format!("{p}.conv1.{i}"),
            false,
            Some(Bn {
                prefix: &b1,
                eps: BN_EPS,
            }),
            &geom,
        )?;
        let h = g.relu(&h, &format!("{p}.relu.{i}"));
        let b2 = format!("{p}.bn2.{i}");
        let h = g.conv(
            &h,
            &format!("{p}.conv2.{i}"),
            false,
            Some(Bn {
                prefix: &b2,
                eps: BN_EPS,
            }),
            &geom,
        )?;
        y = Some(match y {
            None => h,
            Some(acc) => g.add(&acc, &h, &format!("{p}.sum"))?,
        });
    }
    let y = y.ok_or_else(|| ExportError::graph(format!("{p}: ASPP without dilations")))?;
    let y = g.add(&y, x, &format!("{p}.residual"))?;
    Ok(g.relu(&y, &format!("{p}.relu")))
}

/// `SegmentationHead` at `p`: conv0 + ReLU, ASPP (dilations 1, 2, 3), conv_classes.
fn seg_head(g: &mut GraphBuilder, x: &Value, p: &str) -> Result<Value> {
    let k3 = ConvGeom::symmetric(&[1, 1, 1]);
    let h = g.conv(x, &format!("{p}.conv0"), true, None, &k3)?;
    let h = g.relu(&h, &format!("{p}.relu0"));
    let h = aspp(g, &h, &[1, 2, 3], p)?;
    g.conv(&h, &format!("{p}.conv_classes"), true, None, &k3)
}

/// `CPMegaVoxels` at `p` on `x` (1, f, X, Y, Z): the enriched features and the relation
/// logits (1, relations, supervoxels, voxels).
fn crp(g: &mut GraphBuilder, x: &Value, n_relations: usize, p: &str) -> Result<(Value, Value)> {
    let (f, size) = (x.channels(), x.spatial().to_vec());
    if size.iter().any(|&s| s < 2) {
        return Err(ExportError::graph(format!(
            "{p}: every spatial size must be at least 2, got {size:?}"
        )));
    }
    let n_vox: usize = size.iter().product();
    let x_agg = aspp(g, x, &[1, 2, 3], &format!("{p}.aspp"))?;
    let pad: Vec<usize> = size.iter().map(|s| (s + 1) % 2).collect();
    let geom = ConvGeom {
        stride: vec![2; 3],
        dilation: vec![1; 3],
        lo: pad.clone(),
        hi: pad,
    };
    let mega = g.conv(&x_agg, &format!("{p}.mega_context.0"), true, None, &geom)?;
    let m: usize = mega.spatial().iter().product();
    let cf = mega.channels();
    let mega = g.reshape(&mega, &[1, cf, m], &format!("{p}.mega"))?;
    let mut contexts = vec![x.clone()];
    let mut logits = Vec::with_capacity(n_relations);
    for r in 0..n_relations {
        let key = format!("{p}.context_prior_logits.{r}.0");
        let logit = g.conv(&x_agg, &key, true, None, &ConvGeom::pointwise(3))?;
        if logit.channels() != m {
            return Err(ExportError::graph(format!(
                "{key}: {} supervoxels, the {size:?} grid has {m}",
                logit.channels()
            )));
        }
        let logit = g.reshape(&logit, &[1, m, n_vox], &key)?;
        let prob = g.unary("Sigmoid", &logit, &key);
        // bmm(sigmoid(logit)^T, mega^T)^T = mega @ sigmoid(logit): (1, 2f, N).
        let rel = g.matmul(&mega, &prob, &key)?;
        contexts.push(g.reshape(&rel, &[1, cf, size[0], size[1], size[2]], &key)?);
        logits.push(g.reshape(&logit, &[1, 1, m, n_vox], &key)?);
    }
    let refs: Vec<&Value> = contexts.iter().collect();
    let h = g.concat(&refs, 1, &format!("{p}.context"))?;
    let h = g.conv(
        &h,
        &format!("{p}.resize.0"),
        false,
        None,
        &ConvGeom::pointwise(3),
    )?;
    if h.channels() != f {
        return Err(ExportError::graph(format!(
            "{p}.resize.0: {} channels, expected {f}",
            h.channels()
        )));
    }
    let h = process(g, &h, &[1], &format!("{p}.resize.1"))?;
    let refs: Vec<&Value> = logits.iter().collect();
    let p_logits = g.concat(&refs, 1, &format!("{p}.P_logits"))?;
    Ok((h, p_logits))
}

fn crp_opt(g: &mut GraphBuilder, x: Value, cfg: &Config) -> Result<(Value, Option<Value>)> {
    if cfg.context_prior {
        let (h, p) = crp(g, &x, cfg.n_relations, "net_3d_decoder.CP_mega_voxels")?;
        Ok((h, Some(p)))
    } else {
        Ok((x, None))
    }
}

/// The dataset's 3D UNet (`net_3d_decoder`) on `x3d` (1, feature, X, Y, Z).
fn unet3d(g: &mut GraphBuilder, x3d: &Value, cfg: &Config) -> Result<NetOutputs> {
    let p = "net_3d_decoder";
    match cfg.dataset {
        Dataset::Nyu => {
            let x_1_8 = process_down(g, x3d, &format!("{p}.process_1_4"))?;
            let x_1_16 = process_down(g, &x_1_8, &format!("{p}.process_1_8"))?;
            let (x_1_16, p_logits) = crp_opt(g, x_1_16, cfg)?;
            let up = upsample(g, &x_1_16, &format!("{p}.up_1_16_1_8"))?;
            let up_1_8 = g.add(&up, &x_1_8, &format!("{p}.skip_1_8"))?;
            let up = upsample(g, &up_1_8, &format!("{p}.up_1_8_1_4"))?;
            let up_1_4 = g.add(&up, x3d, &format!("{p}.skip_1_4"))?;
            let ssc_logit = seg_head(g, &up_1_4, &format!("{p}.ssc_head_1_4"))?;
            Ok(NetOutputs {
                ssc_logit,
                p_logits,
            })
        }
        Dataset::Kitti => {
            let x_l2 = process_down(g, x3d, &format!("{p}.process_l1"))?;
            let x_l3 = process_down(g, &x_l2, &format!("{p}.process_l2"))?;
            let (x_l3, p_logits) = crp_opt(g, x_l3, cfg)?;
            let up = upsample(g, &x_l3, &format!("{p}.up_13_l2"))?;
            let up_l2 = g.add(&up, &x_l2, &format!("{p}.skip_l2"))?;
            let up = upsample(g, &up_l2, &format!("{p}.up_12_l1"))?;
            let up_l1 = g.add(&up, x3d, &format!("{p}.skip_l1"))?;
            let up_full = upsample(g, &up_l1, &format!("{p}.up_l1_lfull"))?;
            let ssc_logit = seg_head(g, &up_full, &format!("{p}.ssc_head"))?;
            Ok(NetOutputs {
                ssc_logit,
                p_logits,
            })
        }
    }
}

/// The whole network on the graph inputs `img` (1, 3, H, W) f32, `pix` (N, 2) i64 and `fov`
/// (N) bool. In fp16 graphs the image is cast to fp16 first (the outputs are cast back by
/// the caller).
pub(crate) fn monoscene(
    g: &mut GraphBuilder,
    img: &Value,
    pix: &Value,
    fov: &Value,
    cfg: &Config,
) -> Result<NetOutputs> {
    let img = match g.precision {
        crate::graph::Precision::F32 => img.clone(),
        crate::graph::Precision::F16 => g.cast(img, DataType::Float16, "img"),
    };
    let feats = unet2d(g, &img, cfg, &cfg.project_res)?;
    let x3d = flosp(g, &feats, pix, fov, cfg)?;
    let expect = [
        1,
        cfg.feature,
        cfg.projected_grid()[0],
        cfg.projected_grid()[1],
        cfg.projected_grid()[2],
    ];
    if x3d.shape != expect {
        return Err(ExportError::graph(format!(
            "FLoSP gives {:?}, the 3D UNet takes {expect:?}",
            x3d.shape
        )));
    }
    unet3d(g, &x3d, cfg)
}

#[cfg(test)]
mod tests {
    use super::make_divisible;

    #[test]
    fn make_divisible_follows_geffnet() {
        // SE reductions of B0 / B7 block inputs and the 10 % rule.
        assert_eq!(make_divisible(32.0 * 0.25, 1), 8);
        assert_eq!(make_divisible(16.0 * 6.0, 8), 96);
        assert_eq!(make_divisible(35.2, 8), 32);
        assert_eq!(make_divisible(1408.0, 8), 1408);
        assert_eq!(make_divisible(27.0, 8), 32);
        assert_eq!(make_divisible(5.0, 8), 8);
    }
}
