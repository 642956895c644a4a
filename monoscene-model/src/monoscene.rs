//! MonoScene: the 2D UNet on the image, FLoSP lifting its features at several scales to the
//! 3D grid (summed), and the dataset's 3D UNet with the context relation prior.

use crate::efficientnet::{Backbone, Config as EfficientNetConfig};
use crate::error::{input_err, Error, Result};
use crate::flosp::FLoSP;
use crate::layers::Act;
use crate::limits::{
    MAX_CLASSES, MAX_FEATURE, MAX_PROJECT_SCALE, MAX_RELATIONS, MAX_TENSOR_ELEMENTS,
};
use crate::ops::epilogue::add_act;
use crate::recompute::{self, Level};
use crate::unet2d::{Features2d, UNet2d};
pub use crate::unet3d::Output;
use crate::unet3d::{UNet3d, UNet3dKitti, UNet3dNyu};
use crate::weights::{HyperParameters, ShapeMap, WeightFile};
use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;
use monoscene_data::Dataset;
use serde::{Deserialize, Serialize};
use std::path::Path;
use std::sync::Arc;

/// MonoScene's configuration; start from [`Config::nyu`] or [`Config::kitti`] and override
/// any field.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Config {
    /// Dataset (3D UNet and voxel layout).
    pub dataset: Dataset,
    /// The EfficientNet of the 2D UNet (the reference uses B7).
    pub backbone: Backbone,
    /// Channels of the 2D outputs and of the 3D features at the projection scale.
    pub feature: usize,
    /// 3D scale of the projection (1 for NYUv2's 1:4 grid, 2 for SemanticKITTI's 1:2).
    pub project_scale: usize,
    /// Output scene size (X, Y, Z).
    pub full_scene_size: [usize; 3],
    /// Number of semantic classes (empty included).
    pub n_classes: usize,
    /// 2D scales whose features FLoSP projects and sums (subset of 1, 2, 4, 8).
    pub project_res: Vec<usize>,
    /// Number of CRP relation maps.
    pub n_relations: usize,
    /// Whether the 3D context relation prior is used.
    pub context_prior: bool,
    /// Drop-connect rate of the backbone (training only; the reference uses 0).
    #[serde(default)]
    pub drop_connect_rate: f64,
    /// The factor the training images were scaled down by (1: the dataset's own size). The
    /// network is evaluated and run at that scale unless told otherwise: a small model
    /// trained on 160x120 images sees other features at 640x480.
    #[serde(default = "one")]
    pub image_downscale: usize,
}

fn one() -> usize {
    1
}

impl Config {
    /// The official NYUv2 model: B7, feature 200, projection scale 1, 60x36x60, 12 classes,
    /// scales 1, 2, 4, 8, 4 relations, CRP on.
    pub fn nyu() -> Self {
        Self {
            dataset: Dataset::Nyu,
            backbone: Backbone::B7,
            feature: 200,
            project_scale: 1,
            full_scene_size: [60, 36, 60],
            n_classes: 12,
            project_res: vec![1, 2, 4, 8],
            n_relations: 4,
            context_prior: true,
            drop_connect_rate: 0.0,
            image_downscale: 1,
        }
    }

    /// The official SemanticKITTI model: B7, feature 64, projection scale 2, 256x256x32,
    /// 20 classes, scales 1, 2, 4, 8, 4 relations, CRP on.
    pub fn kitti() -> Self {
        Self {
            dataset: Dataset::Kitti,
            backbone: Backbone::B7,
            feature: 64,
            project_scale: 2,
            full_scene_size: [256, 256, 32],
            n_classes: 20,
            project_res: vec![1, 2, 4, 8],
            n_relations: 4,
            context_prior: true,
            drop_connect_rate: 0.0,
            image_downscale: 1,
        }
    }

    /// The SSCBench-KITTI-360 model of the reference's port (SSCBench `method/MonoScene`):
    /// SemanticKITTI's network with 19 classes.
    pub fn kitti360() -> Self {
        Self {
            dataset: Dataset::Kitti360,
            n_classes: 19,
            ..Self::kitti()
        }
    }

    /// The preset of `dataset`.
    pub fn preset(dataset: Dataset) -> Self {
        match dataset {
            Dataset::Nyu => Self::nyu(),
            Dataset::Kitti => Self::kitti(),
            Dataset::Kitti360 => Self::kitti360(),
        }
    }

