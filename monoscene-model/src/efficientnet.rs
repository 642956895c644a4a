//! EfficientNet backbones `tf_efficientnet_b0_ns` .. `tf_efficientnet_b7_ns` as geffnet
//! (rwightman/gen-efficientnet-pytorch) defines them: the seven-stage B0 architecture scaled by
//! a width multiplier (channels rounded to multiples of 8) and a depth multiplier (repeats
//! rounded up), TensorFlow "same" padding, BatchNorm with eps 1e-3, SiLU, squeeze-excitation
//! and residuals with optional drop-connect. State-dict keys are geffnet's (`conv_stem`, `bn1`,
//! `blocks.S.I.conv_dw`, ..., `conv_head`, `bn2`); the classifier is not built (MonoScene
//! replaces it with an identity).

use crate::error;
use crate::layers::{sigmoid, Act, Conv2d, Conv2dSpec, Norm, Padding2d};
use crate::ops::epilogue::add_act;
use crate::recompute::{self, Level};
#[cfg(feature = "onnx")]
use crate::{
    layers::FoldAffine,
    onnx::{graph_err, ConvGeom, Graph, Value},
};
use candle_core::{DType, Module, Result, Tensor};
use candle_nn::{ModuleT, VarBuilder};
use serde::{Deserialize, Serialize};

/// The NoisyStudent EfficientNets MonoScene can use as its 2D encoder.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum Backbone {
    /// `tf_efficientnet_b0_ns` (width 1.0, depth 1.0).
    B0,
    /// `tf_efficientnet_b1_ns` (1.0, 1.1).
    B1,
    /// `tf_efficientnet_b2_ns` (1.1, 1.2).
    B2,
    /// `tf_efficientnet_b3_ns` (1.2, 1.4).
    B3,
    /// `tf_efficientnet_b4_ns` (1.4, 1.8).
    B4,
    /// `tf_efficientnet_b5_ns` (1.6, 2.2).
    B5,
    /// `tf_efficientnet_b6_ns` (1.8, 2.6).
    B6,
    /// `tf_efficientnet_b7_ns` (2.0, 3.1), MonoScene's backbone.
    B7,
}

impl Backbone {
    /// All variants, smallest first.
    pub const ALL: [Backbone; 8] = [
        Backbone::B0,
        Backbone::B1,
        Backbone::B2,
        Backbone::B3,
        Backbone::B4,
        Backbone::B5,
        Backbone::B6,
        Backbone::B7,
    ];

    /// (channel multiplier, depth multiplier) as geffnet's `tf_efficientnet_bN_ns`.
    pub fn multipliers(self) -> (f64, f64) {
        match self {
            Backbone::B0 => (1.0, 1.0),
            Backbone::B1 => (1.0, 1.1),
            Backbone::B2 => (1.1, 1.2),
            Backbone::B3 => (1.2, 1.4),
            Backbone::B4 => (1.4, 1.8),
            Backbone::B5 => (1.6, 2.2),
            Backbone::B6 => (1.8, 2.6),
            Backbone::B7 => (2.0, 3.1),
        }
    }

    /// geffnet's model name, e.g. `tf_efficientnet_b7_ns`.
    pub fn name(self) -> &'static str {
        match self {
            Backbone::B0 => "tf_efficientnet_b0_ns",
            Backbone::B1 => "tf_efficientnet_b1_ns",
            Backbone::B2 => "tf_efficientnet_b2_ns",
            Backbone::B3 => "tf_efficientnet_b3_ns",
            Backbone::B4 => "tf_efficientnet_b4_ns",
            Backbone::B5 => "tf_efficientnet_b5_ns",
            Backbone::B6 => "tf_efficientnet_b6_ns",
            Backbone::B7 => "tf_efficientnet_b7_ns",
        }
    }
}

