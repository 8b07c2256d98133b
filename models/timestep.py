"""Diffusion-time helpers of the Wan2.2 DiT: the sinusoidal timestep embedding and the UniPC schedule.

The official embedding (`sinusoidal_embedding_1d`, reference §3.2) is computed in float64. Float64 does not
belong in an exported graph, and a plain fp32 `cos(t * omega)` is off by up to ~3e-5 at t = 999 (the angle
itself is only known to half an fp32 ulp of ~1000). `sinusoidal_embedding` instead evaluates the angle in
fp32 with an exact Cody-Waite style decomposition (integer part of t times omega split into short-mantissa
pieces whose products are exact, reduced modulo 2*pi with a split 2*pi), so it matches the float64
reference to a few fp32 ulps with fp32 ops only (Mul, Sub, Add, Round, Cos, Sin) and exports to ONNX.
"""
from __future__ import annotations

import math

import numpy as np
import torch

_TWO_PI_PIECES = None  # filled lazily: 2*pi split into (10-bit, 10-bit, fp32) pieces


def _split(value: np.ndarray, bits: int) -> np.ndarray:
    """Round each float64 value to `bits` significant bits (the result is exact in fp32)."""
    mantissa, exponent = np.frexp(value)
    return np.ldexp(np.round(mantissa * 2.0**bits), exponent - bits)


def _pieces(value: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """value (float64) = p1 + p2 + p3 (+ ~2^-44 relative), p1 and p2 with 10 significant bits, p3 fp32."""
    p1 = _split(value, 10)
    p2 = _split(value - p1, 10)
    p3 = (value - p1 - p2).astype(np.float32).astype(np.float64)
    return p1, p2, p3


def frequencies(dim: int) -> np.ndarray:
    """omega_j = 10000^(-j / (dim/2)), j = 0 .. dim/2 - 1, float64 (the official formula)."""
    if dim <= 0 or dim % 2:
        raise ValueError(f"sinusoidal embedding width must be a positive even number, got {dim}")
    half = dim // 2
    return np.power(10000.0, -np.arange(half, dtype=np.float64) / half)


def sinusoidal_embedding(t: torch.Tensor, dim: int) -> torch.Tensor:
    """Timestep embedding [..., dim] float32 = [cos(t * omega), sin(t * omega)] (cos first).

    t: any float tensor (the diffusion timestep in [0, num_train_timesteps], typically the truncated
    integer the scheduler yields). Accurate to a few fp32 ulps of the float64 reference for |t| < 8192;
    uses fp32 ops only, so it can run inside an exported graph.
    """
    omega = frequencies(dim)
    w1, w2, w3 = (torch.from_numpy(p.astype(np.float32)).to(t.device) for p in _pieces(omega))
    c1, c2, c3 = (float(np.float32(p)) for p in _pieces(np.array(2.0 * math.pi)))
    w_all = torch.from_numpy(omega.astype(np.float32)).to(t.device)
    t = t.to(torch.float32)[..., None]
    t_int = torch.round(t)  # |t_int| < 2^13, so t_int * w1 and t_int * w2 are exact in fp32
    t_frac = t - t_int  # exact, |t_frac| <= 0.5
    a1 = t_int * w1
    turns = torch.round(a1 * (1.0 / (2.0 * math.pi)))
    reduced = a1 - turns * c1  # exact: both terms are short multiples of a common power of two
    angle = reduced - turns * c2 - turns * c3 + t_int * w2 + t_int * w3 + t_frac * w_all
    return torch.cat([torch.cos(angle), torch.sin(angle)], dim=-1)


def sinusoidal_embedding_float64(t: np.ndarray, dim: int) -> np.ndarray:
    """The official float64 formula, for tests and for tables computed outside any graph."""
    angle = np.asarray(t, dtype=np.float64)[..., None] * frequencies(dim)
    return np.concatenate([np.cos(angle), np.sin(angle)], axis=-1)


def flow_unipc_timesteps(steps: int, shift: float,
                         num_train_timesteps: int = 1000) -> tuple[torch.Tensor, torch.Tensor]:
    """Wan2.2's FlowUniPCMultistepScheduler schedule (reference §5): (timesteps int64 [S], sigmas fp32 [S+1]).

    sigma_max is the fp32 value of 1 - 1/N (0.999 for N = 1000), sigma_min = 0;
    sigma = linspace(sigma_max, sigma_min, S + 1)[:-1] in float64, then sigma <- shift*sigma/(1+(shift-1)*sigma);
    timesteps = int64(sigma * N) (truncation), sigmas = [sigma, 0] in fp32. Index i (0-based) is step i.
    """
    if steps < 1 or num_train_timesteps < 2 or not shift > 0:
        raise ValueError(f"need steps >= 1, num_train_timesteps >= 2, shift > 0; got {steps}, "
                         f"{num_train_timesteps}, {shift}")
    alphas = np.linspace(1.0, 1.0 / num_train_timesteps, num_train_timesteps)[::-1].copy()
    train_sigmas = (1.0 - alphas).astype(np.float32)
    sigma_max, sigma_min = float(train_sigmas[0]), float(train_sigmas[-1])
    sigmas = np.linspace(sigma_max, sigma_min, steps + 1)[:-1]
    sigmas = shift * sigmas / (1.0 + (shift - 1.0) * sigmas)
    timesteps = (sigmas * num_train_timesteps).astype(np.int64)
    sigmas = np.concatenate([sigmas, [0.0]]).astype(np.float32)
    return torch.from_numpy(timesteps), torch.from_numpy(sigmas)