    /// The size (X, Y, Z) of the projected grid the 3D UNet takes.
    pub fn projected_grid(&self) -> [usize; 3] {
        self.full_scene_size.map(|s| s / self.project_scale.max(1))
    }

    /// The number of projected voxels (length of `projected_pix` and `fov_mask`).
    pub fn n_voxels(&self) -> usize {
        self.projected_grid().iter().product()
    }

    /// Checks that the network can be built and run with this configuration.
    pub fn validate(&self) -> Result<()> {
        let bad = |m: String| Err(Error::Config(m));
        if self.project_res.is_empty() {
            return bad("project_res is empty".into());
        }
        if let Some(s) = self.project_res.iter().find(|s| ![1, 2, 4, 8].contains(*s)) {
            return bad(format!(
                "project_res holds {s}; the 2D scales are 1, 2, 4 and 8"
            ));
        }
        if let Some(s) = self
            .project_res
            .iter()
            .enumerate()
            .find_map(|(i, s)| self.project_res[..i].contains(s).then_some(s))
        {
            return bad(format!("project_res holds the scale {s} twice"));
        }
        if self.n_classes == 0 {
            return bad("n_classes is 0".into());
        }
        if self.context_prior && self.n_relations == 0 {
            return bad("the context prior needs n_relations >= 1".into());
        }
        if self.project_scale == 0 {
            return bad("project_scale is 0".into());
        }
        // The images' scale: at least 32 pixels a side, as the samples' downscaling.
        let max = monoscene_data::dataset::max_downscale(self.dataset);
        if !(1..=max).contains(&self.image_downscale) {
            return bad(format!(
                "image_downscale {} is not in 1..={max} (a {} image of at least 32 pixels a side)",
                self.image_downscale,
                self.dataset.name()
            ));
        }
        // The DDR bottlenecks squeeze to feature / 4 channels and expand back.
        if self.feature < 4 || !self.feature.is_multiple_of(4) {
            return bad(format!(
                "feature {} must be a positive multiple of 4 (the 3D bottlenecks use feature / 4)",
                self.feature
            ));
        }
        let grid = self.projected_grid();
        if grid.iter().any(|&g| g == 0 || g % 4 != 0) {
            return bad(format!(
                "the projected grid {grid:?} (scene {:?} / {}) must be divisible by 4 on every axis",
                self.full_scene_size, self.project_scale
            ));
        }
        if self.dataset.outdoor()
            && self
                .full_scene_size
                .iter()
                .any(|&s| s % self.project_scale != 0)
        {
            return bad(format!(
                "the scene {:?} is not divisible by project_scale {}",
                self.full_scene_size, self.project_scale
            ));
        }
        if self.context_prior && grid.iter().any(|&g| g / 4 < 2) {
            return bad(format!(
                "the CRP needs a 1:16 grid of at least 2 per axis, got {grid:?}"
            ));
        }
        // Upper bounds: a configuration can come from a stranger's file, and each of these
        // sizes is multiplied into an allocation. The reference uses feature 200 / 64, 12 / 20
        // classes, 4 relations; the bounds leave room for experiments, not for typos.
        for (name, value, max) in [
            ("feature", self.feature, MAX_FEATURE),
            ("n_classes", self.n_classes, MAX_CLASSES),
            ("n_relations", self.n_relations, MAX_RELATIONS),
            ("project_scale", self.project_scale, MAX_PROJECT_SCALE),
        ] {
            if value > max {
                return bad(format!(
                    "{name} {value} is above the largest this network takes, {max}"
                ));
            }
        }
        let elements = |dims: &[usize]| dims.iter().try_fold(1usize, |n, &d| n.checked_mul(d));
        let scene = self.full_scene_size;
        // Each bounded above, but their products are the file's numbers too.
        let proj = elements(&grid).unwrap_or(usize::MAX);
        // The largest tensors: the 3D features, the class logits and the CRP relation maps
        // (relations x supervoxels x voxels of the 1:4 grid).
        let crp = elements(&grid.map(|g| g / 4)).unwrap_or(usize::MAX);
        let largest = [
            elements(&scene),
            elements(&[self.feature, proj]),
            elements(&[self.n_classes, scene[0], scene[1], scene[2]]),
            if self.context_prior {
                elements(&[self.n_relations, crp, crp / 8])
            } else {
                Some(0)
            },
        ];
        if largest
            .iter()
            .any(|n| n.is_none_or(|n| n > MAX_TENSOR_ELEMENTS))
        {
            return bad(format!(
                "scene {scene:?} with feature {}, {} classes and {} relations needs tensors above {} elements",
                self.feature, self.n_classes, self.n_relations, MAX_TENSOR_ELEMENTS
            ));
        }
        if !(0.0..1.0).contains(&self.drop_connect_rate) {
            return bad(format!(
                "drop_connect_rate {} is not in [0, 1)",
                crate::error::brief(&self.drop_connect_rate)
            ));
        }
        Ok(())
    }