impl std::fmt::Display for Backbone {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for Backbone {
    type Err = error::Error;
    /// Accepts `b7`, `B7`, `efficientnet_b7`, `tf_efficientnet_b7_ns`.
    fn from_str(s: &str) -> error::Result<Self> {
        let t = s.to_ascii_lowercase();
        let t = t.strip_prefix("tf_").unwrap_or(&t);
        let t = t.strip_prefix("efficientnet_").unwrap_or(t);
        let t = t.strip_suffix("_ns").unwrap_or(t);
        Backbone::ALL
            .into_iter()
            .find(|b| format!("b{}", *b as usize) == t)
            .ok_or_else(|| {
                error::Error::Config(format!(
                    "unknown backbone {s:?} (expected b0..b7 or tf_efficientnet_b0_ns..b7_ns)"
                ))
            })
    }
}

/// Configuration of an [`EfficientNet`].
#[derive(Clone, Debug, PartialEq)]
pub struct Config {
    /// Width multiplier.
    pub channel_multiplier: f64,
    /// Depth multiplier.
    pub depth_multiplier: f64,
    /// BatchNorm epsilon (1e-3 for the TensorFlow ports).
    pub bn_eps: f64,
    /// BatchNorm momentum (PyTorch's default 0.1: geffnet's `_ns` models keep it).
    pub bn_momentum: f64,
    /// Drop-connect rate of the last block (block `i` of `n` uses `rate * i / n`), training
    /// only. MonoScene builds its backbone with geffnet's default 0.
    pub drop_connect_rate: f64,
    /// Input channels.
    pub in_chans: usize,
}

impl Config {
    /// The configuration of `backbone`.
    pub fn from_backbone(backbone: Backbone) -> Self {
        let (channel_multiplier, depth_multiplier) = backbone.multipliers();
        Self {
            channel_multiplier,
            depth_multiplier,
            bn_eps: 1e-3,
            bn_momentum: 0.1,
            drop_connect_rate: 0.0,
            in_chans: 3,
        }
    }

    /// `round_channels` of geffnet: `chs * multiplier` to a multiple of 8, at most 10 % down.
    pub fn round_channels(&self, chs: usize) -> usize {
        make_divisible(chs as f64 * self.channel_multiplier, 8)
    }

    /// The stages: for each, `(block kind, repeats, kernel, stride, expansion, out channels)`
    /// after width and depth scaling.
    pub fn stages(&self) -> Vec<StageSpec> {
        ARCH.iter()
            .map(|&(kind, r, k, s, e, c)| StageSpec {
                kind,
                repeats: (r as f64 * self.depth_multiplier).ceil() as usize,
                kernel: k,
                stride: s,
                expansion: e,
                out_chs: self.round_channels(c),
            })
            .collect()
    }

    /// Channels of the stem (`conv_stem`).
    pub fn stem_chs(&self) -> usize {
        self.round_channels(32)
    }

    /// Channels of `conv_head` (the last feature map): `round_channels(1280)`.
    pub fn num_features(&self) -> usize {
        self.round_channels(1280)
    }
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

/// The block type of a stage.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum BlockKind {
    /// Depthwise-separable (`ds`): depthwise conv, SE, pointwise conv.
    DepthwiseSeparable,
    /// Inverted residual (`ir`): pointwise expansion, depthwise conv, SE, pointwise projection.
    InvertedResidual,
}

/// One stage of the architecture after scaling.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct StageSpec {
    /// Block type.
    pub kind: BlockKind,
    /// Number of blocks.
    pub repeats: usize,
    /// Depthwise kernel size.
    pub kernel: usize,
    /// Stride of the first block.
    pub stride: usize,
    /// Expansion ratio.
    pub expansion: usize,
    /// Output channels.
    pub out_chs: usize,
}

