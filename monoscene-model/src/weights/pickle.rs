//! A small unpickler for the `data.pkl` of torch zip checkpoints: it builds plain values
//! (dicts, lists, numbers, strings), recognises torch tensors (`_rebuild_tensor_v2` and the
//! parameter / subclass wrappers) and keeps every other class instance as an [`Value::Object`]
//! that still records its dict items, list items and state, so dict subclasses such as
//! Lightning's `AttributeDict` (`REDUCE`/`NEWOBJ` of the class, then `SETITEMS`) read like
//! dicts. No code is ever run.
//!
//! Limitation: the memo holds copies, so a container fetched from the memo (`BINGET`) after
//! being filled is seen as it was when it was memoised (torch's writer fetches only classes,
//! strings and finished tensors).

use candle_core::DType;
use std::collections::HashMap;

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
    /// The stack marker (never in a finished value).
    Mark,
}

impl Value {
    /// The key-value pairs of a dict or of a dict-like object.
    pub fn items(&self) -> Option<&[(Value, Value)]> {
        match self {
            Value::Dict(d) => Some(d),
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
            _ => None,
        }
    }

    /// The number, if this is an int or a float.
    pub fn as_f64(&self) -> Option<f64> {
        match self {
            Value::Int(i) => Some(*i as f64),
            Value::Float(f) => Some(*f),
            _ => None,
        }
    }

    /// The bool, if this is one.
    pub fn as_bool(&self) -> Option<bool> {
        match self {
            Value::Bool(b) => Some(*b),
            Value::Int(i) => Some(*i != 0),
            _ => None,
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
}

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
        if self.pos + n > self.data.len() {
            return err(format!("truncated pickle at byte {}", self.pos));
        }
        let s = &self.data[self.pos..self.pos + n];
        self.pos += n;
        Ok(s)
    }
    fn u8(&mut self) -> PResult<u8> {
        Ok(self.take(1)?[0])
    }
    fn u16(&mut self) -> PResult<u16> {
        let b = self.take(2)?;
        Ok(u16::from_le_bytes([b[0], b[1]]))
    }
    fn u32(&mut self) -> PResult<u32> {
        let b = self.take(4)?;
        Ok(u32::from_le_bytes([b[0], b[1], b[2], b[3]]))
    }
    fn u64(&mut self) -> PResult<u64> {
        let b = self.take(8)?;
        let mut a = [0u8; 8];
        a.copy_from_slice(b);
        Ok(u64::from_le_bytes(a))
    }
    fn line(&mut self) -> PResult<&'a str> {
        let start = self.pos;
        while self.pos < self.data.len() && self.data[self.pos] != b'\n' {
            self.pos += 1;
        }
        if self.pos >= self.data.len() {
            return err("unterminated text line in pickle");
        }
        let s = &self.data[start..self.pos];
        self.pos += 1;
        std::str::from_utf8(s).map_err(|_| PickleError("non-UTF-8 text in pickle".into()))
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
        other => return err(format!("unsupported tensor storage type {other}")),
    })
}

fn usize_seq(v: &Value, what: &str) -> PResult<Vec<usize>> {
    let seq = v
        .as_seq()
        .ok_or_else(|| PickleError(format!("tensor {what} is not a tuple: {v:?}")))?;
    seq.iter()
        .map(|x| match x.as_i64() {
            Some(i) if i >= 0 => Ok(i as usize),
            _ => err(format!("tensor {what} has a bad entry {x:?}")),
        })
        .collect()
}

