"""3-D rotary position embedding of the Wan2.2 DiT with real cos/sin tables (reference §3.4).

A head of width d holds d/2 rotation pairs of adjacent elements (2m, 2m+1) (interleaved, not rotate-half).
The pairs are split into frame / row / column groups exactly as Wan does: d - 4*(d//6) elements for the
frame axis and 2*(d//6) each for rows and columns (44/42/42 for d = 128). Pair m of an axis group of k
elements rotates by p * 10000^(-2j/k), j the pair's index inside its group, p the token's 0-based position
on that axis. Tables are built with float64 angles in numpy and cast to fp32, outside any graph;
`apply_rope` uses real fp32 ops only, so it exports to ONNX.

`apply_rope` takes the angle tables spread to one entry per element (`pair_tables`): x * cos + swap(x) * sin,
swap exchanging the two elements of every pair and sin carrying the pair's sign (-sin on the first element).
Per element this is the same two products and one sum as x0 cos - x1 sin / x0 sin + x1 cos (a - b = a + (-b)
and a + b = b + a hold exactly in IEEE arithmetic), so the numbers do not change; the graph gets
one MatMul, two Mul and one Add instead of a pair reshape, split, stack and flatten (issue 12).
"""
from __future__ import annotations

import functools

import numpy as np
import torch


def axis_widths(head_dim: int) -> tuple[int, int, int]:
    """Elements per axis group (frame, row, column) of a head: (d - 4*(d//6), 2*(d//6), 2*(d//6))."""
    if head_dim <= 0 or head_dim % 2:
        raise ValueError(f"RoPE needs a positive even head width, got {head_dim}")
    side = 2 * (head_dim // 6)
    return head_dim - 2 * side, side, side


def rope_angles(grid: tuple[int, int, int], head_dim: int, max_positions: int = 1024) -> np.ndarray:
    """float64 angles [L, head_dim/2] for the tokens of a (F, H, W) grid in frame-major order."""
    frames, rows, cols = (int(n) for n in grid)
    if min(frames, rows, cols) < 1 or max(frames, rows, cols) > max_positions:
        raise ValueError(f"token grid {grid} needs 1..{max_positions} positions per axis")
    groups = []
    for positions, width in zip((frames, rows, cols), axis_widths(head_dim)):
        inv = np.power(10000.0, -np.arange(0, width, 2, dtype=np.float64) / width)
        groups.append(np.outer(np.arange(positions, dtype=np.float64), inv))
    f, h, w = groups
    shape = (frames, rows, cols)
    angles = np.concatenate([
        np.broadcast_to(f[:, None, None, :], shape + (f.shape[1],)),
        np.broadcast_to(h[None, :, None, :], shape + (h.shape[1],)),
        np.broadcast_to(w[None, None, :, :], shape + (w.shape[1],)),
    ], axis=-1)
    return angles.reshape(frames * rows * cols, head_dim // 2)


def rope_tables(grid: tuple[int, int, int], head_dim: int,
                max_positions: int = 1024) -> tuple[torch.Tensor, torch.Tensor]:
    """(cos, sin), each float32 [L, head_dim/2], L = F*H*W, from float64 angles."""
    angles = rope_angles(grid, head_dim, max_positions)
    return (torch.from_numpy(np.cos(angles).astype(np.float32)),
            torch.from_numpy(np.sin(angles).astype(np.float32)))


def pair_tables(cos: torch.Tensor, sin: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Angle tables [L, d/2] -> per-element tables [L, 1, d] for `apply_rope` (the 1 broadcasts over heads):
    cos repeated on both elements of a pair, sin negated on the first (-sin, +sin)."""
    return (torch.stack([cos, cos], dim=-1).flatten(-2)[:, None],
            torch.stack([-sin, sin], dim=-1).flatten(-2)[:, None])


@functools.lru_cache(maxsize=None)
def pair_swap(head_dim: int, dtype: torch.dtype, device=None) -> torch.Tensor:
    """[d, d] permutation matrix: x @ P exchanges the two elements of every pair (x[2m] <-> x[2m+1]).
    Built once per (width, dtype, device) from numpy, so an exported graph holds it as one constant and
    no attention call copies it; read-only (shared). Built outside inference mode even when first asked for
    inside it (feature caching runs under torch.inference_mode), so a later autograd forward may use it."""
    swap = [i ^ 1 for i in range(head_dim)]
    with torch.inference_mode(False):
        return torch.from_numpy(np.eye(head_dim, dtype=np.float32)[swap]).to(dtype=dtype, device=device)


def apply_rope(x: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
    """Rotate interleaved pairs of x [B, L, n_heads, d] by the `pair_tables` [L, 1, d]; returns [B, L, n_heads, d].

    out[2m] = x[2m] cos - x[2m+1] sin, out[2m+1] = x[2m] sin + x[2m+1] cos.
    The pair swap is a matmul with a permutation matrix: exact for finite x (one product by 1 per output,
    the rest are zeros), and one MatMul in the graph, several times faster in onnxruntime than a Gather on
    the last axis.
    """
    return x * cos + (x @ pair_swap(x.shape[-1], x.dtype, x.device)) * sin
