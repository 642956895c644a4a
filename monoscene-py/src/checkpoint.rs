//! `load_checkpoint`: a checkpoint's weights and hyper-parameters as numpy and Python
//! values, read without executing anything of its pickle.

use crate::arrays::tensor_to_numpy;
use crate::OrPyErr;
use candle_core::Device;
use monoscene::model::weights::pickle::Value;
use monoscene::model::weights::{
    Checkpoint, WeightFile, CONFIG_METADATA_KEY, HPARAMS_METADATA_KEY,
};
use pyo3::exceptions::{PyUserWarning, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList, PyTuple};
use std::cell::Cell;
use std::path::PathBuf;

/// Deeper than any hyper-parameter of a MonoScene checkpoint; the unpickler bounds nesting
/// too, this keeps the conversion's own recursion bounded whatever the value.
const MAX_DEPTH: usize = 32;

/// An unpickled value as plain Python data: dicts, lists, tuples, scalars, strings and
/// bytes as themselves, tensors as numpy arrays, a class reference as its dotted name, an
/// object of a dict subclass (Lightning's `AttributeDict`) or an attribute holder (argparse's
/// `Namespace`) as a dict, numpy scalars as numbers, numpy arrays (flattened) and `torch.Size` as lists.
fn pickle_to_py<'py>(
    py: Python<'py>,
    v: &Value,
    ckpt: &Checkpoint,
    depth: usize,
    budget: &Cell<usize>,
) -> PyResult<Bound<'py, PyAny>> {
    if depth > MAX_DEPTH {
        return Err(PyValueError::new_err(format!(
            "{}: hyper_parameters nest deeper than {MAX_DEPTH} levels",
            ckpt.path().display()
        )));
    }
    let seq = |items: &[Value]| -> PyResult<Vec<Bound<'py, PyAny>>> {
        items
            .iter()
            .map(|x| pickle_to_py(py, x, ckpt, depth + 1, budget))
            .collect()
    };
    let dict = |items: &[(Value, Value)]| -> PyResult<Bound<'py, PyAny>> {
        let d = PyDict::new(py);
        for (k, x) in items {
            d.set_item(
                pickle_to_py(py, k, ckpt, depth + 1, budget)?,
                pickle_to_py(py, x, ckpt, depth + 1, budget)?,
            )?;
        }
        Ok(d.into_any())
    };
    // A numpy scalar or array, a torch.Size: the numbers it holds.
    if let Some(plain) = v.plain_data() {
        return pickle_to_py(py, &plain, ckpt, depth + 1, budget);
    }
    Ok(match v {
        Value::None => py.None().into_bound(py),
        Value::Bool(b) => b.into_pyobject(py)?.to_owned().into_any(),
        Value::Int(i) => i.into_pyobject(py)?.into_any(),
        Value::Float(f) => f.into_pyobject(py)?.into_any(),
        Value::Str(s) => s.into_pyobject(py)?.into_any(),
        Value::Bytes(b) => pyo3::types::PyBytes::new(py, b).into_any(),
        Value::List(items) | Value::Set(items) => PyList::new(py, seq(items)?)?.into_any(),
        Value::Tuple(items) => PyTuple::new(py, seq(items)?)?.into_any(),
        Value::Dict(items) => dict(items)?,
        Value::Global { module, name } => format!("{module}.{name}").into_pyobject(py)?.into_any(),
        Value::Tensor(t) => {
            charge(ckpt, budget, t.copy_bytes())?;
            tensor_to_numpy(py, &ckpt.load_ref(t, &Device::Cpu).or_py()?)?
        }
        Value::Object { list, .. } if !list.is_empty() => PyList::new(py, seq(list)?)?.into_any(),
        Value::Object { .. } if v.items().is_some_and(|i| !i.is_empty()) => {
            dict(v.items().unwrap_or_default())?
        }
        Value::PersId(_) | Value::Object { .. } => v.brief().into_pyobject(py)?.into_any(),
    })
}

