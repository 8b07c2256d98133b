"""Tiny text encoder standing in for umT5-XXL (reference §7): token ids [B, n] -> context [B, n, text_dim].

Like umT5 as Wan uses it, padding is masked inside the encoder and the padded rows of the output are zero
(Wan trims the T5 output to the real tokens and the DiT zero-pads it back, reference §3.3). Token ids come
from runtime.text.tokenize (0 = pad).
"""
from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from models.config import TextConfig
from runtime.text import PAD_ID, VOCAB_SIZE


class TextLayer(nn.Module):
    """Pre-norm transformer layer: x + attn(norm(x)) with pad keys masked, then x + mlp(norm(x))."""

    def __init__(self, width: int, num_heads: int):
        super().__init__()
        self.num_heads = num_heads
        self.norm1 = nn.LayerNorm(width)
        self.qkv = nn.Linear(width, 3 * width)
        self.proj = nn.Linear(width, width)
        self.norm2 = nn.LayerNorm(width)
        self.mlp = nn.Sequential(nn.Linear(width, 4 * width), nn.GELU(approximate="tanh"),
                                 nn.Linear(4 * width, width))

    def forward(self, x: torch.Tensor, key_bias: torch.Tensor) -> torch.Tensor:
        """x [B, n, width], key_bias [B, 1, 1, n] (0 for tokens, -inf-like for pads)."""
        q, k, v = self.qkv(self.norm1(x)).unflatten(-1, (3, self.num_heads, -1)).permute(2, 0, 3, 1, 4)
        attn = F.scaled_dot_product_attention(q, k, v, attn_mask=key_bias)
        x = x + self.proj(attn.transpose(1, 2).flatten(2))
        return x + self.mlp(self.norm2(x))


class TinyTextEncoder(nn.Module):
    """Embedding + learned positions + pre-norm layers + final norm + Linear to text_dim."""

    def __init__(self, cfg: TextConfig, text_dim: int):
        super().__init__()
        self.cfg = cfg
        self.token_embedding = nn.Embedding(VOCAB_SIZE, cfg.width)
        self.pos_embedding = nn.Parameter(torch.randn(cfg.n_tokens, cfg.width) * 0.02)
        self.layers = nn.ModuleList([TextLayer(cfg.width, cfg.num_heads) for _ in range(cfg.num_layers)])
        self.norm = nn.LayerNorm(cfg.width)
        self.out = nn.Linear(cfg.width, text_dim)

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        """tokens int64 [B, n], n <= n_tokens -> [B, n, text_dim] float32, zero rows at pad positions.

        An all-pad row attends to nothing useful but stays finite (its output is zeroed anyway).
        """
        n = tokens.shape[1]
        if n > self.cfg.n_tokens:
            raise ValueError(f"{n} tokens, more than the encoder's n_tokens = {self.cfg.n_tokens}")
        keep = (tokens != PAD_ID)
        key_bias = torch.where(keep, 0.0, -1e4)[:, None, None, :].to(torch.float32)
        x = self.token_embedding(tokens) + self.pos_embedding[:n]
        for layer in self.layers:
            x = layer(x, key_bias)
        return self.out(self.norm(x)) * keep[..., None].to(torch.float32)
