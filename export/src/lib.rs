//! ONNX export of the MonoScene network, verified against onnxruntime.
//!
//! [`export_onnx`] writes a built [`MonoScene`] (2D UNet, FLoSP, 3D UNet with the context
//! relation prior) as one ONNX model whose graph inputs are exactly what the network's
//! forward takes, so the camera can change without re-exporting:
//!
//! * `img` float32 `[1, 3, H, W]`: the image, normalised as in training (see the sidecar);
//! * `projected_pix` int64 `[N, 2]`: pixel (x, y) in `img` (its `H x W`: for a network trained
//!   on downscaled images, the camera's pixel divided by the factor) of every voxel centroid of
//!   the projection grid, in the dataset's voxel order;
//! * `fov_mask` bool `[N]`: whether each voxel projects inside `img`;
//!
//! and whose outputs are `ssc_logit` float32 `[1, classes, X, Y, Z]` and, with
//! [`ExportOptions::with_relations`], the CRP's `p_logits` `[1, relations, supervoxels, N]`.
//!
//! The graph is not a second description of the network: the model walks itself
//! ([`MonoScene::to_onnx`], each block emitting its nodes beside its `forward_t`, with
//! `monoscene-model`'s `onnx` feature). Every BatchNorm is folded into the convolution
//! before it, TensorFlow "same" padding becomes Conv pads (the image size is fixed at
//! export), FLoSP becomes `Div` / `Mod`, `Mul` / `Add`, `Where` and `Gather`, and
//! initializers are named after the state-dict keys of the layers they come from
//! (`net_rgb.encoder.original_model.conv_stem.weight`, ...). This crate adds the files:
//! models past protobuf's 2 GB limit store their weights as ONNX external data, and a
//! sidecar `<name>.json` next to `<name>.onnx` names the preset, the classes, the input
//! layout and the image normalization ([`ModelJson`]); the same JSON is in the model's
//! metadata under [`METADATA_KEY`]. [`ExportOptions::fp16`] stores weights and activations
//! as float16 (inputs and outputs stay float32).
//!
//! ```
//! use candle_core::{DType, Device};
//! use monoscene_export::{export_onnx, ExportOptions};
//! use monoscene_model::{weights, Backbone, Config, MonoScene};
//!
//! // A small NYUv2-layout network with the reference's synthetic weights.
//! let cfg = Config {
//!     backbone: Backbone::B0,
//!     feature: 8,
//!     full_scene_size: [8, 8, 8],
//!     project_res: vec![1, 2],
//!     ..Config::nyu()
//! };
//! let model = MonoScene::new(&cfg, weights::synthetic_var_builder(DType::F32, &Device::Cpu))?;
//! let opts = ExportOptions { image_size: [32, 48], ..ExportOptions::for_dataset(cfg.dataset) };
//! let dir = std::env::temp_dir().join(format!("monoscene-export-doc-{}", std::process::id()));
//! std::fs::create_dir_all(&dir)?;
//! let report = export_onnx(&model, &opts, dir.join("model.onnx"))?;
//! assert_eq!(report.outputs[0].name, "ssc_logit");
//! assert_eq!(report.outputs[0].shape, vec![1, 12, 8, 8, 8]);
//! assert!(dir.join("model.json").exists());
//! # std::fs::remove_dir_all(&dir)?;
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

#![warn(missing_docs)]

pub mod error;
pub mod sidecar;
mod write;

pub use error::{ExportError, Result};
/// The ONNX protobuf messages (prost-derived, no `protoc` at build time).
pub use monoscene_model::onnx::proto as onnx;
pub use sidecar::{ModelJson, TensorSpec};
pub use write::{external_data_path, PROTOBUF_LIMIT};

use crate::onnx::{
    tensor_proto::DataType, GraphProto, ModelProto, OperatorSetIdProto, StringStringEntryProto,
};
use monoscene_model::onnx::{value_info, FloatType, Graph, Value};
use monoscene_model::weights::{expected_shapes, WeightFile};
use monoscene_model::{Config, Dataset, MonoScene};
use prost::Message;
use std::path::{Path, PathBuf};