    /// The configuration a checkpoint's hyper-parameters describe: the dataset's preset with
    /// every field the hyper-parameters set. The backbone is not among them (the reference
    /// always uses B7); pass the state dict's `shapes` to detect it, and the fields the
    /// hyper-parameters leave out that the shapes tell (classes, feature, the CRP).
    pub fn from_hyper_parameters(hp: &HyperParameters, shapes: Option<&ShapeMap>) -> Result<Self> {
        let dataset: Dataset = match &hp.dataset {
            Some(d) => d.parse().map_err(|e| Error::Config(format!("{e}")))?,
            None => match shapes.and_then(|s| Self::infer_dataset(s, "net_3d_decoder.")) {
                Some(d) => d,
                None => return Err(Error::Config("hyper-parameters name no dataset".into())),
            },
        };
        let mut cfg = Self::preset(dataset);
        // What the hyper-parameters leave out the weights' shapes say, as for a bare state
        // dict.
        let inferred = shapes.and_then(|s| Self::infer_from_shapes(s).ok());
        if let Some(s) =
            inferred.filter(|s| (s.dataset == Dataset::Nyu) == (dataset == Dataset::Nyu))
        {
            cfg.n_classes = s.n_classes;
            cfg.feature = s.feature;
            cfg.context_prior = s.context_prior;
            cfg.n_relations = s.n_relations;
        }
        if let Some(v) = hp.n_classes {
            cfg.n_classes = v;
        }
        if let Some(v) = hp.feature {
            cfg.feature = v;
        }
        if let Some(v) = hp.project_scale {
            cfg.project_scale = v;
        }
        if let Some(v) = hp.full_scene_size {
            cfg.full_scene_size = v;
        }
        if let Some(v) = &hp.project_res {
            cfg.project_res = v.clone();
        }
        if let Some(v) = hp.n_relations {
            cfg.n_relations = v;
        }
        if let Some(v) = hp.context_prior {
            cfg.context_prior = v;
        }
        if let Some(b) = shapes.and_then(|s| infer_backbone(s, BACKBONE_PREFIX)) {
            cfg.backbone = b;
        }
        Ok(cfg)
    }

    fn infer_dataset(shapes: &ShapeMap, prefix: &str) -> Option<Dataset> {
        if shapes.contains_key(&format!("{prefix}ssc_head_1_4.conv_classes.weight")) {
            Some(Dataset::Nyu)
        } else if shapes.contains_key(&format!("{prefix}ssc_head.conv_classes.weight")) {
            Some(Dataset::Kitti)
        } else {
            None
        }
    }

