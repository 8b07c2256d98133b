"""Rectified flow of Wan2.2 (reference `wan22_ti2v5b.md` §4-§5): the shifted sigma schedule, the TI2V
training target, classifier-free guidance and the Euler sampler step.

Convention (reference §5): x_sigma = (1 - sigma) * x0 + sigma * eps, the model predicts the velocity
v = eps - x0, x0 = x_sigma - sigma * v, and one Euler step is x <- x + (sigma_next - sigma) * v. The model sees
the truncated integer timestep t = int(sigma * N) (N = num_train_timesteps), the update uses the float sigma.

Training draws the sigma of each sample from Wan's shifted schedule over N training steps
(`flow_unipc_timesteps(N, shift)`: index i uniform in 0..N-1, its integer t and fp32 sigma), so training
sees exactly the (t, sigma) pairs the sampler's shifted schedule is made of, denser near sigma = 1 as the
shift intends. Sampling uses the same function with S steps (40 for the project: index s* = 17 is t = 870,
the video-noise level of planning). The UniPC corrector of Wan's default solver is not implemented; the
sampler is first-order Euler on the same sigmas (Wan's own `flow_unipc` solver falls back to first order at
its final step too).

Pure tensor functions, no module state: the same numbers are recomputed by the torch-free runtime sampler
(runtime/video.py), which the tests hold against these.
"""
from __future__ import annotations

import torch

from models.config import NoiseConfig
from models.timestep import flow_unipc_timesteps


def sampling_schedule(noise: NoiseConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """The project's sampler schedule: (timesteps int64 [S], sigmas fp32 [S + 1], last sigma 0) for
    S = noise.sampling_steps at noise.shift. Index noise.s_star of it is the planning level (870 for tiny)."""
    return flow_unipc_timesteps(noise.sampling_steps, noise.shift, noise.num_train_timesteps)


def training_schedule(noise: NoiseConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """(timesteps int64 [N], sigmas fp32 [N]) of the shifted schedule over all N training steps."""
    t, s = flow_unipc_timesteps(noise.num_train_timesteps, noise.shift, noise.num_train_timesteps)
    return t, s[:-1]


def draw_training_sigmas(noise: NoiseConfig, batch: int, generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """Per sample (timestep float32 [B], sigma float32 [B]) drawn uniformly from `training_schedule`."""
    timesteps, sigmas = training_schedule(noise)
    index = torch.randint(0, len(sigmas), (batch,), generator=generator)
    return timesteps[index].to(torch.float32), sigmas[index]


def noised(x0: torch.Tensor, eps: torch.Tensor, sigma: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(x_sigma, velocity target) for clean latents x0 [B, ...], noise eps (same shape), sigma [B]:
    x_sigma = (1 - sigma) x0 + sigma eps, target = eps - x0."""
    s = sigma.reshape(-1, *([1] * (x0.dim() - 1))).to(x0.dtype)
    return (1 - s) * x0 + s * eps, eps - x0


def cfg_combine(cond: torch.Tensor, uncond: torch.Tensor, scale: float) -> torch.Tensor:
    """Classifier-free guidance as Wan combines its two forward passes: uncond + scale * (cond - uncond)."""
    return uncond + scale * (cond - uncond)


def euler_step(x: torch.Tensor, velocity: torch.Tensor, sigma: float, sigma_next: float) -> torch.Tensor:
    """One flow-matching Euler step from sigma to sigma_next: x + (sigma_next - sigma) * v."""
    return x + (float(sigma_next) - float(sigma)) * velocity
