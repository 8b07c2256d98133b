"""Stage 1 of the world model: train the tiny image autoencoder (`image_encoder.*`: encoder + decoder) on
scene camera frames, then measure its latent statistics.

Interface (models/image_encoder.py, Wan2.2 VAE single-frame encode/decode, reference §6.4): encode RGB
[B, 3, H, W] in [-1, 1] -> normalised latent [B, z, 1, H/16, W/16] = (mu - latent_mean) / latent_std;
decode inverts it. The tiny encoder returns mu only (deterministic, as Wan's encode returns mu), so the
"KL" term is a small L2 penalty on mu that keeps the latent scale bounded; after training, the per-channel
mean and std of mu over training frames (every pixel) are measured and stored in the encoder's
`latent_mean` / `latent_std` tensors. They travel in the checkpoint next to the weights, which is where
Wan keeps its own (hard-coded beside the VAE, `Wan2_2_VAE.__init__`); they are not in AWAMConfig because a
checkpoint's config must equal its random-init base preset (models/checkpoint.py).

Loss: L1 + MSE of the reconstruction in [-1, 1] plus latent_penalty * mean(mu^2). Frames: every camera
frame of a scene (current and 8 future). PSNR is on uint8 frames: 10 log10(255^2 / MSE), decode clamped.

Decoder-only fine-tune (`decoder_only`, `awam train --stage autoencoder --init CKPT --decoder-only`): the
encoder and the stored latent statistics stay as they are (so the video DiT and the heads trained on
those latents stay valid); only `image_encoder.decoder.*` trains, on decode(encode(x) + latent_noise * n),
n ~ N(0, I) on the normalised latent, L1 + MSE against x. The noise teaches the decoder to decode the
imperfect latents the sampler produces (imagined frames), not only the encoder's own.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

TRAINABLE_PREFIX = "image_encoder."
STAT_KEYS = ("image_encoder.latent_mean", "image_encoder.latent_std")


@dataclass(frozen=True)
class AutoencoderConfig:
    steps: int = 3000
    batch: int = 32
    lr: float = 2e-3
    lr_final_fraction: float = 0.05
    warmup_steps: int = 100
    latent_penalty: float = 1e-4
    crop: tuple[int, int] = (64, 128)
    """Training crops (height, width), placed at multiples of 16: the networks are convolutional, so a
    quarter-frame crop costs a quarter of a frame and sees the same statistics."""
    grad_clip: float = 1.0
    stats_frames: int = 4000
    """Training frames (evenly spaced) over which latent_mean / latent_std are measured."""
    seed: int = 0
    decoder_only: bool = False
    """Train image_encoder.decoder.* only; the encoder and latent statistics are kept (not re-measured)."""
    latent_noise: float = 0.0
    """decoder_only: std of the Gaussian noise added to the normalised latents before decoding."""

    def __post_init__(self):
        if self.latent_noise < 0 or (self.latent_noise > 0 and not self.decoder_only):
            raise ValueError(f"latent_noise {self.latent_noise}: must be >= 0, and > 0 only with decoder_only "
                             "(the noise is on the normalised latent, which needs fixed statistics)")


def frames_of(scene) -> np.ndarray:
    """All camera frames of a scene, uint8 [9, H, W, 3]: t = 0, 0.5, ... 4 s."""
    return np.concatenate([scene.camera[None], scene.future_camera], axis=0)


def to_model_input(frames_uint8: np.ndarray) -> torch.Tensor:
    """uint8 [N, H, W, 3] RGB -> float32 [N, 3, H, W] in [-1, 1] (runtime.preprocess's x / 127.5 - 1)."""
    x = torch.from_numpy(np.ascontiguousarray(frames_uint8)).permute(0, 3, 1, 2).to(torch.float32)
    return x / 127.5 - 1.0


def to_uint8(images: torch.Tensor) -> np.ndarray:
    """float [N, 3, H, W] in [-1, 1] (clamped) -> uint8 [N, H, W, 3], rounding as x * 127.5 + 127.5."""
    x = ((images.clamp(-1, 1) + 1) * 127.5).round().to(torch.uint8)
    return x.permute(0, 2, 3, 1).contiguous().numpy()


def psnr_uint8(a: np.ndarray, b: np.ndarray) -> float:
    """PSNR in dB of two uint8 images of one shape (inf when equal)."""
    mse = float(np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2))
    return math.inf if mse == 0 else 10.0 * math.log10(255.0**2 / mse)


