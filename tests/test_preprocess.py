"""runtime.preprocess's table lookups equal the elementwise formulas of the contract bit for bit."""
from __future__ import annotations

import numpy as np
import pytest

from runtime.preprocess import preprocess

MEAN, STD = [0.485, 0.456, 0.406], [0.229, 0.224, 0.225]


def _formulas(image, spec):
    """The contract written out elementwise: resize (opencv INTER_AREA), colour order, then
    x / 127.5 - 1 (backbone) and (x / 255 - mean) / std (scorer) in float32, NCHW."""
    import cv2

    out = []
    for name in ("backbone", "scorer"):
        s = spec[name]
        x = cv2.resize(image, (s["width"], s["height"]), interpolation=cv2.INTER_AREA)
        if s["color"] == "BGR":
            x = x[:, :, ::-1]
        x = x.astype(np.float32)
        if name == "backbone":
            x = x / np.float32(127.5) - np.float32(1.0)
        else:
            x = (x / np.float32(255.0) - np.asarray(s["mean"], np.float32)) / np.asarray(s["std"], np.float32)
        out.append(np.ascontiguousarray(x.transpose(2, 0, 1)[None]))
    return out


@pytest.mark.parametrize("color", ["RGB", "BGR"])
@pytest.mark.parametrize("size", [(128, 256), (37, 61)])
def test_preprocess_equals_the_elementwise_formulas_bit_for_bit_on_every_uint8_value(color, size):
    rng = np.random.default_rng(0)
    h, w = size
    image = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
    image.reshape(-1, 3)[:256] = np.arange(256, dtype=np.uint8)[:, None]  # every value in every channel
    for backbone_hw, scorer_hw, mean, std in (((h, w), (112, 224), MEAN, STD), ((64, 96), (h, w), [0.5, 0.25, 0.0],
                                                                                [0.5, 2.0, 1.0])):
        spec = {"backbone": {"color": color, "height": backbone_hw[0], "width": backbone_hw[1]},
                "scorer": {"color": color, "height": scorer_hw[0], "width": scorer_hw[1], "mean": mean, "std": std}}
        got = preprocess(image, spec)
        for g, want in zip(got, _formulas(image, spec)):
            assert g.dtype == np.float32 and g.flags.c_contiguous and g.shape == want.shape
            assert np.array_equal(g.view(np.uint32), want.view(np.uint32))  # the same bits, not just close
