//! numpy arrays in and out: images, label grids and tensors, each checked for dtype, shape
//! and layout with an error naming what was expected.

use candle_core::{DType, Tensor};
use monoscene::data::image::RgbImage;
use numpy::{
    dtype, Element, PyArrayDescrMethods, PyArrayDyn, PyArrayMethods, PyUntypedArray,
    PyUntypedArrayMethods,
};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use std::path::PathBuf;

/// An image argument: a file to read, or pixels in memory.
pub enum ImageArg {
    /// A path (str or os.PathLike).
    Path(PathBuf),
    /// An `(H, W, 3)` uint8 array, copied.
    Pixels(RgbImage),
}

/// `what`'s dtype and shape as a message says them.
fn describe(a: &Bound<'_, PyUntypedArray>) -> String {
    let layout = if a.is_c_contiguous() {
        ""
    } else {
        ", not C-contiguous"
    };
    format!("dtype {} and shape {:?}{layout}", a.dtype(), a.shape())
}

/// The numpy array `obj`, or a `ValueError` naming `arg` and `expected`.
fn untyped<'py>(
    obj: &Bound<'py, PyAny>,
    arg: &str,
    expected: &str,
) -> PyResult<Bound<'py, PyUntypedArray>> {
    obj.cast::<PyUntypedArray>().cloned().map_err(|_| {
        let ty = obj
            .get_type()
            .name()
            .map(|n| n.to_string())
            .unwrap_or_else(|_| "?".into());
        PyValueError::new_err(format!("{arg}: expected {expected}, got a {ty}"))
    })
}

/// The elements of a C-contiguous array of element type `T`, or a `ValueError`.
fn elements<T: Element + Copy>(
    a: &Bound<'_, PyUntypedArray>,
    arg: &str,
    expected: &str,
) -> PyResult<Vec<T>> {
    let py = a.py();
    let bad = || PyValueError::new_err(format!("{arg}: expected {expected}, got {}", describe(a)));
    if !a.dtype().is_equiv_to(&dtype::<T>(py)) || !a.is_c_contiguous() {
        return Err(bad());
    }
    let typed = a.cast::<PyArrayDyn<T>>().map_err(|_| bad())?;
    let ro = typed.try_readonly()?;
    Ok(ro.as_slice().map_err(|_| bad())?.to_vec())
}

impl ImageArg {
    /// A path, or a C-contiguous uint8 array: `(H, W, 3)` RGB, `(H, W, 4)` RGBA or `(H, W)`
    /// grey, read as RGB as an image file of that kind is (grey repeated, alpha dropped).
    pub fn extract(obj: &Bound<'_, PyAny>) -> PyResult<Self> {
        if let Ok(path) = obj.extract::<PathBuf>() {
            return Ok(ImageArg::Path(path));
        }
        let expected = "a path, or a C-contiguous numpy array of dtype uint8 and shape (H, W, 3) \
                        (RGB), (H, W, 4) (RGBA) or (H, W) (grey)";
        let a = untyped(obj, "image", expected)?;
        let shape = a.shape().to_vec();
        let channels = match shape.as_slice() {
            [_, _] => 1,
            [_, _, c @ (3 | 4)] => *c,
            _ => {
                return Err(PyValueError::new_err(format!(
                    "image: expected {expected}, got {}",
                    describe(&a)
                )))
            }
        };
        let mut data = elements::<u8>(&a, "image", expected)?;
        if channels != 3 {
            data = data
                .chunks_exact(channels)
                .flat_map(|p| {
                    if channels == 1 {
                        [p[0]; 3]
                    } else {
                        [p[0], p[1], p[2]]
                    }
                })
                .collect();
        }
        let rgb = RgbImage::from_raw(shape[1], shape[0], data)
            .map_err(|e| PyValueError::new_err(format!("image: {e}")))?;
        Ok(ImageArg::Pixels(rgb))
    }
}

/// A float array of exactly `shape`, for cameras (`arg` names it in errors).
pub fn f64_matrix(obj: &Bound<'_, PyAny>, arg: &str, shape: &[usize]) -> PyResult<Vec<f64>> {
    let expected = format!(
        "a matrix of shape {shape:?} of real numbers (a numpy array of a float or integer \
         dtype, or nested lists)"
    );
    let np = obj.py().import("numpy")?;
    // Lists, tuples and tensors as numpy reads them.
    let array = np.call_method1("asarray", (obj,)).map_err(|e| {
        PyValueError::new_err(format!(
            "{arg}: expected {expected}: numpy cannot read it ({e})"
        ))
    })?;
    let a = untyped(&array, arg, &expected)?;
    if a.shape() != shape || !matches!(a.dtype().kind(), b'i' | b'u' | b'f') {
        return Err(PyValueError::new_err(format!(
            "{arg}: expected {expected}, got {}",
            describe(&a)
        )));
    }
    // numpy converts (and makes contiguous) a copy.
    let converted = np.call_method1("ascontiguousarray", (&array, "float64"))?;
    elements::<f64>(&converted.cast::<PyUntypedArray>()?.clone(), arg, &expected)
}