def lr_at(step: int, steps: int, lr: float, warmup: int, final_fraction: float) -> float:
    """Linear warm-up for `warmup` steps, then cosine from lr to lr * final_fraction at `steps`."""
    if step < warmup:
        return lr * (step + 1) / warmup
    progress = (step - warmup) / max(1, steps - warmup)
    return lr * (final_fraction + (1 - final_fraction) * 0.5 * (1 + math.cos(math.pi * min(1.0, progress))))


def raw_latent(encoder, images: torch.Tensor) -> torch.Tensor:
    """mu [B, z, h, w] before normalisation (the encoder network's output)."""
    return encoder.encoder(images)


def reconstruction_loss(encoder, images: torch.Tensor, latent_penalty: float) -> tuple[torch.Tensor, dict]:
    """L1 + MSE of decode(mu) against images [B, 3, H, W] in [-1, 1], plus latent_penalty * mean(mu^2)."""
    mu = raw_latent(encoder, images)
    recon = encoder.decoder(mu)
    l1, l2 = F.l1_loss(recon, images), F.mse_loss(recon, images)
    penalty = mu.pow(2).mean()
    info = {"l1": float(l1.detach()), "mse": float(l2.detach()), "mu2": float(penalty.detach())}
    return l1 + l2 + latent_penalty * penalty, info


def decoder_loss(encoder, images: torch.Tensor, latent_noise: float,
                 generator: torch.Generator) -> tuple[torch.Tensor, dict]:
    """L1 + MSE of decode(encode(images) + latent_noise * n) against images [B, 3, H, W] in [-1, 1]; the
    encoder runs without gradient; n [B, z, 1, h, w] is drawn from `generator`."""
    with torch.no_grad():
        z = encoder.encode(images)
    if latent_noise:
        z = z + latent_noise * torch.randn(z.shape, generator=generator)
    recon = encoder.decode(z)[:, :, 0]
    l1, l2 = F.l1_loss(recon, images), F.mse_loss(recon, images)
    return l1 + l2, {"l1": float(l1.detach()), "mse": float(l2.detach())}


