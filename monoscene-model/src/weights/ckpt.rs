//! PyTorch (Lightning) checkpoints, memory-mapped: torch's zip format (`<name>/data.pkl` plus
//! one stored entry per storage, `<name>/data/<key>`), and the format `torch.save` wrote
//! before torch 1.6 (pickles, then the storages one after another). The pickle is read with
//! [`super::pickle`]; the `state_dict` (either the top-level object or its `state_dict`
//! entry) gives the tensors, `hyper_parameters` (Lightning's `AttributeDict`) the model
//! settings.

use super::pickle::{budget_for, unpickle, unpickle_prefix, TensorRef, Value};
use super::ShapeMap;
use crate::error::{brief, prefix, Error, Result};
use candle_core::{DType, Device, Shape, Tensor};
use memmap2::Mmap;
use std::collections::HashMap;
use std::io::Read;
use std::path::{Path, PathBuf};

/// The largest copy an expanded tensor (overlapping strides) may ask for: MonoScene's
/// largest weight is a few MiB, and no MonoScene tensor is stored expanded.
pub(super) const MAX_GATHER_BYTES: usize = 1 << 28;

/// How many foreign callables [`Checkpoint::foreign_calls`] names.
const FOREIGN_SHOWN: usize = 8;

/// A memory-mapped torch checkpoint (zip, or the format before torch 1.6).
pub struct Checkpoint {
    path: PathBuf,
    mmap: Mmap,
    storages: Storages,
    tensors: Vec<(String, TensorRef)>,
    index: HashMap<String, usize>,
    root: Value,
    foreign: Vec<String>,
}

impl std::fmt::Debug for Checkpoint {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Checkpoint")
            .field("path", &self.path)
            .field("tensors", &self.tensors.len())
            .finish()
    }
}

/// The first (up to) 24 bytes of the regular file `path`, which tell the formats apart.
pub(super) fn magic(path: &Path) -> Result<Vec<u8>> {
    let f = monoscene_data::error::open_regular(path)?;
    let mut magic = Vec::with_capacity(24);
    f.take(24)
        .read_to_end(&mut magic)
        .map_err(|e| Error::io(path, e))?;
    Ok(magic)
}

/// What `root` asks to call beyond plain data, for an error: ` (the pickle asks for a.b, ..)`,
/// or nothing.
fn asks_for(root: &Value) -> String {
    let calls = root.foreign_calls(FOREIGN_SHOWN);
    if calls.is_empty() {
        String::new()
    } else {
        format!(" (the pickle asks for {})", calls.join(", "))
    }
}

/// A checkpoint's storages: key -> (byte offset in the file, byte length).
type Storages = HashMap<String, (usize, usize)>;

/// The pickle and the storages of a torch zip checkpoint: `<archive>/data.pkl`, and one stored
/// entry per storage, `<archive>/data/<key>`.
fn zip_parts(path: &Path, mmap: &[u8]) -> Result<(Value, Storages)> {
    let fmt = |m: String| Error::format(path, m);
    // torch's archives start at byte 0. Left to detect the start, zip misplaces the central
    // directory of a file whose first record is as long as the zip64 end records torch adds
    // (a first name of 30 bytes: `torch.save` to a 21-character file name).
    let config = zip::read::Config {
        archive_offset: zip::read::ArchiveOffset::Known(0),
    };
    let mut archive = zip::ZipArchive::with_config(config, std::io::Cursor::new(mmap))
        .map_err(|e| fmt(format!("bad zip archive: {e}")))?;
    let mut pkl_name: Option<String> = None;
    let mut entries = Storages::new();
    for i in 0..archive.len() {
        let entry = archive
            .by_index(i)
            .map_err(|e| fmt(format!("bad zip entry {i}: {e}")))?;
        let name = entry
            .name()
            .map_err(|e| fmt(format!("bad zip entry name: {e}")))?;
        let name = name.into_owned();
        // The archive's names are the file's words: quoted short and printable.
        let shown = prefix(&name);
        if name.ends_with("data.pkl") && !name.contains("/data/") {
            pkl_name = Some(name.clone());
        }
        if entry.compression() != zip::CompressionMethod::Stored {
            // torch stores every entry uncompressed; compressed ones cannot be mapped.
            if name.contains("/data/") {
                return Err(fmt(format!(
                    "entry {shown} is compressed (torch writes them stored)"
                )));
            }
            continue;
        }
        let start = entry
            .data_start()
            .ok_or_else(|| fmt(format!("entry {shown} has no data offset")))?;
        // The central directory is the file's word only: its entries must lie inside it.
        let (size, stored) = (entry.size(), entry.compressed_size());
        let end = start.checked_add(size);
        if size != stored || end.is_none_or(|e| e > mmap.len() as u64) {
            return Err(fmt(format!(
                "entry {shown} declares {size} bytes at offset {start}, beyond the file's {} bytes",
                mmap.len()
            )));
        }
        entries.insert(name, (start as usize, size as usize));
    }
    drop(archive);
    let pkl_name = pkl_name.ok_or_else(|| fmt("no data.pkl in the archive".into()))?;
    let pkl_shown = prefix(&pkl_name);
    let archive_dir = pkl_name.trim_end_matches("data.pkl").to_string();
    let &(pkl_start, pkl_len) = entries
        .get(&pkl_name)
        .ok_or_else(|| fmt(format!("{pkl_shown} is compressed")))?;
    let pkl = &mmap[pkl_start..pkl_start + pkl_len];
    let root = unpickle(pkl).map_err(|e| fmt(format!("{pkl_shown}: {e}")))?;
    let storages: Storages = entries
        .iter()
        .filter_map(|(name, &loc)| {
            name.strip_prefix(&archive_dir)
                .and_then(|n| n.strip_prefix("data/"))
                .map(|k| (k.to_string(), loc))
        })
        .collect();
    Ok((root, storages))
}

