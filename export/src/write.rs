//! Writing an ONNX model: one protobuf file, or the protobuf plus an external-data file
//! holding the large initializers (ONNX's convention for models past protobuf's 2 GB
//! limit); every file is written to a temporary sibling, and the files of one model (with
//! its sidecar) are moved into place together ([`monoscene_data::error::commit_all`]).

use crate::error::{ExportError, Result};
use crate::onnx::{tensor_proto::DataLocation, ModelProto, StringStringEntryProto};
use prost::Message;
use std::io::Write;
use std::path::{Path, PathBuf};

/// Protobuf's hard limit on a message (2 GiB - 1): larger models need external data.
pub const PROTOBUF_LIMIT: u64 = i32::MAX as u64;

/// Initializers smaller than this stay inside the protobuf in external-data models (the
/// `onnx` package's default threshold).
const INLINE_THRESHOLD: usize = 1024;

/// Offsets of external tensors are multiples of this (a page, so runtimes can map them).
const ALIGN: u64 = 4096;

/// A file being written atomically (`monoscene-data`'s `open_atomic`: a temporary sibling
/// renamed onto the target when committed, removed if dropped uncommitted).
pub(crate) struct AtomicFile {
    target: PathBuf,
    file: std::io::BufWriter<atomic_write_file::AtomicWriteFile>,
}

impl AtomicFile {
    /// Creates the temporary file for `target`.
    pub fn create(target: &Path) -> Result<Self> {
        let file =
            monoscene_data::error::open_atomic(target).map_err(|e| ExportError::io(target, e))?;
        Ok(Self {
            target: target.to_path_buf(),
            file: std::io::BufWriter::with_capacity(1 << 20, file),
        })
    }

    /// Appends `bytes`.
    pub fn write_all(&mut self, bytes: &[u8]) -> Result<()> {
        self.file
            .write_all(bytes)
            .map_err(|e| ExportError::io(&self.target, e))
    }

    /// The written file, its buffer flushed, and its target, for [`commit_all`].
    fn staged(self) -> Result<(atomic_write_file::AtomicWriteFile, PathBuf)> {
        let f = self
            .file
            .into_inner()
            .map_err(|e| ExportError::io(&self.target, e.into_error()))?;
        Ok((f, self.target))
    }
}

/// Moves `files` into place together: all of them, or none.
fn commit_all(files: Vec<AtomicFile>) -> Result<()> {
    let staged = files
        .into_iter()
        .map(AtomicFile::staged)
        .collect::<Result<Vec<_>>>()?;
    monoscene_data::error::commit_all(staged).map_err(|(p, e)| ExportError::io(&p, e))
}

/// The external-data file of the model at `path`: `<file name>.data` beside it.
pub fn external_data_path(path: &Path) -> PathBuf {
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "model.onnx".into());
    path.with_file_name(format!("{name}.data"))
}

/// What [`write_model`] wrote.
pub(crate) struct Written {
    /// Bytes of the protobuf file.
    pub model_bytes: u64,
    /// The external-data file and its size, when used.
    pub external: Option<(PathBuf, u64)>,
}

/// Writes `model` to `path`, and `sidecar` (a path and its text) with it; with `external`, the
/// initializers of 1 KiB and more go to [`external_data_path`] (page-aligned), referenced by
/// relative location. The files take their places together, or none does. Without
/// `external`, an external-data file an earlier export left beside `path` is removed.
pub(crate) fn write_model(
    mut model: ModelProto,
    path: &Path,
    external: bool,
    sidecar: Option<(&Path, &[u8])>,
) -> Result<Written> {
    let mut ext = None;
    // Keeps the data file's temporary until the model is written too.
    let mut data_file = None;
    if external {
        let data_path = external_data_path(path);
        let location = data_path
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        let mut f = AtomicFile::create(&data_path)?;
        let mut offset = 0u64;
        let graph = model
            .graph
            .as_mut()
            .ok_or_else(|| ExportError::graph("model without a graph"))?;
        for t in graph.initializer.iter_mut() {
            if t.raw_data.len() < INLINE_THRESHOLD {
                continue;
            }
            let pad = offset.next_multiple_of(ALIGN) - offset;
            f.write_all(&vec![0u8; pad as usize])?;
            offset += pad;
            let len = t.raw_data.len() as u64;
            f.write_all(&t.raw_data)?;
            let entry = |k: &str, v: String| StringStringEntryProto {
                key: k.to_string(),
                value: v,
            };
            t.external_data = vec![
                entry("location", location.clone()),
                entry("offset", offset.to_string()),
                entry("length", len.to_string()),
            ];
            t.data_location = DataLocation::External as i32;
            t.raw_data = Vec::new();
            offset += len;
        }
        data_file = Some(f);
        ext = Some((data_path, offset));
    }
    let len = model.encoded_len() as u64;
    if len > PROTOBUF_LIMIT {
        return Err(ExportError::Serialize {
            path: path.to_path_buf(),
            msg: format!(
                "the model is {len} bytes, past protobuf's 2 GB limit; write its weights as external data"
            ),
        });
    }
    let bytes = model.encode_to_vec();
    drop(model);
    let mut f = AtomicFile::create(path)?;
    f.write_all(&bytes)?;
    let mut files: Vec<AtomicFile> = data_file.into_iter().chain([f]).collect();
    if let Some((p, text)) = sidecar {
        let mut s = AtomicFile::create(p)?;
        s.write_all(text)?;
        files.push(s);
    }
    commit_all(files)?;
    if !external {
        // The old model's weights, which the new one does not read.
        let stale = external_data_path(path);
        if stale.is_file() {
            std::fs::remove_file(&stale).map_err(|e| ExportError::io(&stale, e))?;
        }
    }
    Ok(Written {
        model_bytes: bytes.len() as u64,
        external: ext,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn atomic_file_leaves_nothing_when_dropped() {
        let dir =
            std::env::temp_dir().join(format!("monoscene-export-atomic-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let target = dir.join("x.bin");
        {
            let mut f = AtomicFile::create(&target).unwrap();
            f.write_all(b"abc").unwrap();
        }
        assert!(!target.exists());
        assert_eq!(
            std::fs::read_dir(&dir).unwrap().count(),
            0,
            "no temporary file stays"
        );
        let mut f = AtomicFile::create(&target).unwrap();
        f.write_all(b"hello").unwrap();
        commit_all(vec![f]).unwrap();
        assert_eq!(std::fs::read(&target).unwrap(), b"hello");
        assert_eq!(std::fs::read_dir(&dir).unwrap().count(), 1);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn external_data_sits_beside_the_model() {
        assert_eq!(
            external_data_path(Path::new("/a/b/model.onnx")),
            PathBuf::from("/a/b/model.onnx.data")
        );
    }
}
