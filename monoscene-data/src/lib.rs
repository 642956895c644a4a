//! Dataset readers (NYUv2, SemanticKITTI, KITTI-360), camera geometry, supervision targets and synthetic scenes for MonoScene.
