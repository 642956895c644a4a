//! The error type of this crate.

use candle_core::DType;

/// Errors of the losses and metrics: bad shapes, dtypes or label values of the inputs (each
/// names the argument and what is wrong), missing inputs of an enabled loss term, and errors
/// of the underlying candle operations.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// An input tensor has the wrong shape.
    #[error("`{arg}`: expected shape {expected}, got {got:?}")]
    Shape {
        /// The argument, e.g. `target`.
        arg: &'static str,
        /// The expected shape, in words (e.g. `(B, X, Y, Z) = (2, 10, 6, 10)`).
        expected: String,
        /// The shape that was given.
        got: Vec<usize>,
    },
    /// An input tensor has a dtype this function does not accept.
    #[error("`{arg}`: dtype {got:?} is not accepted, expected {expected}")]
    DType {
        /// The argument.
        arg: &'static str,
        /// The dtype that was given.
        got: DType,
        /// The accepted dtypes, in words.
        expected: &'static str,
    },
    /// A label is not a class id in `0..n_classes` (nor, where it may be, 255: unknown).
    #[error(
        "`{arg}`: value {value} at flat index {index} is not a class id in 0..{n_classes}{}",
        if *.unknown_allowed { " nor 255 (unknown)" } else { "" }
    )]
    Label {
        /// The argument (`target` or `prediction`).
        arg: &'static str,
        /// The offending value.
        value: i64,
        /// Its position in the flattened (row-major) tensor.
        index: usize,
        /// The number of classes.
        n_classes: usize,
        /// Whether 255 (unknown) is a label there (in a target, not in a prediction).
        unknown_allowed: bool,
    },
    /// An input has a value that is not allowed (negative count, NaN weight, ...).
    #[error("`{arg}`: {msg}")]
    Value {
        /// The argument.
        arg: &'static str,
        /// What is wrong.
        msg: String,
    },
    /// A loss term is enabled in [`crate::Losses`] but its input was not given.
    #[error("loss term `{term}` is enabled but its input `{input}` is missing")]
    MissingInput {
        /// The term (`frustum`, `relation`).
        term: &'static str,
        /// The missing field of [`crate::LossInputs`].
        input: &'static str,
    },
    /// [`crate::Losses::total`] was called with every term disabled.
    #[error("no loss term is enabled")]
    NoTermEnabled,
    /// An error of a candle tensor operation.
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
}

/// The result type of this crate.
pub type Result<T> = std::result::Result<T, Error>;