    /// The configuration a MonoScene state dict (official key names) implies: dataset,
    /// backbone, feature, classes, CRP and relations from the shapes; scene size, projection
    /// scale and 2D scales from the dataset's preset.
    pub fn infer_from_shapes(shapes: &ShapeMap) -> Result<Self> {
        let p = "net_3d_decoder.";
        let dataset = Self::infer_dataset(shapes, p).ok_or_else(|| {
            // Say what the file holds instead: often no MonoScene weights at all.
            let first = shapes.keys().min().map_or(String::new(), |k| {
                format!(", the first {}", crate::error::prefix(k))
            });
            let mine = shapes
                .keys()
                .filter(|k| k.starts_with("net_rgb.") || k.starts_with(p))
                .count();
            // DataParallel's `module.`, torch.compile's `_orig_mod.`, a wrapper's `model.`.
            let wrapped = shapes
                .keys()
                .filter_map(|k| k.find(".net_3d_decoder.").map(|i| &k[..=i]))
                .next()
                .map_or(String::new(), |w| {
                    format!(
                        "; its keys are under {}: save the network's own state dict",
                        crate::error::prefix(w)
                    )
                });
            Error::Config(format!(
                "the weights hold no MonoScene 3D decoder (no \
                 net_3d_decoder.ssc_head*.conv_classes.weight): {} tensors, {mine} of them \
                 MonoScene's{first}{wrapped}",
                shapes.len()
            ))
        })?;
        let mut cfg = Self::preset(dataset);
        let (head, first) = match dataset {
            Dataset::Nyu => ("ssc_head_1_4", "process_1_4"),
            Dataset::Kitti | Dataset::Kitti360 => ("ssc_head", "process_l1"),
        };
        // A key of another rank than the architecture's keeps the preset's value here, and
        // the shape check of loading names it.
        let dim = |key: String, axis: usize| shapes.get(&key).and_then(|s| s.get(axis)).copied();
        if let Some(n) = dim(format!("{p}{head}.conv_classes.weight"), 0) {
            cfg.n_classes = n;
            // Weights alone do not name the street dataset: 19 classes are KITTI-360's.
            if dataset == Dataset::Kitti && cfg.n_classes == Config::kitti360().n_classes {
                cfg.dataset = Dataset::Kitti360;
            }
        }
        if let Some(f) = dim(format!("{p}{first}.0.main.0.conv1.weight"), 1) {
            cfg.feature = f;
        }
        let rel = |r: usize| format!("{p}CP_mega_voxels.context_prior_logits.{r}.0.weight");
        cfg.context_prior = shapes.contains_key(&rel(0));
        if cfg.context_prior {
            cfg.n_relations = (0..).take_while(|&r| shapes.contains_key(&rel(r))).count();
        }
        if let Some(b) = infer_backbone(shapes, BACKBONE_PREFIX) {
            cfg.backbone = b;
        }
        Ok(cfg)
    }
}

/// Where the network keeps its EfficientNet: the reference's key prefix of the backbone's own
/// state dict (`net_rgb.encoder.original_model.conv_stem.weight`, ...).
pub const BACKBONE_PREFIX: &str = "net_rgb.encoder.original_model.";

/// The EfficientNet variant whose stem width and stage depths match the keys under `prefix`.
pub fn infer_backbone(shapes: &ShapeMap, prefix: &str) -> Option<Backbone> {
    let stem = shapes.get(&format!("{prefix}conv_stem.weight"))?;
    Backbone::ALL.into_iter().find(|&b| {
        let cfg = EfficientNetConfig::from_backbone(b);
        let dw = |s: usize, i: usize| format!("{prefix}blocks.{s}.{i}.conv_dw.weight");
        stem.first() == Some(&cfg.stem_chs())
            && cfg.stages().iter().enumerate().all(|(s, st)| {
                shapes.contains_key(&dw(s, st.repeats - 1))
                    && !shapes.contains_key(&dw(s, st.repeats))
            })
    })
}

/// The MonoScene network (`net_rgb` and `net_3d_decoder`, the reference's key prefixes).
#[derive(Clone, Debug)]
pub struct MonoScene {
    config: Config,
    net_rgb: UNet2d,
    net_3d_decoder: UNet3d,
    flosp: FLoSP,
}

impl MonoScene {
    /// Builds the network with the weights of `vb` (keys `net_rgb....`, `net_3d_decoder....`).
    pub fn new(cfg: &Config, vb: VarBuilder) -> candle_core::Result<Self> {
        cfg.validate().map_err(candle_core::Error::wrap)?;
        let mut enc = EfficientNetConfig::from_backbone(cfg.backbone);
        enc.drop_connect_rate = cfg.drop_connect_rate;
        let net_rgb = UNet2d::new(&enc, cfg.feature, vb.pp("net_rgb"))?;
        let vb3 = vb.pp("net_3d_decoder");
        let net_3d_decoder = match cfg.dataset {
            Dataset::Nyu => UNet3d::Nyu(UNet3dNyu::new(
                cfg.n_classes,
                cfg.feature,
                cfg.full_scene_size,
                cfg.n_relations,
                cfg.context_prior,
                vb3,
            )?),
            Dataset::Kitti | Dataset::Kitti360 => UNet3d::Kitti(UNet3dKitti::new(
                cfg.n_classes,
                cfg.feature,
                cfg.full_scene_size,
                cfg.project_scale,
                cfg.n_relations,
                cfg.context_prior,
                vb3,
            )?),
        };
        Ok(Self {
            config: cfg.clone(),
            net_rgb,
            net_3d_decoder,
            flosp: FLoSP::new(cfg.full_scene_size, cfg.project_scale, cfg.dataset),
        })
    }

