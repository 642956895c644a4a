//! Weights: memory-mapped safetensors files and Lightning `.ckpt` checkpoints with the
//! reference's state-dict key names, one-error key/shape checks against the model, conversion
//! of checkpoints to safetensors, and the fixtures' synthetic weights.
//!
//! Loading copies each tensor once, out of the memory map.

pub mod ckpt;
pub mod pickle;
mod synthetic;

pub use ckpt::Checkpoint;
pub use synthetic::{
    fnv1a64, synthetic_tensor, synthetic_values, synthetic_var_builder, synthetic_varmap,
    SyntheticBackend,
};

use crate::error::{Error, Result};
use candle_core::{DType, Device, Shape, Tensor, Var};
use candle_nn::{var_builder::SimpleBackend, VarBuilder, VarMap};
use memmap2::Mmap;
use pickle::Value;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::borrow::Cow;
use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use std::sync::Mutex;

/// State-dict keys and shapes.
pub type ShapeMap = BTreeMap<String, Vec<usize>>;

/// Records the key and shape of every tensor a constructor requests (handing it zero-strided
/// zeros, so nothing is allocated or read).
struct Recorder(std::sync::Arc<Mutex<ShapeMap>>);

impl SimpleBackend for Recorder {
    fn get(
        &self,
        s: Shape,
        name: &str,
        _: candle_nn::Init,
        dtype: DType,
        dev: &Device,
    ) -> candle_core::Result<Tensor> {
        if let Ok(mut m) = self.0.lock() {
            m.insert(name.to_string(), s.dims().to_vec());
        }
        Tensor::zeros((), dtype, dev)?.broadcast_as(s)
    }

    fn get_unchecked(&self, name: &str, _: DType, _: &Device) -> candle_core::Result<Tensor> {
        candle_core::bail!("shape recording needs a shape for {name}")
    }

    fn contains_tensor(&self, _: &str) -> bool {
        true
    }
}

/// The state-dict keys and shapes the model built by `build` reads (BatchNorm's
/// `num_batches_tracked` is not read).
pub fn expected_shapes<T>(
    build: impl FnOnce(VarBuilder<'static>) -> candle_core::Result<T>,
) -> Result<ShapeMap> {
    let map = std::sync::Arc::new(Mutex::new(ShapeMap::new()));
    let vb = VarBuilder::from_backend(Box::new(Recorder(map.clone())), DType::F32, Device::Cpu);
    build(vb)?;
    let shapes = map
        .lock()
        .map_err(|_| Error::Config("shape recorder poisoned".into()))?
        .clone();
    Ok(shapes)
}

/// Compares the model's `expected` keys and shapes with those `found` in `source`; lists
/// every missing, unexpected and mis-shaped key in one [`Error::KeyMismatch`]. BatchNorm's
/// `num_batches_tracked` (which the model does not read) may be present or not, but only
/// beside a BatchNorm's `running_mean` and as a single value (`[]` or `[1]`): a file's every
/// key is then one the architecture can mean, of a size it can mean.
pub fn check_shapes(source: &Path, expected: &ShapeMap, found: &ShapeMap) -> Result<()> {
    const COUNTER: &str = "num_batches_tracked";
    let mut missing = Vec::new();
    let mut mismatched = Vec::new();
    for (k, e) in expected.iter().filter(|(k, _)| !k.ends_with(COUNTER)) {
        match found.get(k) {
            None => missing.push((k.clone(), e.clone())),
            Some(f) if f != e => mismatched.push((k.clone(), e.clone(), f.clone())),
            Some(_) => {}
        }
    }
    let mut unexpected = Vec::new();
    for (k, f) in found {
        let counter = k
            .strip_suffix(COUNTER)
            .is_some_and(|layer| expected.contains_key(&format!("{layer}running_mean")));
        if counter && (f.len() > 1 || f.iter().any(|&d| d != 1)) {
            return Err(Error::format(
                source,
                format!(
                    "{}: a batch-norm counter is one value, this one has shape {}",
                    crate::error::prefix(k),
                    crate::error::brief(f)
                ),
            ));
        } else if !counter && !expected.contains_key(k) {
            unexpected.push(k.clone());
        }
    }
    if missing.is_empty() && unexpected.is_empty() && mismatched.is_empty() {
        Ok(())
    } else {
        Err(Error::KeyMismatch {
            path: source.to_path_buf(),
            missing,
            unexpected,
            mismatched,
        })
    }
}

/// The variables of `varmap` an optimiser should update, with their keys, in key order: all
/// but BatchNorm running statistics (which training-mode forwards update themselves).
pub fn trainable_vars(varmap: &VarMap) -> Vec<(String, Var)> {
    let Ok(data) = varmap.data().lock() else {
        return Vec::new();
    };
    let mut named: Vec<(String, Var)> = data
        .iter()
        .filter(|(k, _)| !k.ends_with("running_mean") && !k.ends_with("running_var"))
        .map(|(k, v)| (k.clone(), v.clone()))
        .collect();
    named.sort_by(|a, b| a.0.cmp(&b.0));
    named
}

fn st_dtype(d: safetensors::Dtype) -> Option<DType> {
    use safetensors::Dtype as S;
    Some(match d {
        S::F32 => DType::F32,
        S::F64 => DType::F64,
        S::F16 => DType::F16,
        S::BF16 => DType::BF16,
        S::I64 => DType::I64,
        S::I32 => DType::I32,
        S::I16 => DType::I16,
        S::U32 => DType::U32,
        S::U8 | S::BOOL => DType::U8,
        _ => return None,
    })
}

fn to_st_dtype(d: DType) -> Option<safetensors::Dtype> {
    use safetensors::Dtype as S;
    Some(match d {
        DType::F32 => S::F32,
        DType::F64 => S::F64,
        DType::F16 => S::F16,
        DType::BF16 => S::BF16,
        DType::I64 => S::I64,
        DType::I32 => S::I32,
        DType::I16 => S::I16,
        DType::U32 => S::U32,
        DType::U8 => S::U8,
        _ => return None,
    })
}

/// A memory-mapped safetensors file.
pub struct SafetensorsFile {
    path: PathBuf,
    mmap: Mmap,
    data_start: usize,
    tensors: HashMap<String, (DType, Vec<usize>, usize, usize)>,
    metadata: HashMap<String, String>,
}

impl std::fmt::Debug for SafetensorsFile {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SafetensorsFile")
            .field("path", &self.path)
            .field("tensors", &self.tensors.len())
            .finish()
    }
}

