//! A small unpickler for the `data.pkl` of torch zip checkpoints: it builds plain values
//! (dicts, lists, numbers, strings), recognises torch tensors (`_rebuild_tensor_v2` and the
//! parameter / subclass wrappers) and keeps every other class instance as an [`Value::Object`]
//! that still records its dict items, list items and state, so dict subclasses such as
//! Lightning's `AttributeDict` (`REDUCE`/`NEWOBJ` of the class, then `SETITEMS`) read like
//! dicts. No code is ever run.
//!
//! The file is a stranger's, so what it can make the reader do is bounded: values nest at
//! most [`MAX_DEPTH`] levels (so building, comparing and dropping them cannot overflow the
//! stack), and the copies that `DUP` and the memo make are charged against a budget
//! proportional to the pickle's size (so a few hundred bytes cannot ask for exponential
//! memory or quadratic time). Every length is checked against the bytes that remain.
//!
//! The memo holds copies, not shared objects: a container fetched from the memo (`BINGET`)
//! reads as it is when fetched, copied from the stack while it is built there, or, once it has
//! left the stack (filled then), from a copy made as it left, in a second pass over the pickle
//! that a first pass which fetched such a container asks for (torch's writer fetches none: one
//! pass, and no copies beyond the memo's own). A reference of a container to itself reads as
//! the container was when the reference was made, so a pickle cannot build a cycle.

use crate::error::brief;
use candle_core::DType;
use std::collections::{HashMap, HashSet};

/// A reference to a tensor stored in the checkpoint's `data/<storage>` entry.
#[derive(Clone, Debug, PartialEq)]
pub struct TensorRef {
    /// The storage's key (its entry is `<archive>/data/<key>`).
    pub storage: String,
    /// Element type.
    pub dtype: DType,
    /// Offset of the first element, in elements.
    pub offset: usize,
    /// Shape.
    pub shape: Vec<usize>,
    /// Strides, in elements.
    pub stride: Vec<usize>,
}

impl TensorRef {
    /// The bytes of the tensor's row-major copy, `None` past `usize`.
    pub fn copy_bytes(&self) -> Option<usize> {
        let numel = self
            .shape
            .iter()
            .try_fold(1usize, |n, &d| n.checked_mul(d))?;
        numel.checked_mul(self.dtype.size_in_bytes())
    }
}

/// An unpickled value.
#[derive(Clone, Debug, PartialEq)]
pub enum Value {
    /// `None`.
    None,
    /// A bool.
    Bool(bool),
    /// An int (values beyond 64 bits are rejected).
    Int(i64),
    /// A float.
    Float(f64),
    /// A str.
    Str(String),
    /// bytes / bytearray.
    Bytes(Vec<u8>),
    /// A list.
    List(Vec<Value>),
    /// A tuple.
    Tuple(Vec<Value>),
    /// A dict or OrderedDict, in insertion order.
    Dict(Vec<(Value, Value)>),
    /// A set or frozenset.
    Set(Vec<Value>),
    /// A global (class or function) reference.
    Global {
        /// Module.
        module: String,
        /// Name.
        name: String,
    },
    /// A persistent id (torch storages).
    PersId(Box<Value>),
    /// A torch tensor.
    Tensor(TensorRef),
    /// An instance of another class: its constructor call and what was added to it.
    Object {
        /// The class (or callable).
        class: Box<Value>,
        /// The constructor arguments.
        args: Box<Value>,
        /// Items added by SETITEM(S) (dict subclasses).
        items: Vec<(Value, Value)>,
        /// Items added by APPEND(S) (list subclasses).
        list: Vec<Value>,
        /// The `BUILD` state.
        state: Option<Box<Value>>,
    },
}

impl Value {
    /// The key-value pairs of a dict or of a dict-like object.
    pub fn items(&self) -> Option<&[(Value, Value)]> {
        match self {
            Value::Dict(d) => Some(d),
            // An attribute holder (argparse's Namespace): its attributes are its BUILD state.
            Value::Object {
                items,
                state: Some(state),
                ..
            } if items.is_empty() && matches!(**state, Value::Dict(_)) => state.items(),
            Value::Object { items, .. } => Some(items),
            _ => None,
        }
    }

    /// The value under the string key `key` of a dict (or dict-like object).
    pub fn get(&self, key: &str) -> Option<&Value> {
        self.items()?.iter().find_map(|(k, v)| match k {
            Value::Str(s) if s == key => Some(v),
            _ => None,
        })
    }

    /// The string, if this is one.
    pub fn as_str(&self) -> Option<&str> {
        match self {
            Value::Str(s) => Some(s),
            _ => None,
        }
    }

    /// The integer, if this is an int (or a bool).
    pub fn as_i64(&self) -> Option<i64> {
        match self {
            Value::Int(i) => Some(*i),
            Value::Bool(b) => Some(*b as i64),
            Value::Object { .. } => self.numpy_scalar()?.as_i64(),
            _ => None,
        }
    }

    /// The class (`module.name`, quoted briefly) of an object built by calling it.
    pub fn class_name(&self) -> Option<String> {
        match self {
            Value::Object { class, .. } => match &**class {
                Value::Global { module, name } => Some(brief(&format_args!("{module}.{name}"))),
                _ => None,
            },
            _ => None,
        }
    }

    /// This value, or the plain value a numpy value or `torch.Size` holds
    /// ([`Value::plain_data`]).
    pub fn as_plain(&self) -> std::borrow::Cow<'_, Value> {
        match self.plain_data() {
            Some(plain) => std::borrow::Cow::Owned(plain),
            None => std::borrow::Cow::Borrowed(self),
        }
    }

    /// The number a numpy scalar holds (see [`Value::plain_data`]).
    fn numpy_scalar(&self) -> Option<Value> {
        let Value::Object { class, .. } = self else {
            return None;
        };
        let scalar = matches!(&**class, Value::Global { name, .. } if name == "scalar");
        self.plain_data().filter(|_| scalar)
    }

    /// The number, if this is an int or a float.
    pub fn as_f64(&self) -> Option<f64> {
        match self {
            Value::Int(i) => Some(*i as f64),
            Value::Float(f) => Some(*f),
            Value::Object { .. } => self.numpy_scalar()?.as_f64(),
            _ => None,
        }
    }

    /// The bool, if this is one.
    pub fn as_bool(&self) -> Option<bool> {
        match self {
            Value::Bool(b) => Some(*b),
            Value::Int(i) => Some(*i != 0),
            Value::Object { .. } => self.numpy_scalar()?.as_bool(),
            _ => None,
        }
    }

    /// A description of the value for error messages, at most
    /// [`BRIEF_LEN`](crate::error::BRIEF_LEN) bytes
    /// (a value from a file can be arbitrarily large).
    pub fn brief(&self) -> String {
        brief(self)
    }

    /// The callables (`module.name`) the pickle asked to call beyond those that build plain
    /// data ([`DATA_CALLABLES`] and the tensor rebuilds): each was read as an inert
    /// [`Value::Object`] and never run. At most `max` names, each once, in file order.
    pub fn foreign_calls(&self, max: usize) -> Vec<String> {
        let mut found: Vec<String> = Vec::new();
        let mut todo: Vec<&Value> = vec![self];
        while let Some(v) = todo.pop() {
            if found.len() >= max {
                break;
            }
            if let Value::Object { class, .. } = v {
                if let Value::Global { module, name } = &**class {
                    let full = brief(&format_args!("{module}.{name}"));
                    if !builds_data(module, name) && !found.contains(&full) {
                        found.push(full);
                    }
                }
            }
            todo.extend(v.children().into_iter().rev());
        }
        found
    }

    /// Every tensor inside this value, in file order.
    pub fn tensor_refs(&self) -> Vec<&TensorRef> {
        let mut found = Vec::new();
        let mut todo = vec![self];
        while let Some(v) = todo.pop() {
            if let Value::Tensor(t) = v {
                found.push(t);
            }
            todo.extend(v.children().into_iter().rev());
        }
        found
    }

    /// The values directly inside this one, in file order.
    fn children(&self) -> Vec<&Value> {
        match self {
            Value::List(s) | Value::Tuple(s) | Value::Set(s) => s.iter().collect(),
            Value::Dict(d) => d.iter().flat_map(|(k, x)| [k, x]).collect(),
            Value::PersId(p) => vec![&**p],
            Value::Object {
                class,
                args,
                items,
                list,
                state,
            } => [&**class, &**args]
                .into_iter()
                .chain(items.iter().flat_map(|(k, x)| [k, x]))
                .chain(list.iter())
                .chain(state.as_deref())
                .collect(),
            _ => Vec::new(),
        }
    }

    /// The elements of a list or tuple.
    pub fn as_seq(&self) -> Option<&[Value]> {
        match self {
            Value::List(v) | Value::Tuple(v) => Some(v),
            Value::Object { list, .. } if !list.is_empty() => Some(list),
            _ => None,
        }
    }

    /// The plain value a numpy scalar (`np.float64(1e-4)`: an int, float or bool), a numpy
    /// array (`np.array([..])`: a flat list of them) or a `torch.Size` (a list of ints) holds,
    /// as pickle wrote it: data, not a call. `None` for anything else, or data of another
    /// byte order or element type.
    pub fn plain_data(&self) -> Option<Value> {
        let Value::Object {
            class, args, state, ..
        } = self
        else {
            return None;
        };
        let Value::Global { module, name } = &**class else {
            return None;
        };
        let numpy = matches!(
            module.as_str(),
            "numpy.core.multiarray" | "numpy._core.multiarray"
        );
        let args = args.as_seq()?;
        match (module.as_str(), name.as_str()) {
            ("omegaconf.dictconfig" | "omegaconf.listconfig" | "omegaconf.nodes", _) => {
                omegaconf_data(state.as_deref()?)
            }
            // Protocol 2's bytes (see `raw_bytes`).
            ("_codecs", "encode") => raw_bytes(self).map(Value::Bytes),
            ("torch", "Size") => {
                let dims = args.first()?.as_seq()?;
                dims.iter()
                    .map(|d| d.as_i64().map(Value::Int))
                    .collect::<Option<Vec<_>>>()
                    .map(Value::List)
            }
            (_, "scalar") if numpy => {
                let [dtype, data] = args else { return None };
                let values = numpy_values(dtype, &raw_bytes(data)?)?;
                let [one] = <[Value; 1]>::try_from(values).ok()?;
                Some(one)
            }
            // _reconstruct(ndarray, (0,), b'b') with the state (version, shape, dtype,
            // fortran order, data).
            (_, "_reconstruct") if numpy => {
                let st = state.as_deref()?.as_seq()?;
                let [_, shape, dtype, Value::Bool(false), data] = st else {
                    return None;
                };
                numpy_array(shape, dtype, data)
            }
            // Protocol 5: _frombuffer(data, dtype, shape, order); one dimension reads the same
            // in either order.
            ("numpy.core.numeric" | "numpy._core.numeric", "_frombuffer") => {
                let [data, dtype, shape, Value::Str(order)] = args else {
                    return None;
                };
                let dims = shape.as_seq()?;
                (order == "C" || dims.len() <= 1).then_some(())?;
                numpy_array(shape, dtype, data)
            }
            _ => None,
        }
    }
}

