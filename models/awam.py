"""The assembled Adaptive-WAM: Wan backbone, image and text encoders, one trajectory head per exit, scorer.

State-dict prefixes: `backbone.`, `image_encoder.`, `text_encoder.`, `heads.N.` (N = exit index, in the
order of cfg.exits) and `scorer.`. The real preset's text encoder (umT5-XXL) is external, so
`text_encoder` is None there and the prologue takes text features directly; its image encoder is the
Wan2.2 VAE (models/wan_vae.py, keys `image_encoder.encoder.*`, `.conv1.*`, `.conv2.*`, `.decoder.*`).
`image_encoder_missing` says why when a kind cannot be built.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn as nn

from models.backbone import WanBackbone
from models.config import AWAMConfig
from models.head import TrajectoryHead
from models.scorer import TrajectoryScorer


@dataclass
class PrologueState:
    """Inputs of every backbone segment for one frame (batch 1)."""

    tokens: torch.Tensor
    """Patch tokens [1, L, D] of [z0 ; video noise], frame-major (the hidden state after 0 blocks)."""
    e: torch.Tensor
    """Time embedding rows [2, D] for t = 0 (first latent frame) and t = t* (the rest)."""
    e0: torch.Tensor
    """Time modulation rows [2, 6, D]."""
    n_first: int
    """Tokens of the first latent frame (they get row 0)."""
    context: torch.Tensor
    """Embedded text context [1, text_len, D]."""
    cos: torch.Tensor
    sin: torch.Tensor
    """RoPE per-element tables [L, 1, head_dim] (models.rope.pair_tables)."""
    grid: tuple[int, int, int]
    """Token grid (F_lat, H/32, W/32)."""


def exit_token_grid(cfg: AWAMConfig) -> tuple[int, int, int]:
    """(F_lat, H, W) of the backbone's tokens (frame-major): latent frames x the latent grid over the patch."""
    (h, w), (pf, ph, pw) = cfg.camera.latent_hw, cfg.backbone.patch_size
    return cfg.camera.latent_frames // pf, h // ph, w // pw


def _build_image_encoder(cfg: AWAMConfig) -> tuple[nn.Module | None, str | None]:
    from models.image_encoder import build_image_encoder
    try:
        return build_image_encoder(cfg), None
    except NotImplementedError as exc:
        return None, str(exc) or f"image encoder kind '{cfg.image_encoder.kind}' is not built yet"


def _build_text_encoder(cfg: AWAMConfig) -> nn.Module | None:
    if cfg.text.kind == "umt5-xxl":
        return None
    from models.text_encoder import TinyTextEncoder
    return TinyTextEncoder(cfg.text, cfg.backbone.text_dim)


def build_component(cfg: AWAMConfig, name: str) -> nn.Module | None:
    """One submodule of AdaptiveWAM by its attribute name (None where the preset has none built)."""
    if name == "backbone":
        return WanBackbone(cfg.backbone)
    if name == "image_encoder":
        return _build_image_encoder(cfg)[0]
    if name == "text_encoder":
        return _build_text_encoder(cfg)
    if name == "heads":
        return nn.ModuleList(TrajectoryHead(cfg.backbone.dim, cfg.head, exit_token_grid(cfg)) for _ in cfg.exits)
    if name == "scorer":
        return TrajectoryScorer(cfg)
    raise ValueError(f"unknown component '{name}'")


class AdaptiveWAM(nn.Module):
    def __init__(self, cfg: AWAMConfig):
        super().__init__()
        self.cfg = cfg
        self.backbone = build_component(cfg, "backbone")
        self.image_encoder, self.image_encoder_missing = _build_image_encoder(cfg)
        self.text_encoder = _build_text_encoder(cfg)
        self.heads = build_component(cfg, "heads")
        self.scorer = build_component(cfg, "scorer")

    def head_for(self, exit_block: int) -> TrajectoryHead:
        return self.heads[self.cfg.exits.index(exit_block)]

    def text_features(self, token_ids: torch.Tensor) -> torch.Tensor:
        """Token ids int64 [1, n] -> text-encoder output [1, n, text_dim] (before the backbone's text MLP)."""
        if self.text_encoder is None:
            raise RuntimeError(f"preset '{self.cfg.name}' uses the external text encoder "
                               f"'{self.cfg.text.kind}'; pass text_features to prologue")
        return self.text_encoder(token_ids)

    def encode_image(self, image: torch.Tensor) -> torch.Tensor:
        """RGB [1, 3, H, W] in [-1, 1] -> normalised latent z0 [1, z, 1, H/16, W/16]."""
        if self.image_encoder is None:
            raise RuntimeError(f"preset '{self.cfg.name}': {self.image_encoder_missing}")
        return self.image_encoder(image)

    def prologue(self, image: torch.Tensor | None, video_noise: torch.Tensor, token_ids: torch.Tensor | None = None,
                 *, text_features: torch.Tensor | None = None, z0: torch.Tensor | None = None) -> PrologueState:
        """Everything before block 1 for one frame.

        image [1, 3, H, W] in [-1, 1] (or its latent z0 [1, z, 1, h, w] when already encoded);
        video_noise [z, F_lat - 1, h, w] (the future latent frames); token_ids int64 [1, n] (or
        text_features [1, n, text_dim]). The first-frame tokens get t = 0, the rest t = cfg.noise.timestep.
        """
        if z0 is None:
            z0 = self.encode_image(image)
        if text_features is None:
            text_features = self.text_features(token_ids)
        latent = torch.cat([z0, video_noise.to(z0.dtype)[None]], dim=2)
        tokens, grid = self.backbone.patchify(latent)
        e, e0 = self.backbone.time_rows(self.cfg.noise.timestep)
        cos, sin = self.backbone.rope(grid)
        context = self.backbone.embed_text(text_features)
        return PrologueState(tokens=tokens, e=e, e0=e0, n_first=grid[1] * grid[2], context=context,
                             cos=cos, sin=sin, grid=grid)

    def run_segment(self, state: PrologueState, x: torch.Tensor, first_block: int, last_block: int) -> torch.Tensor:
        """Hidden state after first_block blocks -> after last_block blocks (1-based counts)."""
        return self.backbone.run_blocks(x, first_block, last_block, state.e0, state.n_first, state.context,
                                        state.cos, state.sin)
