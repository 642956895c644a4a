//! The 2D UNet of MonoScene (`UNet2D`: an EfficientNet encoder and the `DecoderBN` decoder,
//! adapted from AdaBins). The decoder taps the encoder's features 4, 5, 6, 8 and 11, goes up
//! with bilinear (align_corners) resizing, concatenation and two (3x3 conv, BatchNorm,
//! LeakyReLU) per step, and maps each of its five scales 1:1 .. 1:16 to `out_feature`
//! channels with a 1x1 convolution.

use crate::efficientnet::{Config as EfficientNetConfig, EfficientNet};
use crate::layers::{Act, Conv2d, Conv2dSpec, Norm};
use crate::ops::resize_bilinear;
use crate::recompute::{self, Level};
use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;

/// `UpSampleBN`: resize to the skip's size, concatenate, then `_net` = (conv3x3, BN,
/// LeakyReLU) x 2.
#[derive(Clone, Debug)]
struct UpSampleBn {
    conv1: Conv2d,
    bn1: Norm,
    conv2: Conv2d,
    bn2: Norm,
    /// The state-dict prefix, naming it in memory reports.
    name: String,
}

impl UpSampleBn {
    fn new(skip_input: usize, out: usize, vb: VarBuilder) -> Result<Self> {
        let name = vb.prefix();
        let vb = vb.pp("_net");
        let spec = Conv2dSpec::torch(3, 1, true);
        Ok(Self {
            name,
            conv1: Conv2d::new(skip_input, out, spec, vb.pp("0"))?,
            bn1: Norm::new(out, 1e-5, 0.1, vb.pp("1"))?,
            conv2: Conv2d::new(out, out, spec, vb.pp("3"))?,
            bn2: Norm::new(out, 1e-5, 0.1, vb.pp("4"))?,
        })
    }

    /// One decoder step: two checkpointing regions, one per convolution (the first region
    /// of the SemanticKITTI network's last step keeps 1.5 GB for the backward pass).
    fn forward_t(&self, x: &Tensor, concat_with: &Tensor, train: bool) -> Result<Tensor> {
        let (conv1, bn1) = (self.conv1.clone(), self.bn1.clone());
        let name = format!("{}._net.0", self.name);
        let f = recompute::region1(Level::Both, &name, train, &[x, concat_with], move |xs| {
            let (_, _, h, w) = xs[1].dims4()?;
            let up = resize_bilinear(&xs[0], h, w, true)?;
            let f = Tensor::cat(&[&up, &xs[1]], 1)?;
            bn1.after_act(&conv1, &f, train, Act::LeakyRelu)
        })?;
        let (conv2, bn2) = (self.conv2.clone(), self.bn2.clone());
        let name = format!("{}._net.3", self.name);
        recompute::region1(Level::Both, &name, train, &[&f], move |xs| {
            bn2.after_act(&conv2, &xs[0], train, Act::LeakyRelu)
        })
    }
}

/// The decoder's five outputs, each with `out_feature` channels.
#[derive(Clone, Debug)]
pub struct Features2d {
    /// 1:1 (input resolution).
    pub x_1_1: Tensor,
    /// 1:2.
    pub x_1_2: Tensor,
    /// 1:4.
    pub x_1_4: Tensor,
    /// 1:8.
    pub x_1_8: Tensor,
    /// 1:16.
    pub x_1_16: Tensor,
}

impl Features2d {
    /// The output at 2D scale `scale` (1, 2, 4, 8 or 16), the reference's `"1_<scale>"`.
    pub fn scale(&self, scale: usize) -> Option<&Tensor> {
        match scale {
            1 => Some(&self.x_1_1),
            2 => Some(&self.x_1_2),
            4 => Some(&self.x_1_4),
            8 => Some(&self.x_1_8),
            16 => Some(&self.x_1_16),
            _ => None,
        }
    }
}

/// `DecoderBN` (with `use_decoder=True`, the only variant MonoScene uses).
#[derive(Clone, Debug)]
pub struct DecoderBn {
    conv2: Conv2d,
    up16: UpSampleBn,
    up8: UpSampleBn,
    up4: UpSampleBn,
    up2: UpSampleBn,
    up1: UpSampleBn,
    resize: [Conv2d; 5],
}