/// The key of the sidecar JSON in the model's `metadata_props`.
pub const METADATA_KEY: &str = "monoscene.model_json";

/// The opsets the exporter writes (the operators it uses are stable across them).
pub const SUPPORTED_OPSETS: std::ops::RangeInclusive<i64> = 13..=21;

/// The default opset.
pub const DEFAULT_OPSET: i64 = 17;

/// When the weights go to an external-data file.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum ExternalData {
    /// Only when the model would pass protobuf's 2 GB limit.
    #[default]
    Auto,
    /// Always (initializers of 1 KiB and more).
    Always,
    /// Never (models past the limit fail to export).
    Never,
}

/// Export options.
#[derive(Clone, Debug, PartialEq)]
pub struct ExportOptions {
    /// The image size (H, W) the model is exported for (fixed: it sets every padding and
    /// resize of the 2D UNet).
    pub image_size: [usize; 2],
    /// ONNX opset (one of [`SUPPORTED_OPSETS`]).
    pub opset: i64,
    /// Store weights and compute activations in float16 (inputs and outputs stay float32).
    pub fp16: bool,
    /// Also output the CRP's relation logits `p_logits` (needs the context prior).
    pub with_relations: bool,
    /// External-data policy.
    pub external_data: ExternalData,
    /// Class names for the sidecar (default: the dataset's names when the class count
    /// matches, else `class_0 ..`).
    pub class_names: Option<Vec<String>>,
    /// Write the `<name>.json` sidecar.
    pub sidecar: bool,
}

impl ExportOptions {
    /// The defaults for `dataset`: its image size (NYUv2 480x640, SemanticKITTI's crop
    /// 370x1220, KITTI-360's 376x1408), opset 17, float32, no relations, automatic external
    /// data, sidecar on.
    pub fn for_dataset(dataset: Dataset) -> Self {
        let (w, h) = monoscene_data::dataset::image_size(dataset);
        let image_size = [h, w];
        Self {
            image_size,
            opset: DEFAULT_OPSET,
            fp16: false,
            with_relations: false,
            external_data: ExternalData::Auto,
            class_names: None,
            sidecar: true,
        }
    }

    /// The defaults for the network `cfg` describes: its dataset's ([`Self::for_dataset`]),
    /// at the image scale it was trained at (a network trained on scaled-down images is
    /// exported at that scale).
    pub fn for_config(cfg: &Config) -> Self {
        let mut opts = Self::for_dataset(cfg.dataset);
        if cfg.image_downscale > 1 {
            opts.image_size = opts.image_size.map(|s| s / cfg.image_downscale);
        }
        opts
    }

    fn validate(&self, cfg: &Config) -> Result<()> {
        let bad = |m: String| Err(ExportError::Options(m));
        if !SUPPORTED_OPSETS.contains(&self.opset) {
            return bad(format!(
                "opset {} is not supported (use {} to {})",
                self.opset,
                SUPPORTED_OPSETS.start(),
                SUPPORTED_OPSETS.end()
            ));
        }
        if self.image_size.contains(&0) {
            return bad(format!("image size {:?} has a zero side", self.image_size));
        }
        // As predict takes them: the network's deepest features are 1:32.
        let (min, max) = (
            monoscene_data::dataset::MIN_IMAGE_SIDE,
            monoscene_data::image::MAX_IMAGE_SIDE as usize,
        );
        if self.image_size.iter().any(|&s| s < min || s > max) {
            let [h, w] = self.image_size;
            return bad(format!(
                "image size {h},{w}: at least {min} and at most {max} pixels a side"
            ));
        }
        if self.with_relations && !cfg.context_prior {
            return bad("with_relations needs a model with the context prior (CRP)".into());
        }
        if let Some(names) = &self.class_names {
            if names.len() != cfg.n_classes {
                return bad(format!(
                    "{} class names for a model with {} classes",
                    names.len(),
                    cfg.n_classes
                ));
            }
        }
        Ok(())
    }
}

/// The ONNX IR version for `opset` (the lowest that carries it, for the widest runtime
/// support).
pub fn ir_version_for(opset: i64) -> i64 {
    match opset {
        ..=14 => 7,
        15..=18 => 8,
        19..=20 => 9,
        _ => 10,
    }
}

