"""Wan2.2 TI2V DiT backbone (reference `wan22_ti2v5b.md` §2-§3), state-dict compatible with `WanModel`.

Shapes: B batch, L = F*H'*W' video tokens (frame-major), D = dim, n heads of width d = D/n.
Differences from the official code that do not change the numbers it computes:
- compact time modulation: the per-token timestep takes only two values (0 for the n_first tokens of the
  first latent frame, t* for the rest), so the embeddings are two rows e [2, D] and e0 [2, 6, D]. Every
  block adds its modulation to the two rows, picks the row of each latent frame and broadcasts it over
  the frame's tokens (`token_rows`, `modulated`): the same (modulation + e0) value per element as the
  official per-token form, 1 + scale included, and no split/concat of the first frame in the graph;
- RoPE with real fp32 cos/sin tables on interleaved pairs (see models/rope.py);
- the sinusoid in fp32 with an exact angle reduction (see models/timestep.py);
- attention is F.scaled_dot_product_attention, unmasked (the model needs no masks).
The residual stream, modulation, gates and head are float32.
"""
from __future__ import annotations

import math

import torch
import torch.nn as nn
import torch.nn.functional as F

from models.config import BackboneConfig
from models.rope import apply_rope, pair_tables, rope_tables
from models.timestep import sinusoidal_embedding


def group_rows(n_first: int, length: int, device=None) -> torch.Tensor:
    """int64 [G]: the time row (0 for the n_first first tokens, 1 for the rest) of each of the G groups of
    gcd(n_first, length) consecutive tokens (a latent frame when n_first is one frame; G = 1 for 0 or L)."""
    return (torch.arange(0, length, math.gcd(n_first, length), device=device) >= n_first).long()


def token_rows(modulation: torch.Tensor, rows: torch.Tensor, n_first: int, length: int,
               scale_chunks: tuple[int, ...]) -> tuple[torch.Tensor, ...]:
    """Per-group modulation chunks: modulation [1, k, D] + rows [2, k, D], 1 added to the chunks in
    scale_chunks, row 0 for the n_first first tokens and row 1 for the rest -> k tensors [G, 1, D]
    (per-sample rows [2, B, 1, k, D] -> [B, G, 1, D]) broadcasting against x viewed [B, G, L/G, D]
    (`group_rows`, `modulated`).

    The values are the official per-token (modulation + e0).chunk(k) with 1 + scale: the same sums, the 1
    added to the same sum elementwise (x + 0 = x on the other chunks). The chunk axis goes first so that
    the graph gathers G rows (not L) and splits contiguous blocks: Add, Add, Gather, Split per block."""
    k = modulation.shape[-2]
    if rows.dim() == 3:  # [2, k, D] -> [k, 2, D]
        table = modulation.transpose(0, 1) + rows.transpose(0, 1)
    else:  # per sample [2, B, 1, k, D] -> [k, B, 2, D]
        table = modulation.transpose(0, 1)[:, None] + rows.squeeze(2).permute(2, 1, 0, 3)
    one = torch.tensor([1.0 if i in scale_chunks else 0.0 for i in range(k)], dtype=table.dtype,
                       device=table.device).reshape(k, *[1] * (table.dim() - 1))
    return (table + one).index_select(-2, group_rows(n_first, length, table.device)).unsqueeze(-2).unbind(0)


def modulated(x: torch.Tensor, scale: torch.Tensor, shift: torch.Tensor | None = None) -> torch.Tensor:
    """x [B, L, D] * scale (+ shift), the [G, 1, D] / [B, G, 1, D] chunks of `token_rows` broadcast over
    the token groups -> [B, L, D]."""
    grouped = x.unflatten(1, (scale.shape[-3], -1))
    out = grouped * scale if shift is None else grouped * scale + shift
    return out.flatten(1, 2)


