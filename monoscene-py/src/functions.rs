//! `export_onnx`, `write_html` and `ssc_metrics`.

use crate::arrays::{label_or_score_tensor, ImageArg};
use crate::predictor::{prepare, PyCamera};
use crate::OrPyErr;
use monoscene::export::{export_opened, ExportOptions};
use monoscene::losses::{Scope, SscMetrics};
use monoscene::model::{Config, Dataset};
use monoscene::view::GridView;
use numpy::{PyArrayMethods, PyUntypedArrayMethods};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use pyo3::types::PyDict;
use std::path::PathBuf;

/// Exports a checkpoint (`.ckpt` or `.safetensors`) to the ONNX file `output` (and its
/// `.json` sidecar), every key and shape checked first, every file written atomically.
/// `image_size` is `(H, W)` (default: the dataset's, 480x640, 370x1220 or 376x1408, divided
/// by the checkpoint's training downscale), 32 to 16384 pixels a side. Returns what was
/// written as a dict.
#[pyfunction]
#[pyo3(signature = (checkpoint, output, opset=17, fp16=false, image_size=None, with_relations=false))]
pub fn export_onnx<'py>(
    py: Python<'py>,
    checkpoint: PathBuf,
    output: PathBuf,
    opset: i64,
    fp16: bool,
    image_size: Option<(usize, usize)>,
    with_relations: bool,
) -> PyResult<Bound<'py, PyDict>> {
    crate::threads_usable()?;
    let file = py
        .detach(|| monoscene::model::weights::WeightFile::open(&checkpoint))
        .or_py()?;
    crate::warn_if_project_res_from_preset(py, &checkpoint, &file)?;
    let report = py
        .detach(|| {
            let cfg = monoscene::model::MonoScene::config_of(&file)?;
            let mut opts = ExportOptions::for_config(&cfg);
            opts.opset = opset;
            opts.fp16 = fp16;
            opts.with_relations = with_relations;
            if let Some((h, w)) = image_size {
                opts.image_size = [h, w];
            }
            export_opened(file, Some(&cfg), &opts, &output)
        })
        .or_py()?;
    let d = PyDict::new(py);
    d.set_item("model_path", &report.model_path)?;
    d.set_item("model_bytes", report.model_bytes)?;
    d.set_item(
        "external_data",
        report.external_data.as_ref().map(|(p, _)| p),
    )?;
    d.set_item("sidecar_path", &report.sidecar_path)?;
    d.set_item("opset", report.opset)?;
    d.set_item("ir_version", report.ir_version)?;
    d.set_item("fp16", report.fp16)?;
    d.set_item("parameter_count", report.parameter_count)?;
    Ok(d)
}

/// The dataset named `name` (`"NYU"`, `"kitti"`, case-insensitive).
fn dataset_of(name: &str) -> PyResult<Dataset> {
    name.parse::<Dataset>().or_py()
}

/// The labels of a grid of `dims` as bytes, each a class id below `n_classes` (or, with
/// `unknown`, 255), or a `ValueError` naming `arg`.
fn grid_labels(
    obj: &Bound<'_, PyAny>,
    arg: &'static str,
    dims: [usize; 3],
    n_classes: usize,
    unknown: bool,
) -> PyResult<Vec<u8>> {
    let expected = format!("a C-contiguous uint8 numpy array of shape {dims:?}");
    let bad = |got: String| PyValueError::new_err(format!("{arg}: expected {expected}, got {got}"));
    let a = obj.cast::<numpy::PyArrayDyn<u8>>().map_err(|_| {
        bad(match obj.cast::<numpy::PyUntypedArray>() {
            Ok(u) => format!("dtype {} and shape {:?}", u.dtype(), u.shape()),
            Err(_) => format!(
                "a {}",
                obj.get_type()
                    .name()
                    .map(|n| n.to_string())
                    .unwrap_or_default()
            ),
        })
    })?;
    if a.shape() != dims {
        return Err(bad(format!("shape {:?}", a.shape())));
    }
    if !a.is_c_contiguous() {
        return Err(bad(
            "an array that is not C-contiguous (numpy.ascontiguousarray makes one)".into(),
        ));
    }
    let labels = a
        .try_readonly()?
        .as_slice()
        .map_err(|e| bad(e.to_string()))?
        .to_vec();
    // A class id beyond the dataset's would be drawn as empty space.
    let known = |v: u8| (v as usize) < n_classes || (unknown && v == 255);
    if let Some((index, &v)) = labels.iter().enumerate().find(|(_, &v)| !known(v)) {
        let e = monoscene::losses::Error::Label {
            arg,
            value: v.into(),
            index,
            n_classes,
            unknown_allowed: unknown,
        };
        return Err(PyValueError::new_err(e.to_string()));
    }
    Ok(labels)
}