/// A model built in memory by [`build_model`].
#[derive(Clone, Debug)]
pub struct BuiltModel {
    /// The ONNX model (all initializers inline).
    pub model: ModelProto,
    /// The sidecar (its `model` / `external_data` file names empty until written).
    pub sidecar: ModelJson,
    /// State-dict entries of the network that the inference graph does not use: `bn2` of
    /// the encoder (the decoder taps `conv_head` before it), the reference's unused
    /// `downsample2..4` branches of stride-1 bottlenecks, `resize_output_1_16` and decoder
    /// levels finer than the finest projected scale. (Folded BatchNorms count as used.)
    pub unused_keys: Vec<String>,
    /// Elements of all initializers.
    pub parameter_count: usize,
    /// Bytes of all initializers.
    pub weight_bytes: usize,
}

/// What [`export_onnx`] wrote.
#[derive(Clone, Debug)]
pub struct ExportReport {
    /// The model file.
    pub model_path: PathBuf,
    /// Its size in bytes.
    pub model_bytes: u64,
    /// The external-data file and its size, when the weights are stored outside.
    pub external_data: Option<(PathBuf, u64)>,
    /// The sidecar, when written.
    pub sidecar_path: Option<PathBuf>,
    /// ONNX opset.
    pub opset: i64,
    /// ONNX IR version.
    pub ir_version: i64,
    /// Whether weights and activations are float16.
    pub fp16: bool,
    /// Graph inputs.
    pub inputs: Vec<TensorSpec>,
    /// Graph outputs.
    pub outputs: Vec<TensorSpec>,
    /// Graph nodes.
    pub node_count: usize,
    /// Initializers.
    pub initializer_count: usize,
    /// Elements of all initializers.
    pub parameter_count: usize,
    /// See [`BuiltModel::unused_keys`].
    pub unused_keys: Vec<String>,
}

fn spec(name: &str, dtype: &str, shape: &[usize], description: String) -> TensorSpec {
    TensorSpec {
        name: name.into(),
        dtype: dtype.into(),
        shape: shape.to_vec(),
        description,
    }
}

