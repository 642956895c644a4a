//! The crate's error type.

use std::path::PathBuf;

/// Errors of an ONNX export.
#[derive(Debug, thiserror::Error)]
pub enum ExportError {
    /// The export options are invalid (or do not fit the model configuration).
    #[error("invalid export options: {0}")]
    Options(String),
    /// The model configuration is invalid, or a weight file could not be read or does not
    /// fit the network (every missing, unexpected and mis-shaped key is listed).
    #[error(transparent)]
    Model(#[from] monoscene_model::Error),
    /// A weight could not be read from its source, or has the wrong size.
    #[error("{source_name}: weight {key}: {msg}")]
    Weight {
        /// The weight source (a file path, or a description of an in-memory source).
        source_name: String,
        /// The state-dict key.
        key: String,
        /// What went wrong.
        msg: String,
    },
    /// A file could not be written (or read back).
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The underlying error.
        source: std::io::Error,
    },
    /// The network's graph could not be assembled from the configuration and the weights'
    /// shapes (for example, a layer whose weight does not fit its input).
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