/// `_rebuild_tensor_v2(storage, storage_offset, size, stride, requires_grad, hooks, ...)`.
fn rebuild_tensor(args: &Value) -> PResult<Value> {
    let a = args
        .as_seq()
        .ok_or_else(|| PickleError("tensor arguments are not a tuple".into()))?;
    if a.len() < 4 {
        return err(format!("tensor rebuild with {} arguments", a.len()));
    }
    let pid = match &a[0] {
        Value::PersId(p) => p,
        other => return err(format!("tensor storage is not a persistent id: {other:?}")),
    };
    let p = pid
        .as_seq()
        .ok_or_else(|| PickleError("storage id is not a tuple".into()))?;
    if p.len() < 5 || p[0].as_str() != Some("storage") {
        return err(format!("unexpected storage id {pid:?}"));
    }
    let dtype = match &p[1] {
        Value::Global { name, .. } => storage_dtype(name)?,
        other => return err(format!("storage type is not a class: {other:?}")),
    };
    let storage = match &p[2] {
        Value::Str(s) => s.clone(),
        Value::Int(i) => i.to_string(),
        other => return err(format!("storage key is not a string: {other:?}")),
    };
    let offset = match a[1].as_i64() {
        Some(o) if o >= 0 => o as usize,
        _ => return err(format!("bad storage offset {:?}", a[1])),
    };
    Ok(Value::Tensor(TensorRef {
        storage,
        dtype,
        offset,
        shape: usize_seq(&a[2], "size")?,
        stride: usize_seq(&a[3], "stride")?,
    }))
}

