//! The crate's error type: every failure names the file and what is wrong with it.

use std::path::{Path, PathBuf};

/// Errors of the dataset readers, the preprocessing cache and the loader.
#[derive(Debug, thiserror::Error)]
pub enum DataError {
    /// The file could not be opened, read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The operating-system error.
        #[source]
        source: std::io::Error,
    },
    /// The file was read but its content is not what the format requires.
    #[error("{path}: {reason}")]
    Format {
        /// The file.
        path: PathBuf,
        /// What is wrong, in words (which field, which value, what was expected).
        reason: String,
    },
    /// An image file is absent.
    #[error("{path}: image not found")]
    MissingImage {
        /// The path that was looked up.
        path: PathBuf,
    },
    /// An image could not be decoded.
    #[error("{path}: cannot decode image: {reason}")]
    ImageDecode {
        /// The file.
        path: PathBuf,
        /// The decoder's message.
        reason: String,
    },
    /// An image has a size the dataset does not allow.
    #[error("{path}: image is {width}x{height}, expected {expected}")]
    ImageSize {
        /// The file.
        path: PathBuf,
        /// Its width in pixels.
        width: u32,
        /// Its height in pixels.
        height: u32,
        /// The size the dataset requires, in words (e.g. "640x480").
        expected: String,
    },
    /// A caller passed arguments that do not fit together (shapes, sizes, indices).
    #[error("invalid argument: {0}")]
    Invalid(String),
    /// A dataset name that is none of ours (at most 40 characters of it).
    #[error("unknown dataset {0:?} (NYU or kitti)")]
    UnknownDataset(String),
    /// A candle tensor operation failed while converting to tensors.
    #[error("tensor conversion: {0}")]
    Tensor(#[from] candle_core::Error),
}

/// Shorthand for results of this crate.
pub type Result<T> = std::result::Result<T, DataError>;

impl DataError {
    /// An [`DataError::Io`] for `path`.
    pub fn io(path: &Path, source: std::io::Error) -> Self {
        DataError::Io {
            path: path.to_path_buf(),
            source,
        }
    }

    /// A [`DataError::Format`] for `path` with the reason `reason`.
    pub fn format(path: &Path, reason: impl Into<String>) -> Self {
        DataError::Format {
            path: path.to_path_buf(),
            reason: reason.into(),
        }
    }
}

/// Reads a whole file, mapping failures to [`DataError::Io`].
pub(crate) fn read_file(path: &Path) -> Result<Vec<u8>> {
    std::fs::read(path).map_err(|e| DataError::io(path, e))
}

/// Writes `bytes` to `path` atomically (all of it or nothing: the `atomic-write-file`
/// crate's temporary sibling, fsync and rename), creating its folder.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    use std::io::Write;
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(|e| DataError::io(dir, e))?;
    }
    let mut f =
        atomic_write_file::AtomicWriteFile::open(path).map_err(|e| DataError::io(path, e))?;
    f.write_all(bytes).map_err(|e| DataError::io(path, e))?;
    f.commit().map_err(|e| DataError::io(path, e))
}
