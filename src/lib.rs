//! MonoScene in Rust: facade crate re-exporting the workspace crates.
pub use monoscene_data as data;
pub use monoscene_export as export;
pub use monoscene_losses as losses;
pub use monoscene_model as model;
