"""Checkpoint -> ONNX bundle, and `awam verify`. Importing the package does not import torch."""
