"""Deployment: fused exact inference, ONNX export, onnxruntime and int8 backends."""
