"""The real preset's caption table from umT5-XXL (models/umt5.py): every caption of the config through
Wan's tokenizer and text encoder once, at export time (reference §7; docs/bundle.md, "Text contexts").

Row i is the encoder output for caption i trimmed to its token count (EOS included) in float32; the
table's R is the longest caption's count, and shorter rows are zero-padded (what Wan's DiT does to the
trimmed T5 output, §3.3).
"""
from __future__ import annotations

import sys

import numpy as np

from export.text_table import CaptionTable, trim_rows
from runtime.text import all_captions


def umt5_caption_table(cfg, encoder, tokenizer, progress_stream=sys.stderr) -> CaptionTable:
    """Encode all_captions(cfg) with a models.umt5.UMT5Encoder and UMT5Tokenizer (or any callable
    text -> token ids with a sha256())."""
    captions = all_captions(cfg.to_dict())
    if encoder.cfg.dim != cfg.backbone.text_dim:
        raise ValueError(f"umT5 width {encoder.cfg.dim} != config backbone.text_dim {cfg.backbone.text_dim}")
    ids = [tokenizer(c, max_length=cfg.text.n_tokens) for c in captions]
    outputs = []
    for i, row in enumerate(ids):
        outputs.append(encoder.encode_captions([row])[0].numpy().astype(np.float32))
        if progress_stream is not None and ((i + 1) % 50 == 0 or i + 1 == len(ids)):
            progress_stream.write(f"\rumT5 captions {i + 1}/{len(ids)}")
            progress_stream.flush()
    if progress_stream is not None:
        progress_stream.write("\n")
    return CaptionTable(tuple(captions), trim_rows(outputs, cfg.backbone.text_dim), "umt5-xxl",
                        f"umt5-xxl spiece.model sha256 {tokenizer.sha256()}")