/// A numpy array of `shape` and `dtype` in C order, from its `data`, as the flat list of its
/// values.
fn numpy_array(shape: &Value, dtype: &Value, data: &Value) -> Option<Value> {
    let count = shape.as_seq()?.iter().try_fold(1usize, |n, d| {
        n.checked_mul(usize::try_from(d.as_i64()?).ok()?)
    })?;
    // A hyper-parameter's array is short; each value read takes tens of bytes.
    if count > MAX_PLAIN_VALUES {
        return None;
    }
    let values = numpy_values(dtype, &raw_bytes(data)?)?;
    (values.len() == count).then_some(Value::List(values))
}

/// The value an OmegaConf container or node (a Hydra config saved as hyper-parameters) holds,
/// from its `BUILD` state: a `DictConfig`'s `_content` as a dict, a `ListConfig`'s as a list, a
/// node's `_val`, each element as plain data. OmegaConf's missing value `???` reads as `None`;
/// an interpolation (`${..}`) stays the string it is. The recursion follows the values' nesting,
/// which the unpickler bounds by [`MAX_DEPTH`].
fn omegaconf_data(state: &Value) -> Option<Value> {
    let plain = |v: &Value| match v {
        Value::Str(s) if s == "???" => Value::None,
        v => v.plain_data().unwrap_or_else(|| v.clone()),
    };
    let content = state.get("_content").or_else(|| state.get("_val"))?;
    Some(match content {
        Value::Dict(d) => Value::Dict(d.iter().map(|(k, v)| (plain(k), plain(v))).collect()),
        Value::List(l) => Value::List(l.iter().map(plain).collect()),
        v => plain(v),
    })
}

/// The most values a numpy array read as plain data holds (class weights: one a class).
const MAX_PLAIN_VALUES: usize = 1 << 16;

/// The bytes of a pickled `bytes`, or of `_codecs.encode(text, 'latin1')` or `bytes()`, which
/// pickle protocol 2 writes for them.
fn raw_bytes(v: &Value) -> Option<Vec<u8>> {
    match v {
        Value::Bytes(b) => Some(b.clone()),
        Value::Object { class, args, .. } => {
            let Value::Global { module, name } = &**class else {
                return None;
            };
            let empty = matches!(module.as_str(), "builtins" | "__builtin__") && name == "bytes";
            if empty && args.as_seq()?.is_empty() {
                return Some(Vec::new());
            }
            let [Value::Str(text), Value::Str(codec)] = args.as_seq()? else {
                return None;
            };
            if (module.as_str(), name.as_str()) != ("_codecs", "encode") || codec != "latin1" {
                return None;
            }
            text.chars()
                .map(|c| u8::try_from(u32::from(c)).ok())
                .collect()
        }
        _ => None,
    }
}

/// The little-endian elements of a numpy `dtype` (`dtype('f8', False, True)` with its state
/// naming the byte order) in `bytes`, as ints, floats or bools.
fn numpy_values(dtype: &Value, bytes: &[u8]) -> Option<Vec<Value>> {
    let Value::Object {
        class, args, state, ..
    } = dtype
    else {
        return None;
    };
    if !matches!(&**class, Value::Global { module, name } if module == "numpy" && name == "dtype") {
        return None;
    }
    let order = state.as_deref().and_then(|s| s.as_seq()?.get(1)?.as_str());
    if order.is_some_and(|o| o == ">") {
        return None;
    }
    let code = args.as_seq()?.first()?.as_str()?;
    let size: usize = code.get(1..)?.parse().ok()?;
    if size == 0 || size > 8 || !bytes.len().is_multiple_of(size) {
        return None;
    }
    if bytes.len() / size > MAX_PLAIN_VALUES {
        return None;
    }
    bytes
        .chunks_exact(size)
        .map(|c| {
            let mut b = [0u8; 8];
            b[..size].copy_from_slice(c);
            let bits = u64::from_le_bytes(b);
            // Sign-extended from `size` bytes.
            let signed = (bits << (64 - 8 * size)) as i64 >> (64 - 8 * size);
            Some(match (code.as_bytes()[0], size) {
                (b'f', 8) => Value::Float(f64::from_bits(bits)),
                (b'f', 4) => Value::Float(f64::from(f32::from_bits(bits as u32))),
                (b'i', _) => Value::Int(signed),
                (b'u', _) => Value::Int(i64::try_from(bits).ok()?),
                (b'b', 1) => Value::Bool(bits != 0),
                _ => return None,
            })
        })
        .collect()
}

/// Callables whose calls build plain data in the checkpoints MonoScene meets (module, name or
/// `*`): Lightning's and argparse's attribute holders, numpy scalars and arrays, versions and
/// paths. Their calls are read as [`Value::Object`]s like any other, but are not reported by
/// [`Value::foreign_calls`].
pub const DATA_CALLABLES: &[(&str, &str)] = &[
    ("pytorch_lightning.utilities.parsing", "AttributeDict"),
    ("lightning.pytorch.utilities.parsing", "AttributeDict"),
    ("lightning_fabric.utilities.data", "AttributeDict"),
    ("argparse", "Namespace"),
    ("numpy.core.multiarray", "scalar"),
    ("numpy._core.multiarray", "scalar"),
    ("numpy.core.multiarray", "_reconstruct"),
    ("numpy._core.multiarray", "_reconstruct"),
    ("numpy.core.numeric", "_frombuffer"),
    ("numpy._core.numeric", "_frombuffer"),
    ("numpy", "dtype"),
    ("numpy", "ndarray"),
    ("builtins", "bytes"),
    ("__builtin__", "bytes"),
    ("_codecs", "encode"),
    ("torch.torch_version", "TorchVersion"),
    ("torch", "device"),
    ("torch", "Size"),
    ("pathlib", "PosixPath"),
    ("pathlib", "WindowsPath"),
    ("collections", "defaultdict"),
    ("collections", "Counter"),
    ("builtins", "list"),
    ("builtins", "tuple"),
    ("omegaconf.dictconfig", "DictConfig"),
    ("omegaconf.listconfig", "ListConfig"),
    ("omegaconf.nodes", "*"),
    ("omegaconf.base", "ContainerMetadata"),
    ("omegaconf.base", "Metadata"),
];

/// Whether a call of `module.name` builds plain data ([`DATA_CALLABLES`]).
pub fn builds_data(module: &str, name: &str) -> bool {
    DATA_CALLABLES
        .iter()
        .any(|(m, n)| *m == module && (*n == "*" || *n == name))
}

/// The deepest nesting of values a pickle may build (torch and Lightning checkpoints nest
/// fewer than 20 levels).
pub const MAX_DEPTH: usize = 100;

/// The memory a pickle's values may take, beyond [`BUDGET_PER_BYTE`] bytes per byte of the
/// pickle, and never more than [`BUDGET_MAX`] in all: enough for any checkpoint (a MonoScene
/// Lightning checkpoint's values take a few MiB), far from what a machine holds.
const BUDGET_BASE: usize = 64 << 20;
const BUDGET_PER_BYTE: usize = 32;
const BUDGET_MAX: usize = 512 << 20;

/// An unpickling error (the caller adds the file name).
#[derive(Debug, Clone, PartialEq)]
pub struct PickleError(pub String);

impl std::fmt::Display for PickleError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}

type PResult<T> = std::result::Result<T, PickleError>;

fn err<T>(msg: impl Into<String>) -> PResult<T> {
    Err(PickleError(msg.into()))
}

struct Reader<'a> {
    data: &'a [u8],
    pos: usize,
}

