"""Export-time text contexts: encode every caption the builder can produce once (docs/bundle.md, "Text
contexts"), so the bundle carries a table and the runtime no text encoder.

A `CaptionTable` is `captions` (exactly `runtime.text.all_captions(config)`, in that order) and `contexts`
float32 [N, R, text_dim], R = the longest caption's token count, rows past a caption's own tokens zero.
Sources:
- the model's own text encoder (`tiny`: runtime.text.tokenize + TinyTextEncoder), `model_caption_table`;
- umT5-XXL (the real preset), `export.umt5_table.umt5_caption_table`;
- a precomputed table file (`load_table_file`; `save_table_file` writes one): an .npz with `captions`
  (unicode [N]) and `contexts` float32 [N, R, text_dim], read with allow_pickle=False. It may hold more
  captions than needed; it must hold every caption of the config.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from runtime.manifest import TEXT_CONTEXTS_FORMAT, TEXT_CONTEXTS_VERSION
from runtime.text import PAD_ID, all_captions, tokenize
from runtime.text_table import FILE, encode_npy

TOKENIZER_WORDS = "awam-words-v1"


class TextTableError(ValueError):
    """A table that does not fit the model (message names the file, the field and both values)."""


@dataclass(frozen=True)
class CaptionTable:
    captions: tuple[str, ...]
    contexts: np.ndarray
    """float32 [N, R, text_dim]."""
    encoder: str
    """What produced it: the config's text kind ('tiny-transformer', 'umt5-xxl')."""
    tokenizer: str
    """'awam-words-v1', or 'umt5-xxl spiece.model sha256 <hex>'."""

    def lookup(self, caption: str) -> np.ndarray:
        return self.contexts[self.captions.index(caption)]


def trim_rows(contexts: list[np.ndarray], text_dim: int) -> np.ndarray:
    """[len_i, text_dim] arrays -> float32 [N, max len_i, text_dim], zero rows after each caption's own."""
    rows = max(int(c.shape[0]) for c in contexts)
    out = np.zeros((len(contexts), rows, text_dim), dtype=np.float32)
    for i, c in enumerate(contexts):
        out[i, :c.shape[0]] = c
    return out


def model_caption_table(model, batch: int = 256) -> CaptionTable:
    """Every caption of `model.cfg` through the model's own text encoder (token ids of runtime.text)."""
    import torch

    if model.text_encoder is None:
        raise TextTableError(f"preset '{model.cfg.name}' has the external text encoder '{model.cfg.text.kind}': "
                             "give a table (--text-table FILE, or export.umt5_table for umT5-XXL)")
    cfg = model.cfg
    captions = all_captions(cfg.to_dict())
    tokens = np.stack([tokenize(c, cfg.text.n_tokens) for c in captions])
    lengths = (tokens != PAD_ID).sum(axis=1)
    outputs = []
    with torch.no_grad():
        for start in range(0, len(captions), batch):
            out = model.text_encoder.eval()(torch.from_numpy(tokens[start:start + batch])).float().numpy()
            outputs += [out[i, :lengths[start + i]] for i in range(out.shape[0])]
    return CaptionTable(tuple(captions), trim_rows(outputs, cfg.backbone.text_dim), cfg.text.kind, TOKENIZER_WORDS)


def check_table(table: CaptionTable, cfg, where: str) -> CaptionTable:
    """The table restricted and ordered to all_captions(cfg); refuses a missing caption or a bad shape."""
    contexts = np.asarray(table.contexts)
    if contexts.dtype != np.float32 or contexts.ndim != 3 or contexts.shape[0] != len(table.captions):
        raise TextTableError(f"{where}: contexts must be float32 [N, R, text_dim] with N = {len(table.captions)} "
                             f"captions, got {contexts.dtype} {list(contexts.shape)}")
    if contexts.shape[2] != cfg.backbone.text_dim:
        raise TextTableError(f"{where}: context width {contexts.shape[2]} != config backbone.text_dim "
                             f"{cfg.backbone.text_dim}")
    if contexts.shape[1] > cfg.text.n_tokens:
        raise TextTableError(f"{where}: {contexts.shape[1]} rows per caption > config text.n_tokens {cfg.text.n_tokens}")
    if not np.all(np.isfinite(contexts)):
        raise TextTableError(f"{where}: contexts contain NaN or infinite values")
    index = {c: i for i, c in enumerate(table.captions)}
    wanted = all_captions(cfg.to_dict())
    missing = [c for c in wanted if c not in index]
    if missing:
        raise TextTableError(f"{where}: {len(missing)} of the {len(wanted)} captions of config '{cfg.name}' are "
                             f"missing, first {missing[0]!r}")
    rows = contexts[[index[c] for c in wanted]]
    used = max(1, int((np.abs(rows).sum(axis=2) != 0).any(axis=0).nonzero()[0].max(initial=0)) + 1)
    return CaptionTable(tuple(wanted), np.ascontiguousarray(rows[:, :used]), table.encoder, table.tokenizer)


def save_table_file(path, table: CaptionTable) -> Path:
    """Write a precomputed table (.npz: captions, contexts, encoder, tokenizer)."""
    path = Path(path)
    np.savez(path, captions=np.array(table.captions, dtype=str), contexts=np.asarray(table.contexts, np.float32),
             encoder=np.array(table.encoder), tokenizer=np.array(table.tokenizer))
    return path


def load_table_file(path) -> CaptionTable:
    """Read a precomputed table written by save_table_file (or any .npz with those arrays)."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as data:
            missing = [k for k in ("captions", "contexts") if k not in data.files]
            if missing:
                raise KeyError(missing[0])
            captions = tuple(str(c) for c in data["captions"])
            contexts = np.asarray(data["contexts"])
            encoder = str(data["encoder"]) if "encoder" in data.files else "external"
            tokenizer = str(data["tokenizer"]) if "tokenizer" in data.files else "external"
    except KeyError as exc:
        raise TextTableError(f"{path}: missing array {exc} (needs captions, contexts)") from None
    except Exception as exc:  # noqa: BLE001 - zip/format errors of an untrusted file
        raise TextTableError(f"{path}: not a readable .npz without pickles ({type(exc).__name__}: {exc})") from None
    if len(set(captions)) != len(captions):
        raise TextTableError(f"{path}: captions are not unique")
    return CaptionTable(captions, contexts, encoder, tokenizer)


def write_table(root: Path, table: CaptionTable, n_tokens: int, caption_limits: dict) -> dict:
    """Write text/contexts.npy under the bundle root and return the manifest's `text` block."""
    from export.onnx_export import file_sha256, file_size

    path = Path(root) / FILE
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(encode_npy(table.contexts))
    return {"n_tokens": int(n_tokens), "tokenizer": table.tokenizer, "encoder": table.encoder,
            "caption": caption_limits,
            "contexts": {"file": FILE, "sha256": file_sha256(path), "size": file_size(path),
                         "format": TEXT_CONTEXTS_FORMAT, "version": TEXT_CONTEXTS_VERSION, "dtype": "float32",
                         "shape": [int(d) for d in table.contexts.shape], "captions": list(table.captions)}}
