//! The `monoscene` Python package: [`Predictor`](predictor::PyPredictor) for labels from a
//! numpy image and its camera, `load_checkpoint` (a checkpoint's weights and
//! hyper-parameters, with no pickle executed), `export_onnx`, `write_html` and
//! `ssc_metrics`. The facade crate does the work; this crate converts arrays and errors.
//!
//! Errors cross as exceptions with the library's one-line messages: `OSError` (or its
//! `FileNotFoundError` / `PermissionError`) when a file cannot be read or written,
//! `ValueError` for everything wrong with what was given, `RuntimeError` for a failure of
//! the computation itself.

#![warn(missing_docs)]

mod arrays;
mod checkpoint;
mod functions;
mod predictor;

use pyo3::exceptions::{
    PyFileNotFoundError, PyOSError, PyPermissionError, PyRuntimeError, PyValueError,
};
use pyo3::prelude::*;
use std::error::Error as StdError;
use std::io::ErrorKind;
use std::sync::atomic::{AtomicBool, Ordering};

/// The exception for `e`: the first I/O error in its chain decides an `OSError` kind, a
/// computation error a `RuntimeError`, anything else is a `ValueError`.
pub(crate) fn to_py_err(e: &(dyn StdError + 'static)) -> PyErr {
    let msg = e.to_string();
    let mut cause: Option<&(dyn StdError + 'static)> = Some(e);
    while let Some(c) = cause {
        if let Some(io) = c.downcast_ref::<std::io::Error>() {
            return match io.kind() {
                ErrorKind::NotFound => PyFileNotFoundError::new_err(msg),
                ErrorKind::PermissionDenied => PyPermissionError::new_err(msg),
                _ => PyOSError::new_err(msg),
            };
        }
        if let Some(monoscene::data::DataError::MissingImage { .. }) = data_error(c) {
            return PyFileNotFoundError::new_err(msg);
        }
        cause = c.source();
    }
    match e.downcast_ref::<monoscene::infer::InferError>() {
        Some(monoscene::infer::InferError::Candle(_)) => PyRuntimeError::new_err(msg),
        _ => PyValueError::new_err(msg),
    }
}

/// The data error inside `e`, itself or wrapped: the wrappers are `#[error(transparent)]`,
/// whose `source()` skips the error they hold.
fn data_error<'a>(e: &'a (dyn StdError + 'static)) -> Option<&'a monoscene::data::DataError> {
    use monoscene::infer::InferError;
    match e.downcast_ref::<InferError>() {
        Some(InferError::Data(d)) | Some(InferError::Model(monoscene::model::Error::Data(d))) => {
            Some(d)
        }
        _ => e.downcast_ref(),
    }
}

/// Whether this process has started the compute threads (a predictor's load, a forward, a
/// view), and whether it is a child forked after that: the threads did not come along, and
/// work handed to them would wait for ever.
static THREADS_STARTED: AtomicBool = AtomicBool::new(false);
static FORKED_AFTER_THREADS: AtomicBool = AtomicBool::new(false);

#[cfg(unix)]
extern "C" fn after_fork_in_child() {
    // Only an atomic store: what a child of a threaded process may do before it execs.
    if THREADS_STARTED.load(Ordering::Relaxed) {
        FORKED_AFTER_THREADS.store(true, Ordering::Relaxed);
    }
}

/// Called before anything that runs on the compute threads: a `RuntimeError` in a process
/// forked after they started (multiprocessing's default start method on Linux), not a hang.
pub(crate) fn threads_usable() -> PyResult<()> {
    if FORKED_AFTER_THREADS.load(Ordering::Relaxed) {
        return Err(PyRuntimeError::new_err(
            "this process was forked after monoscene started its threads, which a fork does not \
             copy: start worker processes with multiprocessing's 'spawn' or 'forkserver' method \
             (multiprocessing.get_context(\"spawn\")), or load the predictor in each worker of \
             a parent that has not used monoscene",
        ));
    }
    THREADS_STARTED.store(true, Ordering::Relaxed);
    Ok(())
}

/// Warns (`UserWarning`) when `path` does not say FLoSP's 2D scales, whose preset values a
/// network trained with others predicts wrong labels with.
pub(crate) fn warn_if_project_res_from_preset(
    py: Python<'_>,
    path: &std::path::Path,
    file: &monoscene::model::weights::WeightFile,
) -> PyResult<()> {
    if !monoscene::model::MonoScene::project_res_from_preset(file).or_py()? {
        return Ok(());
    }
    let msg = format!(
        "{}: it does not say FLoSP's 2D scales (no hyper-parameters give project_res), so the \
         preset's project_res is used: a network trained with other scales predicts wrong \
         labels (`monoscene convert --project-res` writes a file that says them)",
        path.display()
    );
    let msg = std::ffi::CString::new(msg.replace('\0', "?")).unwrap_or_default();
    PyErr::warn(
        py,
        &py.get_type::<pyo3::exceptions::PyUserWarning>(),
        &msg,
        1,
    )
}

/// `?` on library results inside the bindings.
pub(crate) trait OrPyErr<T> {
    /// The value, or the exception of the error.
    fn or_py(self) -> PyResult<T>;
}

impl<T, E: StdError + 'static> OrPyErr<T> for Result<T, E> {
    fn or_py(self) -> PyResult<T> {
        self.map_err(|e| to_py_err(&e))
    }
}

/// MonoScene (monocular 3D semantic scene completion) in Rust: inference from numpy images,
/// safe checkpoint loading, ONNX export, the interactive view and the SSC metrics.
#[pymodule(name = "monoscene")]
fn monoscene_module(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    // numpy's C API is imported now, at import time, not inside the first call that makes
    // an array: a Ctrl-C arriving while it imports would panic there.
    m.py().import("numpy")?;
    numpy::PyArray1::<u8>::zeros(m.py(), 0, false);
    #[cfg(unix)]
    // SAFETY: the handler only stores an atomic; registering it has no other effect.
    unsafe {
        libc::pthread_atfork(None, None, Some(after_fork_in_child));
    }
    m.add_class::<predictor::PyPredictor>()?;
    m.add_class::<predictor::PyCamera>()?;
    m.add_function(wrap_pyfunction!(checkpoint::load_checkpoint, m)?)?;
    m.add_function(wrap_pyfunction!(functions::export_onnx, m)?)?;
    m.add_function(wrap_pyfunction!(functions::write_html, m)?)?;
    m.add_function(wrap_pyfunction!(functions::ssc_metrics, m)?)?;
    Ok(())
}