impl<'a> Reader<'a> {
    fn take(&mut self, n: usize) -> PResult<&'a [u8]> {
        let rest = self.data.len() - self.pos;
        if n > rest {
            return err(format!(
                "truncated pickle: {n} bytes wanted at byte {}, {rest} remain",
                self.pos
            ));
        }
        let s = &self.data[self.pos..self.pos + n];
        self.pos += n;
        Ok(s)
    }
    fn array<const N: usize>(&mut self) -> PResult<[u8; N]> {
        let mut a = [0u8; N];
        a.copy_from_slice(self.take(N)?);
        Ok(a)
    }
    fn u8(&mut self) -> PResult<u8> {
        Ok(self.take(1)?[0])
    }
    fn u16(&mut self) -> PResult<u16> {
        Ok(u16::from_le_bytes(self.array()?))
    }
    fn u32(&mut self) -> PResult<u32> {
        Ok(u32::from_le_bytes(self.array()?))
    }
    /// A 1-, 4- or 8-byte length field.
    fn len(&mut self, bytes: usize) -> PResult<usize> {
        let n = match bytes {
            1 => self.u8()? as u64,
            4 => self.u32()? as u64,
            _ => u64::from_le_bytes(self.array()?),
        };
        usize::try_from(n).map_err(|_| PickleError(format!("length {n} in pickle is too large")))
    }
    fn line(&mut self) -> PResult<&'a str> {
        let rest = &self.data[self.pos..];
        let Some(n) = rest.iter().position(|&b| b == b'\n') else {
            return err(format!("unterminated text line at byte {}", self.pos));
        };
        self.pos += n + 1;
        std::str::from_utf8(&rest[..n]).map_err(|_| PickleError("non-UTF-8 text in pickle".into()))
    }
    fn string(&mut self, n: usize) -> PResult<String> {
        let b = self.take(n)?;
        String::from_utf8(b.to_vec()).map_err(|_| PickleError("invalid UTF-8 string".into()))
    }
}

fn storage_dtype(name: &str) -> PResult<DType> {
    Ok(match name {
        "FloatStorage" => DType::F32,
        "DoubleStorage" => DType::F64,
        "HalfStorage" => DType::F16,
        "BFloat16Storage" => DType::BF16,
        "LongStorage" => DType::I64,
        "IntStorage" => DType::I32,
        "ShortStorage" => DType::I16,
        "ByteStorage" | "BoolStorage" => DType::U8,
        other => return err(format!("unsupported tensor storage type {}", brief(&other))),
    })
}

fn usize_seq(v: &Value, what: &str) -> PResult<Vec<usize>> {
    let seq = v
        .as_seq()
        .ok_or_else(|| PickleError(format!("tensor {what} is not a tuple: {}", brief(v))))?;
    seq.iter()
        .map(|x| match x.as_i64().map(usize::try_from) {
            Some(Ok(i)) => Ok(i),
            _ => err(format!("tensor {what} has a bad entry {}", brief(x))),
        })
        .collect()
}

/// The most axes a tensor may have (numpy's limit; torch's is lower).
const MAX_RANK: usize = 64;

/// `_rebuild_tensor_v2(storage, storage_offset, size, stride, requires_grad, hooks, ...)`.
/// The layout is checked against the storage when the tensor is read.
fn rebuild_tensor(args: &Value) -> PResult<Value> {
    let a = args
        .as_seq()
        .ok_or_else(|| PickleError("tensor arguments are not a tuple".into()))?;
    if a.len() < 4 {
        return err(format!("tensor rebuild with {} arguments", a.len()));
    }
    let pid = match &a[0] {
        Value::PersId(p) => p,
        other => {
            return err(format!(
                "tensor storage is not a persistent id: {}",
                brief(other)
            ))
        }
    };
    let p = pid
        .as_seq()
        .ok_or_else(|| PickleError("storage id is not a tuple".into()))?;
    if p.len() < 5 || p[0].as_str() != Some("storage") {
        return err(format!("unexpected storage id {}", brief(pid)));
    }
    let dtype = match &p[1] {
        Value::Global { name, .. } => storage_dtype(name)?,
        other => return err(format!("storage type is not a class: {}", brief(other))),
    };
    let storage = match &p[2] {
        Value::Str(s) => s.clone(),
        Value::Int(i) => i.to_string(),
        other => return err(format!("storage key is not a string: {}", brief(other))),
    };
    // torch < 1.6 adds the storage's view: a tensor on a slice of a storage, which its own
    // format (and ours) does not describe.
    if p.get(5).is_some_and(|v| *v != Value::None) {
        return err(format!(
            "a tensor on a view of a storage (torch < 1.6): {}",
            brief(pid)
        ));
    }
    let offset = match a[1].as_i64().map(usize::try_from) {
        Some(Ok(o)) => o,
        _ => return err(format!("bad storage offset {}", brief(&a[1]))),
    };
    let (shape, stride) = (usize_seq(&a[2], "size")?, usize_seq(&a[3], "stride")?);
    if shape.len() > MAX_RANK {
        return err(format!(
            "a tensor of {} axes, more than numpy's {MAX_RANK}",
            shape.len()
        ));
    }
    Ok(Value::Tensor(TensorRef {
        storage,
        dtype,
        offset,
        shape,
        stride,
    }))
}

/// The elements of a list, tuple or list-like object, taken out of it.
fn into_seq(v: Value) -> Option<Vec<Value>> {
    match v {
        Value::List(v) | Value::Tuple(v) => Some(v),
        Value::Object { list, .. } if !list.is_empty() => Some(list),
        _ => None,
    }
}

/// What `callable(*args)` becomes (the arguments move into the result: nothing is copied).
fn call(callable: Value, args: Value) -> PResult<Value> {
    if let Value::Global { module, name } = &callable {
        match (module.as_str(), name.as_str()) {
            ("collections", "OrderedDict") | ("builtins", "dict") | ("__builtin__", "dict") => {
                let pairs = into_seq(args)
                    .filter(|a| matches!(a.as_slice(), [Value::List(_)]))
                    .and_then(|a| a.into_iter().next())
                    .and_then(into_seq)
                    .unwrap_or_default();
                let d = pairs
                    .into_iter()
                    .filter_map(into_seq)
                    .filter(|kv| kv.len() == 2)
                    .filter_map(|kv| {
                        let mut kv = kv.into_iter();
                        Some((kv.next()?, kv.next()?))
                    })
                    .collect();
                return Ok(Value::Dict(d));
            }
            ("torch._utils", "_rebuild_tensor_v2") | ("torch._utils", "_rebuild_tensor") => {
                return rebuild_tensor(&args)
            }
            ("torch._utils", "_rebuild_parameter")
            | ("torch._utils", "_rebuild_parameter_with_state") => {
                return into_seq(args)
                    .and_then(|a| a.into_iter().next())
                    .ok_or_else(|| PickleError("parameter rebuild without data".into()));
            }
            ("torch._tensor", "_rebuild_from_type_v2") => {
                // (func, new_type, args, state): the tensor is func(*args). Each level of
                // this recursion unwraps one level of nesting, so it is bounded by MAX_DEPTH.
                if let Some(a) = into_seq(args).filter(|a| a.len() >= 3) {
                    let mut a = a.into_iter();
                    if let (Some(func), Some(_ty), Some(inner)) = (a.next(), a.next(), a.next()) {
                        return call(func, inner);
                    }
                }
                return err("_rebuild_from_type_v2 with bad arguments");
            }
            ("builtins" | "__builtin__", "set" | "frozenset") => {
                let items = into_seq(args)
                    .and_then(|a| a.into_iter().next())
                    .and_then(into_seq)
                    .unwrap_or_default();
                return Ok(Value::Set(items));
            }
            // Protocols 0 and 1 build an instance as _reconstructor(cls, object, None): an
            // instance of cls, its state set by BUILD after.
            // A dict subclass's (Lightning's AttributeDict) is _reconstructor(cls, dict, items).
            ("copy_reg", "_reconstructor") | ("copyreg", "_reconstructor") => {
                if let Some([cls @ Value::Global { .. }, Value::Global { module, name }, state]) =
                    args.as_seq()
                {
                    let builtin = matches!(module.as_str(), "builtins" | "__builtin__");
                    match (builtin, name.as_str(), state) {
                        (true, "object", Value::None) => {
                            return call(cls.clone(), Value::Tuple(Vec::new()))
                        }
                        (true, "dict", Value::Dict(items)) => {
                            return Ok(Value::Object {
                                class: Box::new(cls.clone()),
                                args: Box::new(Value::Tuple(Vec::new())),
                                items: items.clone(),
                                list: Vec::new(),
                                state: None,
                            });
                        }
                        _ => {}
                    }
                }
            }
            _ => {}
        }
    }
    Ok(Value::Object {
        class: Box::new(callable),
        args: Box::new(args),
        items: Vec::new(),
        list: Vec::new(),
        state: None,
    })
}

/// A value on the stack or in the memo, with a bound on its nesting depth.
struct Slot {
    value: Value,
    depth: usize,
    /// The memo ids this stack value was put under (an id put again on another value since
    /// is left here, and skipped: [`Machine::live`] says where it is), and whether it has
    /// grown since: the memo holds copies, so a reference to a container put while empty and
    /// filled after is copied from the stack while it is there, and after that from a copy
    /// made as it leaves the stack (complete then) when a second pass asks for it.
    memo_ids: Vec<u64>,
    grown: bool,
}

/// What a value's place on the stack or in the memo is charged: its value and depth (the
/// memo bookkeeping of a [`Slot`], empty for nearly every value, is charged by the PUTs
/// that fill it).
const SLOT_BYTES: usize = std::mem::size_of::<(Value, usize)>();