impl SafetensorsFile {
    /// Maps `path` and reads its header.
    pub fn open(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref().to_path_buf();
        let file = monoscene_data::error::open_regular(&path)?;
        // SAFETY: read-only map; the file must not be truncated while it is open.
        let mmap = unsafe { Mmap::map(&file) }.map_err(|e| Error::io(&path, e))?;
        let (n, meta) = safetensors::SafeTensors::read_metadata(&mmap).map_err(|e| {
            let e = crate::error::prefix(&e.to_string());
            Error::format(&path, format!("not a safetensors file: {e}"))
        })?;
        let data_start = 8 + n;
        let mut tensors = HashMap::new();
        for (name, info) in meta.tensors() {
            let dtype = st_dtype(info.dtype).ok_or_else(|| {
                Error::format(
                    &path,
                    format!(
                        "tensor {}: unsupported dtype {:?}",
                        crate::error::prefix(&name),
                        info.dtype
                    ),
                )
            })?;
            let (a, b) = info.data_offsets;
            if data_start + b > mmap.len() {
                return Err(Error::format(
                    &path,
                    format!(
                        "tensor {} lies outside the file",
                        crate::error::prefix(&name)
                    ),
                ));
            }
            tensors.insert(name, (dtype, info.shape.clone(), a, b));
        }
        let metadata = meta.metadata().clone().unwrap_or_default();
        Ok(Self {
            path,
            mmap,
            data_start,
            tensors,
            metadata,
        })
    }

    /// The file.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The header's `__metadata__`.
    pub fn metadata(&self) -> &HashMap<String, String> {
        &self.metadata
    }

    /// Keys and shapes.
    pub fn shapes(&self) -> ShapeMap {
        self.tensors
            .iter()
            .map(|(k, (_, s, _, _))| (k.clone(), s.clone()))
            .collect()
    }

    /// The bytes, dtype and shape of tensor `key`.
    pub fn tensor_bytes(&self, key: &str) -> Result<(&[u8], DType, &[usize])> {
        let (dtype, shape, a, b) = self
            .tensors
            .get(key)
            .ok_or_else(|| Error::format(&self.path, format!("no tensor {key}")))?;
        Ok((
            &self.mmap[self.data_start + a..self.data_start + b],
            *dtype,
            shape.as_slice(),
        ))
    }