/// torch's magic number (0x1950a86a20f9469cfc6c) as `torch.save` pickled it first in the
/// format before torch 1.6, after the protocol opcode: LONG1 of 10 bytes, then STOP.
const LEGACY_MAGIC: [u8; 13] = [
    0x8a, 0x0a, 0x6c, 0xfc, 0x9c, 0x46, 0xf9, 0x20, 0x6a, 0xa8, 0x50, 0x19, b'.',
];

/// Where the magic number of a checkpoint of torch < 1.6 ends in `data`, if `data` starts with
/// one (any pickle protocol from 2; protocols 4 and 5 frame it first).
fn legacy_magic_end(data: &[u8]) -> Option<usize> {
    let [0x80, 2..=5, rest @ ..] = data else {
        return None;
    };
    let start = match rest.first() {
        Some(0x95) => 2 + 9, // FRAME and its 8-byte length
        _ => 2,
    };
    let end = start + LEGACY_MAGIC.len();
    (data.get(start..end)? == LEGACY_MAGIC).then_some(end)
}

/// Whether `data` starts as a checkpoint of torch < 1.6.
pub(super) fn is_legacy(data: &[u8]) -> bool {
    legacy_magic_end(data).is_some()
}

/// The pickle and the storages (key -> byte offset and length in `data`) of a checkpoint in
/// torch's format before 1.6: after the magic number, pickles of the protocol version
/// (1001), the system's information, the object (storages as persistent ids), and the
/// storage keys; then each storage in that order, its element count (int64, little-endian)
/// and its bytes.
fn legacy_parts(path: &Path, data: &[u8]) -> Result<(Value, Storages)> {
    let fmt = |m: String| Error::format(path, m);
    let mut at =
        legacy_magic_end(data).ok_or_else(|| fmt("no magic number of torch < 1.6".into()))?;
    // The four pickles share one budget, that of one pickle the file's size.
    let mut budget = budget_for(data.len());
    let mut next = |what: &str| -> Result<Value> {
        let (v, n) =
            unpickle_prefix(&data[at..], &mut budget).map_err(|e| fmt(format!("{what}: {e}")))?;
        at += n;
        Ok(v)
    };
    match next("its protocol version")? {
        Value::Int(1001) => {}
        v => {
            let v = match v {
                Value::Int(i) => i.to_string(),
                v => v.brief(),
            };
            return Err(fmt(format!(
                "protocol version {v} of torch's format before 1.6 (1001 is read)"
            )));
        }
    }
    // torch wrote the counts and data little-endian on any machine; a file that says it came
    // from a big-endian one is of a layout torch's reader did not take either.
    let info = next("its system information")?;
    if info.get("little_endian") == Some(&Value::Bool(false)) {
        return Err(fmt("written on a big-endian machine".into()));
    }
    drop(info);
    let root = next("its pickle")?;
    let keys = next("its list of storages")?;
    let keys = keys
        .as_seq()
        .ok_or_else(|| fmt(format!("a list of storages that is {}", keys.brief())))?;
    // A storage's element size is its type's, which the tensors on it name.
    let dtypes: HashMap<&str, DType> = root
        .tensor_refs()
        .into_iter()
        .map(|t| (t.storage.as_str(), t.dtype))
        .collect();
    let mut storages = Storages::new();
    for key in keys {
        let key = match key {
            Value::Str(s) => s.clone(),
            Value::Int(i) => i.to_string(),
            other => return Err(fmt(format!("a storage key that is {}", other.brief()))),
        };
        let shown = prefix(&key);
        // Without its element size the storages after it cannot be found either.
        let es = dtypes
            .get(key.as_str())
            .ok_or_else(|| {
                fmt(format!(
                    "storage {shown}: no tensor of a type read here is on it{}; the types \
                     read are float, double, half, bfloat16, long, int, short, byte and bool",
                    asks_for(&root)
                ))
            })?
            .size_in_bytes();
        let count = data
            .get(at..at + 8)
            .map(|b| u64::from_le_bytes([b[0], b[1], b[2], b[3], b[4], b[5], b[6], b[7]]));
        let start = at + 8;
        let end = count
            .and_then(|c| usize::try_from(c).ok())
            .and_then(|c| c.checked_mul(es))
            .and_then(|bytes| start.checked_add(bytes))
            .filter(|&end| end <= data.len())
            .ok_or_else(|| {
                fmt(format!(
                    "storage {shown} at byte {at}: {} elements, beyond the file's {} bytes",
                    count.map_or("no count of".to_string(), |c| c.to_string()),
                    data.len()
                ))
            })?;
        if storages.insert(key, (start, end - start)).is_some() {
            return Err(fmt(format!("storage {shown} is listed twice")));
        }
        at = end;
    }
    Ok((root, storages))
}

