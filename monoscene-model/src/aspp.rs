//! 3D atrous spatial pyramid pooling (`ASPP`, from LMSCNet) and the completion head
//! (`SegmentationHead`: 3x3x3 conv, ASPP, 3x3x3 conv to class logits).

use crate::layers::{Act, Conv3d, Norm};
use crate::ops::epilogue::add_act;
use candle_core::{Module, Result, Tensor};
use candle_nn::{ModuleT, VarBuilder};

/// `ASPP(planes, dilations)`: for each dilation d a branch (3x3x3 conv dilated d, BN, ReLU,
/// 3x3x3 conv dilated d, BN); the branch sum plus the input, through a ReLU. Keys `conv1.i`,
/// `bn1.i`, `conv2.i`, `bn2.i`.
#[derive(Clone, Debug)]
pub struct Aspp {
    branches: Vec<(Conv3d, Norm, Conv3d, Norm)>,
}

impl Aspp {
    /// Builds the block with `planes` channels and one branch per dilation.
    pub fn new(planes: usize, dilations: &[usize], vb: VarBuilder) -> Result<Self> {
        if dilations.is_empty() {
            candle_core::bail!("aspp: needs at least one dilation")
        }
        let branches = dilations
            .iter()
            .enumerate()
            .map(|(i, &d)| {
                Ok((
                    Conv3d::k3(planes, planes, d, false, vb.pp(format!("conv1.{i}")))?,
                    Norm::new(planes, 1e-5, 0.1, vb.pp(format!("bn1.{i}")))?,
                    Conv3d::k3(planes, planes, d, false, vb.pp(format!("conv2.{i}")))?,
                    Norm::new(planes, 1e-5, 0.1, vb.pp(format!("bn2.{i}")))?,
                ))
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(Self { branches })
    }
}

impl ModuleT for Aspp {
    fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        // The sum accumulates into the first branch's output (in place in eval mode).
        let mut y: Option<Tensor> = None;
        for (c1, b1, c2, b2) in &self.branches {
            let h = b1.after_act(c1, x, train, Act::Relu)?;
            let h = b2.after(c2, &h, train)?;
            y = Some(match y {
                None => h,
                Some(acc) => add_act(acc, &[&h], Act::Identity)?,
            });
        }
        match y {
            Some(y) => add_act(y, &[x], Act::Relu),
            None => candle_core::bail!("aspp: no branches"),
        }
    }
}

/// `SegmentationHead(inplanes, planes, classes, dilations)`: `conv0` (3x3x3 with bias) and
/// ReLU, the ASPP block (its keys at the head's level), `conv_classes` (3x3x3 with bias).
#[derive(Clone, Debug)]
pub struct SegmentationHead {
    conv0: Conv3d,
    aspp: Aspp,
    conv_classes: Conv3d,
}

impl SegmentationHead {
    /// Builds the head.
    pub fn new(
        inplanes: usize,
        planes: usize,
        n_classes: usize,
        dilations: &[usize],
        vb: VarBuilder,
    ) -> Result<Self> {
        Ok(Self {
            conv0: Conv3d::k3(inplanes, planes, 1, true, vb.pp("conv0"))?,
            aspp: Aspp::new(planes, dilations, vb.clone())?,
            conv_classes: Conv3d::k3(planes, n_classes, 1, true, vb.pp("conv_classes"))?,
        })
    }
}

impl ModuleT for SegmentationHead {
    fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let x = self.conv0.forward_act(x, Act::Relu)?;
        let x = self.aspp.forward_t(&x, train)?;
        self.conv_classes.forward(&x)
    }
}