    /// Loads tensor `key` (one copy out of the map).
    pub fn tensor(&self, key: &str, device: &Device) -> Result<Tensor> {
        let (bytes, dtype, shape) = self.tensor_bytes(key)?;
        Ok(Tensor::from_raw_buffer(bytes, dtype, shape, device)?)
    }
}

/// `t` as `dtype` if it has the shape `s` the model expects (a [`SimpleBackend::get`] of a file).
pub(crate) fn shape_checked(
    path: &Path,
    name: &str,
    t: Tensor,
    s: &Shape,
    dtype: DType,
) -> candle_core::Result<Tensor> {
    check_shape(path, name, &t, s)?;
    let t = t.to_dtype(dtype)?;
    if !all_finite(&t)? {
        candle_core::bail!(
            "{}: tensor {name} has non-finite values (NaN or infinity)",
            path.display()
        )
    }
    Ok(t)
}

/// Refuses tensor `name` of `path` when its shape is not the model's `s`.
fn check_shape(path: &Path, name: &str, t: &Tensor, s: &Shape) -> candle_core::Result<()> {
    if t.shape() != s {
        candle_core::bail!(
            "{}: tensor {name} has shape {:?}, the model expects {:?}",
            path.display(),
            t.dims(),
            s.dims()
        )
    }
    Ok(())
}

/// Tensors read, converted and checked by [`WeightFile::load_checked`], handed to the build
/// by name.
struct Loaded {
    path: PathBuf,
    tensors: HashMap<String, Tensor>,
}

impl SimpleBackend for Loaded {
    fn get(
        &self,
        s: Shape,
        name: &str,
        _: candle_nn::Init,
        dtype: DType,
        dev: &Device,
    ) -> candle_core::Result<Tensor> {
        let t = self.get_unchecked(name, dtype, dev)?;
        check_shape(&self.path, name, &t, &s)?;
        Ok(t)
    }

    fn get_unchecked(&self, name: &str, dtype: DType, _: &Device) -> candle_core::Result<Tensor> {
        match self.tensors.get(name) {
            Some(t) => t.to_dtype(dtype),
            None => candle_core::bail!(
                "{}: tensor {} is not one the model's shapes named",
                self.path.display(),
                crate::error::prefix(name)
            ),
        }
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.tensors.contains_key(name)
    }
}

/// Whether every value of the float tensor `t` is finite (integer tensors always are).
pub fn all_finite(t: &Tensor) -> candle_core::Result<bool> {
    if !t.dtype().is_float() {
        return Ok(true);
    }
    let (storage, layout) = t.storage_and_layout();
    if let (candle_core::Storage::Cpu(candle_core::CpuStorage::F32(v)), Some((a, b))) =
        (&*storage, layout.contiguous_offsets())
    {
        return Ok(v[a..b]
            .par_chunks(1 << 16)
            .all(|c| c.iter().all(|x| x.is_finite())));
    }
    drop(storage);
    let v = t
        .to_device(&Device::Cpu)?
        .to_dtype(DType::F32)?
        .flatten_all()?
        .to_vec1::<f32>()?;
    Ok(v.iter().all(|x| x.is_finite()))
}

/// Whether every value of all `tensors` is finite, as [`all_finite`] of each, with one read
/// for all the tensors whose ops are compositions (a GPU's): the sum of `x * 0` over them,
/// NaN exactly where a value is not finite, instead of each tensor copied to the host.
pub fn all_finite_together<'a>(
    tensors: impl IntoIterator<Item = &'a Tensor>,
) -> candle_core::Result<bool> {
    let mut sum: Option<Tensor> = None;
    for t in tensors {
        if crate::ops::kernels_on(t.device()) || !t.dtype().is_float() {
            if !all_finite(t)? {
                return Ok(false);
            }
            continue;
        }
        let s = t.affine(0.0, 0.0)?.sum_all()?.to_dtype(DType::F32)?;
        sum = Some(match sum {
            None => s,
            Some(acc) => (acc + s)?,
        });
    }
    match sum {
        None => Ok(true),
        Some(s) => Ok(s.to_scalar::<f32>()?.is_finite()),
    }
}

