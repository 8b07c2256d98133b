"""Stage 2 of the world model: video pre-training of the 30-block DiT with Wan2.2's TI2V objective.

Per scene the video is 3 latent frames (docs/contracts.md, "Video latents"): the normalised latents of the
current camera frame (t = 0 s) and of the frames at 2 s and 4 s (future_camera[3] and [7]), each encoded
alone by the frozen image autoencoder (Wan2.2 compresses 4 frames per latent frame; the tiny encoder is
single-frame, so latent frame k is the last frame of its group of 4, the frame that Wan's causal encoder
reaches last). Objective (reference §4, training branch with first-frame conditioning always on):
- the first latent frame stays clean and its tokens get t = 0;
- the 2 future latent frames are noised by rectified flow, x = (1 - sigma) x0 + sigma eps, with one
  (t, sigma) per sample drawn from the shifted schedule (models/flow_matching.py);
- the model predicts the velocity eps - x0; the loss is its MSE over the future frames (the model's
  frame-0 output is discarded, as Wan's sampler discards it);
- the text context is the caption builder's caption (runtime.text, as the car sees it) through the tiny
  text encoder, trained together with the DiT; with probability caption_dropout it is replaced by zeros,
  which is exactly what the encoder outputs for an empty caption (all pads), so the unconditional branch
  of classifier-free guidance is the empty caption.
Trained: backbone.* and text_encoder.*; the image autoencoder is frozen.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from models.autoencoder import lr_at, to_model_input
from models.flow_matching import draw_training_sigmas, noised

from runtime.video import FUTURE_FRAME_INDEX  # future_camera rows of latent frames 1 and 2 (t = 2 s, 4 s)

TRAINABLE_PREFIXES = ("backbone.", "text_encoder.")


@dataclass(frozen=True)
class VideoConfig:
    steps: int = 2000
    batch: int = 32
    lr: float = 5e-4
    lr_final_fraction: float = 0.05
    warmup_steps: int = 100
    weight_decay: float = 0.01
    caption_dropout: float = 0.1
    grad_clip: float = 1.0
    seed: int = 0


@dataclass
class VideoData:
    """N scenes: latents [N, 3, z, h, w] (normalised; frames t = 0, 2, 4 s), token_ids int64 [N, n]."""

    latents: torch.Tensor
    token_ids: torch.Tensor

    def __len__(self) -> int:
        return self.latents.shape[0]


def video_frames(scene) -> np.ndarray:
    """uint8 [3, H, W, 3]: the current frame and the frames at 2 s and 4 s."""
    return np.stack([scene.camera] + [scene.future_camera[i] for i in FUTURE_FRAME_INDEX])


def caption_tokens(model, scene) -> np.ndarray:
    """int64 [n_tokens]: runtime.text's caption of the scene's ego history, tokenized as the runtime does."""
    from runtime.text import build_caption, tokenize

    return tokenize(build_caption(scene.ego_history, model.cfg.to_dict()), model.cfg.text.n_tokens)


@torch.no_grad()
def encode_scenes(model, scenes_frames: np.ndarray, tokens: np.ndarray, chunk: int = 128) -> VideoData:
    """scenes_frames uint8 [N, 3, H, W, 3], tokens int64 [N, n] -> VideoData with the frozen encoder."""
    n = scenes_frames.shape[0]
    flat = scenes_frames.reshape(-1, *scenes_frames.shape[2:])
    out = [model.image_encoder.encode(to_model_input(flat[s:s + chunk]))[:, :, 0] for s in range(0, len(flat), chunk)]
    latents = torch.cat(out).reshape(n, 3, *out[0].shape[1:])
    return VideoData(latents=latents.contiguous(), token_ids=torch.from_numpy(np.asarray(tokens, dtype=np.int64)))


def ti2v_loss(model, latents: torch.Tensor, token_ids: torch.Tensor, generator: torch.Generator,
              noise_cfg, caption_dropout: float) -> tuple[torch.Tensor, dict]:
    """TI2V flow-matching loss of a batch: latents [B, 3, z, h, w], token_ids [B, n]. Draw order from the
    generator: sigma indices [B], eps [B, z, 2, h, w], caption keep draws [B]."""
    video = latents.permute(0, 2, 1, 3, 4)  # [B, z, F, h, w]
    first, future = video[:, :, :1], video[:, :, 1:]
    timesteps, sigmas = draw_training_sigmas(noise_cfg, video.shape[0], generator)
    eps = torch.randn(future.shape, generator=generator, dtype=future.dtype)
    x_sigma, target = noised(future, eps, sigmas)
    keep = (torch.rand(video.shape[0], generator=generator) >= caption_dropout).to(torch.float32)
    context = model.text_encoder(token_ids) * keep[:, None, None]
    velocity = model.backbone(torch.cat([first, x_sigma], dim=2), timesteps, context)
    loss = F.mse_loss(velocity[:, :, 1:], target)
    return loss, {"sigma": float(sigmas.mean())}


def trainable_parameters(model) -> dict:
    return {n: p for n, p in model.named_parameters() if n.startswith(TRAINABLE_PREFIXES)}


def train_video(model, data: VideoData, cfg: VideoConfig, *, state_file=None, save_every: int = 50,
                stop_after: int | None = None, stop_file=None, show_progress: bool = True):
    """Train backbone + text encoder of `model` (its image encoder frozen) on `data`. Returns (log, done)."""
    from models.train_state import run_loop

    for name, p in model.named_parameters():
        p.requires_grad_(name.startswith(TRAINABLE_PREFIXES))
    params = trainable_parameters(model)
    decay = [p for n, p in params.items() if p.dim() >= 2]
    no_decay = [p for n, p in params.items() if p.dim() < 2]
    optimizer = torch.optim.AdamW([{"params": decay, "weight_decay": cfg.weight_decay},
                                   {"params": no_decay, "weight_decay": 0.0}], lr=cfg.lr, betas=(0.9, 0.99))

    def loss_fn(step, rng, generator):
        index = torch.from_numpy(rng.integers(0, len(data), cfg.batch))
        return ti2v_loss(model, data.latents[index], data.token_ids[index], generator, model.cfg.noise,
                         cfg.caption_dropout)

    model.backbone.train()
    model.text_encoder.train()
    try:
        return run_loop(stage="video", config=dataclasses.asdict(cfg), steps=cfg.steps, params=params,
                        optimizer=optimizer, seed=cfg.seed, state_file=state_file, save_every=save_every,
                        lr_fn=lambda s: lr_at(s, cfg.steps, cfg.lr, cfg.warmup_steps, cfg.lr_final_fraction),
                        loss_fn=loss_fn, grad_clip=cfg.grad_clip, stop_after=stop_after,
                        stop_file=stop_file, show_progress=show_progress)
    finally:
        model.eval()
        for p in model.parameters():
            p.requires_grad_(False)


@torch.no_grad()
def validation_loss(model, data: VideoData, noise_cfg, seed: int = 0, sigma_indices=(17,), chunk: int = 64) -> dict:
    """Mean velocity MSE on `data` at fixed sampler steps (default the planning level s* = 17), noise from
    a fixed seed, full captions: comparable across checkpoints."""
    from models.flow_matching import sampling_schedule

    timesteps, sigmas = sampling_schedule(noise_cfg)
    out = {}
    for i in sigma_indices:
        generator = torch.Generator().manual_seed(seed)
        losses = []
        for s in range(0, len(data), chunk):
            video = data.latents[s:s + chunk].permute(0, 2, 1, 3, 4)
            eps = torch.randn(video[:, :, 1:].shape, generator=generator)
            sig = sigmas[i].repeat(video.shape[0])
            x_sigma, target = noised(video[:, :, 1:], eps, sig)
            context = model.text_encoder(data.token_ids[s:s + chunk])
            v = model.backbone(torch.cat([video[:, :, :1], x_sigma], dim=2),
                               timesteps[i].to(torch.float32).repeat(video.shape[0]), context)
            losses.append(float(F.mse_loss(v[:, :, 1:], target, reduction="sum")) / target[0].numel())
        out[f"val_mse_t{int(timesteps[i])}"] = round(sum(losses) / len(data), 5)
    return out