def random_crops(frames_uint8: np.ndarray, index: np.ndarray, crop: tuple[int, int], rng) -> np.ndarray:
    """uint8 [B, ch, cw, 3]: frames[index] cropped at offsets drawn from rng on the stride-16 grid
    (draw order: row offsets [B], then column offsets [B])."""
    ch, cw = crop
    height, width = frames_uint8.shape[1:3]
    rows = rng.integers(0, (height - ch) // 16 + 1, len(index)) * 16
    cols = rng.integers(0, (width - cw) // 16 + 1, len(index)) * 16
    return np.stack([frames_uint8[i, r:r + ch, c:c + cw] for i, r, c in zip(index, rows, cols)])


@torch.no_grad()
def measure_latent_stats(encoder, frames_uint8: np.ndarray, chunk: int = 256) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-channel (mean [z], std [z]) of mu over every pixel of the frames (float64 accumulation)."""
    total = total_sq = None
    count = 0
    for start in range(0, len(frames_uint8), chunk):
        mu = raw_latent(encoder, to_model_input(frames_uint8[start:start + chunk])).to(torch.float64)
        s, sq = mu.sum(dim=(0, 2, 3)), mu.pow(2).sum(dim=(0, 2, 3))
        total = s if total is None else total + s
        total_sq = sq if total_sq is None else total_sq + sq
        count += mu.shape[0] * mu.shape[2] * mu.shape[3]
    mean = total / count
    std = (total_sq / count - mean.pow(2)).clamp_min(1e-12).sqrt()
    return mean.to(torch.float32), std.to(torch.float32)


def set_latent_stats(encoder, mean: torch.Tensor, std: torch.Tensor) -> None:
    with torch.no_grad():
        encoder.latent_mean.copy_(mean)
        encoder.latent_std.copy_(std)


@torch.no_grad()
def evaluate(encoder, frames_uint8: np.ndarray, chunk: int = 128) -> dict:
    """Mean PSNR (dB) of decode(encode(frame)) over the frames, and the normalised latents' per-channel
    mean |mean| and mean std (close to 0 and 1 when the stored statistics fit these frames)."""
    scores, latents = [], []
    for start in range(0, len(frames_uint8), chunk):
        batch = frames_uint8[start:start + chunk]
        z = encoder.encode(to_model_input(batch))
        latents.append(z[:, :, 0])
        recon = to_uint8(encoder.decode(z)[:, :, 0])
        scores += [psnr_uint8(a, b) for a, b in zip(recon, batch)]
    z = torch.cat(latents)
    return {"psnr_db": round(float(np.mean(scores)), 3), "frames": len(scores),
            "latent_abs_mean": round(float(z.mean(dim=(0, 2, 3)).abs().mean()), 4),
            "latent_std": round(float(z.std(dim=(0, 2, 3)).mean()), 4)}


def train_autoencoder(model, frames_uint8: np.ndarray, cfg: AutoencoderConfig, *, state_file=None,
                      save_every: int = 100, stop_after: int | None = None, stop_file=None, show_progress: bool = True):
    """Train model.image_encoder (an AdaptiveWAM's) on uint8 frames [N, H, W, 3]; then measure and store the
    latent statistics of the weights reached (also when this call stopped early: they are not part of the
    resume point and are measured again at the end of a resumed run). With cfg.decoder_only only the decoder
    trains (decoder_loss) and the statistics are kept. Returns (loss log, steps done)."""
    import dataclasses

    from models.train_state import run_loop

    encoder = model.image_encoder
    prefix = "decoder." if cfg.decoder_only else ""
    params = {TRAINABLE_PREFIX + n: p for n, p in encoder.named_parameters()
              if p.requires_grad and n.startswith(prefix)}
    optimizer = torch.optim.AdamW(params.values(), lr=cfg.lr, weight_decay=0.0)

    def loss_fn(step, rng, generator):
        index = rng.integers(0, len(frames_uint8), cfg.batch)
        batch = to_model_input(random_crops(frames_uint8, index, cfg.crop, rng))
        if cfg.decoder_only:
            return decoder_loss(encoder, batch, cfg.latent_noise, generator)
        return reconstruction_loss(encoder, batch, cfg.latent_penalty)

    encoder.train()
    log, done = run_loop(stage="autoencoder", config=dataclasses.asdict(cfg), steps=cfg.steps, params=params,
                         optimizer=optimizer, seed=cfg.seed, state_file=state_file, save_every=save_every,
                         lr_fn=lambda s: lr_at(s, cfg.steps, cfg.lr, cfg.warmup_steps, cfg.lr_final_fraction),
                         loss_fn=loss_fn, grad_clip=cfg.grad_clip, stop_after=stop_after,
                         stop_file=stop_file, show_progress=show_progress)
    encoder.eval()
    if done > 0 and not cfg.decoder_only:
        pick = np.linspace(0, len(frames_uint8) - 1, min(cfg.stats_frames, len(frames_uint8))).round().astype(int)
        set_latent_stats(encoder, *measure_latent_stats(encoder, frames_uint8[pick]))
    return log, done