impl SimpleBackend for SafetensorsFile {
    fn get(
        &self,
        s: Shape,
        name: &str,
        _: candle_nn::Init,
        dtype: DType,
        dev: &Device,
    ) -> candle_core::Result<Tensor> {
        let t = self.tensor(name, dev).map_err(candle_core::Error::wrap)?;
        shape_checked(&self.path, name, t, &s, dtype)
    }

    fn get_unchecked(&self, name: &str, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
        self.tensor(name, dev)
            .map_err(candle_core::Error::wrap)?
            .to_dtype(dtype)
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.tensors.contains_key(name)
    }
}

/// The `hyper_parameters` of a MonoScene Lightning checkpoint (every field optional).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct HyperParameters {
    /// Number of classes.
    pub n_classes: Option<usize>,
    /// Class names.
    pub class_names: Option<Vec<String>>,
    /// 3D feature channels.
    pub feature: Option<usize>,
    /// Training class weights.
    pub class_weights: Option<Vec<f32>>,
    /// 3D scale of the projection.
    pub project_scale: Option<usize>,
    /// Output scene size.
    pub full_scene_size: Option<[usize; 3]>,
    /// `"NYU"` or `"kitti"`.
    pub dataset: Option<String>,
    /// CRP relations.
    pub n_relations: Option<usize>,
    /// CRP on.
    pub context_prior: Option<bool>,
    /// Frustum proportion loss on.
    pub fp_loss: Option<bool>,
    /// 2D scales projected by FLoSP.
    pub project_res: Option<Vec<usize>>,
    /// Frustums per image side for the frustum loss.
    pub frustum_size: Option<usize>,
    /// Relation loss on.
    pub relation_loss: Option<bool>,
    /// Cross-entropy loss on.
    #[serde(rename = "CE_ssc_loss")]
    pub ce_ssc_loss: Option<bool>,
    /// Geometric scene-class affinity loss on.
    pub geo_scal_loss: Option<bool>,
    /// Semantic scene-class affinity loss on.
    pub sem_scal_loss: Option<bool>,
    /// Learning rate.
    pub lr: Option<f64>,
    /// Weight decay.
    pub weight_decay: Option<f64>,
}