/// EfficientNet-B0: `ds_r1_k3_s1_e1_c16_se0.25`, `ir_r2_k3_s2_e6_c24_se0.25`,
/// `ir_r2_k5_s2_e6_c40`, `ir_r3_k3_s2_e6_c80`, `ir_r3_k5_s1_e6_c112`, `ir_r4_k5_s2_e6_c192`,
/// `ir_r1_k3_s1_e6_c320` (all with SE ratio 0.25).
const ARCH: [(BlockKind, usize, usize, usize, usize, usize); 7] = [
    (BlockKind::DepthwiseSeparable, 1, 3, 1, 1, 16),
    (BlockKind::InvertedResidual, 2, 3, 2, 6, 24),
    (BlockKind::InvertedResidual, 2, 5, 2, 6, 40),
    (BlockKind::InvertedResidual, 3, 3, 2, 6, 80),
    (BlockKind::InvertedResidual, 3, 5, 1, 6, 112),
    (BlockKind::InvertedResidual, 4, 5, 2, 6, 192),
    (BlockKind::InvertedResidual, 1, 3, 1, 6, 320),
];

const SE_RATIO: f64 = 0.25;

/// Squeeze-excitation: global mean, 1x1 reduce (+bias), SiLU, 1x1 expand (+bias), sigmoid gate.
#[derive(Clone, Debug)]
struct SqueezeExcite {
    reduce_w: Tensor,
    reduce_b: Tensor,
    expand_w: Tensor,
    expand_b: Tensor,
}

impl SqueezeExcite {
    fn new(chs: usize, reduced: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            reduce_w: vb.get((reduced, chs, 1, 1), "conv_reduce.weight")?,
            reduce_b: vb.get(reduced, "conv_reduce.bias")?,
            expand_w: vb.get((chs, reduced, 1, 1), "conv_expand.weight")?,
            expand_b: vb.get(chs, "conv_expand.bias")?,
        })
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        // The 1x1 convolutions of a (N, C, 1, 1) map, as products summed per sample: a matrix
        // product's sums would depend on the batch's size, and data-parallel ranks of one
        // sample each then differ from one process in the last bits. In f32 whatever the
        // dtype, as a matrix product would sum bf16 products.
        let (n, c, _, _) = x.dims4()?;
        let f32 = |t: &Tensor| t.to_dtype(DType::F32);
        let s = f32(&x.mean_keepdim((2, 3))?)?.reshape((n, 1, c))?;
        let (r, _, _, _) = self.reduce_w.dims4()?;
        let s = s
            .broadcast_mul(&f32(&self.reduce_w)?.reshape((1, r, c))?)?
            .sum(2)?
            .broadcast_add(&f32(&self.reduce_b)?)?;
        let s = Act::Silu.tensor(&s)?.reshape((n, 1, r))?;
        let s = s
            .broadcast_mul(&f32(&self.expand_w)?.reshape((1, c, r))?)?
            .sum(2)?
            .broadcast_add(&f32(&self.expand_b)?)?;
        let gate = sigmoid(&s)?.reshape((n, c, 1, 1))?.to_dtype(x.dtype())?;
        x.broadcast_mul(&gate)
    }

    /// The block (state-dict prefix `k`) as ONNX nodes (the 1x1 convolutions as `Conv`).
    #[cfg(feature = "onnx")]
    fn to_onnx(&self, g: &mut Graph, x: &Value, k: &str) -> error::Result<Value> {
        let pw = ConvGeom::pointwise(2);
        let s = g.global_avg_pool(x, k);
        let reduce = format!("{k}.conv_reduce");
        let s = g.conv(&s, &reduce, &self.reduce_w, Some(&self.reduce_b), &pw, "")?;
        let s = g.act(s, Act::Silu, &format!("{k}.act1"));
        let expand = format!("{k}.conv_expand");
        let s = g.conv(&s, &expand, &self.expand_w, Some(&self.expand_b), &pw, "")?;
        let gate = g.unary("Sigmoid", &s, &format!("{k}.gate"));
        Ok(g.binary("Mul", x, &gate, k))
    }
}

