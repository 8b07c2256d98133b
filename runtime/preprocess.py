"""Camera image -> graph inputs, as the manifest's `preprocessing` says (opencv INTER_AREA resize).

Input: uint8 RGB image H x W x 3, any size. Outputs float32 [1, 3, height, width] (NCHW):
backbone scaled x / 127.5 - 1 to [-1, 1]; scorer (x / 255 - mean) / std (ImageNet statistics by default).

Each normalisation is a function of one uint8 value (and its channel), so it is applied through a
256-entry float32 table computed with the same float32 operations (x.astype(float32) / 127.5 - 1, and
(x / 255 - mean[c]) / std[c]): the outputs are bit-identical to the elementwise formulas, and the per-frame
work is one resize, one uint8 transpose to NCHW and one table lookup per channel plane (cv2.LUT) instead
of four float passes and a float transpose (about 3x faster on the tiny preset's frames).
"""
from __future__ import annotations

from functools import lru_cache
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


_VALUES = np.arange(256, dtype=np.uint8).astype(np.float32)
"""Every uint8 value as float32, the domain of the normalisation tables."""


@lru_cache(maxsize=None)
def _backbone_table() -> np.ndarray:
    """[1, 256] float32: v / 127.5 - 1 for every uint8 value v, in float32 as the formula computes it."""
    table = (_VALUES / np.float32(127.5) - np.float32(1.0)).reshape(1, 256)
    table.setflags(write=False)
    return table


@lru_cache(maxsize=16)
def _scorer_tables(mean: tuple[float, ...], std: tuple[float, ...]) -> np.ndarray:
    """[3, 1, 256] float32: (v / 255 - mean[c]) / std[c] for channel c and every uint8 value v."""
    mean_f = np.broadcast_to(np.asarray(mean, dtype=np.float32), (3,))[:, None]
    std_f = np.broadcast_to(np.asarray(std, dtype=np.float32), (3,))[:, None]
    tables = ((_VALUES[None, :] / np.float32(255.0) - mean_f) / std_f).reshape(3, 1, 256)
    tables.setflags(write=False)
    return tables


def _lut(src: np.ndarray, table: np.ndarray, dst: np.ndarray) -> None:
    got = cv2.LUT(src, table, dst=dst)  # opencv writes into a matching C-contiguous dst
    if got.ctypes.data != dst.ctypes.data:
        dst[...] = got


def _normalised(resized: np.ndarray, tables: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """[1, 3, h, w] float32 from uint8 [h, w, 3] through per-channel tables [3, 1, 256] (or one [1, 256]),
    written into `out` when given (C-contiguous float32 of that shape)."""
    planes = np.ascontiguousarray(resized.transpose(2, 0, 1))  # uint8 NCHW: the cheap transpose
    h, w = planes.shape[1:]
    if out is None:
        out = np.empty((1, 3, h, w), dtype=np.float32)
    elif out.shape != (1, 3, h, w) or out.dtype != np.float32 or not out.flags.c_contiguous:
        raise ValueError(f"out must be C-contiguous float32 {(1, 3, h, w)}, got {out.dtype} {out.shape}")
    if tables.ndim == 2:  # one table for every channel: one lookup over the stacked planes
        _lut(planes.reshape(3 * h, w), tables, out.reshape(3 * h, w))
    else:
        for c in range(3):
            _lut(planes[c], tables[c], out[0, c])
    return out


def backbone_input(image: np.ndarray, spec: Mapping, out: np.ndarray | None = None) -> np.ndarray:
    """x / 127.5 - 1 of the resized image (x as float32), [1, 3, height, width] float32 (into `out`)."""
    return _normalised(_resized(image, spec), _backbone_table(), out)


def scorer_input(image: np.ndarray, spec: Mapping, out: np.ndarray | None = None) -> np.ndarray:
    """(x / 255 - mean) / std of the resized image (float32, per channel), [1, 3, height, width] float32
    (into `out`)."""
    tables = _scorer_tables(tuple(float(m) for m in spec["mean"]), tuple(float(s) for s in spec["std"]))
    return _normalised(_resized(image, spec), tables, out)


def preprocess(image: np.ndarray, preprocessing: Mapping, out: tuple[np.ndarray, np.ndarray] | None = None
               ) -> tuple[np.ndarray, np.ndarray]:
    """(backbone input, scorer input) for one frame; `out` = two arrays to fill instead (the runtime passes
    its bound input buffers), returned."""
    image = check_image(image)
    backbone, scorer = (None, None) if out is None else out
    return (backbone_input(image, preprocessing["backbone"], backbone),
            scorer_input(image, preprocessing["scorer"], scorer))