impl Checkpoint {
    /// Opens `path` and reads its pickle (tensor data stays in the memory map).
    pub fn open(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref().to_path_buf();
        let file = monoscene_data::error::open_regular(&path)?;
        // SAFETY: the map is read-only; like every memory-mapped reader we rely on the file
        // not being truncated while it is open.
        let mmap = unsafe { Mmap::map(&file) }.map_err(|e| Error::io(&path, e))?;
        let (root, storages) = if mmap.starts_with(b"PK\x03\x04") || mmap.starts_with(b"PK\x05\x06")
        {
            zip_parts(&path, &mmap)?
        } else if is_legacy(&mmap) {
            legacy_parts(&path, &mmap)?
        } else {
            return Err(Error::format(
                &path,
                "not a torch checkpoint (no zip header, nor the magic number of torch < 1.6)",
            ));
        };
        let fmt = |m: String| Error::format(&path, m);
        let named = |v: &Value| -> Vec<(String, TensorRef)> {
            let items = v.items().unwrap_or_default();
            let pairs = items.iter().filter_map(|(k, v)| match (k, v) {
                (Value::Str(k), Value::Tensor(t)) => Some((k.clone(), t.clone())),
                _ => None,
            });
            pairs.collect()
        };
        // Lightning's checkpoints hold it under state_dict; torchvision's, DeiT's and many
        // training scripts' under model.
        let state_dict = match (root.get("state_dict"), root.get("model")) {
            (Some(sd), _) => sd,
            (None, Some(m)) if named(&root).is_empty() => m,
            _ => &root,
        };
        if state_dict.items().is_none() {
            return Err(fmt("the checkpoint holds no state dict".into()));
        }
        let tensors = named(state_dict);
        if tensors.is_empty() {
            return Err(fmt(format!(
                "the state dict holds no tensors of a type read here{}; one is read at the \
                 top level, under state_dict or under model",
                asks_for(&root)
            )));
        }
        let index = tensors
            .iter()
            .enumerate()
            .map(|(i, (k, _))| (k.clone(), i))
            .collect();
        let foreign = root.foreign_calls(FOREIGN_SHOWN);
        let ckpt = Self {
            path,
            mmap,
            storages,
            tensors,
            index,
            root,
            foreign,
        };
        // Check every tensor's extent now, so later reads cannot fail on the layout.
        for (k, t) in &ckpt.tensors {
            ckpt.byte_range(k, t)?;
        }
        Ok(ckpt)
    }

