//! The MonoScene network in candle.
pub mod ops;