/// Builds the ONNX model of `model` in memory.
pub fn build_model(model: &MonoScene, opts: &ExportOptions) -> Result<BuiltModel> {
    let cfg = model.config();
    cfg.validate()?;
    opts.validate(cfg)?;
    let float = if opts.fp16 {
        FloatType::F16
    } else {
        FloatType::F32
    };
    let mut g = Graph::new(float);
    let [h, w] = opts.image_size;
    let n = cfg.n_voxels();
    let img = g.input("img", &[1, 3, h, w]);
    let pix = g.input("projected_pix", &[n, 2]);
    let fov = g.input("fov_mask", &[n]);
    let outs = model.to_onnx(&mut g, &img, &pix, &fov)?;
    let finish = |g: &mut Graph, v: &Value, name: &str| -> Result<Value> {
        let v = match float {
            FloatType::F32 => v.clone(),
            FloatType::F16 => g.cast(v, DataType::Float, name),
        };
        Ok(g.rename(&v, name)?)
    };
    let ssc = finish(&mut g, &outs.ssc_logit, "ssc_logit")?;
    if ssc.shape.len() != 5 || ssc.shape[..2] != [1, cfg.n_classes] {
        return Err(ExportError::graph(format!(
            "ssc_logit has shape {:?}",
            ssc.shape
        )));
    }
    let out_grid = [ssc.shape[2], ssc.shape[3], ssc.shape[4]];
    let mut outputs = vec![spec(
        "ssc_logit",
        "float32",
        &ssc.shape,
        "semantic scene completion logits (1, classes, X, Y, Z); argmax over axis 1 gives the labels".into(),
    )];
    if opts.with_relations {
        let p = outs
            .p_logits
            .as_ref()
            .ok_or_else(|| ExportError::graph("the network has no relation logits"))?;
        let p = finish(&mut g, p, "p_logits")?;
        outputs.push(spec(
            "p_logits",
            "float32",
            &p.shape,
            "CRP relation logits (1, relations, supervoxels, voxels of the 1:16 / 1:8 grid)".into(),
        ));
    }
    let voxels = sidecar::voxel_layout(cfg, out_grid);
    let order = format!(
        "row-major over the ({}) grid {:?}",
        voxels.input_order_axes.join(", "),
        voxels.input_order_shape
    );
    let inputs = vec![
        spec(
            "img",
            "float32",
            &img.shape,
            "RGB image (1, 3, H, W), normalised: (pixel / 255 - mean) / std".into(),
        ),
        spec(
            "projected_pix",
            "int64",
            &pix.shape,
            format!(
                "pixel (x, y) in img ({h}x{w}; for a network trained on downscaled images the \
                 camera's pixel divided by the factor, rounded down) of every voxel centroid of \
                 the projection grid, {order}",
                h = opts.image_size[0],
                w = opts.image_size[1]
            ),
        ),
        spec(
            "fov_mask",
            "bool",
            &fov.shape,
            format!("true where the voxel projects inside img, {order}"),
        ),
    ];
    let classes = opts
        .class_names
        .clone()
        .unwrap_or_else(|| sidecar::default_class_names(cfg.dataset, cfg.n_classes));
    let ir_version = ir_version_for(opts.opset);
    let json = ModelJson {
        format: sidecar::FORMAT.into(),
        format_version: sidecar::FORMAT_VERSION,
        model: String::new(),
        external_data: None,
        preset: cfg.dataset.name().into(),
        config: cfg.clone(),
        classes,
        precision: if opts.fp16 { "float16" } else { "float32" }.into(),
        opset: opts.opset,
        ir_version,
        inputs: inputs.clone(),
        outputs: outputs.clone(),
        voxels,
        image_normalization: sidecar::image_normalization(opts.image_size),
    };
    let shapes = expected_shapes(|vb| MonoScene::new(cfg, vb))?;
    let used = g.used_keys();
    let unused_keys: Vec<String> = shapes
        .keys()
        .filter(|k| !used.contains(*k))
        .cloned()
        .collect();
    let (nodes, initializers) = g.into_parts();
    let parameter_count = initializers
        .iter()
        .map(|t| t.dims.iter().product::<i64>() as usize)
        .sum();
    let weight_bytes = initializers.iter().map(|t| t.raw_data.len()).sum();
    let dt = |d: &str| match d {
        "int64" => DataType::Int64,
        "bool" => DataType::Bool,
        _ => DataType::Float,
    };
    let graph = GraphProto {
        name: format!("monoscene_{}", cfg.dataset.name().to_ascii_lowercase()),
        doc_string: format!(
            "MonoScene ({}, {}, feature {}, scene {:?}), exported by monoscene-export",
            cfg.dataset.name(),
            cfg.backbone.name(),
            cfg.feature,
            cfg.full_scene_size
        ),
        input: inputs
            .iter()
            .map(|s| value_info(&s.name, dt(&s.dtype), &s.shape))
            .collect(),
        output: outputs
            .iter()
            .map(|s| value_info(&s.name, dt(&s.dtype), &s.shape))
            .collect(),
        node: nodes,
        initializer: initializers,
        ..Default::default()
    };
    let model = ModelProto {
        ir_version,
        opset_import: vec![OperatorSetIdProto {
            domain: String::new(),
            version: opts.opset,
        }],
        producer_name: "monoscene-export".into(),
        producer_version: env!("CARGO_PKG_VERSION").into(),
        doc_string:
            "MonoScene: monocular 3D semantic scene completion (Cao & de Charette, CVPR 2022)"
                .into(),
        graph: Some(graph),
        ..Default::default()
    };
    Ok(BuiltModel {
        model,
        sidecar: json,
        unused_keys,
        parameter_count,
        weight_bytes,
    })
}