/// geffnet's `drop_connect`: in training, zero whole samples with probability `rate` and
/// scale the others by `1 / (1 - rate)`. The draws of block `name` are keyed by the samples
/// ([`crate::draws`]) where the trainer gives keys.
fn drop_connect(x: &Tensor, rate: f64, train: bool, name: &str) -> Result<Tensor> {
    if !train || rate <= 0.0 {
        return Ok(x.clone());
    }
    let keep = 1.0 - rate;
    let n = x.dim(0)?;
    let mut shape = vec![1; x.rank()];
    shape[0] = n;
    // Replayed when the block is recomputed in the backward pass (activation checkpointing).
    let mask = recompute::replayable(|| {
        let u = match crate::draws::uniforms(n, crate::draws::site(name)) {
            Some(u) => Tensor::from_vec(u, n, x.device())?.to_dtype(DType::F32)?,
            None => Tensor::rand(0f32, 1f32, n, x.device())?,
        };
        (u + keep)?.floor()?.to_dtype(x.dtype())?.reshape(shape)
    })?;
    (x / keep)?.broadcast_mul(&mask)
}

/// One block of a stage (`blocks.S.I`).
#[derive(Clone, Debug)]
struct Block {
    conv_pw: Option<(Conv2d, Norm)>,
    conv_dw: Conv2d,
    bn_dw: Norm,
    se: SqueezeExcite,
    conv_out: Conv2d,
    bn_out: Norm,
    residual: bool,
    drop_connect_rate: f64,
    /// The state-dict prefix (`blocks.S.I`), naming it in memory reports.
    name: String,
}

impl Block {
    /// A block of `stage` taking `in_chs` channels at `stride` (the stage's first block has
    /// the stage's, the others 1).
    fn new(
        cfg: &Config,
        stage: &StageSpec,
        in_chs: usize,
        stride: usize,
        drop_connect_rate: f64,
        vb: VarBuilder,
    ) -> Result<Self> {
        let (kind, out_chs, kernel, expansion) =
            (stage.kind, stage.out_chs, stage.kernel, stage.expansion);
        let bn = |c, name: &str| Norm::new(c, cfg.bn_eps, cfg.bn_momentum, vb.pp(name));
        let pointwise = Conv2dSpec {
            kernel: 1,
            stride: 1,
            dilation: 1,
            groups: 1,
            padding: Padding2d::Symmetric([0, 0]),
            bias: false,
        };
        let reduced = make_divisible(in_chs as f64 * SE_RATIO, 1);
        let (mid, conv_pw, dw_bn, out_conv, out_bn) = match kind {
            BlockKind::DepthwiseSeparable => (in_chs, None, "bn1", "conv_pw", "bn2"),
            BlockKind::InvertedResidual => {
                let mid = make_divisible(in_chs as f64 * expansion as f64, 8);
                let pw = Conv2d::new(in_chs, mid, pointwise, vb.pp("conv_pw"))?;
                (mid, Some((pw, bn(mid, "bn1")?)), "bn2", "conv_pwl", "bn3")
            }
        };
        let dw = Conv2dSpec {
            kernel,
            stride,
            dilation: 1,
            groups: mid,
            padding: Padding2d::Same,
            bias: false,
        };
        Ok(Self {
            conv_pw,
            conv_dw: Conv2d::new(mid, mid, dw, vb.pp("conv_dw"))?,
            bn_dw: bn(mid, dw_bn)?,
            se: SqueezeExcite::new(mid, reduced, vb.pp("se"))?,
            conv_out: Conv2d::new(mid, out_chs, pointwise, vb.pp(out_conv))?,
            bn_out: bn(out_chs, out_bn)?,
            residual: stride == 1 && in_chs == out_chs,
            drop_connect_rate,
            name: vb.prefix(),
        })
    }

