//! The `model.json` sidecar written next to an exported model: what a deployment needs to
//! feed the network and read its output without this code base.

use monoscene_model::{Config, Dataset};
use serde::{Deserialize, Serialize};

/// The value of [`ModelJson::format`].
pub const FORMAT: &str = "monoscene-onnx";
/// The value of [`ModelJson::format_version`].
pub const FORMAT_VERSION: u32 = 1;

/// One graph input or output.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct TensorSpec {
    /// The graph's name for it.
    pub name: String,
    /// Element type as ONNX writes it (`float32`, `int64`, `bool`).
    pub dtype: String,
    /// Fixed shape.
    pub shape: Vec<usize>,
    /// What it holds.
    pub description: String,
}

/// The voxel grids of the inputs and the output.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct VoxelLayout {
    /// The grid (X, Y, Z) that FLoSP fills (`full_scene_size / project_scale`).
    pub projection_grid: [usize; 3],
    /// The 3D scale of the projection grid relative to the output.
    pub project_scale: usize,
    /// The shape whose row-major flattening orders `projected_pix` and `fov_mask`.
    pub input_order_shape: [usize; 3],
    /// The axes of `input_order_shape`, e.g. `["x", "z", "y"]` for NYUv2.
    pub input_order_axes: [String; 3],
    /// The output grid (X, Y, Z) of `ssc_logit`.
    pub output_grid: [usize; 3],
}

/// How the image input is normalised: `(pixel / 255 - mean) / std` per RGB channel.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ImageNormalization {
    /// Channel order of `img`.
    pub color_order: String,
    /// Factor applied to 8-bit pixel values first.
    pub scale: f64,
    /// Per-channel mean subtracted after scaling.
    pub mean: [f32; 3],
    /// Per-channel standard deviation divided by last.
    pub std: [f32; 3],
    /// The fixed input size (H, W).
    pub image_size: [usize; 2],
}

/// The sidecar's contents.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ModelJson {
    /// Always [`FORMAT`].
    pub format: String,
    /// Always [`FORMAT_VERSION`].
    pub format_version: u32,
    /// The model file (name relative to the sidecar).
    pub model: String,
    /// The external-data file, when the weights are stored outside the model.
    pub external_data: Option<String>,
    /// The dataset preset (`NYU` or `kitti`).
    pub preset: String,
    /// The full network configuration.
    pub config: Config,
    /// Class names, in logit order.
    pub classes: Vec<String>,
    /// `float32` or `float16` (weights and activations; inputs and outputs stay float32).
    pub precision: String,
    /// ONNX opset.
    pub opset: i64,
    /// ONNX IR version.
    pub ir_version: i64,
    /// Graph inputs.
    pub inputs: Vec<TensorSpec>,
    /// Graph outputs.
    pub outputs: Vec<TensorSpec>,
    /// Voxel grids and orders.
    pub voxels: VoxelLayout,
    /// Image normalization.
    pub image_normalization: ImageNormalization,
}

/// The dataset's class names when `n` matches its class count, else `class_0 ..`.
pub(crate) fn default_class_names(dataset: Dataset, n: usize) -> Vec<String> {
    let names: &[&str] = match dataset {
        Dataset::Nyu => &monoscene_data::labels::NYU_CLASS_NAMES,
        Dataset::Kitti => &monoscene_data::labels::KITTI_CLASS_NAMES,
        Dataset::Kitti360 => &monoscene_data::labels::KITTI360_CLASS_NAMES,
    };
    if names.len() == n {
        names.iter().map(|s| s.to_string()).collect()
    } else {
        (0..n).map(|i| format!("class_{i}")).collect()
    }
}

/// The voxel layout of `cfg` whose network outputs the grid `output_grid`.
pub(crate) fn voxel_layout(cfg: &Config, output_grid: [usize; 3]) -> VoxelLayout {
    let [gx, gy, gz] = cfg.projected_grid();
    let (shape, axes) = match cfg.dataset {
        Dataset::Nyu => ([gx, gz, gy], ["x", "z", "y"]),
        Dataset::Kitti | Dataset::Kitti360 => ([gx, gy, gz], ["x", "y", "z"]),
    };
    VoxelLayout {
        projection_grid: [gx, gy, gz],
        project_scale: cfg.project_scale,
        input_order_shape: shape,
        input_order_axes: axes.map(String::from),
        output_grid,
    }
}

/// The reference's image normalization (torchvision's ImageNet statistics).
pub(crate) fn image_normalization(image_size: [usize; 2]) -> ImageNormalization {
    ImageNormalization {
        color_order: "RGB".into(),
        scale: 1.0 / 255.0,
        mean: monoscene_data::image::IMAGENET_MEAN,
        std: monoscene_data::image::IMAGENET_STD,
        image_size,
    }
}
