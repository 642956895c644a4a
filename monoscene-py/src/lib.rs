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
    m.add_class::<predictor::PyPredictor>()?;
    m.add_class::<predictor::PyCamera>()?;
    m.add_function(wrap_pyfunction!(checkpoint::load_checkpoint, m)?)?;
    m.add_function(wrap_pyfunction!(functions::export_onnx, m)?)?;
    m.add_function(wrap_pyfunction!(functions::write_html, m)?)?;
    m.add_function(wrap_pyfunction!(functions::ssc_metrics, m)?)?;
    Ok(())
}
