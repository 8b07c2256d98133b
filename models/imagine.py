"""Video generation in PyTorch: the TI2V sampler of Wan2.2 on the tiny world model (reference §4-§5).

Per scene: z0 = encode(current frame); x = the start noise (runtime.noise.draw_plan_noise(config, seed)
["video_noise"], the same draw the planner uses, [z, F_lat - 1, h, w]); for each of the S = 40 steps of the
project's schedule (models.flow_matching.sampling_schedule: t_i integer, sigma_i float) two forward passes
on [z0 ; x] at t_i, one with the caption's text context and one with the empty caption's (zeros), combined
by CFG (uncond + g * (cond - uncond)); the model's frame-0 output is discarded (frame 0 is pinned to z0);
x <- x + (sigma_{i+1} - sigma_i) * v. Then every future latent frame is decoded alone. The runtime repeats
this with the exported graphs (runtime/video.py); `sampler_step` is the unit the parity test compares.
"""
from __future__ import annotations

import numpy as np
import torch

from models.flow_matching import cfg_combine, euler_step, sampling_schedule


def guidance_of(model, guidance: float | None) -> float:
    """The CFG scale to sample with: `guidance` when given, else the model config's noise.guidance."""
    return model.cfg.noise.guidance if guidance is None else float(guidance)


@torch.no_grad()
def sampler_step(model, z0: torch.Tensor, x: torch.Tensor, cond: torch.Tensor, uncond: torch.Tensor,
                 timestep: float, sigma: float, sigma_next: float, guidance: float) -> torch.Tensor:
    """One step: z0 [B, z, 1, h, w], x [B, z, F-1, h, w] at sigma, text contexts [B, n, text_dim]
    (encoder outputs) -> x at sigma_next. Two passes (cond, uncond), batch rows independent."""
    latent = torch.cat([z0, x], dim=2)
    v_cond = model.backbone(latent, float(timestep), cond)[:, :, 1:]
    v_uncond = model.backbone(latent, float(timestep), uncond)[:, :, 1:]
    return euler_step(x, cfg_combine(v_cond, v_uncond, guidance), sigma, sigma_next)


@torch.no_grad()
def imagine_latents(model, z0: torch.Tensor, token_ids: torch.Tensor, noise: torch.Tensor,
                    guidance: float | None = None, steps: int | None = None) -> torch.Tensor:
    """z0 [B, z, 1, h, w], token_ids int64 [B, n], start noise [B, z, F-1, h, w] -> future latents (same
    shape) after the first `steps` (default all) steps of the schedule, at CFG scale `guidance` (default
    model.cfg.noise.guidance)."""
    timesteps, sigmas = sampling_schedule(model.cfg.noise)
    guidance = guidance_of(model, guidance)
    cond = model.text_encoder(token_ids)
    uncond = torch.zeros_like(cond)
    x = noise
    for i in range(len(timesteps) if steps is None else steps):
        x = sampler_step(model, z0, x, cond, uncond, float(timesteps[i]), float(sigmas[i]), float(sigmas[i + 1]),
                         guidance)
    return x


@torch.no_grad()
def decode_frames(model, latents: torch.Tensor) -> np.ndarray:
    """Future latents [B, z, F-1, h, w] -> uint8 frames [B, F-1, H, W, 3] (each latent frame decoded alone)."""
    from models.autoencoder import to_uint8

    frames = [to_uint8(model.image_encoder.decode(latents[:, :, k:k + 1])[:, :, 0]) for k in range(latents.shape[2])]
    return np.stack(frames, axis=1)


@torch.no_grad()
def imagine_scenes(model, scenes, seed: int = 0, guidance: float | None = None, chunk: int = 16) -> np.ndarray:
    """uint8 imagined frames [N, F-1, H, W, 3] (t = 2 s, 4 s) for scenes (scenes.io.Scene), noise seed per
    scene = `seed` + its position, so a scene's frames do not depend on the chunking."""
    from models.autoencoder import to_model_input
    from models.video_train import caption_tokens
    from runtime.noise import draw_plan_noise

    config = model.cfg.to_dict()
    out = []
    for s in range(0, len(scenes), chunk):
        part = scenes[s:s + chunk]
        z0 = model.image_encoder.encode(to_model_input(np.stack([sc.camera for sc in part])))
        tokens = torch.from_numpy(np.stack([caption_tokens(model, sc) for sc in part]))
        noise = torch.from_numpy(np.stack([draw_plan_noise(config, seed + s + k)["video_noise"]
                                           for k in range(len(part))]))
        out.append(decode_frames(model, imagine_latents(model, z0, tokens, noise, guidance)))
    return np.concatenate(out)
