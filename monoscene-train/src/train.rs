//! One training step of MonoScene (forward in training mode, the switchable losses, backward,
//! AdamW), PyTorch-style weight initialisation, and checkpoints that resume exactly.

use crate::optim::{AdamW, AdamWConfig, MultiStepLr, OptimError};
use candle_core::{DType, Device, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};
use monoscene_data::rng::Rng;
use monoscene_data::Batch;
use monoscene_losses::{LossInputs, Losses};
use monoscene_model::draws::with_sample_keys;
use monoscene_model::ops::{with_precision, Precision};
use monoscene_model::recompute::{self, Checkpointing, Saved, SavedActivations};
use monoscene_model::weights::{
    all_finite, all_finite_together, trainable_vars, SafetensorsFile, ShapeMap, WeightFile,
    CONFIG_METADATA_KEY, TRAINING_STATE_PREFIX,
};
use monoscene_model::{Config, MonoScene};
use std::collections::{BTreeMap, HashMap};
use std::path::Path;

/// Errors of the training pipeline.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    /// A tensor operation failed.
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
    /// Building or loading the model failed.
    #[error(transparent)]
    Model(#[from] monoscene_model::Error),
    /// A loss failed.
    #[error(transparent)]
    Loss(#[from] monoscene_losses::Error),
    /// The optimizer state failed.
    #[error(transparent)]
    Optim(#[from] OptimError),
    /// Reading or preparing a sample failed.
    #[error(transparent)]
    Data(#[from] monoscene_data::DataError),
    /// Writing the configuration into the weights' metadata failed.
    #[error(transparent)]
    Json(#[from] serde_json::Error),
    /// A batch lacks what the enabled losses need, or a file does not fit.
    #[error("{0}")]
    Invalid(String),
    /// The loss or the weights became NaN or infinite (the weights were not saved).
    #[error("{0}")]
    NonFinite(String),
    /// A collective operation of data-parallel training failed (another rank, the transport).
    #[error("data-parallel training: {0}")]
    Dist(#[from] monoscene_model::dist::DistError),
    /// Reading or writing a file failed.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// The cause.
        source: std::io::Error,
    },
}

/// Result of this module.
pub type Result<T> = std::result::Result<T, TrainError>;

/// Replaces the gradients of `vars` by their sum over the ranks of `group` (where there is
/// one; in one all-reduce) divided by `scenes`, the number of scenes of the step on all ranks:
/// the mean gradient per scene. Dividing once, after every sum, keeps the bits of one process
/// whose batch holds the ranks' scenes in rank order ([`Losses::sum_over_scenes`]).
///
/// A variable without a gradient keeps none (the optimizer leaves it alone, as in one
/// process); every rank runs the same network, so the same variables have one. A rank whose
/// gradients differ in number is found first, over the host group (NCCL would not). The host
/// reduction pays for the check since it ships rank 0's count anyway.
///
/// [`Losses::sum_over_scenes`]: monoscene_losses::Losses::sum_over_scenes
fn mean_gradients(
    group: Option<&dyn monoscene_model::dist::Collective>,
    vars: &[Var],
    grads: &mut candle_core::backprop::GradStore,
    scenes: usize,
) -> Result<()> {
    let per_scene = |sum: &Tensor| match scenes {
        0 | 1 => Ok(sum.clone()),
        n => sum / n as f64,
    };
    let with: Vec<&Var> = vars
        .iter()
        .filter(|v| grads.get(v.as_tensor()).is_some())
        .collect();
    let Some(group) = group else {
        for v in with {
            if let Some(g) = grads.get(v.as_tensor()) {
                let mean = per_scene(g)?;
                grads.insert(v.as_tensor(), mean);
            }
        }
        return Ok(());
    };
    let count: usize = with.iter().map(|v| v.as_tensor().elem_count()).sum();
    let mut theirs = (count as u64).to_le_bytes().to_vec();
    group.broadcast(0, &mut theirs)?;
    if theirs != (count as u64).to_le_bytes() {
        return Err(monoscene_model::dist::DistError::Mismatch(format!(
            "rank 0 averages another number of gradient values than this rank's {count}"
        ))
        .into());
    }
    if with.is_empty() {
        return Ok(());
    }
    let mut parts = Vec::with_capacity(with.len());
    for v in &with {
        if let Some(g) = grads.get(v.as_tensor()) {
            parts.push(g.to_dtype(DType::F32)?.flatten_all()?);
        }
    }
    // One reduction of every gradient, on their device (a transport like NCCL keeps it there).
    let sum = group.all_reduce_tensor(&Tensor::cat(&parts, 0)?)?;
    let mean = per_scene(&sum)?;
    let mut at = 0;
    for v in with {
        let t = v.as_tensor();
        let k = t.elem_count();
        let g = mean
            .narrow(0, at, k)?
            .reshape(t.shape())?
            .to_dtype(t.dtype())?;
        at += k;
        grads.insert(t, g);
    }
    Ok(())
}

/// `f` with drop-connect's masks keyed by `batch`'s samples, where the loader gave them keys
/// (else fresh draws).
fn keyed<R>(batch: &Batch, f: impl FnOnce() -> R) -> R {
    match &batch.draw_keys {
        Some(keys) => with_sample_keys(keys, f),
        None => f(),
    }
}

/// How to train.
#[derive(Clone, Debug, PartialEq)]
pub struct TrainOptions {
    /// Optimizer hyper-parameters (`lr` is the base rate of the schedule).
    pub adamw: AdamWConfig,
    /// Epochs at which the learning rate is multiplied by `gamma` (MultiStepLR).
    pub milestones: Vec<usize>,
    /// Learning-rate factor per milestone.
    pub gamma: f64,
    /// Which loss terms to optimise.
    pub losses: Losses,
    /// Class weights of the cross-entropy.
    pub class_weights: Vec<f32>,
    /// Seed of the weight initialisation.
    pub seed: u64,
    /// Which regions the training forward recomputes in the backward pass (activation
    /// checkpointing: less memory, more time; the gradients are the same).
    pub checkpointing: Checkpointing,
    /// The precision of the convolutions in the training step's forward and backward passes
    /// (bf16 products with f32 sums, or f32); the weights, their gradients and the optimizer
    /// state are f32 either way.
    pub precision: Precision,
    /// The precision of the activations that checkpointing keeps at its regions' boundaries
    /// (bf16: half their memory, rounding them and their gradients; see
    /// [`SavedActivations`]). Without checkpointing it changes nothing.
    pub saved: SavedActivations,
}

/// The loss terms of one step, as plain numbers.
#[derive(Clone, Debug, PartialEq)]
pub struct StepLosses {
    /// Each enabled term by name (`ce`, `sem_scal`, `geo_scal`, `frustum`, `relation`).
    pub terms: BTreeMap<String, f64>,
    /// Their sum.
    pub total: f64,
}

impl StepLosses {
    /// Every number divided by `n` (sums over `n` scenes made means).
    fn divided(mut self, n: f64) -> StepLosses {
        self.total /= n;
        for v in self.terms.values_mut() {
            *v /= n;
        }
        self
    }
}

/// Initialises every variable as PyTorch initialises a fresh module, deterministically from
/// `seed`: convolution / linear weights and biases uniform in ±1/sqrt(fan_in) (kaiming-uniform
/// with a = sqrt(5)), BatchNorm weights 1 and biases 0, running means 0 and variances 1.
pub fn init_weights(varmap: &VarMap, seed: u64) -> Result<()> {
    let data = varmap
        .data()
        .lock()
        .map_err(|_| TrainError::Invalid("the variable map is poisoned".into()))?;
    let names: Vec<&String> = {
        let mut n: Vec<&String> = data.keys().collect();
        n.sort();
        n
    };
    let is_bn = |prefix: &str| data.contains_key(&format!("{prefix}.running_mean"));
    // Fan-in of each module prefix, from its weight.
    let fan_in = |prefix: &str| -> Option<usize> {
        let w = data.get(&format!("{prefix}.weight"))?;
        (w.rank() >= 2).then(|| w.dims()[1..].iter().product())
    };
    for (i, name) in names.iter().enumerate() {
        let var = &data[*name];
        let (prefix, leaf) = name.rsplit_once('.').unwrap_or(("", name.as_str()));
        let shape = var.dims().to_vec();
        let n: usize = shape.iter().product();
        let value = if leaf == "running_mean" {
            Tensor::zeros(shape.as_slice(), DType::F32, var.device())?
        } else if leaf == "running_var" {
            Tensor::ones(shape.as_slice(), DType::F32, var.device())?
        } else if is_bn(prefix) {
            let v = if leaf == "weight" { 1.0 } else { 0.0 };
            Tensor::full(v as f32, shape.as_slice(), var.device())?
        } else {
            let fan = if shape.len() >= 2 {
                shape[1..].iter().product::<usize>()
            } else {
                fan_in(prefix).unwrap_or(n)
            };
            let bound = 1.0 / (fan.max(1) as f64).sqrt();
            let mut rng = Rng::derive(seed, i as u64);
            let v: Vec<f32> = (0..n).map(|_| rng.uniform(-bound, bound) as f32).collect();
            Tensor::from_vec(v, shape.as_slice(), var.device())?
        };
        var.set(&value.to_dtype(var.dtype())?)?;
    }
    Ok(())
}

/// Copies the weights of `file` (same state-dict keys) into `varmap`; every variable must be
/// present with its shape (extra keys such as `num_batches_tracked` are ignored).
pub fn load_into(varmap: &VarMap, file: &WeightFile) -> Result<()> {
    load_vars(
        varmap,
        file.path(),
        &file.shapes(),
        |n| Some(n.to_string()),
        |key, dev| file.tensor(key, dev),
    )
}

pub use monoscene_model::BACKBONE_PREFIX;

/// Copies ImageNet weights of the network's EfficientNet into `varmap`: `file` holds the
/// backbone's own state dict, as geffnet and timm write it (`conv_stem.weight`,
/// `blocks.0.0.conv_dw.weight`, ...), whose `classifier.*` is left out. Every variable of the
/// backbone must be there with its shape, and nothing else; the rest of the network keeps its
/// values. The reference starts training from such weights (geffnet's `pretrained=True`).
pub fn load_backbone(varmap: &VarMap, file: &WeightFile) -> Result<()> {
    let shapes: ShapeMap = file
        .shapes()
        .into_iter()
        .filter(|(k, _)| !k.starts_with("classifier."))
        .collect();
    let network = |k: &String| k.starts_with("net_rgb.") || k.starts_with("net_3d_decoder.");
    if shapes.keys().any(network) {
        return Err(TrainError::Invalid(format!(
            "{}: a whole MonoScene network, not a backbone's weights: --init takes it",
            file.path().display()
        )));
    }
    let key = |name: &str| name.strip_prefix(BACKBONE_PREFIX).map(str::to_string);
    load_vars(varmap, file.path(), &shapes, key, |key, dev| {
        file.tensor(key, dev)
    })
}

/// Sets the variables of `varmap` that `key` names a file key for (its name in the file) to
/// the tensor `get` reads from `path`, whose keys and shapes are `shapes`: all of them
/// checked first, then each value for finiteness.
fn load_vars(
    varmap: &VarMap,
    path: &Path,
    shapes: &ShapeMap,
    key: impl Fn(&str) -> Option<String>,
    get: impl Fn(&str, &Device) -> monoscene_model::Result<Tensor>,
) -> Result<()> {
    let data = varmap
        .data()
        .lock()
        .map_err(|_| TrainError::Invalid("the variable map is poisoned".into()))?;
    let vars: Vec<(String, &Var)> = data
        .iter()
        .filter_map(|(name, var)| key(name).map(|k| (k, var)))
        .collect();
    // The same check as loading for inference: every missing, unexpected and mis-shaped key.
    let expected: ShapeMap = vars
        .iter()
        .map(|(k, v)| (k.clone(), v.dims().to_vec()))
        .collect();
    monoscene_model::weights::check_shapes(path, &expected, shapes)?;
    for (name, var) in vars {
        let t = get(&name, var.device())?.to_dtype(var.dtype())?;
        if !all_finite(&t)? {
            return Err(TrainError::NonFinite(format!(
                "{}: tensor {name} has non-finite values (NaN or infinity)",
                path.display()
            )));
        }
        var.set(&t)?;
    }
    Ok(())
}

/// The variables of `varmap` by name, refused (for `path`) if any is NaN or infinite.
fn finite_tensors(varmap: &VarMap, path: &Path) -> Result<Vec<(String, Tensor)>> {
    let data = varmap
        .data()
        .lock()
        .map_err(|_| TrainError::Invalid("the variable map is poisoned".into()))?;
    let tensors: Vec<(String, Tensor)> = data
        .iter()
        .map(|(k, v)| (k.clone(), v.as_tensor().clone()))
        .collect();
    drop(data);
    // One read where all are finite (on a GPU, one copy to the host rather than one each).
    if all_finite_together(tensors.iter().map(|(_, t)| t))? {
        return Ok(tensors);
    }
    for (k, t) in &tensors {
        if !all_finite(t)? {
            return Err(TrainError::NonFinite(format!(
                "{}: not written: variable {k} is NaN or infinite",
                path.display()
            )));
        }
    }
    Ok(tensors)
}

/// Serialises `tensors` with `config` and `extra` in the metadata and writes them to `path`
/// atomically (an unnamed temporary file where the file system has them, then a rename).
fn write_safetensors(
    tensors: Vec<(String, Tensor)>,
    config: &Config,
    extra: &[(&str, String)],
    path: &Path,
) -> Result<()> {
    let mut meta = HashMap::new();
    meta.insert(
        CONFIG_METADATA_KEY.to_string(),
        serde_json::to_string(config)?,
    );
    meta.insert("format".into(), "pt".into());
    for (k, v) in extra {
        meta.insert(k.to_string(), v.clone());
    }
    let bytes = safetensors::serialize(tensors, Some(meta))
        .map_err(|e| TrainError::Invalid(format!("{}: cannot write: {e}", path.display())))?;
    Ok(monoscene_model::weights::write_atomic(path, &bytes)?)
}

/// Writes the variables of `varmap` to a safetensors file with `config` in its metadata,
/// atomically (temporary file, then rename).
pub fn save_weights(varmap: &VarMap, config: &Config, path: &Path) -> Result<()> {
    write_safetensors(finite_tensors(varmap, path)?, config, &[], path)
}

/// Makes candle's own pool (its element-wise ops) park its workers right after each op,
/// unless `CANDLE_BARRIER_POOL_SPIN_LIMIT` is set: a training step's backward runs thousands
/// of small element-wise ops between the convolution kernels (candle adds each gradient into
/// its store), and a worker spinning candle's default 25 000 rounds after each takes a core
/// from those kernels (the demo step 3-14 % faster, six runs each: Zen 3, 2 cores). Call it
/// at the start of `main`, before any thread starts: candle reads the limit once, when its
/// pool starts.
pub fn park_candle_workers() {
    if std::env::var_os("CANDLE_BARRIER_POOL_SPIN_LIMIT").is_none() {
        std::env::set_var("CANDLE_BARRIER_POOL_SPIN_LIMIT", "0");
    }
}

/// A model being trained: its variables, optimizer and schedule.
pub struct Trainer {
    model: MonoScene,
    varmap: VarMap,
    optimizer: AdamW,
    schedule: MultiStepLr,
    options: TrainOptions,
    class_weights: Tensor,
    device: Device,
}

impl Trainer {
    /// A freshly initialised model (or the weights of `init`) ready to train on `device`.
    pub fn new(
        cfg: &Config,
        options: TrainOptions,
        init: Option<&Path>,
        device: &Device,
    ) -> Result<Self> {
        let varmap = VarMap::new();
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, device);
        let model = MonoScene::new(cfg, vb)?;
        init_weights(&varmap, options.seed)?;
        if let Some(path) = init {
            load_into(&varmap, &WeightFile::open(path)?)?;
        }
        let optimizer = AdamW::new(trainable_vars(&varmap), options.adamw)?;
        if options.class_weights.len() != cfg.n_classes {
            return Err(TrainError::Invalid(format!(
                "{} class weights for {} classes",
                options.class_weights.len(),
                cfg.n_classes
            )));
        }
        let class_weights = Tensor::new(options.class_weights.as_slice(), device)?;
        let schedule = MultiStepLr {
            base_lr: options.adamw.lr,
            milestones: options.milestones.clone(),
            gamma: options.gamma,
        };
        Ok(Self {
            model,
            varmap,
            optimizer,
            schedule,
            options,
            class_weights,
            device: device.clone(),
        })
    }

    /// The model (its weights are the trainer's variables).
    pub fn model(&self) -> &MonoScene {
        &self.model
    }

    /// The learning rate of the next step.
    pub fn lr(&self) -> f64 {
        self.optimizer.lr()
    }

    /// Applies the schedule for `epoch`.
    pub fn start_epoch(&mut self, epoch: usize) {
        self.optimizer.set_lr(self.schedule.lr_at(epoch));
    }

    /// The batch's voxel projection and FOV mask at the model's projection scale.
    fn projection<'a>(&self, batch: &'a Batch) -> Result<(&'a Tensor, &'a Tensor)> {
        let scale = self.model.config().project_scale;
        let missing =
            |what: &str| TrainError::Invalid(format!("batch has no {what} at scale {scale}"));
        let pix = batch
            .projected_pix(scale)
            .ok_or_else(|| missing("projected pixels"))?;
        let fov = batch.fov_mask(scale).ok_or_else(|| missing("FOV mask"))?;
        Ok((pix, fov))
    }

    /// The enabled loss terms of the model's training-mode forward on `batch`, each the mean
    /// over its scenes, as tensors and as numbers.
    pub fn losses(&self, batch: &Batch) -> Result<(monoscene_losses::LossTerms, StepLosses)> {
        let scenes = batch.img.dim(0)?;
        let (sums, numbers) = self.scene_losses(batch)?;
        Ok((sums.divided(scenes)?, numbers.divided(scenes as f64)))
    }

    /// The enabled loss terms of the model's training-mode forward on `batch`, each summed
    /// over its scenes in scene order ([`monoscene_losses::Losses::sum_over_scenes`]), as
    /// tensors and as numbers.
    fn scene_losses(&self, batch: &Batch) -> Result<(monoscene_losses::LossTerms, StepLosses)> {
        let (pix, fov) = self.projection(batch)?;
        let out = recompute::with_saved(self.options.saved, || {
            recompute::with_mode(self.options.checkpointing, || {
                keyed(batch, || self.model.forward_t(&batch.img, pix, fov, true))
            })
        })?;
        let target = batch
            .target
            .as_ref()
            .ok_or_else(|| TrainError::Invalid("training batch without labels".into()))?;
        let l = self.options.losses;
        let masks = match l.frustum {
            true => Some(
                batch
                    .frustum_masks()?
                    .ok_or_else(|| TrainError::Invalid("batch has no frustums".into()))?,
            ),
            false => None,
        };
        let p_logits = if l.relation {
            out.p_logits.as_ref()
        } else {
            None
        };
        if l.relation && (p_logits.is_none() || batch.cp_matrices.is_none()) {
            return Err(TrainError::Invalid(
                "the relation loss needs the CRP and the batch's relation matrices".into(),
            ));
        }
        let terms = l.sum_over_scenes(&LossInputs {
            logits: &out.ssc_logit,
            target,
            class_weights: Some(&self.class_weights),
            frustum_masks: masks.as_ref(),
            frustum_class_counts: batch.frustums_class_dists.as_ref(),
            p_logits,
            cp_matrices: batch.cp_matrices.as_ref(),
        })?;
        let scalar =
            |t: &Tensor| -> Result<f64> { Ok(t.to_dtype(DType::F64)?.to_scalar::<f64>()?) };
        let mut named = BTreeMap::new();
        for (name, t) in terms.named() {
            named.insert(name.to_string(), scalar(t)?);
        }
        let total = scalar(&terms.total)?;
        // A diverged run stops here, before its weights reach a checkpoint (the last one
        // written stays the last good one).
        if !total.is_finite() {
            return Err(TrainError::NonFinite(format!(
                "the loss is {total} at this step: training diverged (a lower learning rate?); \
                 the weights were not updated ({named:?})"
            )));
        }
        Ok((
            terms,
            StepLosses {
                terms: named,
                total,
            },
        ))
    }

    /// What the training forward of `batch` keeps for the backward pass, by region (the
    /// largest first; see [`recompute::report`]). Nothing changes: no weight, no statistic.
    pub fn memory_report(&self, batch: &Batch) -> Result<Vec<Saved>> {
        let (pix, fov) = self.projection(batch)?;
        let (_, saved) = recompute::report(|| {
            keyed(batch, || self.model.forward_t(&batch.img, pix, fov, true))
        })?;
        Ok(saved)
    }

    /// The L2 norm of each trainable variable's gradient of `batch`'s mean loss per scene, by
    /// name in order: what a step hands to AdamW. Nothing is updated but batch norm's running
    /// statistics, as by any training forward.
    pub fn gradient_norms(&self, batch: &Batch) -> Result<Vec<(String, f64)>> {
        let precision = self.options.precision;
        let (terms, _) = with_precision(precision, || self.losses(batch))?;
        let grads = with_precision(precision, || recompute::backward(&terms.total))?;
        let mut named = trainable_vars(&self.varmap);
        named.sort_by(|a, b| a.0.cmp(&b.0));
        if named.is_empty() {
            return Ok(Vec::new());
        }
        let squares = named
            .iter()
            .map(|(_, v)| match grads.get(v.as_tensor()) {
                Some(g) => g.to_dtype(DType::F32)?.sqr()?.sum_all(),
                None => Tensor::zeros((), DType::F32, &self.device),
            })
            .collect::<candle_core::Result<Vec<_>>>()?;
        // One read for all of them.
        let squares: Vec<f32> = Tensor::stack(&squares, 0)?.to_vec1()?;
        Ok(named
            .into_iter()
            .zip(squares)
            .map(|((k, _), s)| (k, f64::from(s).sqrt()))
            .collect())
    }

    /// One optimisation step on `batch`; returns the losses before the update.
    pub fn step(&mut self, batch: &Batch) -> Result<StepLosses> {
        self.step_accumulated(std::slice::from_ref(batch))
    }

    /// One optimisation step on the mean loss per scene of `batches` (gradient accumulation:
    /// the gradients of each batch's summed loss are summed, over the batches and the ranks,
    /// then divided by the number of scenes, before the one update; batch norm sees each batch
    /// alone, unlike the reference's batch norm synchronised over its GPUs: a batch of 4
    /// matches that). Returns the mean losses per scene before the
    /// update.
    pub fn step_accumulated(&mut self, batches: &[Batch]) -> Result<StepLosses> {
        let k = batches.len();
        if k == 0 {
            return Err(TrainError::Invalid(
                "a step needs at least one batch".into(),
            ));
        }
        let vars: Vec<Var> = trainable_vars(&self.varmap)
            .into_iter()
            .map(|(_, v)| v)
            .collect();
        let mut sums: Vec<Option<Tensor>> = vec![None; vars.len()];
        // The losses summed over every scene of the step, and how many scenes.
        let mut total = StepLosses {
            terms: BTreeMap::new(),
            total: 0.0,
        };
        let mut scenes = 0;
        let mut last = None;
        for batch in batches {
            let (terms, losses) =
                with_precision(self.options.precision, || self.scene_losses(batch))?;
            scenes += batch.img.dim(0)?;
            // The sum's gradients, divided by the number of scenes once all are summed.
            // The recomputed regions' forwards run inside the backward pass, so in its scope.
            let grads =
                with_precision(self.options.precision, || recompute::backward(&terms.total))?;
            if k > 1 {
                for (sum, v) in sums.iter_mut().zip(&vars) {
                    if let Some(g) = grads.get(v.as_tensor()) {
                        *sum = Some(match sum.take() {
                            None => g.clone(),
                            Some(a) => (a + g)?,
                        });
                    }
                }
            }
            for (name, v) in losses.terms {
                *total.terms.entry(name).or_insert(0.0) += v;
            }
            total.total += losses.total;
            last = Some(grads);
        }
        let Some(mut grads) = last else {
            return Err(TrainError::Invalid(
                "a step needs at least one batch".into(),
            ));
        };
        for (sum, v) in sums.into_iter().zip(&vars) {
            if let Some(g) = sum {
                grads.insert(v.as_tensor(), g);
            }
        }
        let group = monoscene_model::dist::current();
        let ranks = group.as_ref().map_or(1, |g| g.size());
        mean_gradients(group.as_deref(), &vars, &mut grads, scenes * ranks)?;
        if let Some(group) = &group {
            // What is logged: the losses of every rank's scenes, summed in f32 in rank order
            // as one process sums its scenes' (the same bits, for ranks of one scene each).
            let mut l: Vec<f32> = std::iter::once(total.total)
                .chain(total.terms.values().copied())
                .map(|v| v as f32)
                .collect();
            group.all_reduce_f32(&mut l)?;
            total.total = l[0] as f64;
            for (v, s) in total.terms.values_mut().zip(&l[1..]) {
                *v = *s as f64;
            }
        }
        self.optimizer.step(&grads)?;
        if !self.optimizer.weights_finite()? {
            return Err(TrainError::NonFinite(
                "an update made weights NaN or infinite: training diverged (a lower \
                 learning rate?); nothing of this step was saved"
                    .into(),
            ));
        }
        Ok(total.divided((scenes * ranks) as f64))
    }

    /// Makes every rank of this thread's data-parallel group ([`monoscene_model::dist`]) hold
    /// rank 0's weights (and optimizer state none has yet): the start of a run on many ranks.
    /// Without a group, nothing to do.
    pub fn broadcast_weights(&self) -> Result<()> {
        let Some(group) = monoscene_model::dist::current() else {
            return Ok(());
        };
        let all = {
            let data = self
                .varmap
                .data()
                .lock()
                .map_err(|_| TrainError::Invalid("the weights' lock is poisoned".into()))?;
            let mut all: Vec<(String, Var)> =
                data.iter().map(|(k, v)| (k.clone(), v.clone())).collect();
            all.sort_by(|a, b| a.0.cmp(&b.0));
            all
        };
        // One broadcast of every value (little-endian f32), each variable its slice of it.
        let mut bytes: Vec<u8> = Vec::new();
        for (_, v) in &all {
            let values = v
                .as_tensor()
                .to_dtype(DType::F32)?
                .flatten_all()?
                .to_vec1::<f32>()?;
            bytes.extend(values.iter().flat_map(|x| x.to_le_bytes()));
        }
        let len = bytes.len();
        group.broadcast(0, &mut bytes)?;
        if bytes.len() != len {
            return Err(monoscene_model::dist::DistError::Mismatch(format!(
                "rank 0 holds {} weight values, this rank {}",
                bytes.len() / 4,
                len / 4
            ))
            .into());
        }
        let mut at = 0;
        for (_, v) in all {
            let t = v.as_tensor();
            let n = 4 * t.elem_count();
            let values: Vec<f32> = bytes[at..at + n]
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect();
            at += n;
            v.set(&Tensor::from_vec(values, t.shape(), t.device())?.to_dtype(t.dtype())?)?;
        }
        Ok(())
    }

    /// Writes everything a resumed run needs into the one file `path`, atomically: the
    /// weights under their names with the network's configuration, the optimizer's state
    /// under [`TRAINING_STATE_PREFIX`], and `extra` metadata (the loop's position). One file
    /// is one unit: after a kill or a full disk at any instant, `path` is the previous
    /// checkpoint or this one, never a mix.
    pub fn save_checkpoint(&self, path: &Path, extra: &[(&str, String)]) -> Result<()> {
        let mut tensors = finite_tensors(&self.varmap, path)?;
        tensors.extend(
            self.optimizer
                .state_tensors()?
                .into_iter()
                .map(|(k, t)| (format!("{TRAINING_STATE_PREFIX}{k}"), t)),
        );
        write_safetensors(tensors, self.model.config(), extra, path)
    }

    /// Restores the weights and optimizer state of a checkpoint written by
    /// [`Trainer::save_checkpoint`]; one written for another network is refused.
    pub fn restore_checkpoint(&mut self, file: &SafetensorsFile) -> Result<()> {
        let path = file.path();
        let stored = match file.metadata().get(CONFIG_METADATA_KEY) {
            Some(j) => serde_json::from_str::<Config>(j).ok(),
            None => None,
        };
        if stored.as_ref() != Some(self.model.config()) {
            return Err(TrainError::Invalid(format!(
                "{}: not a checkpoint of the network the run's settings describe",
                path.display()
            )));
        }
        let weights: ShapeMap = file
            .shapes()
            .into_iter()
            .filter(|(k, _)| !k.starts_with(TRAINING_STATE_PREFIX))
            .collect();
        load_vars(
            &self.varmap,
            path,
            &weights,
            |n| Some(n.to_string()),
            |name, dev| file.tensor(name, dev),
        )?;
        self.optimizer.restore_from(file, TRAINING_STATE_PREFIX)?;
        Ok(())
    }

    /// Sets the backbone to the ImageNet weights of `file` ([`load_backbone`]), before the
    /// first step.
    pub fn load_backbone(&mut self, file: &WeightFile) -> Result<()> {
        load_backbone(&self.varmap, file)
    }

    /// The device the trainer runs on.
    pub fn device(&self) -> &Device {
        &self.device
    }

    /// The optimizer (its state, for inspection).
    pub fn optimizer(&self) -> &AdamW {
        &self.optimizer
    }
}

/// Writes the current weights of `trainer` (with its config) to `path`, atomically.
pub fn save_weights_of(trainer: &Trainer, path: &Path) -> Result<()> {
    save_weights(&trainer.varmap, trainer.model.config(), path)
}