impl Slot {
    fn new(value: Value, depth: usize) -> Self {
        Slot {
            value,
            depth,
            memo_ids: Vec::new(),
            grown: false,
        }
    }
}

/// The memory `v` itself takes (its own allocation and text), without its children: its slot
/// counted twice, for the slack of the vectors that hold it.
fn own_bytes(v: &Value) -> usize {
    2 * SLOT_BYTES
        + match v {
            Value::Str(s) => s.len(),
            Value::Bytes(b) => b.len(),
            Value::Global { module, name } => module.len() + name.len(),
            Value::Tensor(t) => t.storage.len() + 16 * t.shape.len(),
            Value::Dict(d) | Value::Object { items: d, .. } => {
                d.len() * std::mem::size_of::<(Value, Value)>()
            }
            _ => 0,
        }
}

/// Takes the memory a deep copy of `v` needs from `budget`, before the copy is made; stops
/// as soon as the budget is spent.
fn charge(budget: &mut usize, v: &Value) -> Option<()> {
    *budget = budget.checked_sub(own_bytes(v))?;
    v.children().into_iter().try_for_each(|c| charge(budget, c))
}

/// A copy of `slot`, its memory taken from `budget` before the copy is made.
fn charged_copy(budget: &mut usize, slot: &Slot) -> Option<Slot> {
    charge(budget, &slot.value)?;
    Some(Slot::new(slot.value.clone(), slot.depth))
}

struct Machine {
    stack: Vec<Slot>,
    /// The stack's length at each open MARK (Python's metastack).
    marks: Vec<usize>,
    memo: HashMap<u64, Slot>,
    /// The stack index of each memo entry's value while it is on the stack.
    live: HashMap<u64, usize>,
    /// The memo ids whose container was read through the memo (a first pass collects them);
    /// in a second pass, `Some` of those, copied again as they leave the stack.
    refresh: Option<HashSet<u64>>,
    gotten: HashSet<u64>,
    /// The memo entries that are copies of a container taken before it was filled, whose
    /// container has left the stack; a first pass that reads one asks for a second pass.
    stale: HashSet<u64>,
    reread: bool,
    /// Bytes the values may still take.
    budget: usize,
    limit: usize,
}

impl Machine {
    fn over_budget<T>(&self) -> PResult<T> {
        err(format!(
            "the pickle builds more than {} MiB of values (copies through DUP or the memo?)",
            self.limit >> 20
        ))
    }
    fn spend(&mut self, bytes: usize) -> PResult<()> {
        match self.budget.checked_sub(bytes) {
            Some(b) => {
                self.budget = b;
                Ok(())
            }
            None => self.over_budget(),
        }
    }
    /// Pushes a value made of children at most `child_depth` deep (0 for a leaf).
    fn push(&mut self, value: Value, child_depth: usize) -> PResult<()> {
        let depth = child_depth + 1;
        if depth > MAX_DEPTH {
            return err(format!(
                "the pickle nests values deeper than {MAX_DEPTH} levels"
            ));
        }
        self.spend(own_bytes(&value))?;
        self.stack.push(Slot::new(value, depth));
        Ok(())
    }
    fn leaf(&mut self, value: Value) -> PResult<()> {
        self.push(value, 0)
    }
    fn floor(&self) -> usize {
        self.marks.last().copied().unwrap_or(0)
    }
    /// The index of the top of the stack, which must lie above the last MARK.
    fn top_index(&self) -> PResult<usize> {
        match self.stack.len() {
            n if n > self.floor() => Ok(n - 1),
            _ => err("pickle stack underflow"),
        }
    }
    fn pop(&mut self) -> PResult<Slot> {
        let i = self.top_index()?;
        let slot = self.stack.remove(i);
        self.leaves_stack(&slot, i)?;
        Ok(slot)
    }
    /// The memo entries of `slot`, at stack index `index`, as it leaves the stack: a value
    /// that grew after it was put is marked stale, or, in a second pass that reads it, copied
    /// into the memo again.
    fn leaves_stack(&mut self, slot: &Slot, index: usize) -> PResult<()> {
        for &id in &slot.memo_ids {
            if self.live.get(&id) != Some(&index) {
                continue;
            }
            self.live.remove(&id);
            if !slot.grown {
                continue;
            }
            match &self.refresh {
                None => {
                    self.stale.insert(id);
                }
                Some(ids) if ids.contains(&id) => {
                    let Some(copy) = charged_copy(&mut self.budget, slot) else {
                        return self.over_budget();
                    };
                    self.memo.insert(id, copy);
                }
                Some(_) => {}
            }
        }
        Ok(())
    }
    /// The values above the last MARK, and the depth of the deepest.
    fn pop_mark(&mut self) -> PResult<(Vec<Value>, usize)> {
        let m = self
            .marks
            .pop()
            .ok_or_else(|| PickleError("pickle mark not found".into()))?;
        let first = m.min(self.stack.len());
        let slots = self.stack.split_off(first);
        for (k, slot) in slots.iter().enumerate() {
            self.leaves_stack(slot, first + k)?;
        }
        let depth = slots.iter().map(|s| s.depth).max().unwrap_or(0);
        Ok((slots.into_iter().map(|s| s.value).collect(), depth))
    }
    fn top(&mut self) -> PResult<&mut Slot> {
        let i = self.top_index()?;
        Ok(&mut self.stack[i])
    }
    /// The top value, about to receive children at most `child_depth` deep.
    fn grow_top(&mut self, child_depth: usize) -> PResult<&mut Value> {
        let top = self.top()?;
        top.depth = top.depth.max(child_depth + 1);
        top.grown |= !top.memo_ids.is_empty();
        if top.depth > MAX_DEPTH {
            return err(format!(
                "the pickle nests values deeper than {MAX_DEPTH} levels"
            ));
        }
        Ok(&mut top.value)
    }
    /// A copy of the top of the stack, charged before it is made.
    fn copy_top(&mut self) -> PResult<Slot> {
        let i = self.top_index()?;
        match charged_copy(&mut self.budget, &self.stack[i]) {
            Some(copy) => Ok(copy),
            None => self.over_budget(),
        }
    }
    fn memo_put(&mut self, id: u64) -> PResult<()> {
        // The table's own entry and the slot's note of it, with their slack.
        self.spend(2 * std::mem::size_of::<(u64, u64, Value, usize)>())?;
        let slot = self.copy_top()?;
        self.memo.insert(id, slot);
        self.stale.remove(&id);
        let i = self.top_index()?;
        // An id put again names the new value only (the old one's note of it is skipped).
        if self.live.insert(id, i) != Some(i) {
            self.stack[i].memo_ids.push(id);
        }
        Ok(())
    }
    fn memo_get(&mut self, id: u64) -> PResult<()> {
        if self.refresh.is_none() {
            self.gotten.insert(id);
            self.reread |= self.stale.contains(&id);
        }
        let on_stack = self.live.get(&id).and_then(|&i| self.stack.get(i));
        let Some(slot) = on_stack.filter(|s| s.grown).or_else(|| self.memo.get(&id)) else {
            return err(format!("pickle memo entry {id} missing"));
        };
        match charged_copy(&mut self.budget, slot) {
            Some(copy) => {
                self.stack.push(copy);
                Ok(())
            }
            None => self.over_budget(),
        }
    }
    fn set_items(&mut self, kv: Vec<Value>, depth: usize) -> PResult<()> {
        if !kv.len().is_multiple_of(2) {
            return err("odd number of dict items in pickle");
        }
        let dict = match self.grow_top(depth)? {
            Value::Dict(d) => d,
            Value::Object { items, .. } => items,
            other => return err(format!("SETITEMS on a non-dict {}", brief(other))),
        };
        let mut it = kv.into_iter();
        while let (Some(k), Some(v)) = (it.next(), it.next()) {
            dict.push((k, v));
        }
        Ok(())
    }
    fn append(&mut self, vals: Vec<Value>, depth: usize) -> PResult<()> {
        match self.grow_top(depth)? {
            Value::List(l) => l.extend(vals),
            Value::Object { list, .. } => list.extend(vals),
            Value::Set(s) => s.extend(vals),
            other => return err(format!("APPENDS on a non-list {}", brief(other))),
        }
        Ok(())
    }
}

/// Unpickles `data` (protocols 0 to 5, the opcodes data pickles use), within the bounds the
/// module documentation names.
pub fn unpickle(data: &[u8]) -> std::result::Result<Value, PickleError> {
    unpickle_prefix(data, &mut budget_for(data.len())).map(|(v, _)| v)
}

/// The memory the values of a pickle of `len` bytes may take (the module's bounds).
pub fn budget_for(len: usize) -> usize {
    len.saturating_mul(BUDGET_PER_BYTE)
        .saturating_add(BUDGET_BASE)
        .min(BUDGET_MAX)
}

/// Unpickles the pickle at the start of `data`, as [`unpickle`], its values taking at most
/// `budget` bytes (what they take is taken from it: pickles read one after another share
/// one budget); also returns its length (the bytes up to its STOP), where what follows it
/// starts.
pub fn unpickle_prefix(
    data: &[u8],
    budget: &mut usize,
) -> std::result::Result<(Value, usize), PickleError> {
    let start = *budget;
    // A reference to a container that was filled after it was put, read once it has left
    // the stack, needs a copy made as it left: a second pass makes those, for the entries
    // the first one read (torch's writer makes none such, so one pass is the rule).
    match run(data, budget, None)? {
        Pass::Done(value, len) => Ok((value, len)),
        Pass::Again(gotten) => {
            *budget = start;
            match run(data, budget, Some(gotten))? {
                Pass::Done(value, len) => Ok((value, len)),
                Pass::Again(_) => err("the pickle's memo cannot be read in two passes"),
            }
        }
    }
}

