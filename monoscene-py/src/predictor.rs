//! `Predictor` and `Camera`: a loaded network, and where an image's camera comes from.

use crate::arrays::{f64_matrix, new_array, tensor_to_numpy, ImageArg};
use crate::OrPyErr;
use monoscene::data::camera::Intrinsics;
use monoscene::data::kitti::KittiCalib;
use monoscene::infer::{self, Prepared};
use monoscene::model::Dataset;
use pyo3::exceptions::{PyRuntimeError, PyValueError};
use pyo3::prelude::*;
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// Where an image's camera comes from: a NYUv2 scan, a SemanticKITTI calibration,
/// KITTI-360's camera, or any pinhole camera.
#[pyclass(name = "Camera", module = "monoscene", frozen)]
#[derive(Clone)]
pub struct PyCamera(pub infer::Camera);

#[pymethods]
impl PyCamera {
    /// The camera of a NYUv2 `.bin` scan (pose and volume origin); the image must be the
    /// dataset's 640x480. A missing file raises `FileNotFoundError`.
    #[staticmethod]
    fn nyu_scan(path: PathBuf) -> PyResult<Self> {
        // Refused here, not at the first predict: a wrong path is the caller's now.
        if !path.is_file() {
            return Err(pyo3::exceptions::PyFileNotFoundError::new_err(format!(
                "{}: no such NYUv2 scan",
                path.display()
            )));
        }
        Ok(PyCamera(infer::Camera::NyuScan(path)))
    }

    /// The camera of a SemanticKITTI sequence's `calib.txt` (`P2` and `Tr`).
    #[staticmethod]
    fn kitti(calib: PathBuf) -> PyResult<Self> {
        Ok(PyCamera(infer::Camera::Kitti(
            KittiCalib::read(&calib).or_py()?,
        )))
    }

    /// KITTI-360's rectified perspective camera 00.
    #[staticmethod]
    fn kitti360() -> Self {
        PyCamera(infer::Camera::Kitti360)
    }

    /// Any pinhole camera: `intrinsics` a 3x3 matrix K in pixels of the image as given
    /// (`[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`: a skew or another last row is refused),
    /// `pose` an optional 4x4 camera-to-scene matrix (scene z up, the camera looking along
    /// its z, image y down; `None` places the dataset's volume in front of the camera).
    #[staticmethod]
    #[pyo3(signature = (intrinsics, pose=None))]
    fn pinhole(intrinsics: &Bound<'_, PyAny>, pose: Option<&Bound<'_, PyAny>>) -> PyResult<Self> {
        let k = f64_matrix(intrinsics, "intrinsics", &[3, 3])?;
        let k = [[k[0], k[1], k[2]], [k[3], k[4], k[5]], [k[6], k[7], k[8]]];
        let k = Intrinsics::from_pinhole_matrix(&k)
            .map_err(|e| PyValueError::new_err(format!("intrinsics: {e}")))?;
        monoscene::scene::check_intrinsics(&k)
            .map_err(|e| PyValueError::new_err(format!("intrinsics: {e}")))?;
        let pose = match pose {
            None => None,
            Some(p) => {
                let m = f64_matrix(p, "pose", &[4, 4])?;
                let mut pose = [[0.0; 4]; 4];
                for (i, row) in pose.iter_mut().enumerate() {
                    row.copy_from_slice(&m[4 * i..4 * i + 4]);
                }
                monoscene::scene::check_pose(&pose)
                    .map_err(|e| PyValueError::new_err(format!("pose: {e}")))?;
                Some(pose)
            }
        };
        Ok(PyCamera(infer::Camera::Pinhole {
            intrinsics: k,
            pose,
        }))
    }

    fn __repr__(&self) -> String {
        match &self.0 {
            infer::Camera::NyuScan(p) => format!("Camera.nyu_scan({:?})", p.display().to_string()),
            infer::Camera::Kitti(_) => "Camera.kitti(...)".into(),
            infer::Camera::Kitti360 => "Camera.kitti360()".into(),
            infer::Camera::Pinhole { .. } => "Camera.pinhole(...)".into(),
        }
    }
}

/// `image` made ready for a model of `dataset` (no model needed), at `factor`: through
/// the predictor when one is given, so the image scale it was trained at applies.
pub fn prepare(
    predictor: Option<&infer::Predictor>,
    dataset: Dataset,
    image: ImageArg,
    camera: &infer::Camera,
) -> Result<Prepared, infer::InferError> {
    let array = Path::new("<array>");
    match (predictor, image) {
        (Some(p), ImageArg::Path(path)) => p.prepare(&path, camera),
        (Some(p), ImageArg::Pixels(rgb)) => p.prepare_rgb(rgb, array, camera),
        (None, ImageArg::Path(path)) => infer::prepare(dataset, &path, camera),
        (None, ImageArg::Pixels(rgb)) => infer::prepare_rgb(dataset, rgb, array, camera),
    }
}

/// The most threads a predictor's own pool may have (each is an OS thread with its stack).
const MAX_THREADS: usize = 1024;

