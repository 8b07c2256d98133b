"""Torch-free runtime: loads a bundle and plans with numpy, onnxruntime, onnx (metadata) and opencv."""