    /// The block, a region of its own in `All` checkpointing.
    fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let this = self.clone();
        recompute::region1(Level::Fine, &self.name, train, &[x], move |xs| {
            this.forward_plain(&xs[0], train)
        })
    }

    fn forward_plain(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let mut h = x.clone();
        if let Some((conv, bn)) = &self.conv_pw {
            h = bn.after_act(conv, &h, train, Act::Silu)?;
        }
        h = self.bn_dw.after_act(&self.conv_dw, &h, train, Act::Silu)?;
        h = self.se.forward(&h)?;
        h = self.bn_out.after(&self.conv_out, &h, train)?;
        if self.residual {
            h = add_act(
                drop_connect(&h, self.drop_connect_rate, train, &self.name)?,
                &[x],
                Act::Identity,
            )?;
        }
        Ok(h)
    }

    /// [`Block::forward_plain`] in eval mode as ONNX nodes.
    #[cfg(feature = "onnx")]
    fn to_onnx(&self, g: &mut Graph, x: &Value) -> error::Result<Value> {
        let mut h = x.clone();
        if let Some((conv, bn)) = &self.conv_pw {
            h = bn.to_onnx_after(conv, g, &h, Act::Silu)?;
        }
        h = self.bn_dw.to_onnx_after(&self.conv_dw, g, &h, Act::Silu)?;
        h = self.se.to_onnx(g, &h, &format!("{}.se", self.name))?;
        h = self
            .bn_out
            .to_onnx_after(&self.conv_out, g, &h, Act::Identity)?;
        if self.residual {
            h = g.add_act(h, &[x], Act::Identity, &format!("{}.residual", self.name))?;
        }
        Ok(h)
    }
}

/// The EfficientNet trunk: `conv_stem`, `bn1`, SiLU, seven stages of blocks, `conv_head`,
/// `bn2`, SiLU.
#[derive(Clone, Debug)]
pub struct EfficientNet {
    conv_stem: Conv2d,
    bn1: Norm,
    stages: Vec<Vec<Block>>,
    conv_head: Conv2d,
    bn2: Norm,
    stage_chs: Vec<usize>,
    num_features: usize,
    /// The state-dict prefix, naming the regions of memory reports.
    name: String,
}

impl EfficientNet {
    /// Builds the network with its weights from `vb` (geffnet's key names).
    pub fn new(cfg: &Config, vb: VarBuilder) -> Result<Self> {
        let stem = cfg.stem_chs();
        let conv_stem = Conv2d::new(
            cfg.in_chans,
            stem,
            Conv2dSpec {
                kernel: 3,
                stride: 2,
                dilation: 1,
                groups: 1,
                padding: Padding2d::Same,
                bias: false,
            },
            vb.pp("conv_stem"),
        )?;
        let bn1 = Norm::new(stem, cfg.bn_eps, cfg.bn_momentum, vb.pp("bn1"))?;
        let specs = cfg.stages();
        let block_count: usize = specs.iter().map(|s| s.repeats).sum();
        let mut in_chs = stem;
        let mut block_idx = 0;
        let mut stages = Vec::with_capacity(specs.len());
        let mut stage_chs = Vec::with_capacity(specs.len());
        for (si, spec) in specs.iter().enumerate() {
            let mut blocks = Vec::with_capacity(spec.repeats);
            for bi in 0..spec.repeats {
                let rate = cfg.drop_connect_rate * block_idx as f64 / block_count as f64;
                let stride = if bi == 0 { spec.stride } else { 1 };
                let key = format!("blocks.{si}.{bi}");
                blocks.push(Block::new(cfg, spec, in_chs, stride, rate, vb.pp(key))?);
                in_chs = spec.out_chs;
                block_idx += 1;
            }
            stages.push(blocks);
            stage_chs.push(spec.out_chs);
        }
        let num_features = cfg.num_features();
        let conv_head = Conv2d::new(
            in_chs,
            num_features,
            Conv2dSpec::torch(1, 0, false),
            vb.pp("conv_head"),
        )?;
        let bn2 = Norm::new(num_features, cfg.bn_eps, cfg.bn_momentum, vb.pp("bn2"))?;
        Ok(Self {
            conv_stem,
            bn1,
            stages,
            conv_head,
            bn2,
            stage_chs,
            num_features,
            name: vb.prefix(),
        })
    }