impl HyperParameters {
    /// Reads the fields from an unpickled `hyper_parameters` value; `ckpt` resolves tensor
    /// values (the class weights).
    pub fn from_value(v: &Value, ckpt: Option<&Checkpoint>) -> Result<Self> {
        let path = ckpt.map(|c| c.path().to_path_buf()).unwrap_or_default();
        // An OmegaConf config (Hydra's) as the dict it holds.
        let plain = v.as_plain();
        let v = &*plain;
        // An object of another kind would read as holding nothing, and every field would
        // come from the preset unseen; so would an OmegaConf config not read as plain data.
        if let Value::Object { class, items, .. } = v {
            if let (Value::Global { module, name }, true) = (&**class, items.is_empty()) {
                if !pickle::builds_data(module, name) || module.starts_with("omegaconf") {
                    return Err(Error::format(
                        &path,
                        format!(
                            "hyper_parameters is a {} object, which is not read (a dict, \
                             Lightning's AttributeDict, an argparse Namespace or an OmegaConf \
                             DictConfig is)",
                            v.class_name().unwrap_or_default()
                        ),
                    ));
                }
            }
        }
        // Each field as plain data: an OmegaConf ListConfig or a numpy value as what it holds.
        let get = |k: &str| v.get(k).map(|x| interpolated(v, x.as_plain()));
        let bad = |k: &str, v: &Value| {
            let what = match v.class_name() {
                Some(class) => format!("a {class} object"),
                None => v.brief(),
            };
            Error::format(
                &path,
                format!("hyper_parameters.{k} has an unexpected value: {what}"),
            )
        };
        let uint = |k: &str| -> Result<Option<usize>> {
            match get(k).as_deref() {
                None | Some(Value::None) => Ok(None),
                Some(x) => match x.as_i64() {
                    Some(i) if i >= 0 => Ok(Some(i as usize)),
                    _ => Err(bad(k, x)),
                },
            }
        };
        let boolean = |k: &str| -> Result<Option<bool>> {
            match get(k).as_deref() {
                None | Some(Value::None) => Ok(None),
                Some(x) => x.as_bool().map(Some).ok_or_else(|| bad(k, x)),
            }
        };
        let float = |k: &str| -> Result<Option<f64>> {
            match get(k).as_deref() {
                None | Some(Value::None) => Ok(None),
                Some(x) => x.as_f64().map(Some).ok_or_else(|| bad(k, x)),
            }
        };
        let uints = |k: &str| -> Result<Option<Vec<usize>>> {
            match get(k).as_deref() {
                None | Some(Value::None) => Ok(None),
                Some(x) => {
                    let seq = x.as_seq().ok_or_else(|| bad(k, x))?;
                    seq.iter()
                        .map(|e| match e {
                            Value::Str(s) => s.trim().parse::<usize>().map_err(|_| bad(k, x)),
                            e => match e.as_i64() {
                                Some(i) if i >= 0 => Ok(i as usize),
                                _ => Err(bad(k, x)),
                            },
                        })
                        .collect::<Result<Vec<_>>>()
                        .map(Some)
                }
            }
        };
        let full_scene_size = match uints("full_scene_size")? {
            None => None,
            Some(s) if s.len() == 3 => Some([s[0], s[1], s[2]]),
            Some(_) => {
                return Err(bad(
                    "full_scene_size",
                    get("full_scene_size").as_deref().unwrap_or(&Value::None),
                ))
            }
        };
        let class_names = match get("class_names").as_deref() {
            None | Some(Value::None) => None,
            Some(x) => Some(
                x.as_seq()
                    .ok_or_else(|| bad("class_names", x))?
                    .iter()
                    .map(|e| {
                        e.as_str()
                            .map(str::to_string)
                            .ok_or_else(|| bad("class_names", x))
                    })
                    .collect::<Result<Vec<_>>>()?,
            ),
        };
        let class_weights = match get("class_weights").as_deref() {
            None | Some(Value::None) => None,
            // One weight per class: a longer tensor is no class weighting (and its layout
            // could ask for gigabytes).
            Some(Value::Tensor(t))
                if t.shape
                    .iter()
                    .try_fold(1usize, |n, &d| n.checked_mul(d))
                    .is_none_or(|n| n > crate::limits::MAX_CLASSES) =>
            {
                return Err(Error::format(
                    &path,
                    format!(
                        "hyper_parameters.class_weights has shape {}, more than one weight per class",
                        crate::error::brief(&t.shape)
                    ),
                ))
            }
            Some(Value::Tensor(t)) => match ckpt {
                Some(c) => Some(
                    c.load_ref(t, &Device::Cpu)?
                        .to_dtype(DType::F32)?
                        .flatten_all()?
                        .to_vec1::<f32>()?,
                ),
                None => None,
            },
            Some(x) => Some(
                x.as_seq()
                    .ok_or_else(|| bad("class_weights", x))?
                    .iter()
                    .map(|e| {
                        e.as_f64()
                            .map(|f| f as f32)
                            .ok_or_else(|| bad("class_weights", x))
                    })
                    .collect::<Result<Vec<_>>>()?,
            ),
        };
        let dataset = match get("dataset").as_deref() {
            None | Some(Value::None) => None,
            Some(x) => Some(x.as_str().ok_or_else(|| bad("dataset", x))?.to_string()),
        };
        Ok(Self {
            n_classes: uint("n_classes")?,
            class_names,
            feature: uint("feature")?,
            class_weights,
            project_scale: uint("project_scale")?,
            full_scene_size,
            dataset,
            n_relations: uint("n_relations")?,
            context_prior: boolean("context_prior")?,
            fp_loss: boolean("fp_loss")?,
            project_res: uints("project_res")?,
            frustum_size: uint("frustum_size")?,
            relation_loss: boolean("relation_loss")?,
            ce_ssc_loss: boolean("CE_ssc_loss")?,
            geo_scal_loss: boolean("geo_scal_loss")?,
            sem_scal_loss: boolean("sem_scal_loss")?,
            lr: float("lr")?,
            weight_decay: float("weight_decay")?,
        })
    }
}

/// How many interpolations in a row [`interpolated`] follows (a cycle ends there).
const MAX_INTERPOLATIONS: usize = 8;