/// How a pass of [`run`] ended: the value and its length, or the memo entries the second
/// pass must copy again.
enum Pass {
    Done(Value, usize),
    Again(HashSet<u64>),
}

/// One pass of the unpickler over `data`; `refresh` is `None` in the first pass.
fn run(
    data: &[u8],
    budget: &mut usize,
    refresh: Option<HashSet<u64>>,
) -> std::result::Result<Pass, PickleError> {
    let limit = *budget;
    let mut r = Reader { data, pos: 0 };
    let mut m = Machine {
        stack: Vec::with_capacity(256),
        marks: Vec::new(),
        memo: HashMap::new(),
        live: HashMap::new(),
        refresh,
        gotten: HashSet::new(),
        stale: HashSet::new(),
        reread: false,
        budget: limit,
        limit,
    };
    loop {
        let op = r.u8()?;
        match op {
            0x80 => {
                r.u8()?;
            } // PROTO
            0x95 => {
                r.len(8)?;
            } // FRAME
            b'.' => break,
            b'(' => {
                m.spend(2 * std::mem::size_of::<usize>())?;
                m.marks.push(m.stack.len());
            }
            b'}' => m.leaf(Value::Dict(Vec::new()))?,
            b']' => m.leaf(Value::List(Vec::new()))?,
            b')' => m.leaf(Value::Tuple(Vec::new()))?,
            0x8f => m.leaf(Value::Set(Vec::new()))?, // EMPTY_SET
            b'd' => {
                let (kv, depth) = m.pop_mark()?;
                m.leaf(Value::Dict(Vec::new()))?;
                m.set_items(kv, depth)?;
            }
            b'l' => {
                let (v, depth) = m.pop_mark()?;
                m.push(Value::List(v), depth)?;
            }
            b't' => {
                let (v, depth) = m.pop_mark()?;
                m.push(Value::Tuple(v), depth)?;
            }
            0x91 => {
                let (v, depth) = m.pop_mark()?;
                m.push(Value::Set(v), depth)?;
            } // FROZENSET
            0x85..=0x87 => {
                let n = (op - 0x84) as usize;
                let mut items = Vec::with_capacity(n);
                for _ in 0..n {
                    items.push(m.pop()?);
                }
                items.reverse();
                let depth = items.iter().map(|s| s.depth).max().unwrap_or(0);
                m.push(
                    Value::Tuple(items.into_iter().map(|s| s.value).collect()),
                    depth,
                )?;
            } // TUPLE1, TUPLE2, TUPLE3
            b'a' => {
                let v = m.pop()?;
                m.append(vec![v.value], v.depth)?;
            }
            b'e' | 0x90 => {
                let (v, depth) = m.pop_mark()?;
                m.append(v, depth)?;
            } // APPENDS, ADDITEMS
            b's' => {
                let v = m.pop()?;
                let k = m.pop()?;
                let depth = v.depth.max(k.depth);
                m.set_items(vec![k.value, v.value], depth)?;
            }
            b'u' => {
                let (kv, depth) = m.pop_mark()?;
                m.set_items(kv, depth)?;
            }
            b'J' => {
                let v = r.u32()? as i32;
                m.leaf(Value::Int(v as i64))?;
            }
            b'K' => {
                let v = r.u8()?;
                m.leaf(Value::Int(v as i64))?;
            }
            b'M' => {
                let v = r.u16()?;
                m.leaf(Value::Int(v as i64))?;
            }
            0x8a | 0x8b => {
                let n = r.len(if op == 0x8a { 1 } else { 4 })?;
                let b = r.take(n)?;
                if n > 8 {
                    return err(format!("integer of {n} bytes in pickle"));
                }
                let mut v: i64 = 0;
                for (i, byte) in b.iter().enumerate() {
                    v |= (*byte as i64) << (8 * i);
                }
                if n > 0 && n < 8 && b[n - 1] & 0x80 != 0 {
                    v -= 1i64 << (8 * n);
                }
                m.leaf(Value::Int(v))?;
            }
            b'I' | b'L' => {
                let s = r.line()?.trim_end_matches('L');
                let v = match s {
                    "00" => Value::Bool(false),
                    "01" => Value::Bool(true),
                    _ => Value::Int(s.parse().map_err(|_| {
                        PickleError(format!("bad integer {} in pickle", brief(&s)))
                    })?),
                };
                m.leaf(v)?;
            }
            b'G' => {
                let v = f64::from_be_bytes(r.array()?);
                m.leaf(Value::Float(v))?;
            }
            b'F' => {
                let s = r.line()?;
                let v = s
                    .parse()
                    .map_err(|_| PickleError(format!("bad float {} in pickle", brief(&s))))?;
                m.leaf(Value::Float(v))?;
            }
            b'N' => m.leaf(Value::None)?,
            0x88 => m.leaf(Value::Bool(true))?,
            0x89 => m.leaf(Value::Bool(false))?,
            b'X' | 0x8c | 0x8d => {
                let n = r.len(match op {
                    b'X' => 4,
                    0x8c => 1,
                    _ => 8,
                })?;
                let s = r.string(n)?;
                m.leaf(Value::Str(s))?;
            } // BINUNICODE, SHORT_BINUNICODE, BINUNICODE8
            b'T' | b'U' => {
                let n = r.len(if op == b'T' { 4 } else { 1 })?;
                let b = r.take(n)?;
                let v = match std::str::from_utf8(b) {
                    Ok(s) => Value::Str(s.to_string()),
                    Err(_) => Value::Bytes(b.to_vec()),
                };
                m.leaf(v)?;
            } // BINSTRING, SHORT_BINSTRING
            b'B' | b'C' | 0x8e | 0x96 => {
                let n = r.len(match op {
                    b'B' => 4,
                    b'C' => 1,
                    _ => 8,
                })?;
                let b = r.take(n)?.to_vec();
                m.leaf(Value::Bytes(b))?;
            } // BINBYTES, SHORT_BINBYTES, BINBYTES8, BYTEARRAY8
            b'V' => {
                let s = r.line()?.to_string();
                m.leaf(Value::Str(s))?;
            }
            b'c' => {
                let module = r.line()?.to_string();
                let name = r.line()?.to_string();
                m.leaf(Value::Global { module, name })?;
            }
            0x93 => {
                let name = m.pop()?;
                let module = m.pop()?;
                match (module.value, name.value) {
                    (Value::Str(module), Value::Str(name)) => {
                        m.leaf(Value::Global { module, name })?
                    }
                    (a, b) => return err(format!("STACK_GLOBAL of {}, {}", brief(&a), brief(&b))),
                }
            }
            b'R' | 0x81 => {
                let args = m.pop()?;
                let callable = m.pop()?;
                let depth = args.depth.max(callable.depth);
                let v = call(callable.value, args.value)?;
                m.push(v, depth)?;
            } // REDUCE, NEWOBJ
            0x92 => {
                let kwargs = m.pop()?;
                let args = m.pop()?;
                let cls = m.pop()?;
                let depth = kwargs.depth.max(args.depth).max(cls.depth);
                let v = call(cls.value, args.value)?;
                m.push(v, depth)?;
            } // NEWOBJ_EX
            b'b' => {
                let state = m.pop()?;
                match m.grow_top(state.depth)? {
                    Value::Object { state: s, .. } => *s = Some(Box::new(state.value)),
                    Value::Dict(d) => {
                        if let Value::Dict(extra) = state.value {
                            d.extend(extra);
                        }
                    }
                    // Tensors and plain values ignore their state.
                    _ => {}
                }
            } // BUILD
            b'Q' => {
                let pid = m.pop()?;
                m.push(Value::PersId(Box::new(pid.value)), pid.depth)?;
            }
            b'P' => {
                let s = r.line()?.to_string();
                m.push(Value::PersId(Box::new(Value::Str(s))), 1)?;
            }
            b'h' => {
                let id = r.u8()? as u64;
                m.memo_get(id)?;
            }
            b'j' => {
                let id = r.u32()? as u64;
                m.memo_get(id)?;
            }
            b'g' => {
                let s = r.line()?;
                let id = s
                    .parse()
                    .map_err(|_| PickleError(format!("bad memo id {}", brief(&s))))?;
                m.memo_get(id)?;
            }
            b'q' => {
                let id = r.u8()? as u64;
                m.memo_put(id)?;
            }
            b'r' => {
                let id = r.u32()? as u64;
                m.memo_put(id)?;
            }
            b'p' => {
                let s = r.line()?;
                let id = s
                    .parse()
                    .map_err(|_| PickleError(format!("bad memo id {}", brief(&s))))?;
                m.memo_put(id)?;
            }
            0x94 => {
                let id = m.memo.len() as u64;
                m.memo_put(id)?;
            } // MEMOIZE
            b'0' => {
                if m.stack.len() > m.floor() {
                    m.pop()?;
                } else {
                    m.pop_mark()?;
                }
            } // POP (of a value, or of an empty mark, as Python does)
            b'1' => {
                m.pop_mark()?;
            }
            b'2' => {
                let v = m.copy_top()?;
                m.stack.push(v);
            } // DUP
            other => {
                return err(format!(
                    "unsupported pickle opcode 0x{other:02x} at byte {}",
                    r.pos - 1
                ))
            }
        }
    }
    if m.reread {
        return Ok(Pass::Again(m.gotten));
    }
    *budget = m.budget;
    // The result, not copied again for a memo that no opcode reads any more.
    let i = m.top_index()?;
    Ok(Pass::Done(m.stack.swap_remove(i).value, r.pos))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// What numpy (2.4) pickles for its scalars and arrays, and argparse for a Namespace,
    /// reads as the plain values: hyper-parameters hold them.
    #[test]
    fn numpy_values_and_namespaces_read_as_plain_data() {
        let scalars = unpickle(b"\x80\x02\x7d\x71\x00\x28\x58\x01\x00\x00\x00\x6e\x71\x01\x63\x6e\x75\x6d\x70\x79\x2e\x5f\x63\x6f\x72\x65\x2e\x6d\x75\x6c\x74\x69\x61\x72\x72\x61\x79\x0a\x73\x63\x61\x6c\x61\x72\x0a\x71\x02\x63\x6e\x75\x6d\x70\x79\x0a\x64\x74\x79\x70\x65\x0a\x71\x03\x58\x02\x00\x00\x00\x69\x38\x71\x04\x89\x88\x87\x71\x05\x52\x71\x06\x28\x4b\x03\x58\x01\x00\x00\x00\x3c\x71\x07\x4e\x4e\x4e\x4a\xff\xff\xff\xff\x4a\xff\xff\xff\xff\x4b\x00\x74\x71\x08\x62\x63\x5f\x63\x6f\x64\x65\x63\x73\x0a\x65\x6e\x63\x6f\x64\x65\x0a\x71\x09\x58\x08\x00\x00\x00\x0c\x00\x00\x00\x00\x00\x00\x00\x71\x0a\x58\x06\x00\x00\x00\x6c\x61\x74\x69\x6e\x31\x71\x0b\x86\x71\x0c\x52\x71\x0d\x86\x71\x0e\x52\x71\x0f\x58\x02\x00\x00\x00\x6c\x72\x71\x10\x68\x02\x68\x03\x58\x02\x00\x00\x00\x66\x38\x71\x11\x89\x88\x87\x71\x12\x52\x71\x13\x28\x4b\x03\x68\x07\x4e\x4e\x4e\x4a\xff\xff\xff\xff\x4a\xff\xff\xff\xff\x4b\x00\x74\x71\x14\x62\x68\x09\x58\x0a\x00\x00\x00\x2d\x43\x1c\xc3\xab\xc3\xa2\x36\x1a\x3f\x71\x15\x68\x0b\x86\x71\x16\x52\x71\x17\x86\x71\x18\x52\x71\x19\x58\x02\x00\x00\x00\x6f\x6e\x71\x1a\x68\x02\x68\x03\x58\x02\x00\x00\x00\x62\x31\x71\x1b\x89\x88\x87\x71\x1c\x52\x71\x1d\x28\x4b\x03\x58\x01\x00\x00\x00\x7c\x71\x1e\x4e\x4e\x4e\x4a\xff\xff\xff\xff\x4a\xff\xff\xff\xff\x4b\x00\x74\x71\x1f\x62\x68\x09\x58\x01\x00\x00\x00\x01\x71\x20\x68\x0b\x86\x71\x21\x52\x71\x22\x86\x71\x23\x52\x71\x24\x58\x01\x00\x00\x00\x66\x71\x25\x68\x02\x68\x03\x58\x02\x00\x00\x00\x66\x34\x71\x26\x89\x88\x87\x71\x27\x52\x71\x28\x28\x4b\x03\x68\x07\x4e\x4e\x4e\x4a\xff\xff\xff\xff\x4a\xff\xff\xff\xff\x4b\x00\x74\x71\x29\x62\x68\x09\x58\x04\x00\x00\x00\x00\x00\x00\x3f\x71\x2a\x68\x0b\x86\x71\x2b\x52\x71\x2c\x86\x71\x2d\x52\x71\x2e\x75\x2e").unwrap();
        assert_eq!(scalars.get("n").unwrap().as_i64(), Some(12));
        assert_eq!(scalars.get("lr").unwrap().as_f64(), Some(1e-4));
        assert_eq!(scalars.get("on").unwrap().as_bool(), Some(true));
        assert_eq!(scalars.get("f").unwrap().as_f64(), Some(0.5));
        assert_eq!(scalars.get("lr").unwrap().as_i64(), None);
        let array = unpickle(b"\x80\x02\x63\x6e\x75\x6d\x70\x79\x2e\x5f\x63\x6f\x72\x65\x2e\x6d\x75\x6c\x74\x69\x61\x72\x72\x61\x79\x0a\x5f\x72\x65\x63\x6f\x6e\x73\x74\x72\x75\x63\x74\x0a\x71\x00\x63\x6e\x75\x6d\x70\x79\x0a\x6e\x64\x61\x72\x72\x61\x79\x0a\x71\x01\x4b\x00\x85\x71\x02\x63\x5f\x63\x6f\x64\x65\x63\x73\x0a\x65\x6e\x63\x6f\x64\x65\x0a\x71\x03\x58\x01\x00\x00\x00\x62\x71\x04\x58\x06\x00\x00\x00\x6c\x61\x74\x69\x6e\x31\x71\x05\x86\x71\x06\x52\x71\x07\x87\x71\x08\x52\x71\x09\x28\x4b\x01\x4b\x02\x85\x71\x0a\x63\x6e\x75\x6d\x70\x79\x0a\x64\x74\x79\x70\x65\x0a\x71\x0b\x58\x02\x00\x00\x00\x66\x34\x71\x0c\x89\x88\x87\x71\x0d\x52\x71\x0e\x28\x4b\x03\x58\x01\x00\x00\x00\x3c\x71\x0f\x4e\x4e\x4e\x4a\xff\xff\xff\xff\x4a\xff\xff\xff\xff\x4b\x00\x74\x71\x10\x62\x89\x68\x03\x58\x09\x00\x00\x00\x00\x00\xc2\x80\x3f\x00\x00\x20\x40\x71\x11\x68\x05\x86\x71\x12\x52\x71\x13\x74\x71\x14\x62\x2e").unwrap();
        assert_eq!(
            array.plain_data(),
            Some(Value::List(vec![Value::Float(1.0), Value::Float(2.5)]))
        );
        let ns = unpickle(b"\x80\x02\x63\x61\x72\x67\x70\x61\x72\x73\x65\x0a\x4e\x61\x6d\x65\x73\x70\x61\x63\x65\x0a\x71\x00\x29\x81\x71\x01\x7d\x71\x02\x28\x58\x07\x00\x00\x00\x66\x65\x61\x74\x75\x72\x65\x71\x03\x4b\x40\x58\x07\x00\x00\x00\x64\x61\x74\x61\x73\x65\x74\x71\x04\x58\x03\x00\x00\x00\x4e\x59\x55\x71\x05\x75\x62\x2e").unwrap();
        assert_eq!(ns.get("feature").and_then(Value::as_i64), Some(64));
        assert_eq!(ns.get("dataset").and_then(Value::as_str), Some("NYU"));
        assert!(ns.foreign_calls(8).is_empty());
    }

    /// A container referenced again through the memo reads as what it holds in the end, not
    /// as it was when it was put there (empty): `a = [1, 2]; {'x': a, 'y': a, 'z': {'k': a}}`.
    #[test]
    fn shared_references_read_whole() {
        let v = unpickle(b"\x80\x02}q\x00(X\x01\x00\x00\x00xq\x01]q\x02(K\x01K\x02eX\x01\x00\x00\x00yq\x03h\x02X\x01\x00\x00\x00zq\x04}q\x05X\x01\x00\x00\x00kq\x06h\x02su.").unwrap();
        let a = Value::List(vec![Value::Int(1), Value::Int(2)]);
        assert_eq!(v.get("x"), Some(&a));
        assert_eq!(v.get("y"), Some(&a));
        assert_eq!(v.get("z").and_then(|z| z.get("k")), Some(&a));
    }

    /// numpy arrays of protocols 2 (`_reconstruct`) and 5 (`_frombuffer`), empty ones too,
    /// read as their values; a Fortran-ordered one of two dimensions is not read.
    #[test]
    fn numpy_arrays_of_both_protocols_and_empty_ones_are_read() {
        for data in [
            &b"\x80\x02\x7d\x71\x00\x28\x58\x01\x00\x00\x00\x61\x71\x01\x63\x6e\x75\x6d\x70\x79\x2e\x5f\x63\x6f\x72\x65\x2e\x6d\x75\x6c\x74\x69\x61\x72\x72\x61\x79\x0a\x5f\x72\x65\x63\x6f\x6e\x73\x74\x72\x75\x63\x74\x0a\x71\x02\x63\x6e\x75\x6d\x70\x79\x0a\x6e\x64\x61\x72\x72\x61\x79\x0a\x71\x03\x4b\x00\x85\x71\x04\x63\x5f\x63\x6f\x64\x65\x63\x73\x0a\x65\x6e\x63\x6f\x64\x65\x0a\x71\x05\x58\x01\x00\x00\x00\x62\x71\x06\x58\x06\x00\x00\x00\x6c\x61\x74\x69\x6e\x31\x71\x07\x86\x71\x08\x52\x71\x09\x87\x71\x0a\x52\x71\x0b\x28\x4b\x01\x4b\x01\x4b\x02\x86\x71\x0c\x63\x6e\x75\x6d\x70\x79\x0a\x64\x74\x79\x70\x65\x0a\x71\x0d\x58\x02\x00\x00\x00\x66\x34\x71\x0e\x89\x88\x87\x71\x0f\x52\x71\x10\x28\x4b\x03\x58\x01\x00\x00\x00\x3c\x71\x11\x4e\x4e\x4e\x4a\xff\xff\xff\xff\x4a\xff\xff\xff\xff\x4b\x00\x74\x71\x12\x62\x89\x68\x05\x58\x09\x00\x00\x00\x00\x00\xc2\x80\x3f\x00\x00\x00\x40\x71\x13\x68\x07\x86\x71\x14\x52\x71\x15\x74\x71\x16\x62\x58\x01\x00\x00\x00\x65\x71\x17\x68\x02\x68\x03\x4b\x00\x85\x71\x18\x68\x09\x87\x71\x19\x52\x71\x1a\x28\x4b\x01\x4b\x00\x85\x71\x1b\x68\x10\x89\x63\x5f\x5f\x62\x75\x69\x6c\x74\x69\x6e\x5f\x5f\x0a\x62\x79\x74\x65\x73\x0a\x71\x1c\x29\x52\x71\x1d\x74\x71\x1e\x62\x58\x01\x00\x00\x00\x66\x71\x1f\x68\x02\x68\x03\x4b\x00\x85\x71\x20\x68\x09\x87\x71\x21\x52\x71\x22\x28\x4b\x01\x4b\x02\x4b\x02\x86\x71\x23\x68\x10\x88\x68\x05\x58\x14\x00\x00\x00\x00\x00\xc2\x80\x3f\x00\x00\xc2\x80\x3f\x00\x00\xc2\x80\x3f\x00\x00\xc2\x80\x3f\x71\x24\x68\x07\x86\x71\x25\x52\x71\x26\x74\x71\x27\x62\x75\x2e"[..],
            &b"\x80\x05\x95\xd4\x00\x00\x00\x00\x00\x00\x00\x7d\x94\x28\x8c\x01\x61\x94\x8c\x13\x6e\x75\x6d\x70\x79\x2e\x5f\x63\x6f\x72\x65\x2e\x6e\x75\x6d\x65\x72\x69\x63\x94\x8c\x0b\x5f\x66\x72\x6f\x6d\x62\x75\x66\x66\x65\x72\x94\x93\x94\x28\x96\x08\x00\x00\x00\x00\x00\x00\x00\x00\x00\x80\x3f\x00\x00\x00\x40\x94\x8c\x05\x6e\x75\x6d\x70\x79\x94\x8c\x05\x64\x74\x79\x70\x65\x94\x93\x94\x8c\x02\x66\x34\x94\x89\x88\x87\x94\x52\x94\x28\x4b\x03\x8c\x01\x3c\x94\x4e\x4e\x4e\x4a\xff\xff\xff\xff\x4a\xff\xff\xff\xff\x4b\x00\x74\x94\x62\x4b\x01\x4b\x02\x86\x94\x8c\x01\x43\x94\x74\x94\x52\x94\x8c\x01\x65\x94\x68\x04\x28\x96\x00\x00\x00\x00\x00\x00\x00\x00\x94\x68\x0b\x4b\x00\x85\x94\x68\x0f\x74\x94\x52\x94\x8c\x01\x66\x94\x68\x04\x28\x96\x10\x00\x00\x00\x00\x00\x00\x00\x00\x00\x80\x3f\x00\x00\x80\x3f\x00\x00\x80\x3f\x00\x00\x80\x3f\x94\x68\x0b\x4b\x02\x4b\x02\x86\x94\x8c\x01\x46\x94\x74\x94\x52\x94\x75\x2e"[..],
        ] {
            let v = unpickle(data).unwrap();
            let array = |k: &str| v.get(k).and_then(Value::plain_data);
            assert_eq!(
                array("a"),
                Some(Value::List(vec![Value::Float(1.0), Value::Float(2.0)]))
            );
            assert_eq!(array("e"), Some(Value::List(Vec::new())));
            assert_eq!(array("f"), None);
            assert!(v.foreign_calls(8).is_empty(), "{:?}", v.foreign_calls(8));
        }
    }

    /// Protocols 0 and 1 build an instance through `copy_reg._reconstructor`: an argparse
    /// Namespace and a Lightning AttributeDict (a dict subclass) of theirs read as those of
    /// protocol 2.
    #[test]
    fn instances_of_protocols_0_and_1_read_as_their_class() {
        for data in [&b"\x28\x64\x70\x30\x0a\x56\x68\x70\x0a\x70\x31\x0a\x63\x63\x6f\x70\x79\x5f\x72\x65\x67\x0a\x5f\x72\x65\x63\x6f\x6e\x73\x74\x72\x75\x63\x74\x6f\x72\x0a\x70\x32\x0a\x28\x63\x70\x79\x74\x6f\x72\x63\x68\x5f\x6c\x69\x67\x68\x74\x6e\x69\x6e\x67\x2e\x75\x74\x69\x6c\x69\x74\x69\x65\x73\x2e\x70\x61\x72\x73\x69\x6e\x67\x0a\x41\x74\x74\x72\x69\x62\x75\x74\x65\x44\x69\x63\x74\x0a\x70\x33\x0a\x63\x5f\x5f\x62\x75\x69\x6c\x74\x69\x6e\x5f\x5f\x0a\x64\x69\x63\x74\x0a\x70\x34\x0a\x28\x64\x70\x35\x0a\x56\x66\x65\x61\x74\x75\x72\x65\x0a\x70\x36\x0a\x49\x36\x34\x0a\x73\x56\x64\x61\x74\x61\x73\x65\x74\x0a\x70\x37\x0a\x56\x4e\x59\x55\x0a\x70\x38\x0a\x73\x74\x70\x39\x0a\x52\x70\x31\x30\x0a\x73\x2e"[..], &b"\x7d\x71\x00\x58\x02\x00\x00\x00\x68\x70\x71\x01\x63\x63\x6f\x70\x79\x5f\x72\x65\x67\x0a\x5f\x72\x65\x63\x6f\x6e\x73\x74\x72\x75\x63\x74\x6f\x72\x0a\x71\x02\x28\x63\x70\x79\x74\x6f\x72\x63\x68\x5f\x6c\x69\x67\x68\x74\x6e\x69\x6e\x67\x2e\x75\x74\x69\x6c\x69\x74\x69\x65\x73\x2e\x70\x61\x72\x73\x69\x6e\x67\x0a\x41\x74\x74\x72\x69\x62\x75\x74\x65\x44\x69\x63\x74\x0a\x71\x03\x63\x5f\x5f\x62\x75\x69\x6c\x74\x69\x6e\x5f\x5f\x0a\x64\x69\x63\x74\x0a\x71\x04\x7d\x71\x05\x28\x58\x07\x00\x00\x00\x66\x65\x61\x74\x75\x72\x65\x71\x06\x4b\x40\x58\x07\x00\x00\x00\x64\x61\x74\x61\x73\x65\x74\x71\x07\x58\x03\x00\x00\x00\x4e\x59\x55\x71\x08\x75\x74\x71\x09\x52\x71\x0a\x73\x2e"[..]] {
            let v = unpickle(data).unwrap();
            let hp = v.get("hp").unwrap();
            assert_eq!(
                hp.class_name().as_deref(),
                Some("pytorch_lightning.utilities.parsing.AttributeDict")
            );
            assert_eq!(hp.get("feature").and_then(Value::as_i64), Some(64));
            assert!(v.foreign_calls(8).is_empty(), "{:?}", v.foreign_calls(8));
        }
        for data in [&b"\x28\x64\x70\x30\x0a\x56\x68\x70\x0a\x70\x31\x0a\x63\x63\x6f\x70\x79\x5f\x72\x65\x67\x0a\x5f\x72\x65\x63\x6f\x6e\x73\x74\x72\x75\x63\x74\x6f\x72\x0a\x70\x32\x0a\x28\x63\x61\x72\x67\x70\x61\x72\x73\x65\x0a\x4e\x61\x6d\x65\x73\x70\x61\x63\x65\x0a\x70\x33\x0a\x63\x5f\x5f\x62\x75\x69\x6c\x74\x69\x6e\x5f\x5f\x0a\x6f\x62\x6a\x65\x63\x74\x0a\x70\x34\x0a\x4e\x74\x70\x35\x0a\x52\x70\x36\x0a\x28\x64\x70\x37\x0a\x56\x66\x65\x61\x74\x75\x72\x65\x0a\x70\x38\x0a\x49\x36\x34\x0a\x73\x56\x64\x61\x74\x61\x73\x65\x74\x0a\x70\x39\x0a\x56\x4e\x59\x55\x0a\x70\x31\x30\x0a\x73\x62\x73\x2e"[..], &b"\x7d\x71\x00\x58\x02\x00\x00\x00\x68\x70\x71\x01\x63\x63\x6f\x70\x79\x5f\x72\x65\x67\x0a\x5f\x72\x65\x63\x6f\x6e\x73\x74\x72\x75\x63\x74\x6f\x72\x0a\x71\x02\x28\x63\x61\x72\x67\x70\x61\x72\x73\x65\x0a\x4e\x61\x6d\x65\x73\x70\x61\x63\x65\x0a\x71\x03\x63\x5f\x5f\x62\x75\x69\x6c\x74\x69\x6e\x5f\x5f\x0a\x6f\x62\x6a\x65\x63\x74\x0a\x71\x04\x4e\x74\x71\x05\x52\x71\x06\x7d\x71\x07\x28\x58\x07\x00\x00\x00\x66\x65\x61\x74\x75\x72\x65\x71\x08\x4b\x40\x58\x07\x00\x00\x00\x64\x61\x74\x61\x73\x65\x74\x71\x09\x58\x03\x00\x00\x00\x4e\x59\x55\x71\x0a\x75\x62\x73\x2e"[..]] {
            let v = unpickle(data).unwrap();
            let hp = v.get("hp").unwrap();
            assert_eq!(hp.class_name().as_deref(), Some("argparse.Namespace"));
            assert_eq!(hp.get("feature").and_then(Value::as_i64), Some(64));
            assert_eq!(hp.get("dataset").and_then(Value::as_str), Some("NYU"));
            assert!(v.foreign_calls(8).is_empty(), "{:?}", v.foreign_calls(8));
        }
    }

    /// Memo ids put again and again, on one value or on two in turn, take linear time (a
    /// quadratic bookkeeping of them would take billions of steps here).
    #[test]
    fn memo_ids_put_again_take_linear_time() {
        let n = 60_000;
        let mut p = vec![0x80, 4, b']'];
        p.extend(std::iter::repeat_n(0x94, n)); // MEMOIZE: ids 0..n on one list
        for _ in 0..n {
            p.extend([b'q', 0]); // BINPUT 0 on the same list
        }
        p.extend([b'.']);
        assert_eq!(unpickle(&p).unwrap(), Value::List(Vec::new()));
        let mut p = vec![0x80, 4, b']'];
        for _ in 0..n {
            // BINPUT 0 on a None pushed and popped, then on the list again.
            p.extend([b'N', b'q', 0, b'0', b'q', 0]);
        }
        p.extend([b'.']);
        assert_eq!(unpickle(&p).unwrap(), Value::List(Vec::new()));
    }

    /// A numpy dtype referenced again through the memo keeps its byte order (set by `BUILD`
    /// after it was put): two arrays of one big-endian dtype are both refused, not the second
    /// read as little-endian.
    #[test]
    fn a_memoised_dtype_keeps_its_byte_order() {
        let v = unpickle(b"\x80\x02\x7d\x71\x00\x28\x58\x01\x00\x00\x00\x61\x71\x01\x63\x6e\x75\x6d\x70\x79\x2e\x5f\x63\x6f\x72\x65\x2e\x6d\x75\x6c\x74\x69\x61\x72\x72\x61\x79\x0a\x5f\x72\x65\x63\x6f\x6e\x73\x74\x72\x75\x63\x74\x0a\x71\x02\x63\x6e\x75\x6d\x70\x79\x0a\x6e\x64\x61\x72\x72\x61\x79\x0a\x71\x03\x4b\x00\x85\x71\x04\x63\x5f\x63\x6f\x64\x65\x63\x73\x0a\x65\x6e\x63\x6f\x64\x65\x0a\x71\x05\x58\x01\x00\x00\x00\x62\x71\x06\x58\x06\x00\x00\x00\x6c\x61\x74\x69\x6e\x31\x71\x07\x86\x71\x08\x52\x71\x09\x87\x71\x0a\x52\x71\x0b\x28\x4b\x01\x4b\x01\x85\x71\x0c\x63\x6e\x75\x6d\x70\x79\x0a\x64\x74\x79\x70\x65\x0a\x71\x0d\x58\x02\x00\x00\x00\x66\x38\x71\x0e\x89\x88\x87\x71\x0f\x52\x71\x10\x28\x4b\x03\x58\x01\x00\x00\x00\x3e\x71\x11\x4e\x4e\x4e\x4a\xff\xff\xff\xff\x4a\xff\xff\xff\xff\x4b\x00\x74\x71\x12\x62\x89\x68\x05\x58\x09\x00\x00\x00\x3f\xc3\xb0\x00\x00\x00\x00\x00\x00\x71\x13\x68\x07\x86\x71\x14\x52\x71\x15\x74\x71\x16\x62\x58\x01\x00\x00\x00\x62\x71\x17\x68\x02\x68\x03\x4b\x00\x85\x71\x18\x68\x09\x87\x71\x19\x52\x71\x1a\x28\x4b\x01\x4b\x01\x85\x71\x1b\x68\x10\x89\x68\x05\x58\x08\x00\x00\x00\x40\x00\x00\x00\x00\x00\x00\x00\x71\x1c\x68\x07\x86\x71\x1d\x52\x71\x1e\x74\x71\x1f\x62\x75\x2e").unwrap();
        assert_eq!(v.get("a").and_then(Value::plain_data), None);
        assert_eq!(v.get("b").and_then(Value::plain_data), None);
    }

    #[test]
    fn dict_subclass_via_newobj_reads_as_dict() {
        // {'hp': AttributeDict(n=12)} in protocol 2, the layout Lightning writes.
        let mut p = vec![0x80, 2, b'}', b'q', 0, b'('];
        p.extend(b"X\x02\x00\x00\x00hp");
        p.extend(b"cpytorch_lightning.utilities.parsing\nAttributeDict\n");
        p.extend([b')', 0x81, b'(']);
        p.extend(b"X\x01\x00\x00\x00nK\x0c");
        p.extend(b"X\x01\x00\x00\x00fG");
        p.extend(0.5f64.to_be_bytes());
        p.extend([b'u', b'u', b'.']);
        let v = unpickle(&p).unwrap();
        let hp = v.get("hp").unwrap();
        assert_eq!(hp.get("n").and_then(Value::as_i64), Some(12));
        assert_eq!(hp.get("f").and_then(Value::as_f64), Some(0.5));
        assert!(matches!(hp, Value::Object { .. }));
    }

    #[test]
    fn negative_long1_and_truncation() {
        let v = unpickle(&[0x80, 2, 0x8a, 1, 0xff, b'.']).unwrap();
        assert_eq!(v, Value::Int(-1));
        assert!(unpickle(&[0x80, 2, b'X', 9, 0, 0, 0, b'a']).is_err());
        assert!(unpickle(&[0x80, 2, 0x07, b'.']).is_err());
    }

    fn refused(p: &[u8], what: &str) {
        let t = std::time::Instant::now();
        let e = unpickle(p).expect_err("a hostile pickle was accepted").0;
        assert!(e.contains(what), "{e}");
        assert!(e.len() < 300, "error of {} bytes", e.len());
        assert!(t.elapsed().as_secs() < 5, "took {:?}", t.elapsed());
    }

    #[test]
    fn deep_nesting_is_refused_not_overflowed() {
        let mut p = vec![0x80, 2];
        p.extend(std::iter::repeat_n(b'(', 200_000));
        p.extend(std::iter::repeat_n(b'l', 200_000));
        p.push(b'.');
        refused(&p, "deeper than");
        // Nesting through the memo: each round wraps the previous list in a new one.
        let mut p = vec![0x80, 2, b']', b'q', 0];
        for _ in 0..5000 {
            p.extend([b']', b'h', 0, b'a', b'q', 0, b'0']);
        }
        p.push(b'.');
        assert!(unpickle(&p).is_err());
        // Just inside the bound is fine.
        let mut p = vec![0x80, 2];
        p.extend(std::iter::repeat_n(b'(', MAX_DEPTH - 1));
        p.extend(std::iter::repeat_n(b'l', MAX_DEPTH - 1));
        p.extend([b']', b'a', b'.']);
        assert!(unpickle(&p).is_ok());
    }

    #[test]
    fn copies_are_bounded() {
        // DUP then APPEND doubles the list each round.
        let mut p = b"\x80\x02]".to_vec();
        for _ in 0..40 {
            p.extend(b"2a");
        }
        p.push(b'.');
        refused(&p, "MiB of values");
        // Memo get/put doubling.
        let mut p = b"\x80\x02]q\x00".to_vec();
        for _ in 0..40 {
            p.extend(b"h\x00h\x00aq\x00");
        }
        p.push(b'.');
        refused(&p, "MiB of values");
        // Re-memoising a growing list: quadratic copying.
        let mut p = b"\x80\x02]".to_vec();
        for _ in 0..100_000 {
            p.extend(b"K\x00aq\x00");
        }
        p.push(b'.');
        refused(&p, "MiB of values");
    }

    #[test]
    fn huge_lengths_are_refused() {
        for op in [0x8d, 0x8e, 0x96] {
            let mut p = vec![0x80, 4, op];
            p.extend([0xff; 8]);
            p.extend(b"abc.");
            refused(&p, "bytes wanted");
        }
        refused(b"\x80\x02X\xff\xff\xff\xffabc.", "truncated");
        refused(b"\x80\x02\x8b\xff\xff\xff\xffabc.", "truncated");
    }

    #[test]
    fn errors_quote_a_short_prefix() {
        // A long string used as a dict (SETITEMS on a non-dict).
        let mut p = b"\x80\x02X".to_vec();
        let text = "x".repeat(1 << 20);
        p.extend((text.len() as u32).to_le_bytes());
        p.extend(text.as_bytes());
        p.extend(b"K\x00K\x00s.");
        refused(&p, "non-dict");
        let v = Value::Str("y".repeat(10_000));
        assert!(v.brief().len() <= crate::error::BRIEF_LEN + 3);
        assert_eq!(Value::Int(3).brief(), "Int(3)");
    }

    #[test]
    fn marks_fence_the_stack() {
        // POP_MARK and stack underflow across a mark.
        assert_eq!(unpickle(b"\x80\x02K\x01(K\x021.").unwrap(), Value::Int(1));
        assert!(unpickle(b"\x80\x02K\x01(a.").is_err());
        assert!(unpickle(b"\x80\x02(.").is_err());
    }
}