/// Takes `bytes` of copies out of what is left of the checkpoint's [`Checkpoint::copy_budget`]
/// (a small file can describe tensors far larger than it is), or says the file asks for more.
fn charge(ckpt: &Checkpoint, budget: &Cell<usize>, bytes: Option<usize>) -> PyResult<()> {
    match bytes.and_then(|b| budget.get().checked_sub(b)) {
        Some(left) => {
            budget.set(left);
            Ok(())
        }
        None => Err(PyValueError::new_err(format!(
            "{}: its tensors would take more than {} MiB as arrays, far more than the file holds",
            ckpt.path().display(),
            ckpt.copy_budget() >> 20
        ))),
    }
}

/// A JSON text of a safetensors file's metadata as Python data.
fn json_to_py<'py>(py: Python<'py>, text: &str) -> PyResult<Bound<'py, PyAny>> {
    py.import("json")?.call_method1("loads", (text,))
}

/// Reads a MonoScene checkpoint, an official Lightning `.ckpt` or a `.safetensors` of
/// ours, or any torch state dict (a `.pth`, zip or of torch < 1.6), with the CLI's checks
/// and without executing any of its pickle: a safe replacement for `torch.load` of such a
/// file.
///
/// Returns `(weights, hyper_parameters)`: the state dict as a dict of numpy arrays in the
/// stored dtype (bfloat16 as float32, bool as uint8; int8 is refused), sorted by key; the
/// `.ckpt`'s `hyper_parameters` (tensors as arrays), or the hyper-parameters (else the
/// network's configuration) a safetensors file of ours stores, as a dict. A training checkpoint's
/// optimizer state is left out. A pickle that asks to call anything beyond plain data is
/// read as inert data, with a `UserWarning` naming the calls.
#[pyfunction]
pub fn load_checkpoint<'py>(
    py: Python<'py>,
    path: PathBuf,
) -> PyResult<(Bound<'py, PyDict>, Bound<'py, PyAny>)> {
    let file = py.detach(|| WeightFile::open(&path)).or_py()?;
    if !file.foreign_calls().is_empty() {
        let calls = file.foreign_calls().join(", ");
        let calls: String = calls.chars().take(400).collect();
        PyErr::warn(
            py,
            &py.get_type::<PyUserWarning>(),
            &std::ffi::CString::new(
                format!(
                    "{}: its pickle asks to call {calls}; nothing was run (read as inert data)",
                    path.display()
                )
                .replace('\0', "?"),
            )
            .unwrap_or_default(),
            1,
        )?;
    }
    // A safetensors file's tensors are disjoint extents of it: no bound beyond its size.
    let budget = Cell::new(usize::MAX);
    if let WeightFile::Checkpoint(c) = &file {
        budget.set(c.copies_fit("as arrays").or_py()?);
    }
    let weights = PyDict::new(py);
    for (key, _) in file.shapes() {
        let t = file.tensor(&key, &Device::Cpu).or_py()?;
        weights.set_item(&key, tensor_to_numpy(py, &t)?)?;
    }
    let hparams = match &file {
        WeightFile::Checkpoint(c) => match c.hyper_parameters() {
            Some(v) => pickle_to_py(py, v, c, 0, &budget)?,
            None => PyDict::new(py).into_any(),
        },
        WeightFile::Safetensors(s) => {
            let meta = s.metadata();
            match meta
                .get(HPARAMS_METADATA_KEY)
                .or_else(|| meta.get(CONFIG_METADATA_KEY))
            {
                Some(text) => json_to_py(py, text).map_err(|_| {
                    PyValueError::new_err(format!(
                        "{}: its metadata holds hyper-parameters that are not JSON",
                        path.display()
                    ))
                })?,
                None => PyDict::new(py).into_any(),
            }
        }
    };
    Ok((weights, hparams))
}