/// What `callable(*args)` becomes.
fn call(callable: Value, args: Value) -> PResult<Value> {
    if let Value::Global { module, name } = &callable {
        match (module.as_str(), name.as_str()) {
            ("collections", "OrderedDict") | ("builtins", "dict") | ("__builtin__", "dict") => {
                let mut d = Vec::new();
                if let Some([Value::List(pairs)]) = args.as_seq() {
                    for p in pairs {
                        if let Some([k, v]) = p.as_seq() {
                            d.push((k.clone(), v.clone()));
                        }
                    }
                }
                return Ok(Value::Dict(d));
            }
            ("torch._utils", "_rebuild_tensor_v2") | ("torch._utils", "_rebuild_tensor") => {
                return rebuild_tensor(&args)
            }
            ("torch._utils", "_rebuild_parameter")
            | ("torch._utils", "_rebuild_parameter_with_state") => {
                if let Some(first) = args.as_seq().and_then(|a| a.first()) {
                    return Ok(first.clone());
                }
                return err("parameter rebuild without data");
            }
            ("torch._tensor", "_rebuild_from_type_v2") => {
                // (func, new_type, args, state): the tensor is func(*args).
                if let Some([func, _ty, inner, ..]) = args.as_seq() {
                    return call(func.clone(), inner.clone());
                }
                return err("_rebuild_from_type_v2 with bad arguments");
            }
            ("builtins", "set") | ("builtins", "frozenset") => {
                let items = args
                    .as_seq()
                    .and_then(|a| a.first())
                    .and_then(|l| l.as_seq())
                    .map(|s| s.to_vec())
                    .unwrap_or_default();
                return Ok(Value::Set(items));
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

struct Machine {
    stack: Vec<Value>,
    memo: HashMap<u64, Value>,
}

impl Machine {
    fn pop(&mut self) -> PResult<Value> {
        match self.stack.pop() {
            Some(Value::Mark) => err("unexpected mark on the pickle stack"),
            Some(v) => Ok(v),
            None => err("pickle stack underflow"),
        }
    }
    fn pop_mark(&mut self) -> PResult<Vec<Value>> {
        match self.stack.iter().rposition(|v| *v == Value::Mark) {
            Some(i) => {
                let items = self.stack.split_off(i + 1);
                self.stack.pop();
                Ok(items)
            }
            None => err("pickle mark not found"),
        }
    }
    fn top(&mut self) -> PResult<&mut Value> {
        self.stack
            .last_mut()
            .ok_or_else(|| PickleError("pickle stack underflow".into()))
    }
    fn memo_put(&mut self, id: u64) -> PResult<()> {
        let v = self.top()?.clone();
        self.memo.insert(id, v);
        Ok(())
    }
    fn memo_get(&mut self, id: u64) -> PResult<()> {
        match self.memo.get(&id) {
            Some(v) => {
                let v = v.clone();
                self.stack.push(v);
                Ok(())
            }
            None => err(format!("pickle memo entry {id} missing")),
        }
    }
    fn set_items(&mut self, kv: Vec<Value>) -> PResult<()> {
        if !kv.len().is_multiple_of(2) {
            return err("odd number of dict items in pickle");
        }
        let target = self.top()?;
        let dict = match target {
            Value::Dict(d) => d,
            Value::Object { items, .. } => items,
            other => return err(format!("SETITEMS on a non-dict {other:?}")),
        };
        let mut it = kv.into_iter();
        while let (Some(k), Some(v)) = (it.next(), it.next()) {
            dict.push((k, v));
        }
        Ok(())
    }
    fn append(&mut self, vals: Vec<Value>) -> PResult<()> {
        match self.top()? {
            Value::List(l) => l.extend(vals),
            Value::Object { list, .. } => list.extend(vals),
            Value::Set(s) => s.extend(vals),
            other => return err(format!("APPENDS on a non-list {other:?}")),
        }
        Ok(())
    }
}

/// Unpickles `data` (protocols 0 to 5, the opcodes data pickles use).
pub fn unpickle(data: &[u8]) -> std::result::Result<Value, PickleError> {
    let mut r = Reader { data, pos: 0 };
    let mut m = Machine {
        stack: Vec::with_capacity(256),
        memo: HashMap::new(),
    };
    loop {
        let op = r.u8()?;
        match op {
            0x80 => {
                r.u8()?;
            } // PROTO
            0x95 => {
                r.u64()?;
            } // FRAME
            b'.' => break,
            b'(' => m.stack.push(Value::Mark),
            b'}' => m.stack.push(Value::Dict(Vec::new())),
            b']' => m.stack.push(Value::List(Vec::new())),
            b')' => m.stack.push(Value::Tuple(Vec::new())),
            0x8f => m.stack.push(Value::Set(Vec::new())), // EMPTY_SET
            b'd' => {
                let kv = m.pop_mark()?;
                m.stack.push(Value::Dict(Vec::new()));
                m.set_items(kv)?;
            }
            b'l' => {
                let v = m.pop_mark()?;
                m.stack.push(Value::List(v));
            }
            b't' => {
                let v = m.pop_mark()?;
                m.stack.push(Value::Tuple(v));
            }
            0x91 => {
                let v = m.pop_mark()?;
                m.stack.push(Value::Set(v));
            } // FROZENSET
            0x85 => {
                let a = m.pop()?;
                m.stack.push(Value::Tuple(vec![a]));
            }
            0x86 => {
                let b = m.pop()?;
                let a = m.pop()?;
                m.stack.push(Value::Tuple(vec![a, b]));
            }
            0x87 => {
                let c = m.pop()?;
                let b = m.pop()?;
                let a = m.pop()?;
                m.stack.push(Value::Tuple(vec![a, b, c]));
            }
            b'a' => {
                let v = m.pop()?;
                m.append(vec![v])?;
            }
            b'e' | 0x90 => {
                let v = m.pop_mark()?;
                m.append(v)?;
            } // APPENDS, ADDITEMS
            b's' => {
                let v = m.pop()?;
                let k = m.pop()?;
                m.set_items(vec![k, v])?;
            }
            b'u' => {
                let kv = m.pop_mark()?;
                m.set_items(kv)?;
            }
            b'J' => {
                let v = r.u32()? as i32;
                m.stack.push(Value::Int(v as i64));
            }
            b'K' => {
                let v = r.u8()?;
                m.stack.push(Value::Int(v as i64));
            }
            b'M' => {
                let v = r.u16()?;
                m.stack.push(Value::Int(v as i64));
            }
            0x8a | 0x8b => {
                let n = if op == 0x8a {
                    r.u8()? as usize
                } else {
                    r.u32()? as usize
                };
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
                m.stack.push(Value::Int(v));
            }
            b'I' | b'L' => {
                let s = r.line()?.trim_end_matches('L');
                let v = match s {
                    "00" => Value::Bool(false),
                    "01" => Value::Bool(true),
                    _ => Value::Int(
                        s.parse()
                            .map_err(|_| PickleError(format!("bad integer {s:?} in pickle")))?,
                    ),
                };
                m.stack.push(v);
            }
            b'G' => {
                let b = r.take(8)?;
                let mut a = [0u8; 8];
                a.copy_from_slice(b);
                m.stack.push(Value::Float(f64::from_be_bytes(a)));
            }
            b'F' => {
                let s = r.line()?;
                let v = s
                    .parse()
                    .map_err(|_| PickleError(format!("bad float {s:?} in pickle")))?;
                m.stack.push(Value::Float(v));
            }
            b'N' => m.stack.push(Value::None),
            0x88 => m.stack.push(Value::Bool(true)),
            0x89 => m.stack.push(Value::Bool(false)),
            b'X' => {
                let n = r.u32()? as usize;
                let s = r.string(n)?;
                m.stack.push(Value::Str(s));
            }
            0x8c => {
                let n = r.u8()? as usize;
                let s = r.string(n)?;
                m.stack.push(Value::Str(s));
            }
            0x8d => {
                let n = r.u64()? as usize;
                let s = r.string(n)?;
                m.stack.push(Value::Str(s));
            }
            b'T' | b'U' => {
                let n = if op == b'T' {
                    r.u32()? as usize
                } else {
                    r.u8()? as usize
                };
                let b = r.take(n)?;
                let v = match std::str::from_utf8(b) {
                    Ok(s) => Value::Str(s.to_string()),
                    Err(_) => Value::Bytes(b.to_vec()),
                };
                m.stack.push(v);
            }
            b'B' | b'C' | 0x8e | 0x96 => {
                let n = match op {
                    b'B' => r.u32()? as usize,
                    b'C' => r.u8()? as usize,
                    _ => r.u64()? as usize,
                };
                let b = r.take(n)?.to_vec();
                m.stack.push(Value::Bytes(b));
            }
            b'V' => {
                let s = r.line()?.to_string();
                m.stack.push(Value::Str(s));
            }
            b'c' => {
                let module = r.line()?.to_string();
                let name = r.line()?.to_string();
                m.stack.push(Value::Global { module, name });
            }
            0x93 => {
                let name = m.pop()?;
                let module = m.pop()?;
                match (module, name) {
                    (Value::Str(module), Value::Str(name)) => {
                        m.stack.push(Value::Global { module, name })
                    }
                    (a, b) => return err(format!("STACK_GLOBAL of {a:?}, {b:?}")),
                }
            }
            b'R' | 0x81 => {
                let args = m.pop()?;
                let callable = m.pop()?;
                let v = call(callable, args)?;
                m.stack.push(v);
            }
            0x92 => {
                let _kwargs = m.pop()?;
                let args = m.pop()?;
                let cls = m.pop()?;
                let v = call(cls, args)?;
                m.stack.push(v);
            }
            b'b' => {
                let state = m.pop()?;
                match m.top()? {
                    Value::Object { state: s, .. } => *s = Some(Box::new(state)),
                    Value::Dict(d) => {
                        if let Value::Dict(extra) = state {
                            d.extend(extra);
                        }
                    }
                    // Tensors and plain values ignore their state.
                    _ => {}
                }
            }
            b'Q' => {
                let pid = m.pop()?;
                m.stack.push(Value::PersId(Box::new(pid)));
            }
            b'P' => {
                let s = r.line()?.to_string();
                m.stack.push(Value::PersId(Box::new(Value::Str(s))));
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
                    .map_err(|_| PickleError(format!("bad memo id {s:?}")))?;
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
                    .map_err(|_| PickleError(format!("bad memo id {s:?}")))?;
                m.memo_put(id)?;
            }
            0x94 => {
                let id = m.memo.len() as u64;
                m.memo_put(id)?;
            }
            b'0' => {
                m.stack.pop();
            }
            b'1' => {
                m.pop_mark()?;
            }
            b'2' => {
                let v = m.top()?.clone();
                m.stack.push(v);
            }
            other => {
                return err(format!(
                    "unsupported pickle opcode 0x{other:02x} at byte {}",
                    r.pos - 1
                ))
            }
        }
    }
    let v = m.pop()?;
    Ok(v)
}

#[cfg(test)]
mod tests {
    use super::*;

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
}
