"""umT5-XXL text encoder (reference `wan22_ti2v5b.md` §7), state-dict compatible with the encoder-only
`T5Encoder` of the official `wan/modules/t5.py`, so `models_t5_umt5-xxl-enc-bf16.pth` loads by name
(`load_official_t5`); and the `google/umt5-xxl` sentencepiece tokenizer as Wan calls it (`UMT5Tokenizer`).

Keys (no prefix): `token_embedding.weight` [V, D]; per block i `blocks.i.norm1.weight`,
`blocks.i.attn.{q,k,v,o}.weight` (no biases), `blocks.i.norm2.weight`, `blocks.i.ffn.gate.0.weight`,
`blocks.i.ffn.fc1.weight`, `blocks.i.ffn.fc2.weight`, `blocks.i.pos_embedding.embedding.weight` [32, heads]
(a relative position bias in every layer, shared_pos=False); `norm.weight`. umT5-XXL: V 256,384, D 4096,
64 heads of 64, FFN 10,240, 24 layers: 5,680,910,336 parameters.

Forward: ids int64 [B, L] (+ mask [B, L], 1 = token) -> [B, L, D]. Pre-norm blocks x + attn(norm1(x)),
x + ffn(norm2(x)); RMS norm x * rsqrt(mean(x^2) + 1e-6) * w (no mean, no bias; statistics in fp32, cast
back to the weight's dtype when it is fp16/bf16); attention logits q.k with **no 1/sqrt(d) scaling** plus
the layer's bucketed relative position bias, masked keys at finfo.min, softmax in fp32; gated-GELU FFN
fc2(fc1(x) * gelu_tanh(gate(x))). The official checkpoint is bf16 and Wan runs it in bf16.

Differences from the official code that do not change the numbers it computes:
- dropout is left out (p = 0.1 in the official modules, which run in eval mode: identity);
- `fp16_clamp` only acts on fp16 tensors with an inf; this port runs fp32 or bf16, where it is a no-op;
- `encode_captions` runs each caption's real tokens only instead of padding to 512 with a mask: padded
  keys get finfo.min added to their logits, whose softmax weight is exactly 0, the relative bias depends
  only on j - i, and Wan trims the output to the real tokens (u[:v]) anyway;
- GELU is `F.gelu(approximate='tanh')`, the same formula as the official explicit tanh expression.
"""
from __future__ import annotations

import html
import math
import re
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn as nn
import torch.nn.functional as F

from models.safetensors_loader import load_official_pth


@dataclass(frozen=True)
class UMT5Config:
    vocab: int = 256_384
    dim: int = 4096
    dim_attn: int = 4096
    dim_ffn: int = 10_240
    num_heads: int = 64
    num_layers: int = 24
    num_buckets: int = 32
    max_dist: int = 128
    eps: float = 1e-6


UMT5_XXL = UMT5Config()
TEXT_LEN = 512
"""Wan's tokenizer pads/truncates to 512 tokens including EOS (shared_config text_len)."""


def relative_position_bucket(rel_pos: torch.Tensor, num_buckets: int = 32, max_dist: int = 128) -> torch.Tensor:
    """Bidirectional T5 bucket of rel_pos = key - query (int64): half the buckets per sign (positive in
    the upper half); |rel| < num_buckets / 4 exact, larger distances on a log scale up to max_dist, capped."""
    half = num_buckets // 2
    buckets = (rel_pos > 0).long() * half
    rel = rel_pos.abs()
    max_exact = half // 2
    large = max_exact + (torch.log(rel.float() / max_exact) / math.log(max_dist / max_exact)
                         * (half - max_exact)).long()
    large = torch.minimum(large, torch.full_like(large, half - 1))
    return buckets + torch.where(rel < max_exact, rel, large)