/// A grid of class ids or scores as a tensor: uint8, uint32, int64 kept; other integer
/// dtypes widened to int64; float32 kept (scores).
pub fn label_or_score_tensor(obj: &Bound<'_, PyAny>, arg: &str) -> PyResult<Tensor> {
    let expected = "a C-contiguous numpy array of integer class ids (or float32 scores)";
    let a = untyped(obj, arg, expected)?;
    let shape = a.shape().to_vec();
    let py = obj.py();
    let is = |d: Bound<'_, numpy::PyArrayDescr>| a.dtype().is_equiv_to(&d);
    let cpu = &candle_core::Device::Cpu;
    // The dtypes candle holds as they are, then those widened to int64.
    let widened = |v: Vec<i64>| Tensor::from_vec(v, shape.clone(), cpu);
    let tensor = if is(dtype::<u8>(py)) {
        Tensor::from_vec(elements::<u8>(&a, arg, expected)?, shape, cpu)
    } else if is(dtype::<u32>(py)) {
        Tensor::from_vec(elements::<u32>(&a, arg, expected)?, shape, cpu)
    } else if is(dtype::<f32>(py)) {
        Tensor::from_vec(elements::<f32>(&a, arg, expected)?, shape, cpu)
    } else if is(dtype::<i64>(py)) {
        Tensor::from_vec(elements::<i64>(&a, arg, expected)?, shape, cpu)
    } else if is(dtype::<i32>(py)) {
        widened(wide::<i32>(&a, arg, expected)?)
    } else if is(dtype::<u16>(py)) {
        widened(wide::<u16>(&a, arg, expected)?)
    } else if is(dtype::<i16>(py)) {
        widened(wide::<i16>(&a, arg, expected)?)
    } else if is(dtype::<i8>(py)) {
        widened(wide::<i8>(&a, arg, expected)?)
    } else if is(dtype::<bool>(py)) {
        widened(wide::<bool>(&a, arg, expected)?)
    } else {
        return Err(PyValueError::new_err(format!(
            "{arg}: expected {expected}, got {}",
            describe(&a)
        )));
    };
    tensor.map_err(|e| PyValueError::new_err(format!("{arg}: {e}")))
}

/// The elements of an integer (or bool) array, widened to int64.
fn wide<T: Element + Copy + Into<i64>>(
    a: &Bound<'_, PyUntypedArray>,
    arg: &str,
    expected: &str,
) -> PyResult<Vec<i64>> {
    Ok(elements::<T>(a, arg, expected)?
        .into_iter()
        .map(Into::into)
        .collect())
}

/// A new numpy array of `shape` holding `data`.
pub fn new_array<'py, T: Element>(
    py: Python<'py>,
    data: Vec<T>,
    shape: &[usize],
) -> PyResult<Bound<'py, PyAny>> {
    let flat = numpy::PyArray1::from_vec(py, data);
    Ok(flat.reshape(shape.to_vec())?.into_any())
}

/// A tensor as a numpy array of its dtype (bfloat16, which numpy lacks, as float32; a dtype
/// numpy has no counterpart for, too).
pub fn tensor_to_numpy<'py>(py: Python<'py>, t: &Tensor) -> PyResult<Bound<'py, PyAny>> {
    let shape = t.dims().to_vec();
    let flat = t
        .flatten_all()
        .map_err(|e| pyo3::exceptions::PyRuntimeError::new_err(e.to_string()))?;
    let err = |e: candle_core::Error| pyo3::exceptions::PyRuntimeError::new_err(e.to_string());
    match t.dtype() {
        DType::U8 => new_array(py, flat.to_vec1::<u8>().map_err(err)?, &shape),
        DType::U32 => new_array(py, flat.to_vec1::<u32>().map_err(err)?, &shape),
        DType::I16 => new_array(py, flat.to_vec1::<i16>().map_err(err)?, &shape),
        DType::I32 => new_array(py, flat.to_vec1::<i32>().map_err(err)?, &shape),
        DType::I64 => new_array(py, flat.to_vec1::<i64>().map_err(err)?, &shape),
        DType::F16 => new_array(py, flat.to_vec1::<half::f16>().map_err(err)?, &shape),
        DType::F64 => new_array(py, flat.to_vec1::<f64>().map_err(err)?, &shape),
        DType::F32 => new_array(py, flat.to_vec1::<f32>().map_err(err)?, &shape),
        _ => {
            let f = flat.to_dtype(DType::F32).map_err(err)?;
            new_array(py, f.to_vec1::<f32>().map_err(err)?, &shape)
        }
    }
}
