"""Camera image -> graph inputs, as the manifest's `preprocessing` says (opencv INTER_AREA resize).

Input: uint8 RGB image H x W x 3, any size. Outputs float32 [1, 3, height, width] (NCHW):
backbone scaled x / 127.5 - 1 to [-1, 1]; scorer (x / 255 - mean) / std (ImageNet statistics by default).
"""
from __future__ import annotations

from typing import Mapping

import cv2
import numpy as np


def check_image(image: np.ndarray) -> np.ndarray:
    """The camera image as a C-contiguous uint8 H x W x 3 array; ValueError otherwise."""
    if not isinstance(image, np.ndarray) or image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
        shape = getattr(image, "shape", None)
        dtype = getattr(image, "dtype", type(image).__name__)
        raise ValueError(f"image must be a uint8 H x W x 3 RGB array, got {dtype} {shape}")
    if image.shape[0] < 1 or image.shape[1] < 1:
        raise ValueError(f"image is empty: {image.shape}")
    return np.ascontiguousarray(image)


def _resized(image: np.ndarray, spec: Mapping) -> np.ndarray:
    out = cv2.resize(image, (int(spec["width"]), int(spec["height"])), interpolation=cv2.INTER_AREA)
    if spec["color"] == "BGR":
        out = out[:, :, ::-1]
    return out


def backbone_input(image: np.ndarray, spec: Mapping) -> np.ndarray:
    x = _resized(image, spec).astype(np.float32) / np.float32(127.5) - np.float32(1.0)
    return np.ascontiguousarray(x.transpose(2, 0, 1)[None])


def scorer_input(image: np.ndarray, spec: Mapping) -> np.ndarray:
    mean = np.asarray(spec["mean"], dtype=np.float32)
    std = np.asarray(spec["std"], dtype=np.float32)
    x = (_resized(image, spec).astype(np.float32) / np.float32(255.0) - mean) / std
    return np.ascontiguousarray(x.transpose(2, 0, 1)[None])


def preprocess(image: np.ndarray, preprocessing: Mapping) -> tuple[np.ndarray, np.ndarray]:
    """(backbone input, scorer input) for one frame."""
    image = check_image(image)
    return backbone_input(image, preprocessing["backbone"]), scorer_input(image, preprocessing["scorer"])
