//! The crate's error type.

use std::path::PathBuf;

/// Errors of an ONNX export.
#[derive(Debug, thiserror::Error)]
pub enum ExportError {
    /// The export options are invalid (or do not fit the model configuration).
    #[error("invalid export options: {0}")]
    Options(String),
    /// The model configuration is invalid, a weight file could not be read or does not fit
    /// the network (every missing, unexpected and mis-shaped key is listed), or the network
    /// could not be written as a graph (a float16 export whose folded weights overflow).
    #[error(transparent)]
    Model(#[from] monoscene_model::Error),
    /// A file could not be written (or read back).
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The underlying error.
        source: std::io::Error,
    },
    /// The assembled graph's outputs are not what the configuration promises.
    #[error("cannot build the ONNX graph: {0}")]
    Graph(String),
    /// The model could not be serialised.
    #[error("{path}: cannot serialise the model: {msg}")]
    Serialize {
        /// The output file.
        path: PathBuf,
        /// What went wrong.
        msg: String,
    },
}

/// The crate's result type.
pub type Result<T> = std::result::Result<T, ExportError>;

impl ExportError {
    /// An [`ExportError::Io`] for `path`.
    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        ExportError::Io {
            path: path.into(),
            source,
        }
    }

    /// An [`ExportError::Graph`].
    pub(crate) fn graph(msg: impl Into<String>) -> Self {
        ExportError::Graph(msg.into())
    }
}