class RMSNorm(nn.Module):
    def __init__(self, dim: int, eps: float):
        super().__init__()
        self.eps = eps
        self.weight = nn.Parameter(torch.ones(dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x * torch.rsqrt(x.float().pow(2).mean(dim=-1, keepdim=True) + self.eps)
        if self.weight.dtype in (torch.float16, torch.bfloat16):
            x = x.type_as(self.weight)
        return self.weight * x


class RelativeEmbedding(nn.Module):
    """Bucketed relative position bias [1, heads, Lq, Lk] of one layer."""

    def __init__(self, cfg: UMT5Config):
        super().__init__()
        self.num_buckets, self.max_dist = cfg.num_buckets, cfg.max_dist
        self.embedding = nn.Embedding(cfg.num_buckets, cfg.num_heads)

    def forward(self, lq: int, lk: int) -> torch.Tensor:
        device = self.embedding.weight.device
        rel = torch.arange(lk, device=device)[None] - torch.arange(lq, device=device)[:, None]
        bias = self.embedding(relative_position_bucket(rel, self.num_buckets, self.max_dist))
        return bias.permute(2, 0, 1)[None].contiguous()


class Attention(nn.Module):
    def __init__(self, cfg: UMT5Config):
        super().__init__()
        self.num_heads, self.head_dim = cfg.num_heads, cfg.dim_attn // cfg.num_heads
        self.q = nn.Linear(cfg.dim, cfg.dim_attn, bias=False)
        self.k = nn.Linear(cfg.dim, cfg.dim_attn, bias=False)
        self.v = nn.Linear(cfg.dim, cfg.dim_attn, bias=False)
        self.o = nn.Linear(cfg.dim_attn, cfg.dim, bias=False)

    def forward(self, x: torch.Tensor, mask: torch.Tensor | None, pos_bias: torch.Tensor) -> torch.Tensor:
        b, n, c = x.shape[0], self.num_heads, self.head_dim
        q = self.q(x).view(b, -1, n, c)
        k = self.k(x).view(b, -1, n, c)
        v = self.v(x).view(b, -1, n, c)
        bias = x.new_zeros(b, n, q.shape[1], k.shape[1]) + pos_bias
        if mask is not None:
            bias = bias.masked_fill(mask.view(b, 1, 1, -1) == 0, torch.finfo(x.dtype).min)
        logits = torch.einsum("binc,bjnc->bnij", q, k) + bias  # no 1/sqrt(d)
        weights = F.softmax(logits.float(), dim=-1).type_as(logits)
        out = torch.einsum("bnij,bjnc->binc", weights, v)
        return self.o(out.reshape(b, -1, n * c))


class FeedForward(nn.Module):
    def __init__(self, cfg: UMT5Config):
        super().__init__()
        self.gate = nn.Sequential(nn.Linear(cfg.dim, cfg.dim_ffn, bias=False), nn.GELU(approximate="tanh"))
        self.fc1 = nn.Linear(cfg.dim, cfg.dim_ffn, bias=False)
        self.fc2 = nn.Linear(cfg.dim_ffn, cfg.dim, bias=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(self.fc1(x) * self.gate(x))


class Block(nn.Module):
    def __init__(self, cfg: UMT5Config):
        super().__init__()
        self.norm1 = RMSNorm(cfg.dim, cfg.eps)
        self.attn = Attention(cfg)
        self.norm2 = RMSNorm(cfg.dim, cfg.eps)
        self.ffn = FeedForward(cfg)
        self.pos_embedding = RelativeEmbedding(cfg)

    def forward(self, x: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
        bias = self.pos_embedding(x.shape[1], x.shape[1])
        x = x + self.attn(self.norm1(x), mask, bias)
        return x + self.ffn(self.norm2(x))


class UMT5Encoder(nn.Module):
    """token_embedding -> blocks -> norm. forward(ids [B, L], mask [B, L] or None) -> [B, L, dim]."""

    def __init__(self, cfg: UMT5Config = UMT5_XXL):
        super().__init__()
        self.cfg = cfg
        self.token_embedding = nn.Embedding(cfg.vocab, cfg.dim)
        self.blocks = nn.ModuleList(Block(cfg) for _ in range(cfg.num_layers))
        self.norm = RMSNorm(cfg.dim, cfg.eps)

    def forward(self, ids: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        x = self.token_embedding(ids)
        for block in self.blocks:
            x = block(x, mask)
        return self.norm(x)

    @torch.inference_mode()
    def encode_captions(self, token_ids: list[list[int]]) -> list[torch.Tensor]:
        """One output [len_i, dim] float32 per caption's token ids (EOS included), real tokens only."""
        return [self(torch.tensor([ids], dtype=torch.long))[0].float() for ids in token_ids]


def load_official_t5(path, cfg: UMT5Config = UMT5_XXL, *, dtype: torch.dtype | None = None) -> UMT5Encoder:
    """Build the encoder on the meta device and assign the tensors of `models_t5_umt5-xxl-enc-bf16.pth`
    by name (torch.load weights_only=True, memory-mapped: the file's bf16 tensors are used in place unless
    `dtype` asks for a cast). Strict: the first missing or unexpected key, or a shape mismatch, is an
    error naming the file."""
    with torch.device("meta"):
        model = UMT5Encoder(cfg)
    state = load_official_pth(path, model.state_dict(), mmap=True)
    if dtype is not None:
        state = {k: v.to(dtype) for k, v in state.items()}
    model.load_state_dict(state, strict=True, assign=True)
    return model.eval()


# ------------------------------------------------------------------------------------------- tokenizer

def clean_text(text: str) -> str:
    """Wan's 'whitespace' cleaning: html-unescape twice, strip, collapse whitespace. Wan also runs
    ftfy.fix_text first, which leaves ASCII text unchanged; non-ASCII text is refused here instead."""
    if not text.isascii():
        raise ValueError(f"caption {text!r} is not ASCII (this tokenizer does not apply ftfy.fix_text)")
    return re.sub(r"\s+", " ", html.unescape(html.unescape(text)).strip()).strip()


class UMT5Tokenizer:
    """`google/umt5-xxl`'s sentencepiece model (`spiece.model` in the directory given): ids of the cleaned
    text, then EOS, truncated to TEXT_LEN (as the HF T5 tokenizer with add_special_tokens, truncation)."""

    def __init__(self, directory):
        import sentencepiece

        self.directory = Path(directory)
        self.path = self.directory / "spiece.model"
        if not self.path.is_file():
            raise FileNotFoundError(f"{self.directory}: no spiece.model (give the google/umt5-xxl tokenizer directory)")
        self.sp = sentencepiece.SentencePieceProcessor(model_file=str(self.path))
        self.eos_id = int(self.sp.eos_id())
        if self.eos_id < 0:
            raise ValueError(f"{self.path}: the sentencepiece model has no EOS id")

    def sha256(self) -> str:
        import hashlib

        return hashlib.sha256(self.path.read_bytes()).hexdigest()

    def __call__(self, text: str, max_length: int = TEXT_LEN) -> list[int]:
        ids = list(self.sp.encode(clean_text(text), out_type=int))
        return ids[:max_length - 1] + [self.eos_id]
