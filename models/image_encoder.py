"""Single-frame image encoder with the interface of Wan2.2 VAE's one-image encode (reference §6.4-§6.5).

encode: RGB [B, 3, H, W] (or [B, 3, 1, H, W]) in [-1, 1] -> normalised latent [B, z, 1, H/16, W/16],
z = (mu - latent_mean) / latent_std with per-channel statistics. decode inverts the normalisation and maps
a latent [B, z, 1, h, w] back to RGB [B, 3, 1, 16h, 16w] (for the video objective). For `tiny` the network
is a stride-16 conv stand-in; the real Wan2.2 VAE (kind 'wan2.2-vae', models/wan_vae.py) has the same two
methods, and its exported graph is `single_frame_encoder()` (the 2-D reduction with its own weights).
"""
from __future__ import annotations

import torch
import torch.nn as nn

from models.config import AWAMConfig, CameraConfig, ImageEncoderConfig

STRIDE = 16


def single_image(image: torch.Tensor) -> torch.Tensor:
    """The Wan VAE single-frame interface's input check: RGB [B, 3, H, W] or [B, 3, 1, H, W], H and W
    multiples of STRIDE -> [B, 3, H, W]; anything else is a ValueError naming the shape."""
    if image.dim() == 5:
        if image.shape[2] != 1:
            raise ValueError(f"single-frame encoder got {image.shape[2]} frames")
        image = image[:, :, 0]
    if image.dim() != 4 or image.shape[1] != 3 or image.shape[2] % STRIDE or image.shape[3] % STRIDE:
        raise ValueError(f"expected RGB [B, 3, H, W] with H, W multiples of {STRIDE}, got {tuple(image.shape)}")
    return image


class TinyImageEncoder(nn.Module):
    """Encoder: 4 x (Conv 3x3 stride 2 + SiLU) over cfg.channels, then Conv 3x3 to z (mu).
    Decoder: Conv 3x3 from z + SiLU, 4 x (ConvTranspose 4x4 stride 2 + SiLU), Conv 3x3 to RGB."""

    def __init__(self, cfg: ImageEncoderConfig, camera: CameraConfig):
        super().__init__()
        if len(cfg.channels) != 4:
            raise ValueError(f"tiny-conv image encoder needs 4 channel widths (stride 16), got {cfg.channels}")
        self.cfg, self.camera = cfg, camera
        widths = (3, *cfg.channels)
        down = []
        for c_in, c_out in zip(widths[:-1], widths[1:]):
            down += [nn.Conv2d(c_in, c_out, 3, stride=2, padding=1), nn.SiLU()]
        self.encoder = nn.Sequential(*down, nn.Conv2d(widths[-1], cfg.z_dim, 3, padding=1))
        up = [nn.Conv2d(cfg.z_dim, widths[-1], 3, padding=1), nn.SiLU()]
        rev = widths[::-1]
        for c_in, c_out in zip(rev[:-2], rev[1:-1]):
            up += [nn.ConvTranspose2d(c_in, c_out, 4, stride=2, padding=1), nn.SiLU()]
        up += [nn.ConvTranspose2d(rev[-2], rev[-2], 4, stride=2, padding=1), nn.SiLU(),
               nn.Conv2d(rev[-2], 3, 3, padding=1)]
        self.decoder = nn.Sequential(*up)
        self.latent_mean = nn.Parameter(torch.zeros(cfg.z_dim), requires_grad=False)
        self.latent_std = nn.Parameter(torch.ones(cfg.z_dim), requires_grad=False)

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        return self.encode(image)

    def encode(self, image: torch.Tensor) -> torch.Tensor:
        """RGB [B, 3, H, W] or [B, 3, 1, H, W] in [-1, 1], H and W multiples of 16 -> [B, z, 1, H/16, W/16]."""
        mu = self.encoder(single_image(image))
        return ((mu - self.latent_mean[:, None, None]) / self.latent_std[:, None, None])[:, :, None]

    def decode(self, latent: torch.Tensor) -> torch.Tensor:
        """Normalised latent [B, z, 1, h, w] -> RGB [B, 3, 1, 16h, 16w] (unclamped)."""
        if latent.dim() != 5 or latent.shape[1] != self.cfg.z_dim or latent.shape[2] != 1:
            raise ValueError(f"expected latent [B, {self.cfg.z_dim}, 1, h, w], got {tuple(latent.shape)}")
        mu = latent[:, :, 0] * self.latent_std[:, None, None] + self.latent_mean[:, None, None]
        return self.decoder(mu)[:, :, None]


def build_image_encoder(cfg: AWAMConfig) -> nn.Module:
    """The image encoder of a preset: 'tiny-conv' -> TinyImageEncoder; 'wan2.2-vae' -> models.wan_vae.Wan22VAE."""
    kind = cfg.image_encoder.kind
    if kind == "tiny-conv":
        return TinyImageEncoder(cfg.image_encoder, cfg.camera)
    if kind == "wan2.2-vae":
        from models.wan_vae import Wan22VAE
        return Wan22VAE(cfg.image_encoder)
    raise ValueError(f"unknown image encoder kind '{kind}' (known: tiny-conv, wan2.2-vae)")