    /// Output channels of each of the seven stages.
    pub fn stage_channels(&self) -> &[usize] {
        &self.stage_chs
    }

    /// Channels of `conv_head`'s output.
    pub fn num_features(&self) -> usize {
        self.num_features
    }

    /// The reference encoder's feature list (MonoScene's `Encoder.forward`): entry 0 is the
    /// input, then `conv_stem`, `bn1`, `act1`, the seven stage outputs (4..=10), `conv_head`
    /// (11), `bn2` (12), `act2` (13). As in the reference, whose activations work in place,
    /// entries 2 and 3 (and 12 and 13) are the same activated tensor.
    pub fn features_t(&self, x: &Tensor, train: bool) -> Result<Vec<Tensor>> {
        if x.rank() != 4 || x.dim(1)? != self.conv_stem.weight().dim(1)? {
            return Err(error::input_err(format!(
                "efficientnet: expected an (N, {}, H, W) image, got {:?}",
                self.conv_stem.weight().dim(1)?,
                x.dims()
            )));
        }
        let x = x.to_dtype(DType::F32)?;
        let mut feats = Vec::with_capacity(14);
        feats.push(x.clone());
        // Stem, each stage and the head are checkpointing regions.
        let (conv, bn) = (self.conv_stem.clone(), self.bn1.clone());
        let stem = recompute::region(
            Level::Both,
            &format!("{}.conv_stem", self.name),
            train,
            &[&x],
            move |xs| {
                let stem = conv.forward(&xs[0])?;
                let act = bn.forward_act_t(&stem, train, Act::Silu)?;
                Ok(vec![stem, act])
            },
        )?;
        let [stem, act] = <[Tensor; 2]>::try_from(stem)
            .map_err(|_| candle_core::Error::Msg("efficientnet: stem outputs".into()))?;
        feats.push(stem);
        feats.push(act.clone());
        feats.push(act.clone());
        let mut h = act;
        for (si, stage) in self.stages.iter().enumerate() {
            let blocks = stage.clone();
            let name = format!("{}.blocks.{si}", self.name);
            h = recompute::region1(Level::Coarse, &name, train, &[&h], move |xs| {
                let mut h = xs[0].clone();
                for block in &blocks {
                    h = block.forward_t(&h, train)?;
                }
                Ok(h)
            })?;
            feats.push(h.clone());
        }
        let conv = self.conv_head.clone();
        let name = format!("{}.conv_head", self.name);
        let head = recompute::region1(Level::Both, &name, train, &[&h], move |xs| {
            conv.forward(&xs[0])
        })?;
        // Outside the region: the decoder uses `head`, not `act2`, and a region's backward
        // would give bn2 (zero) gradients that the plain graph does not.
        let act2 = self.bn2.forward_act_t(&head, train, Act::Silu)?;
        feats.push(head);
        feats.push(act2.clone());
        feats.push(act2);
        Ok(feats)
    }
}

#[cfg(feature = "onnx")]
impl EfficientNet {
    /// [`EfficientNet::features_t`] in eval mode as ONNX nodes, entry for entry; the entries
    /// a folded graph has no value for are `None` (`conv_stem` before its folded `bn1`, and
    /// `bn2` / `act2`, which the decoder does not use).
    pub(crate) fn to_onnx(&self, g: &mut Graph, x: &Value) -> error::Result<Vec<Option<Value>>> {
        if x.shape.len() != 4 || x.channels() != self.conv_stem.weight().dim(1)? {
            return Err(graph_err(format!("efficientnet: input {:?}", x.shape)));
        }
        let act = self.bn1.to_onnx_after(&self.conv_stem, g, x, Act::Silu)?;
        let mut feats = vec![Some(x.clone()), None, Some(act.clone()), Some(act.clone())];
        let mut h = act;
        for stage in &self.stages {
            for block in stage {
                h = block.to_onnx(g, &h)?;
            }
            feats.push(Some(h.clone()));
        }
        feats.push(Some(self.conv_head.to_onnx(g, &h, None)?));
        feats.extend([None, None]);
        Ok(feats)
    }
}