    /// The file's length in bytes.
    fn file_len(&self) -> usize {
        self.mmap.len()
    }

    /// The bytes of every state-dict tensor's row-major copy, `None` past `usize`.
    fn saved_bytes(&self) -> Option<usize> {
        self.tensors
            .iter()
            .try_fold(0usize, |total, (_, t)| total.checked_add(t.copy_bytes()?))
    }

    /// How many bytes of row-major copies a reader of every tensor may make: what the file
    /// holds plus one expanded tensor's copy. Tensors may share a storage and strided ones
    /// repeat it, so a small file can describe far more than it holds.
    pub fn copy_budget(&self) -> usize {
        self.file_len().saturating_add(MAX_GATHER_BYTES)
    }

    /// Checks that copies of every state-dict tensor fit [`Self::copy_budget`], before any is
    /// made (`what` they are for names them in the error); returns what is left of it.
    pub fn copies_fit(&self, what: &str) -> Result<usize> {
        let budget = self.copy_budget();
        match self.saved_bytes().and_then(|n| budget.checked_sub(n)) {
            Some(left) => Ok(left),
            None => Err(Error::format(
                &self.path,
                format!(
                    "its tensors would take more than {} MiB {what}, the file holds {} MiB",
                    budget >> 20,
                    self.file_len() >> 20
                ),
            )),
        }
    }

    /// The file.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The whole unpickled object (tensors as [`Value::Tensor`]).
    pub fn root(&self) -> &Value {
        &self.root
    }

    /// The callables the pickle asked to call that build no plain data (such as `os.system`
    /// in a crafted file): read as inert values, never run. At most eight.
    pub fn foreign_calls(&self) -> &[String] {
        &self.foreign
    }

    /// Lightning's `hyper_parameters`, if present.
    pub fn hyper_parameters(&self) -> Option<&Value> {
        self.root.get("hyper_parameters")
    }

    /// The state dict's keys and shapes.
    pub fn shapes(&self) -> ShapeMap {
        self.tensors
            .iter()
            .map(|(k, t)| (k.clone(), t.shape.clone()))
            .collect()
    }

    /// The state dict's keys, in file order.
    pub fn keys(&self) -> impl Iterator<Item = &str> {
        self.tensors.iter().map(|(k, _)| k.as_str())
    }

    /// (first byte, byte length of the span covering every element) of tensor `key`.
    fn byte_range(&self, key: &str, t: &TensorRef) -> Result<(usize, usize)> {
        let &(start, len) = self.storages.get(&t.storage).ok_or_else(|| {
            Error::format(
                &self.path,
                format!(
                    "tensor {}: storage data/{} missing from the archive",
                    prefix(key),
                    prefix(&t.storage)
                ),
            )
        })?;
        let key = prefix(key);
        let bad = |what: String| Error::format(&self.path, format!("tensor {key}: {what}"));
        if t.stride.len() != t.shape.len() {
            return Err(bad(format!(
                "shape {} and stride {} differ in rank",
                brief(&t.shape),
                brief(&t.stride)
            )));
        }
        // Every product and sum checked: the numbers are the file's.
        let es = t.dtype.size_in_bytes();
        let numel = t
            .shape
            .iter()
            .try_fold(1usize, |n, &d| n.checked_mul(d))
            .ok_or_else(|| bad(format!("shape {} overflows", brief(&t.shape))))?;
        let last = if numel == 0 {
            Some(0)
        } else {
            t.shape
                .iter()
                .zip(&t.stride)
                .try_fold(0usize, |acc, (&d, &s)| {
                    acc.checked_add((d - 1).checked_mul(s)?)
                })
        };
        let span = last.and_then(|l| l.checked_add(usize::from(numel != 0)));
        let bytes = span
            .and_then(|n| n.checked_add(t.offset))
            .and_then(|n| n.checked_mul(es));
        // Overlapping strides (an expanded tensor) are gathered into a copy of numel
        // elements, more than the file holds: that copy is bounded.
        let copy = t
            .copy_bytes()
            .filter(|&c| c <= MAX_GATHER_BYTES || span.is_some_and(|s| numel <= s));
        match (span, bytes, copy) {
            (Some(span), Some(bytes), Some(_)) if bytes <= len => {
                Ok((start + t.offset * es, span * es))
            }
            (_, _, None) => Err(bad(format!(
                "shape {} with strides {} repeats its storage into more than {} MiB",
                brief(&t.shape),
                brief(&t.stride),
                MAX_GATHER_BYTES >> 20
            ))),
            _ => Err(bad(format!(
                "shape {}, stride {} at offset {} exceed its storage of {len} bytes",
                brief(&t.shape),
                brief(&t.stride),
                t.offset
            ))),
        }
    }

