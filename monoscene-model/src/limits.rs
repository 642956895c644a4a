//! The largest sizes a network configuration may ask for. A configuration can come from a
//! stranger's file (a checkpoint's hyper-parameters, a converted file's metadata), and each
//! of these sizes is multiplied into an allocation, so [`crate::Config::validate`] and the
//! weight readers check them before anything is built.

/// The largest `feature` a [`Config`](crate::Config) may have.
pub const MAX_FEATURE: usize = 4096;
/// The largest `n_classes` (labels are bytes, and 255 marks unknown voxels).
pub const MAX_CLASSES: usize = 255;
/// The largest `n_relations`.
pub const MAX_RELATIONS: usize = 256;
/// The largest `project_scale`.
pub const MAX_PROJECT_SCALE: usize = 16;
/// The most elements a configuration may ask of one tensor (8 GiB of f32).
pub const MAX_TENSOR_ELEMENTS: usize = 1 << 31;