/// An OmegaConf interpolation of another field (`${n_relations}`, `${model.feature}`: a path
/// from the root, as OmegaConf reads it) as the value it names, through at most
/// [`MAX_INTERPOLATIONS`] of them; anything else (a resolver's `${oc.env:..}`, a relative
/// `${.x}`, a cycle) stays the string it is, which the field's reader then refuses.
fn interpolated<'a>(root: &'a Value, mut x: Cow<'a, Value>) -> Cow<'a, Value> {
    for _ in 0..MAX_INTERPOLATIONS {
        let Some(path) = x
            .as_str()
            .and_then(|s| s.strip_prefix("${")?.strip_suffix('}'))
        else {
            break;
        };
        let key = |k: &str| !k.is_empty() && k.chars().all(|c| c.is_alphanumeric() || c == '_');
        if !path.split('.').all(key) {
            break;
        }
        let Some(found) = path.split('.').try_fold(root, |v, k| v.get(k)) else {
            break;
        };
        x = found.as_plain();
    }
    x
}

/// The `__metadata__` key under which converted files store the model [`crate::Config`].
pub const CONFIG_METADATA_KEY: &str = "monoscene_config";
/// The `__metadata__` key under which converted files store the [`HyperParameters`].
pub const HPARAMS_METADATA_KEY: &str = "monoscene_hyper_parameters";

/// The prefix under which a training checkpoint stores its optimizer's state beside the
/// weights (no key of the network starts with it): a model read from such a file leaves
/// those tensors out, so that a run's checkpoint is a model file too.
pub const TRAINING_STATE_PREFIX: &str = "optimizer.";

/// A weight file of either format.
#[derive(Debug)]
pub enum WeightFile {
    /// A `.safetensors` file.
    Safetensors(SafetensorsFile),
    /// A torch checkpoint (`.ckpt`, `.pth`, `.pt`): zip, or the format before torch 1.6.
    Checkpoint(Checkpoint),
}

impl WeightFile {
    /// Opens `path`, telling the formats apart by content (a zip archive, torch's format
    /// since 1.6; torch's magic number, its format before; else a safetensors header).
    pub fn open(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref();
        match ckpt::magic(path)?.as_slice() {
            [] => Err(Error::format(path, "an empty file, not a weight file")),
            // A zip's first record, or an empty zip's only one (a safetensors file of that
            // start has its header's brace after the 8-byte length).
            [b'P', b'K', 3 | 5, 4 | 6, rest @ ..] if rest.get(4) != Some(&b'{') => {
                Ok(WeightFile::Checkpoint(Checkpoint::open(path)?))
            }
            // What torch.save wrote before torch 1.6: torch's magic number, pickled.
            bytes if ckpt::is_legacy(bytes) => Ok(WeightFile::Checkpoint(Checkpoint::open(path)?)),
            // Another bare pickle (a safetensors file of that start has its JSON header's
            // brace after the 8-byte length).
            [0x80, 2..=5, rest @ ..] if rest.get(6) != Some(&b'{') => Err(Error::format(
                path,
                "a bare pickle, not a torch checkpoint (none of torch < 1.6's magic number)",
            )),
            _ => Ok(WeightFile::Safetensors(SafetensorsFile::open(path)?)),
        }
    }

    /// The file.
    pub fn path(&self) -> &Path {
        match self {
            WeightFile::Safetensors(s) => s.path(),
            WeightFile::Checkpoint(c) => c.path(),
        }
    }

    /// The callables a checkpoint's pickle asked to call that build no plain data (never
    /// run; see [`Checkpoint::foreign_calls`]); none for safetensors.
    pub fn foreign_calls(&self) -> &[String] {
        match self {
            WeightFile::Safetensors(_) => &[],
            WeightFile::Checkpoint(c) => c.foreign_calls(),
        }
    }

    /// Keys and shapes of the state dict (a training checkpoint's optimizer state left out).
    pub fn shapes(&self) -> ShapeMap {
        match self {
            WeightFile::Safetensors(s) => s
                .shapes()
                .into_iter()
                .filter(|(k, _)| !k.starts_with(TRAINING_STATE_PREFIX))
                .collect(),
            WeightFile::Checkpoint(c) => c.shapes(),
        }
    }

    /// The tensor `key` on `device`, in its stored dtype.
    pub fn tensor(&self, key: &str, device: &Device) -> Result<Tensor> {
        match self {
            WeightFile::Safetensors(s) => s.tensor(key, device),
            WeightFile::Checkpoint(c) => c.tensor(key, device),
        }
    }

