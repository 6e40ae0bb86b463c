"""Deployment: the fused exact inference path, ONNX export, and the onnxruntime, OpenVINO, int8
and auto backends."""
