"""The bundle's text contexts: one text-encoder output per caption the caption builder can produce
(docs/bundle.md, "Text contexts"), so no text encoder runs in the car.

`text/contexts.npy` (numpy format, float32 little-endian, C order) holds [N, R, text_dim]: row i is the
text-encoder output for `manifest.text.contexts.captions[i]`, trimmed to R rows (R = the longest caption's
token count; the rows past a caption's own tokens are exactly zero, as umT5's trimmed output is zero-padded
by Wan and as the tiny encoder zeroes its pad rows). The runtime zero-pads a row to the prologue's
`text_context` length n.

`load_text_contexts` runs inside `runtime.bundle.load_bundle` on bytes whose size and sha256 were already
checked against the manifest; it refuses a table whose header, dtype, shape or values disagree with the
manifest or the config, or whose captions are not exactly `runtime.text.all_captions(config)`.
"""
from __future__ import annotations

import io
from dataclasses import dataclass, field
from typing import Mapping

import numpy as np

from runtime.bundle import BundleError
from runtime.text import all_captions

FORMAT = "adaptive-wam-text-contexts"
VERSION = 1
FILE = "text/contexts.npy"


class UnknownCaption(BundleError):
    """A caption the bundle has no text context for (the message names the table file and the caption)."""


@dataclass(frozen=True)
class TextContexts:
    """A validated table: `lookup(caption)` -> float32 [R, text_dim] (read-only view)."""

    rel: str
    captions: tuple[str, ...]
    contexts: np.ndarray = field(repr=False)
    _index: Mapping[str, int] = field(repr=False, compare=False, default_factory=dict)

    @property
    def rows(self) -> int:
        return int(self.contexts.shape[1])

    def lookup(self, caption: str) -> np.ndarray:
        index = self._index.get(caption)
        if index is None:
            raise UnknownCaption(f"{self.rel}: caption {caption!r} is not in the bundle's text table "
                                 f"({len(self.captions)} captions; the bundle was exported for other caption "
                                 f"limits, or the caption builder changed)")
        return self.contexts[index]


def load_text_contexts(raw: bytes, rel: str, spec: Mapping, config: Mapping) -> TextContexts:
    """Parse and check the verified bytes of the table file against its manifest entry and the config."""
    try:
        array = np.load(io.BytesIO(raw), allow_pickle=False)
    except Exception as exc:  # noqa: BLE001 - numpy raises ValueError and others for a bad header
        raise BundleError(f"{rel}: not a readable .npy without pickles ({type(exc).__name__}: {exc})") from None
    if not isinstance(array, np.ndarray) or array.dtype != np.dtype("<f4"):
        raise BundleError(f"{rel}: dtype {getattr(array, 'dtype', type(array).__name__)} != float32 "
                             "(little-endian) in manifest.json text.contexts.dtype")
    if list(array.shape) != list(spec["shape"]):
        raise BundleError(f"{rel}: shape {list(array.shape)} != {list(spec['shape'])} in manifest.json "
                             "text.contexts.shape")
    text_dim = int(config["backbone"]["text_dim"])
    if array.shape[2] != text_dim:
        raise BundleError(f"{rel}: context width {array.shape[2]} != model.config.backbone.text_dim {text_dim}")
    if not np.all(np.isfinite(array)):
        raise BundleError(f"{rel}: contains NaN or infinite values")
    captions = tuple(spec["captions"])
    expected = all_captions(config)
    if list(captions) != expected:
        missing = sorted(set(expected) - set(captions))
        extra = sorted(set(captions) - set(expected))
        raise BundleError(f"manifest.json text.contexts.captions: {len(captions)} captions != the "
                             f"{len(expected)} the caption builder produces for this config (first missing "
                             f"{missing[:1]}, first unexpected {extra[:1]}, or another order)")
    array.flags.writeable = False
    return TextContexts(rel=rel, captions=captions, contexts=array,
                        _index={caption: i for i, caption in enumerate(captions)})


def encode_npy(contexts: np.ndarray) -> bytes:
    """The table file's bytes for float32 [N, R, text_dim] (what the exporter writes)."""
    buffer = io.BytesIO()
    np.save(buffer, np.ascontiguousarray(contexts, dtype="<f4"), allow_pickle=False)
    return buffer.getvalue()