    /// The raw bytes of tensor `key` (row-major, copied only when the tensor is strided),
    /// its dtype and shape.
    pub fn tensor_bytes(
        &self,
        key: &str,
    ) -> Result<(std::borrow::Cow<'_, [u8]>, DType, Vec<usize>)> {
        let t = self.tensor_ref(key)?;
        Ok((self.bytes_of(key, t)?, t.dtype, t.shape.clone()))
    }

    /// The row-major bytes of `t` (named `key` in errors).
    fn bytes_of(&self, key: &str, t: &TensorRef) -> Result<std::borrow::Cow<'_, [u8]>> {
        let (start, span) = self.byte_range(key, t)?;
        let bytes = &self.mmap[start..start + span];
        let es = t.dtype.size_in_bytes();
        // byte_range checked that numel (so every partial product) fits.
        let numel: usize = t.shape.iter().product();
        if numel == 0 {
            return Ok(std::borrow::Cow::Borrowed(&[]));
        }
        let contiguous = {
            let mut expect = 1;
            let mut ok = true;
            for (d, s) in t.shape.iter().zip(&t.stride).rev() {
                if *d != 1 && *s != expect {
                    ok = false;
                }
                expect *= d;
            }
            ok
        };
        if contiguous {
            return Ok(bytes[..numel * es].into());
        }
        // Gather a strided tensor element by element.
        let mut out = Vec::with_capacity(numel * es);
        let mut idx = vec![0usize; t.shape.len()];
        // The element's offset follows the index: a stride added per step, an axis's span
        // taken back where it wraps (byte_range checked that the spans' sum fits).
        let mut off = 0usize;
        for _ in 0..numel {
            out.extend_from_slice(&bytes[off * es..(off + 1) * es]);
            for d in (0..idx.len()).rev() {
                idx[d] += 1;
                if idx[d] < t.shape[d] {
                    off += t.stride[d];
                    break;
                }
                off -= (t.shape[d] - 1) * t.stride[d];
                idx[d] = 0;
            }
        }
        Ok(out.into())
    }

    fn tensor_ref(&self, key: &str) -> Result<&TensorRef> {
        self.index
            .get(key)
            .map(|&i| &self.tensors[i].1)
            .ok_or_else(|| {
                Error::format(
                    &self.path,
                    format!("no tensor {} in the state dict", prefix(key)),
                )
            })
    }

    /// Loads tensor `key` onto `device` (one copy out of the memory map).
    pub fn tensor(&self, key: &str, device: &Device) -> Result<Tensor> {
        let (bytes, dtype, shape) = self.tensor_bytes(key)?;
        Ok(Tensor::from_raw_buffer(&bytes, dtype, &shape, device)?)
    }

    /// Loads a tensor that is not part of the state dict (e.g. `class_weights` of the
    /// hyper-parameters).
    pub fn load_ref(&self, t: &TensorRef, device: &Device) -> Result<Tensor> {
        let bytes = self.bytes_of("(hyper-parameter)", t)?;
        Ok(Tensor::from_raw_buffer(&bytes, t.dtype, &t.shape, device)?)
    }
}

impl candle_nn::var_builder::SimpleBackend for Checkpoint {
    fn get(
        &self,
        s: Shape,
        name: &str,
        _: candle_nn::Init,
        dtype: DType,
        dev: &Device,
    ) -> candle_core::Result<Tensor> {
        let t = self.tensor(name, dev).map_err(candle_core::Error::wrap)?;
        super::shape_checked(&self.path, name, t, &s, dtype)
    }

    fn get_unchecked(&self, name: &str, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
        self.tensor(name, dev)
            .map_err(candle_core::Error::wrap)?
            .to_dtype(dtype)
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.index.contains_key(name)
    }
}