    /// Loads a `.safetensors` file or a Lightning `.ckpt` (official key names) onto `device`.
    /// The configuration comes from the file's metadata (converted files), its
    /// hyper-parameters (checkpoints) or, failing both, its key shapes and the dataset's
    /// preset. Every key and shape is checked first; all differences are reported at once.
    pub fn load(path: impl AsRef<Path>, device: &Device) -> Result<Self> {
        let file = WeightFile::open(path)?;
        let cfg = Self::config_of(&file)?;
        Self::load_with_config(file, &cfg, device)
    }

    /// The configuration [`MonoScene::load`] would use for `file`.
    /// It is validated: a file's sizes are not trusted.
    pub fn config_of(file: &WeightFile) -> Result<Config> {
        let cfg = match file.stored_config()? {
            Some(cfg) => cfg,
            None => {
                let shapes = file.shapes();
                // What the file's keys and hyper-parameters cannot describe is the file's fault.
                let in_file = |e: Error| match e {
                    Error::Config(m) => Error::format(file.path(), m),
                    e => e,
                };
                match file.hyper_parameters()? {
                    Some(hp) => {
                        Config::from_hyper_parameters(&hp, Some(&shapes)).map_err(in_file)?
                    }
                    None => Config::infer_from_shapes(&shapes).map_err(in_file)?,
                }
            }
        };
        cfg.validate().map_err(|e| match e {
            Error::Config(m) => Error::format(file.path(), format!("stored configuration: {m}")),
            e => e,
        })?;
        Ok(cfg)
    }

    /// Whether [`MonoScene::config_of`] takes FLoSP's 2D scales (`project_res`) from the
    /// dataset's preset because `file` does not say them (a bare state dict, hyper-parameters
    /// that leave them out): no weight's shape tells them, and a network trained with others
    /// predicts wrong labels with the preset's.
    pub fn project_res_from_preset(file: &WeightFile) -> Result<bool> {
        Ok(file.stored_config()?.is_none()
            && file
                .hyper_parameters()?
                .is_none_or(|hp| hp.project_res.is_none()))
    }

    /// Loads `file` with an explicit configuration.
    pub fn load_with_config(file: WeightFile, cfg: &Config, device: &Device) -> Result<Self> {
        cfg.validate()?;
        file.load_checked(DType::F32, device, |vb| MonoScene::new(cfg, vb))
    }

    /// The configuration.
    pub fn config(&self) -> &Config {
        &self.config
    }

    /// The 2D UNet.
    pub fn net_rgb(&self) -> &UNet2d {
        &self.net_rgb
    }

    /// The 3D UNet.
    pub fn net_3d_decoder(&self) -> &UNet3d {
        &self.net_3d_decoder
    }

    /// Runs the network: `img` (N, 3, H, W) normalised, `projected_pix` (N, V, 2) the pixel
    /// (x, y) of each voxel of the projection grid at `project_scale` in the dataset's voxel
    /// order (any integer or float dtype), `fov_mask` (N, V) non-zero for voxels in view.
    /// (For N = 1 the batch axis of `projected_pix` and `fov_mask` may be omitted.) `train`
    /// selects training mode (BatchNorm batch statistics and running-stat updates); eval mode
    /// is also "no grad": no gradient flows through its BatchNorms (see
    /// [`crate::layers::Norm`]), so its activations are freed as it goes even with variable
    /// weights.
    pub fn forward_t(
        &self,
        img: &Tensor,
        projected_pix: &Tensor,
        fov_mask: &Tensor,
        train: bool,
    ) -> candle_core::Result<Output> {
        let x_rgb = self.forward_2d_t(img, train)?;
        self.forward_3d_t(&x_rgb, projected_pix, fov_mask, train)
    }