impl ModuleT for EfficientNet {
    /// The activated last feature map (`act2`).
    fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let mut f = self.features_t(x, train)?;
        f.pop()
            .ok_or_else(|| candle_core::Error::Msg("efficientnet: no features".into()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Keyed masks: a sample's mask is its own in any batch; about `rate` of the samples
    /// are dropped, the others scaled by `1 / (1 - rate)`.
    #[test]
    fn drop_connect_masks_follow_the_sample_keys() -> Result<()> {
        use crate::draws::with_sample_keys;
        let dev = candle_core::Device::Cpu;
        let x = Tensor::ones((2, 3, 2, 2), DType::F32, &dev)?;
        let rows = |t: Tensor| -> Result<Vec<f32>> { t.flatten_all()?.to_vec1() };
        let drop = |keys: &[u64], x: &Tensor| {
            with_sample_keys(keys, || drop_connect(x, 0.5, true, "blocks.2.1"))
        };
        let both = rows(drop(&[5, 6], &x)?)?;
        let apart = [
            rows(drop(&[5], &x.narrow(0, 0, 1)?)?)?,
            rows(drop(&[6], &x.narrow(0, 1, 1)?)?)?,
        ]
        .concat();
        assert_eq!(both, apart);
        let keys: Vec<u64> = (0..400).collect();
        let many = rows(drop(&keys, &Tensor::ones((400, 1), DType::F32, &dev)?)?)?;
        assert!(many.iter().all(|&v| v == 0.0 || v == 2.0));
        let dropped = many.iter().filter(|&&v| v == 0.0).count();
        assert!((150..250).contains(&dropped), "{dropped} of 400 dropped");
        assert_eq!(
            many,
            rows(drop(&keys, &Tensor::ones((400, 1), DType::F32, &dev)?)?)?
        );
        Ok(())
    }

    #[test]
    fn b7_and_b0_shapes_follow_geffnet() {
        let b7 = Config::from_backbone(Backbone::B7);
        let s: Vec<(usize, usize)> = b7.stages().iter().map(|s| (s.repeats, s.out_chs)).collect();
        assert_eq!(
            s,
            vec![
                (4, 32),
                (7, 48),
                (7, 80),
                (10, 160),
                (10, 224),
                (13, 384),
                (4, 640)
            ]
        );
        assert_eq!((b7.stem_chs(), b7.num_features()), (64, 2560));
        let b0 = Config::from_backbone(Backbone::B0);
        let s: Vec<(usize, usize)> = b0.stages().iter().map(|s| (s.repeats, s.out_chs)).collect();
        assert_eq!(
            s,
            vec![
                (1, 16),
                (2, 24),
                (2, 40),
                (3, 80),
                (3, 112),
                (4, 192),
                (1, 320)
            ]
        );
        assert_eq!((b0.stem_chs(), b0.num_features()), (32, 1280));
        // B2's width 1.1 rounds 1280 * 1.1 = 1408 and 32 * 1.1 = 35.2 -> 32.
        let b2 = Config::from_backbone(Backbone::B2);
        assert_eq!((b2.stem_chs(), b2.num_features()), (32, 1408));
    }

    #[test]
    fn backbone_names_parse() {
        for b in Backbone::ALL {
            assert_eq!(b.name().parse::<Backbone>().unwrap(), b);
        }
        assert_eq!("B3".parse::<Backbone>().unwrap(), Backbone::B3);
        assert!("b9".parse::<Backbone>().is_err());
    }
}