impl DecoderBn {
    /// Builds the decoder for an encoder with `num_features` channels at its last layer and
    /// the given stage channels (of EfficientNet stages 0, 1, 2 and 4 are tapped) and
    /// `in_chans` image channels.
    pub fn new(
        num_features: usize,
        stage_chs: &[usize],
        in_chans: usize,
        out_feature: usize,
        vb: VarBuilder,
    ) -> Result<Self> {
        if stage_chs.len() < 5 {
            candle_core::bail!("decoder: needs at least 5 encoder stages, got {stage_chs:?}")
        }
        let features = num_features;
        let f16 = features / 2;
        let f8 = features / 4;
        let f4 = features / 8;
        let f2 = features / 16;
        let f1 = features / 32;
        // The reference's quirk: a 1x1 convolution with padding 1.
        let conv2 = Conv2d::new(
            num_features,
            features,
            Conv2dSpec::torch(1, 1, true),
            vb.pp("conv2"),
        )?;
        let r = |cin, name: &str| {
            Conv2d::new(cin, out_feature, Conv2dSpec::torch(1, 0, true), vb.pp(name))
        };
        Ok(Self {
            conv2,
            up16: UpSampleBn::new(features + stage_chs[4], f16, vb.pp("up16"))?,
            up8: UpSampleBn::new(f16 + stage_chs[2], f8, vb.pp("up8"))?,
            up4: UpSampleBn::new(f8 + stage_chs[1], f4, vb.pp("up4"))?,
            up2: UpSampleBn::new(f4 + stage_chs[0], f2, vb.pp("up2"))?,
            up1: UpSampleBn::new(f2 + in_chans, f1, vb.pp("up1"))?,
            resize: [
                r(f1, "resize_output_1_1")?,
                r(f2, "resize_output_1_2")?,
                r(f4, "resize_output_1_4")?,
                r(f8, "resize_output_1_8")?,
                r(f16, "resize_output_1_16")?,
            ],
        })
    }

    /// Decodes the encoder's feature list (see [`EfficientNet::features_t`]).
    pub fn forward_t(&self, features: &[Tensor], train: bool) -> Result<Features2d> {
        if features.len() < 12 {
            candle_core::bail!(
                "decoder: expected the encoder's feature list (>= 12 entries), got {}",
                features.len()
            )
        }
        let x_d0 = self.conv2.forward(&features[11])?;
        let x_1_16 = self.up16.forward_t(&x_d0, &features[8], train)?;
        let x_1_8 = self.up8.forward_t(&x_1_16, &features[6], train)?;
        let x_1_4 = self.up4.forward_t(&x_1_8, &features[5], train)?;
        let x_1_2 = self.up2.forward_t(&x_1_4, &features[4], train)?;
        let x_1_1 = self.up1.forward_t(&x_1_2, &features[0], train)?;
        Ok(Features2d {
            x_1_1: self.resize[0].forward(&x_1_1)?,
            x_1_2: self.resize[1].forward(&x_1_2)?,
            x_1_4: self.resize[2].forward(&x_1_4)?,
            x_1_8: self.resize[3].forward(&x_1_8)?,
            x_1_16: self.resize[4].forward(&x_1_16)?,
        })
    }
}

/// `UNet2D`: `encoder.original_model` (the EfficientNet) and `decoder` (`DecoderBN`).
#[derive(Clone, Debug)]
pub struct UNet2d {
    encoder: EfficientNet,
    decoder: DecoderBn,
}

impl UNet2d {
    /// Builds the 2D UNet on the backbone `cfg` with `out_feature` output channels.
    pub fn new(cfg: &EfficientNetConfig, out_feature: usize, vb: VarBuilder) -> Result<Self> {
        let encoder = EfficientNet::new(cfg, vb.pp("encoder").pp("original_model"))?;
        let decoder = DecoderBn::new(
            encoder.num_features(),
            encoder.stage_channels(),
            cfg.in_chans,
            out_feature,
            vb.pp("decoder"),
        )?;
        Ok(Self { encoder, decoder })
    }

    /// The encoder.
    pub fn encoder(&self) -> &EfficientNet {
        &self.encoder
    }

    /// Runs encoder and decoder on `x` (N, 3, H, W).
    pub fn forward_t(&self, x: &Tensor, train: bool) -> Result<Features2d> {
        let feats = self.encoder.features_t(x, train)?;
        self.decoder.forward_t(&feats, train)
    }
}