/// Exports `model` to the ONNX file `path` (and, with [`ExportOptions::sidecar`], `path`
/// with the extension `json`). Every file is written atomically.
pub fn export_onnx(
    model: &MonoScene,
    opts: &ExportOptions,
    path: impl AsRef<Path>,
) -> Result<ExportReport> {
    let path = path.as_ref();
    let sidecar_path = path.with_extension("json");
    if opts.sidecar && sidecar_path == path {
        return Err(ExportError::Options(format!(
            "{}: the model file cannot have the extension json (the sidecar's)",
            path.display()
        )));
    }
    let built = build_model(model, opts)?;
    let BuiltModel {
        mut model,
        sidecar: mut json,
        unused_keys,
        parameter_count,
        ..
    } = built;
    let external = match opts.external_data {
        ExternalData::Always => true,
        ExternalData::Never => false,
        ExternalData::Auto => model.encoded_len() as u64 > PROTOBUF_LIMIT,
    };
    let file_name = |p: &Path| {
        p.file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default()
    };
    json.model = file_name(path);
    json.external_data = external.then(|| file_name(&external_data_path(path)));
    let text = serde_json::to_string_pretty(&json).map_err(|e| ExportError::Serialize {
        path: sidecar_path.clone(),
        msg: e.to_string(),
    })?;
    model.metadata_props.push(StringStringEntryProto {
        key: METADATA_KEY.into(),
        value: text.clone(),
    });
    let (node_count, initializer_count) = model
        .graph
        .as_ref()
        .map(|g| (g.node.len(), g.initializer.len()))
        .unwrap_or_default();
    let sidecar = opts
        .sidecar
        .then_some((sidecar_path.as_path(), text.as_bytes()));
    let written = write::write_model(model, path, external, sidecar)?;
    let sidecar_written = opts.sidecar.then_some(sidecar_path);
    Ok(ExportReport {
        model_path: path.to_path_buf(),
        model_bytes: written.model_bytes,
        external_data: written.external,
        sidecar_path: sidecar_written,
        opset: json.opset,
        ir_version: json.ir_version,
        fp16: opts.fp16,
        inputs: json.inputs,
        outputs: json.outputs,
        node_count,
        initializer_count,
        parameter_count,
        unused_keys,
    })
}

/// Exports a weight file (a Lightning `.ckpt` with the official key names, or a
/// safetensors file) to `out`. The configuration is `config` or, when `None`, the one
/// [`MonoScene::load`] would use; every key and shape of the file is checked against the
/// network first (all differences in one error). The class names default to the
/// checkpoint's `hyper_parameters.class_names`.
pub fn export_weight_file(
    weights: impl AsRef<Path>,
    config: Option<&Config>,
    opts: &ExportOptions,
    out: impl AsRef<Path>,
) -> Result<ExportReport> {
    // A bad configuration is the caller's, found before the file is read.
    if let Some(cfg) = config {
        cfg.validate()?;
    }
    export_opened(WeightFile::open(weights.as_ref())?, config, opts, out)
}

/// [`export_weight_file`] of a file already open (whose configuration the caller has read).
pub fn export_opened(
    file: WeightFile,
    config: Option<&Config>,
    opts: &ExportOptions,
    out: impl AsRef<Path>,
) -> Result<ExportReport> {
    if let Some(cfg) = config {
        cfg.validate()?;
    }
    // None of the files written (or the stale external data removed) may be the weights.
    let out = out.as_ref();
    let same = |p: &Path| {
        matches!(
            (std::fs::canonicalize(file.path()), std::fs::canonicalize(p)),
            (Ok(a), Ok(b)) if a == b
        )
    };
    for p in [
        out.to_path_buf(),
        out.with_extension("json"),
        external_data_path(out),
    ] {
        if same(&p) {
            return Err(ExportError::io(
                &p,
                std::io::Error::new(
                    std::io::ErrorKind::InvalidInput,
                    "the export would replace the weights it reads",
                ),
            ));
        }
    }
    let cfg = match config {
        Some(c) => c.clone(),
        None => MonoScene::config_of(&file)?,
    };
    let mut opts = opts.clone();
    if opts.class_names.is_none() {
        if let Some(names) = file.hyper_parameters()?.and_then(|hp| hp.class_names) {
            if names.len() == cfg.n_classes {
                opts.class_names = Some(names);
            }
        }
    }
    // The options first, before the weights are read.
    opts.validate(&cfg)?;
    // Every key and shape is checked as the model loads (all differences in one error).
    let model = MonoScene::load_with_config(file, &cfg, &candle_core::Device::Cpu)?;
    export_onnx(&model, &opts, out)
}