    /// The 2D half: the 2D UNet's features at 1:1 .. 1:16 for `img` (N, 3, H, W).
    pub fn forward_2d_t(&self, img: &Tensor, train: bool) -> candle_core::Result<Features2d> {
        let (_, c, _, _) = img
            .dims4()
            .map_err(|_| input_err(format!("img must be (N, 3, H, W), got {:?}", img.dims())))?;
        if c != 3 {
            return Err(input_err(format!(
                "img must have 3 channels, got {:?}",
                img.dims()
            )));
        }
        self.net_rgb.forward_t(img, train)
    }

    /// The 3D half: FLoSP of the 2D features `x_rgb` (summed over `project_res`) and the 3D
    /// UNet. Arguments as [`MonoScene::forward_t`].
    pub fn forward_3d_t(
        &self,
        x_rgb: &Features2d,
        projected_pix: &Tensor,
        fov_mask: &Tensor,
        train: bool,
    ) -> candle_core::Result<Output> {
        let bs = x_rgb.x_1_1.dim(0)?;
        let v = self.config.n_voxels();
        let pix = match projected_pix.rank() {
            2 if bs == 1 => projected_pix.unsqueeze(0)?,
            _ => projected_pix.clone(),
        };
        let mask = match fov_mask.rank() {
            1 if bs == 1 => fov_mask.unsqueeze(0)?,
            _ => fov_mask.clone(),
        };
        if pix.dims() != [bs, v, 2] {
            return Err(input_err(format!(
                "projected_pix must be ({bs}, {v}, 2) for the {:?} grid, got {:?}",
                self.config.projected_grid(),
                projected_pix.dims()
            )));
        }
        if mask.dims() != [bs, v] {
            return Err(input_err(format!(
                "fov_mask must be ({bs}, {v}), got {:?}",
                fov_mask.dims()
            )));
        }
        let mut x3ds = Vec::with_capacity(bs);
        for i in 0..bs {
            // Read to the host once per sample, for every scale and the recomputation.
            let projection = Arc::new(self.flosp.projection(&pix.get(i)?, &mask.get(i)?)?);
            let feats = self
                .config
                .project_res
                .iter()
                .map(|&s| {
                    let x = x_rgb
                        .scale(s)
                        .ok_or_else(|| input_err(format!("no 2D output at scale 1:{s}")))?;
                    recompute::between(&[x], |x| x[0].get(i))
                })
                .collect::<candle_core::Result<Vec<_>>>()?;
            // Checkpointing regions of at most three features each (candle's custom ops take
            // three arguments): the first sums up to three scales, each next one adds up to
            // two to the sum so far.
            let mut x3d: Option<Tensor> = None;
            let mut done = 0;
            while done < feats.len() {
                let take = if x3d.is_none() { 3 } else { 2 }.min(feats.len() - done);
                let scales = self.config.project_res[done..done + take].to_vec();
                let mut inputs: Vec<&Tensor> = x3d.iter().collect();
                inputs.extend(&feats[done..done + take]);
                let (flosp, has_acc) = (self.flosp, x3d.is_some());
                let projection = projection.clone();
                // Named by its scales, so that a memory report tells the regions apart.
                let name = scales
                    .iter()
                    .fold("flosp.scales".to_string(), |n, s| format!("{n}_{s}"));
                x3d = Some(recompute::region1(
                    Level::Both,
                    &name,
                    train,
                    &inputs,
                    move |xs| {
                        let off = usize::from(has_acc);
                        let mut sum: Option<Tensor> = None;
                        for (j, &s) in scales.iter().enumerate() {
                            let p = flosp.forward_projected(&xs[off + j], &projection, s)?;
                            sum = Some(match sum {
                                None => p,
                                Some(acc) => add_act(acc, &[&p], Act::Identity)?,
                            });
                        }
                        let sum = sum.ok_or_else(|| input_err("flosp: no scale"))?;
                        // The sum so far is a term, not the accumulator: it is an input.
                        match has_acc {
                            true => add_act(sum, &[&xs[0]], Act::Identity),
                            false => Ok(sum),
                        }
                    },
                )?);
                done += take;
            }
            x3ds.push(x3d.ok_or_else(|| input_err("project_res is empty"))?);
        }
        let x3d = recompute::between(&x3ds.iter().collect::<Vec<_>>(), |x| Tensor::stack(x, 0))?;
        self.net_3d_decoder.forward_t(&x3d, train)
    }
}