class RMSNorm(nn.Module):
    """x * rsqrt(mean(x^2) + eps) * weight over the last dim, in fp32 (WanRMSNorm)."""

    def __init__(self, dim: int, eps: float):
        super().__init__()
        self.eps = eps
        self.weight = nn.Parameter(torch.ones(dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x32 = x.float()
        return (x32 * torch.rsqrt(x32.pow(2).mean(-1, keepdim=True) + self.eps)).type_as(x) * self.weight


class Attention(nn.Module):
    """Multi-head attention with RMS-normalised q and k over the full width (before the head reshape).

    Self-attention passes RoPE tables; cross-attention (keys from the text context) passes none.
    """

    def __init__(self, dim: int, num_heads: int, eps: float):
        super().__init__()
        self.num_heads = num_heads
        self.q = nn.Linear(dim, dim)
        self.k = nn.Linear(dim, dim)
        self.v = nn.Linear(dim, dim)
        self.o = nn.Linear(dim, dim)
        self.norm_q = RMSNorm(dim, eps)
        self.norm_k = RMSNorm(dim, eps)

    def forward(self, x: torch.Tensor, context: torch.Tensor,
                cos: torch.Tensor | None = None, sin: torch.Tensor | None = None) -> torch.Tensor:
        heads = (self.num_heads, -1)
        q = self.norm_q(self.q(x)).unflatten(-1, heads)  # [B, L, n, d]
        k = self.norm_k(self.k(context)).unflatten(-1, heads)
        v = self.v(context).unflatten(-1, heads)
        if cos is not None:
            q, k = apply_rope(q, cos, sin), apply_rope(k, cos, sin)
        out = F.scaled_dot_product_attention(q.transpose(1, 2), k.transpose(1, 2), v.transpose(1, 2))
        return self.o(out.transpose(1, 2).flatten(2))


class WanBlock(nn.Module):
    """Self-attention (adaLN, gated, RoPE) -> cross-attention to text (norm3, ungated) -> FFN (adaLN, gated)."""

    def __init__(self, cfg: BackboneConfig):
        super().__init__()
        dim = cfg.dim
        self.norm1 = nn.LayerNorm(dim, eps=cfg.eps, elementwise_affine=False)
        self.self_attn = Attention(dim, cfg.num_heads, cfg.eps)
        self.norm3 = nn.LayerNorm(dim, eps=cfg.eps, elementwise_affine=True)
        self.cross_attn = Attention(dim, cfg.num_heads, cfg.eps)
        self.norm2 = nn.LayerNorm(dim, eps=cfg.eps, elementwise_affine=False)
        self.ffn = nn.Sequential(nn.Linear(dim, cfg.ffn_dim), nn.GELU(approximate="tanh"),
                                 nn.Linear(cfg.ffn_dim, dim))
        self.modulation = nn.Parameter(torch.randn(1, 6, dim) / dim**0.5)

    def forward(self, x, e0, n_first, context, cos, sin):
        """x [B, L, D] fp32, e0 [2, 6, D] (or per sample [2, B, 1, 6, D]), context [B, text_len, D],
        cos/sin [L, 1, d] (models.rope.pair_tables) -> x [B, L, D]."""
        shift_sa, scale_sa, gate_sa, shift_ff, scale_ff, gate_ff = token_rows(
            self.modulation, e0, n_first, x.shape[1], scale_chunks=(1, 4))  # scale chunks carry 1 + scale
        h = modulated(self.norm1(x), scale_sa, shift_sa)
        x = x + modulated(self.self_attn(h, h, cos, sin), gate_sa)
        x = x + self.cross_attn(self.norm3(x), context)
        h = modulated(self.norm2(x), scale_ff, shift_ff)
        return x + modulated(self.ffn(h), gate_ff)


class VideoHead(nn.Module):
    """adaLN (from the time embedding e, not e0) + Linear to prod(patch) * out_dim channels per token."""

    def __init__(self, cfg: BackboneConfig):
        super().__init__()
        self.norm = nn.LayerNorm(cfg.dim, eps=cfg.eps, elementwise_affine=False)
        self.head = nn.Linear(cfg.dim, cfg.out_dim * cfg.patch_size[0] * cfg.patch_size[1] * cfg.patch_size[2])
        self.modulation = nn.Parameter(torch.randn(1, 2, cfg.dim) / cfg.dim**0.5)

    def forward(self, x: torch.Tensor, e: torch.Tensor, n_first: int) -> torch.Tensor:
        """x [B, L, D], e [2, D] -> [B, L, 192] (channels ordered (pt, ph, pw, c), c fastest)."""
        shift, scale = token_rows(self.modulation, e.unsqueeze(-2), n_first, x.shape[1], scale_chunks=(1,))
        return self.head(modulated(self.norm(x), scale, shift))


class WanBackbone(nn.Module):
    """The Wan2.2 DiT, runnable block range by block range so planning can stop at an exit and resume."""

    def __init__(self, cfg: BackboneConfig):
        super().__init__()
        self.cfg = cfg
        dim = cfg.dim
        self.patch_embedding = nn.Conv3d(cfg.in_dim, dim, kernel_size=cfg.patch_size, stride=cfg.patch_size)
        self.text_embedding = nn.Sequential(nn.Linear(cfg.text_dim, dim), nn.GELU(approximate="tanh"),
                                            nn.Linear(dim, dim))
        self.time_embedding = nn.Sequential(nn.Linear(cfg.freq_dim, dim), nn.SiLU(), nn.Linear(dim, dim))
        self.time_projection = nn.Sequential(nn.SiLU(), nn.Linear(dim, 6 * dim))
        self.blocks = nn.ModuleList([WanBlock(cfg) for _ in range(cfg.num_layers)])
        self.head = VideoHead(cfg)
        self.initialize_weights()

    def initialize_weights(self) -> None:
        """WanModel.init_weights: Xavier-uniform Linears with zero bias and patch conv, N(0, 0.02) text and time
        MLPs, zero output head (so a fresh model predicts zero velocity)."""
        for module in self.modules():
            if isinstance(module, nn.Linear):
                nn.init.xavier_uniform_(module.weight)
                nn.init.zeros_(module.bias)
        nn.init.xavier_uniform_(self.patch_embedding.weight.flatten(1))  # in place through the view
        for seq in (self.text_embedding, self.time_embedding):
            for module in seq:
                if isinstance(module, nn.Linear):
                    nn.init.normal_(module.weight, std=0.02)
        nn.init.zeros_(self.head.head.weight)

    def time_rows(self, timestep) -> tuple[torch.Tensor, torch.Tensor]:
        """Embeddings for t = 0 (row 0) and t = timestep (row 1): e [2, D], e0 [2, 6, D], fp32."""
        device = self.patch_embedding.weight.device
        if isinstance(timestep, torch.Tensor):
            timestep = timestep.to(device=device, dtype=torch.float32).reshape(())
        else:
            timestep = torch.tensor(float(timestep), device=device)
        t = torch.stack([torch.zeros_like(timestep), timestep])
        e = self.time_embedding(sinusoidal_embedding(t, self.cfg.freq_dim))
        return e, self.time_projection(e).unflatten(1, (6, self.cfg.dim))

    def time_rows_per_sample(self, timesteps: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Training form of `time_rows` with one timestep per batch row: timesteps [B] ->
        e [2, B, 1, D], e0 [2, B, 1, 6, D] (row 0: t = 0, row 1: t = timesteps[b]); the blocks and the head
        broadcast these over the tokens exactly as the [2, D] / [2, 6, D] rows."""
        timesteps = timesteps.to(device=self.patch_embedding.weight.device, dtype=torch.float32).reshape(-1)
        t = torch.stack([torch.zeros_like(timesteps), timesteps])  # [2, B]
        e = self.time_embedding(sinusoidal_embedding(t, self.cfg.freq_dim))  # [2, B, D]
        e0 = self.time_projection(e).unflatten(-1, (6, self.cfg.dim))  # [2, B, 6, D]
        return e[:, :, None], e0[:, :, None]

    def embed_text(self, context: torch.Tensor) -> torch.Tensor:
        """Text-encoder output [B, n, text_dim], n <= text_len -> [B, text_len, D] (zero rows added first)."""
        n = context.shape[1]
        if n > self.cfg.text_len:
            raise ValueError(f"text context has {n} rows, more than text_len = {self.cfg.text_len}")
        return self.text_embedding(F.pad(context, (0, 0, 0, self.cfg.text_len - n)))

    def patchify(self, latent: torch.Tensor) -> tuple[torch.Tensor, tuple[int, int, int]]:
        """Latent [B, C, F, H, W] -> tokens [B, L, D] (frame-major) and the token grid (F, H/2, W/2)."""
        x = self.patch_embedding(latent)
        grid = tuple(int(n) for n in x.shape[2:])
        return x.flatten(2).transpose(1, 2), grid

    def rope(self, grid: tuple[int, int, int]) -> tuple[torch.Tensor, torch.Tensor]:
        """RoPE (cos, sin) per-element tables float32 [L, 1, head_dim] (models.rope.pair_tables) for a token
        grid, on the model's device."""
        cos, sin = pair_tables(*rope_tables(grid, self.cfg.head_dim, self.cfg.rope_max_positions))
        device = self.patch_embedding.weight.device
        return cos.to(device), sin.to(device)

    def run_blocks(self, x, first_block: int, last_block: int, e0, n_first: int, context, cos, sin):
        """Run blocks first_block+1 .. last_block (1-based), i.e. self.blocks[first_block:last_block].

        x [B, L, D] is the hidden state after `first_block` blocks (the patch tokens for 0).
        """
        if not 0 <= first_block <= last_block <= len(self.blocks):
            raise ValueError(f"block range ({first_block}, {last_block}] outside 0..{len(self.blocks)}")
        for block in self.blocks[first_block:last_block]:
            x = block(x, e0, n_first, context, cos, sin)
        return x

    def video_head(self, x, e, n_first: int, grid: tuple[int, int, int]) -> torch.Tensor:
        """Hidden state [B, L, D] -> velocity [B, out_dim, F*pt, H'*ph, W'*pw]."""
        return self.unpatchify(self.head(x, e, n_first), grid)

    def unpatchify(self, tokens: torch.Tensor, grid: tuple[int, int, int]) -> torch.Tensor:
        """[B, L, pt*ph*pw*C] with channels (pt, ph, pw, c), c fastest -> [B, C, F*pt, H'*ph, W'*pw]."""
        pt, ph, pw = self.cfg.patch_size
        frames, rows, cols = grid
        out = tokens.reshape(tokens.shape[0], frames, rows, cols, pt, ph, pw, self.cfg.out_dim)
        out = out.permute(0, 7, 1, 4, 2, 5, 3, 6)  # b f h w p q r c -> b c f p h q w r
        return out.reshape(tokens.shape[0], self.cfg.out_dim, frames * pt, rows * ph, cols * pw)

    def forward(self, latent: torch.Tensor, timestep, context: torch.Tensor,
                n_first: int | None = None) -> torch.Tensor:
        """Velocity for latent [B, C, F, H, W] at `timestep` (a number, or a tensor [B] of one timestep per
        sample), text context [B, n, text_dim], all blocks.

        n_first: tokens with t = 0; default one latent frame (image-to-video), 0 gives text-to-video.
        """
        x, grid = self.patchify(latent)
        if n_first is None:
            n_first = grid[1] * grid[2]
        per_sample = isinstance(timestep, torch.Tensor) and timestep.numel() > 1
        e, e0 = self.time_rows_per_sample(timestep) if per_sample else self.time_rows(timestep)
        cos, sin = self.rope(grid)
        x = self.run_blocks(x, 0, len(self.blocks), e0, n_first, self.embed_text(context), cos, sin)
        return self.video_head(x, e, n_first, grid)