    /// The hyper-parameters: a checkpoint's `hyper_parameters`, or those a conversion stored
    /// in a safetensors file's metadata.
    pub fn hyper_parameters(&self) -> Result<Option<HyperParameters>> {
        match self {
            WeightFile::Checkpoint(c) => c
                .hyper_parameters()
                .map(|v| HyperParameters::from_value(v, Some(c)))
                .transpose(),
            WeightFile::Safetensors(s) => match s.metadata().get(HPARAMS_METADATA_KEY) {
                None => Ok(None),
                Some(j) => serde_json::from_str(j).map(Some).map_err(|e| {
                    Error::format(
                        s.path(),
                        format!(
                            "bad {HPARAMS_METADATA_KEY} metadata: {}",
                            crate::error::prefix(&e.to_string())
                        ),
                    )
                }),
            },
        }
    }

    /// The model configuration stored by a conversion, if any.
    pub fn stored_config(&self) -> Result<Option<crate::Config>> {
        match self {
            WeightFile::Checkpoint(_) => Ok(None),
            WeightFile::Safetensors(s) => match s.metadata().get(CONFIG_METADATA_KEY) {
                None => Ok(None),
                Some(j) => serde_json::from_str(j).map(Some).map_err(|e| {
                    let e = crate::error::prefix(&e.to_string());
                    Error::format(s.path(), format!("bad {CONFIG_METADATA_KEY} metadata: {e}"))
                }),
            },
        }
    }

    /// Checks the file against the model `build` makes (every key and shape, one error
    /// listing all differences), then builds it with the file's weights as `dtype` on
    /// `device`.
    pub fn load_checked<T>(
        self,
        dtype: DType,
        device: &Device,
        build: impl Fn(VarBuilder<'static>) -> candle_core::Result<T>,
    ) -> Result<T> {
        let expected = expected_shapes(&build)?;
        check_shapes(self.path(), &expected, &self.shapes())?;
        let path = self.path().to_path_buf();
        let backend: Box<dyn SimpleBackend> = match self {
            WeightFile::Safetensors(s) => Box::new(s),
            WeightFile::Checkpoint(c) => Box::new(c),
        };
        // Every tensor is copied out of the map, converted and checked before the build, on
        // all threads: the copies' fresh pages are most of the loading time (a second on a
        // NYUv2 checkpoint, one thread), and the threads fault them in side by side.
        // The first bad tensor in key order is the one reported, whichever thread read it.
        let read: Vec<candle_core::Result<Tensor>> = expected
            .par_iter()
            .map(|(name, dims)| {
                let s = Shape::from_dims(dims);
                backend.get(s, name, candle_nn::Init::Const(0.0), dtype, device)
            })
            .collect();
        let mut tensors = HashMap::with_capacity(read.len());
        for (name, t) in expected.keys().zip(read) {
            tensors.insert(name.clone(), t?);
        }
        Ok(build(VarBuilder::from_backend(
            Box::new(Loaded { path, tensors }),
            dtype,
            device.clone(),
        ))?)
    }

    /// Writes the state dict (every tensor, `num_batches_tracked` included) to a safetensors
    /// file at `out`, atomically (a temporary file renamed into place), with `config` and
    /// the hyper-parameters in its metadata.
    pub fn save_safetensors(&self, out: &Path, config: Option<&crate::Config>) -> Result<()> {
        struct Raw<'a> {
            dtype: safetensors::Dtype,
            shape: Vec<usize>,
            data: Cow<'a, [u8]>,
        }
        impl safetensors::View for Raw<'_> {
            fn dtype(&self) -> safetensors::Dtype {
                self.dtype
            }
            fn shape(&self) -> &[usize] {
                &self.shape
            }
            fn data(&self) -> Cow<'_, [u8]> {
                Cow::Borrowed(&self.data)
            }
            fn data_len(&self) -> usize {
                self.data.len()
            }
        }
        let unsupported = |k: &str, d: DType| {
            Error::format(
                self.path(),
                format!("tensor {k}: dtype {d:?} cannot be saved"),
            )
        };
        // A checkpoint's tensors may share their storage, and the output holds a copy of each:
        // bounded, before anything is read, by what the file holds plus one expanded tensor's
        // copy (a safetensors file's tensors are disjoint extents of the file).
        if let WeightFile::Checkpoint(c) = self {
            c.copies_fit("to save")?;
        }
        let mut views: Vec<(String, Raw)> = Vec::new();
        for key in self.shapes().keys() {
            let (data, dtype, shape): (Cow<[u8]>, DType, Vec<usize>) = match self {
                WeightFile::Checkpoint(c) => c.tensor_bytes(key)?,
                WeightFile::Safetensors(s) => {
                    let (b, d, sh) = s.tensor_bytes(key)?;
                    (Cow::Borrowed(b), d, sh.to_vec())
                }
            };
            let st = to_st_dtype(dtype).ok_or_else(|| unsupported(key, dtype))?;
            views.push((
                key.clone(),
                Raw {
                    dtype: st,
                    shape,
                    data,
                },
            ));
        }
        let mut meta = HashMap::new();
        meta.insert("format".to_string(), "pt".to_string());
        if let Some(cfg) = config {
            let j = serde_json::to_string(cfg)
                .map_err(|e| Error::Config(format!("cannot serialise the config: {e}")))?;
            meta.insert(CONFIG_METADATA_KEY.to_string(), j);
        }
        if let Some(hp) = self.hyper_parameters()? {
            let j = serde_json::to_string(&hp)
                .map_err(|e| Error::Config(format!("cannot serialise hyper-parameters: {e}")))?;
            meta.insert(HPARAMS_METADATA_KEY.to_string(), j);
        }
        let bytes = safetensors::serialize(views, Some(meta))
            .map_err(|e| Error::format(out, format!("cannot write safetensors: {e}")))?;
        write_atomic(out, &bytes)
    }
}