#[cfg(feature = "onnx")]
impl MonoScene {
    /// The network in eval mode as ONNX nodes of `g` (block by block, each beside its
    /// `forward_t`) on the graph inputs `img` (1, 3, H, W) float32, `projected_pix` (V, 2)
    /// int64 and `fov_mask` (V) bool, as [`MonoScene::forward_t`] takes them for one sample.
    /// In float16 graphs the image is cast first; the outputs are in the graph's type.
    pub fn to_onnx(
        &self,
        g: &mut crate::onnx::Graph,
        img: &crate::onnx::Value,
        projected_pix: &crate::onnx::Value,
        fov_mask: &crate::onnx::Value,
    ) -> Result<crate::onnx::Outputs> {
        use crate::onnx::{graph_err, proto::tensor_proto::DataType, FloatType};
        if img.shape.len() != 4 || img.shape[..2] != [1, 3] {
            return Err(graph_err(format!(
                "img must be (1, 3, H, W), got {:?}",
                img.shape
            )));
        }
        let img = match g.float_type() {
            FloatType::F32 => img.clone(),
            FloatType::F16 => g.cast(img, DataType::Float16, "img"),
        };
        let res = &self.config.project_res;
        let feats = self.net_rgb.to_onnx(g, &img, res)?;
        let feats: Vec<_> = feats.into_iter().zip(res.iter().copied()).collect();
        let x3d = self.flosp.to_onnx(g, &feats, projected_pix, fov_mask)?;
        let [gx, gy, gz] = self.config.projected_grid();
        if x3d.shape != [1, self.config.feature, gx, gy, gz] {
            return Err(graph_err(format!(
                "FLoSP gives {:?}, the 3D UNet takes (1, {}, {gx}, {gy}, {gz})",
                x3d.shape, self.config.feature
            )));
        }
        self.net_3d_decoder.to_onnx(g, &x3d)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets_validate_and_describe_the_official_models() {
        let nyu = Config::nyu();
        nyu.validate().unwrap();
        assert_eq!(nyu.projected_grid(), [60, 36, 60]);
        assert_eq!(nyu.n_voxels(), 129_600);
        let kitti = Config::kitti();
        kitti.validate().unwrap();
        assert_eq!(kitti.projected_grid(), [128, 128, 16]);
        assert_eq!(kitti.n_voxels(), 262_144);
    }

    #[test]
    fn invalid_configs_are_rejected_with_a_reason() {
        let bad = |c: Config, what: &str| {
            let e = c.validate().unwrap_err().to_string();
            assert!(e.contains(what), "{e}");
        };
        bad(
            Config {
                project_res: vec![],
                ..Config::nyu()
            },
            "project_res",
        );
        bad(
            Config {
                project_res: vec![1, 3],
                ..Config::nyu()
            },
            "3",
        );
        bad(
            Config {
                feature: 6,
                ..Config::nyu()
            },
            "feature",
        );
        bad(
            Config {
                feature: 10,
                ..Config::kitti()
            },
            "feature",
        );
        Config {
            feature: 12,
            ..Config::kitti()
        }
        .validate()
        .unwrap();
        bad(
            Config {
                full_scene_size: [60, 34, 60],
                ..Config::nyu()
            },
            "divisible",
        );
        bad(
            Config {
                project_scale: 0,
                ..Config::kitti()
            },
            "project_scale",
        );
        bad(
            Config {
                n_relations: 0,
                ..Config::nyu()
            },
            "n_relations",
        );
        bad(
            Config {
                full_scene_size: [4, 4, 4],
                ..Config::nyu()
            },
            "CRP",
        );
        for image_downscale in [0, 16] {
            bad(
                Config {
                    image_downscale,
                    ..Config::nyu()
                },
                "image_downscale",
            );
        }
        // Without the CRP the 1:16 grid may be a single voxel.
        Config {
            full_scene_size: [4, 4, 4],
            context_prior: false,
            ..Config::nyu()
        }
        .validate()
        .unwrap();
    }

    #[test]
    fn config_round_trips_through_json_with_reference_names() {
        let j = serde_json::to_string(&Config::kitti()).unwrap();
        assert!(j.contains("\"kitti\"") && j.contains("\"B7\""), "{j}");
        let back: Config = serde_json::from_str(&j).unwrap();
        assert_eq!(back, Config::kitti());
        // Written before the training scale was recorded: scale 1.
        let old = j.replace(",\"image_downscale\":1", "");
        assert_ne!(old, j);
        assert_eq!(
            serde_json::from_str::<Config>(&old).unwrap(),
            Config::kitti()
        );
        assert_eq!("NYU".parse::<Dataset>().unwrap(), Dataset::Nyu);
        assert_eq!("semantic_kitti".parse::<Dataset>().unwrap(), Dataset::Kitti);
        // The port's hyper-parameter and the command line's preset.
        for name in ["kitti_360", "kitti360", "KITTI-360"] {
            assert_eq!(
                name.parse::<Dataset>().unwrap(),
                Dataset::Kitti360,
                "{name}"
            );
        }
        assert!("scannet".parse::<Dataset>().is_err());
        let k = Config::kitti360();
        assert_eq!((k.n_classes, k.dataset.name()), (19, "kitti_360"));
        assert_eq!(
            Config {
                n_classes: 20,
                dataset: Dataset::Kitti,
                ..k
            },
            Config::kitti()
        );
    }

    #[test]
    fn a_street_head_of_19_classes_is_kitti_360() {
        let mut shapes = ShapeMap::new();
        let head = "net_3d_decoder.ssc_head.conv_classes.weight";
        shapes.insert(head.into(), vec![19, 64, 1, 1, 1]);
        let cfg = Config::infer_from_shapes(&shapes).unwrap();
        assert_eq!((cfg.dataset, cfg.n_classes), (Dataset::Kitti360, 19));
        shapes.insert(head.into(), vec![20, 64, 1, 1, 1]);
        let cfg = Config::infer_from_shapes(&shapes).unwrap();
        assert_eq!((cfg.dataset, cfg.n_classes), (Dataset::Kitti, 20));
    }

    #[test]
    fn weights_of_no_monoscene_are_named_for_what_they_hold() {
        let mut shapes = ShapeMap::new();
        shapes.insert("eval.P_logits".into(), vec![1]);
        shapes.insert("net_rgb.encoder.x".into(), vec![2]);
        let e = Config::infer_from_shapes(&shapes).unwrap_err().to_string();
        assert!(
            e.contains("2 tensors, 1 of them MonoScene's, the first eval.P_logits"),
            "{e}"
        );
    }

    #[test]
    fn hyper_parameters_override_the_preset() {
        let hp = HyperParameters {
            dataset: Some("kitti".into()),
            feature: Some(32),
            project_res: Some(vec![1, 2]),
            context_prior: Some(false),
            ..Default::default()
        };
        let cfg = Config::from_hyper_parameters(&hp, None).unwrap();
        assert_eq!(
            cfg,
            Config {
                feature: 32,
                project_res: vec![1, 2],
                context_prior: false,
                ..Config::kitti()
            }
        );
        assert!(Config::from_hyper_parameters(&HyperParameters::default(), None).is_err());
        // What they leave out, the weights' shapes tell: here the feature and the CRP.
        let mut shapes = ShapeMap::new();
        shapes.insert(
            "net_3d_decoder.ssc_head.conv_classes.weight".into(),
            vec![20, 16, 1, 1, 1],
        );
        shapes.insert(
            "net_3d_decoder.process_l1.0.main.0.conv1.weight".into(),
            vec![16, 16, 1, 1, 1],
        );
        let hp = HyperParameters {
            dataset: Some("kitti".into()),
            n_classes: Some(20),
            ..Default::default()
        };
        let cfg = Config::from_hyper_parameters(&hp, Some(&shapes)).unwrap();
        assert_eq!((cfg.feature, cfg.context_prior), (16, false));
    }

    #[test]
    fn wrapped_keys_are_named_with_their_prefix() {
        let mut shapes = ShapeMap::new();
        shapes.insert(
            "module.net_3d_decoder.ssc_head.conv_classes.weight".into(),
            vec![20, 16, 1, 1, 1],
        );
        let e = Config::infer_from_shapes(&shapes).unwrap_err().to_string();
        assert!(e.contains("under module.: save the network's own"), "{e}");
    }
}