/// Writes the interactive 3D view (one self-contained HTML file) of `labels`, a uint8 grid
/// of the dataset's output shape predicted from `image` seen by `camera`; `truth`, a grid
/// of the same shape, is shown beside it. The file is written atomically.
#[pyfunction]
#[pyo3(signature = (path, labels, image, camera, dataset="NYU", truth=None, title=None))]
#[allow(clippy::too_many_arguments)]
pub fn write_html(
    py: Python<'_>,
    path: PathBuf,
    labels: &Bound<'_, PyAny>,
    image: &Bound<'_, PyAny>,
    camera: &PyCamera,
    dataset: &str,
    truth: Option<&Bound<'_, PyAny>>,
    title: Option<String>,
) -> PyResult<()> {
    crate::threads_usable()?;
    let dataset = dataset_of(dataset)?;
    let dims = Config::preset(dataset).full_scene_size;
    let n = Config::preset(dataset).n_classes;
    let labels = grid_labels(labels, "labels", dims, n, false)?;
    let truth = truth
        .map(|t| grid_labels(t, "truth", dims, n, true))
        .transpose()?;
    let image = ImageArg::extract(image)?;
    let title = title.unwrap_or_else(|| {
        path.file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_else(|| "prediction".into())
    });
    let camera = &camera.0;
    py.detach(|| -> PyResult<()> {
        let p = prepare(None, dataset, image, camera).or_py()?;
        let view = GridView::new(dataset, &p.sample, p.origin, dims).or_py()?;
        let mut grids: Vec<(&str, &[u8])> = vec![("prediction", &labels)];
        if let Some(t) = &truth {
            grids.push(("truth", t));
        }
        let page = view.page(&title, &grids, &p.sample).or_py()?;
        monoscene::model::weights::write_atomic(&path, page.as_bytes()).or_py()
    })
}

/// The semantic scene completion scores of `pred` against `target`, as the reference's
/// `SSCMetrics`: `pred` class ids of the target's shape `(B, X, Y, Z)` (or float scores
/// `(B, C, X, Y, Z)`, argmax'ed), `target` class ids with 255 unknown (ignored). The classes
/// are the dataset's (or `n_classes` of them). With `fov_mask` (the target's shape,
/// non-zero inside the camera's view), `"in_fov"` and `"out_fov"` scores are added.
///
/// Returns a dict: `precision`, `recall`, `iou` (scene completion), `miou`,
/// `iou_per_class` (a list, class 0 first), `class_names`.
#[pyfunction]
#[pyo3(signature = (pred, target, dataset=None, n_classes=None, fov_mask=None))]
pub fn ssc_metrics<'py>(
    py: Python<'py>,
    pred: &Bound<'py, PyAny>,
    target: &Bound<'py, PyAny>,
    dataset: Option<&str>,
    n_classes: Option<usize>,
    fov_mask: Option<&Bound<'py, PyAny>>,
) -> PyResult<Bound<'py, PyDict>> {
    let mut metrics = match (dataset, n_classes) {
        (Some(_), Some(_)) => {
            return Err(PyValueError::new_err("give dataset or n_classes, not both"))
        }
        (Some(d), None) => match dataset_of(d)? {
            Dataset::Nyu => SscMetrics::nyu(),
            Dataset::Kitti => SscMetrics::kitti(),
            Dataset::Kitti360 => {
                SscMetrics::with_class_names(monoscene::data::labels::KITTI360_CLASS_NAMES)
            }
        },
        (None, Some(0)) => return Err(PyValueError::new_err("n_classes: at least 1")),
        // Class ids are uint8, 255 the unknown label.
        (None, Some(n)) if n > 255 => {
            return Err(PyValueError::new_err(format!(
                "n_classes: {n} is more than 255 (class ids are 0..255, 255 the unknown label)"
            )))
        }
        (None, Some(n)) => SscMetrics::new(n),
        (None, None) => {
            return Err(PyValueError::new_err(
                "give dataset (\"NYU\", \"kitti\" or \"kitti_360\") or n_classes",
            ))
        }
    };
    let pred = label_or_score_tensor(pred, "pred")?;
    let target = label_or_score_tensor(target, "target")?;
    let fov = fov_mask
        .map(|m| label_or_score_tensor(m, "fov_mask"))
        .transpose()?;
    py.detach(|| metrics.add_batch(&pred, &target, fov.as_ref()))
        .or_py()?;
    let scope_dict = |scope: Scope| -> PyResult<Option<Bound<'py, PyDict>>> {
        let Some(s) = metrics.stats(scope) else {
            return Ok(None);
        };
        let d = PyDict::new(py);
        d.set_item("precision", s.precision)?;
        d.set_item("recall", s.recall)?;
        d.set_item("iou", s.iou)?;
        d.set_item("miou", s.miou)?;
        d.set_item("iou_per_class", s.iou_per_class)?;
        Ok(Some(d))
    };
    let out = scope_dict(Scope::Whole)?.unwrap_or_else(|| PyDict::new(py));
    out.set_item("class_names", metrics.class_names().to_vec())?;
    if let Some(d) = scope_dict(Scope::InFov)? {
        out.set_item("in_fov", d)?;
    }
    if let Some(d) = scope_dict(Scope::OutFov)? {
        out.set_item("out_fov", d)?;
    }
    Ok(out)
}