/// A loaded MonoScene network: labels from an image and its camera.
///
/// `Predictor.load(path, threads=None)` reads an official Lightning `.ckpt` (no pickle is
/// executed) or a `.safetensors` of ours; `threads` sets the size of its own thread pool
/// (default: one thread per core, shared).
#[pyclass(name = "Predictor", module = "monoscene", frozen)]
pub struct PyPredictor {
    inner: Arc<infer::Predictor>,
    pool: Option<rayon::ThreadPool>,
}

impl PyPredictor {
    /// Runs `f` on the predictor's pool, or the shared compute pool.
    fn run<R: Send>(&self, f: impl FnOnce() -> R + Send) -> R {
        match &self.pool {
            Some(pool) => pool.install(f),
            None => monoscene::model::ops::on_compute_pool(f),
        }
    }
}

#[pymethods]
impl PyPredictor {
    /// Loads a checkpoint (official `.ckpt` or our `.safetensors`) onto `device` (`"cpu"`,
    /// `"cuda"` or `"cuda:N"`).
    #[staticmethod]
    #[pyo3(signature = (path, threads=None, device="cpu"))]
    fn load(py: Python<'_>, path: PathBuf, threads: Option<usize>, device: &str) -> PyResult<Self> {
        use monoscene::model::device::{parse, DeviceError};
        let device = parse(device).map_err(|e| match e {
            DeviceError::Unknown(_) => PyValueError::new_err(e.to_string()),
            _ => PyRuntimeError::new_err(e.to_string()),
        })?;
        crate::threads_usable()?;
        let pool = match threads {
            None => None,
            Some(0) => return Err(PyValueError::new_err("threads: at least 1")),
            Some(n) if n > MAX_THREADS => {
                return Err(PyValueError::new_err(format!(
                    "threads: {n} is more than {MAX_THREADS}"
                )))
            }
            Some(n) => Some(
                monoscene::model::ops::compute_pool(n)
                    .map_err(|e| PyRuntimeError::new_err(format!("threads: {e}")))?,
            ),
        };
        use monoscene::model::{weights::WeightFile, MonoScene};
        // One reading of the file: its configuration, the warning, the weights.
        let (file, cfg) = py
            .detach(|| {
                let file = WeightFile::open(&path)?;
                let cfg = MonoScene::config_of(&file)?;
                Ok::<_, infer::InferError>((file, cfg))
            })
            .or_py()?;
        crate::warn_if_project_res_from_preset(py, &path, &file)?;
        let model = py
            .detach(|| {
                Ok::<_, infer::InferError>(MonoScene::load_with_config(file, &cfg, &device)?)
            })
            .or_py()?;
        let inner = infer::Predictor::new(model, device);
        Ok(Self {
            inner: Arc::new(inner),
            pool,
        })
    }

    /// `"NYU"`, `"kitti"` or `"kitti_360"`: the dataset geometry the network was trained for.
    #[getter]
    fn dataset(&self) -> &'static str {
        self.inner.dataset().name()
    }

    /// The output grid's shape, `(X, Y, Z)`.
    #[getter]
    fn grid_shape(&self) -> (usize, usize, usize) {
        let [x, y, z] = self.inner.model().config().full_scene_size;
        (x, y, z)
    }

    /// The class names, index = class id (0 = empty).
    #[getter]
    fn class_names(&self) -> Vec<String> {
        let cfg = self.inner.model().config();
        let names = monoscene::classes::classes(cfg.dataset).names;
        if names.len() == cfg.n_classes {
            names
        } else {
            (0..cfg.n_classes).map(|i| format!("class_{i}")).collect()
        }
    }

    /// Predicts one image: `image` a path or a uint8 array (`(H, W, 3)` RGB, `(H, W, 4)` RGBA
    /// or `(H, W)` grey), `camera` a
    /// `Camera`. Returns the labels, a uint8 array of `grid_shape`; with `logits=True`, the
    /// pair `(labels, logits)`, the logits a float32 array `(C, X, Y, Z)`. The GIL is
    /// released while the network runs.
    #[pyo3(signature = (image, camera, logits=false))]
    fn predict<'py>(
        &self,
        py: Python<'py>,
        image: &Bound<'py, PyAny>,
        camera: &PyCamera,
        logits: bool,
    ) -> PyResult<Bound<'py, PyAny>> {
        crate::threads_usable()?;
        let image = ImageArg::extract(image)?;
        let inner = Arc::clone(&self.inner);
        let camera = &camera.0;
        let pred = py
            .detach(|| {
                self.run(|| {
                    let p = prepare(Some(&inner), inner.dataset(), image, camera)?;
                    inner.predict(&p.sample)
                })
            })
            .or_py()?;
        let labels = new_array(py, pred.labels, &pred.dims)?;
        if !logits {
            return Ok(labels);
        }
        let l = tensor_to_numpy(py, &pred.logits)?;
        Ok((labels, l).into_pyobject(py)?.into_any())
    }

    fn __repr__(&self) -> String {
        let cfg = self.inner.model().config();
        format!(
            "Predictor(dataset={:?}, classes={}, grid={:?})",
            cfg.dataset.name(),
            cfg.n_classes,
            cfg.full_scene_size
        )
    }
}
