//! ONNX export of the MonoScene network, verified against onnxruntime.