/// Writes `bytes` to `path` atomically: all of it or, on any failure, nothing (the data
/// crate's [`monoscene_data::error::write_atomic`], the one implementation in the workspace).
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    Ok(monoscene_data::error::write_atomic(path, bytes)?)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Hyper-parameters in an object of a kind not read (one of its own, or an OmegaConf
    /// DictConfig without its content) are refused, not read as holding nothing.
    #[test]
    fn hyper_parameters_of_an_unknown_kind_are_refused() {
        let global = |module: &str, name: &str| {
            Box::new(Value::Global {
                module: module.into(),
                name: name.into(),
            })
        };
        let object = |class| Value::Object {
            class,
            args: Box::new(Value::Tuple(Vec::new())),
            items: Vec::new(),
            list: Vec::new(),
            state: Some(Box::new(Value::Dict(vec![(
                Value::Str("feature".into()),
                Value::Int(64),
            )]))),
        };
        let dict_config = object(global("omegaconf.dictconfig", "DictConfig"));
        let e = HyperParameters::from_value(&dict_config, None).unwrap_err();
        assert!(
            e.to_string()
                .contains("DictConfig object, which is not read"),
            "{e}"
        );
        let own = object(global("mylib.config", "Config"));
        let e = HyperParameters::from_value(&own, None).unwrap_err();
        assert!(e.to_string().contains("mylib.config.Config object"), "{e}");
        let namespace = object(global("argparse", "Namespace"));
        let hp = HyperParameters::from_value(&namespace, None).unwrap();
        assert_eq!(hp.feature, Some(64));
    }

    #[test]
    fn one_value_not_finite_is_found_on_both_paths() {
        let dev = Device::Cpu;
        let ok = Tensor::randn(0f32, 1.0, (3, 5), &dev).unwrap();
        let ints = Tensor::new(&[1i64, 2], &dev).unwrap();
        for bad in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY] {
            let mut v = vec![0.5f32; 40];
            v[17] = bad;
            let t = Tensor::from_vec(v, (4, 10), &dev).unwrap();
            for dtype in [DType::F32, DType::BF16] {
                let t = t.to_dtype(dtype).unwrap();
                for composed in [false, true] {
                    crate::ops::with_composed(composed, || {
                        assert!(all_finite_together([&ok, &ints]).unwrap());
                        assert!(!all_finite_together([&ok, &t, &ints]).unwrap(), "{bad}");
                        // A sum of finite values that overflows stays finite: only x * 0 is summed.
                        let big = Tensor::full(f32::MAX, 8, &dev).unwrap();
                        assert!(all_finite_together([&big]).unwrap());
                    });
                }
            }
        }
        assert!(all_finite_together(std::iter::empty()).unwrap());
    }
}
