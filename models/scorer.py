"""Trajectory-quality scorer: a DINOv2 ViT image encoder plus a trajectory MLP and six component heads.

`DinoV2Encoder` has the `dinov2_vits14` state-dict keys and order (`reference/dinov2_small.md` §2) and the
hub forward (pre-norm blocks with LayerScale, exact GELU, final LayerNorm). Its positional embedding is
interpolated ONCE for the fixed scorer resolution by the hub rule (bicubic, no antialias, scale factor
(grid + interpolate_offset) / native_grid), so an exported image graph contains no Resize.

Image feature (the choice, documented): concat[normed CLS token, mean of the normed patch tokens], width
2 * embed_dim, the input of DINOv2's own linear evaluation heads (twice that, two encoders side by side, in
the blend EP form). The image part runs once per frame; the
trajectory part is cheap and batched over candidate trajectories.
"""
from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from models.config import COMPONENTS, AWAMConfig, ScorerConfig

EP_INDEX = COMPONENTS.index("ep")
PROGRESS_THRESHOLD_M = 5.0
"""NAVSIM's EP threshold (scorer v1.1 L49; scenes.evaluator.PROGRESS_THRESHOLD_M): EP is 1 where the best
progress is at most this."""
REFERENCE_SCALE_M = 10.0
"""The ratio-form EP head's output unit: metres of reference progress per unit (models.config ep_form)."""


class LayerScale(nn.Module):
    def __init__(self, dim: int, init_values: float = 1.0):
        super().__init__()
        self.gamma = nn.Parameter(torch.full((dim,), init_values))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.gamma


class PatchEmbed(nn.Module):
    def __init__(self, patch: int, dim: int):
        super().__init__()
        self.proj = nn.Conv2d(3, dim, kernel_size=patch, stride=patch)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """[B, 3, H, W] -> [B, (H/p)(W/p), dim], row-major over the patch grid."""
        return self.proj(x).flatten(2).transpose(1, 2)


class ViTAttention(nn.Module):
    """qkv rows are [q | k | v], each split into contiguous heads; SDPA with the default 1/sqrt(d) scale."""

    def __init__(self, dim: int, num_heads: int):
        super().__init__()
        self.num_heads = num_heads
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, n, c = x.shape
        q, k, v = self.qkv(x).reshape(b, n, 3, self.num_heads, c // self.num_heads).permute(2, 0, 3, 1, 4)
        out = F.scaled_dot_product_attention(q, k, v)
        return self.proj(out.transpose(1, 2).reshape(b, n, c))


class ViTMlp(nn.Module):
    def __init__(self, dim: int, hidden: int):
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(self.act(self.fc1(x)))


class ViTBlock(nn.Module):
    def __init__(self, cfg: ScorerConfig):
        super().__init__()
        d = cfg.embed_dim
        self.norm1 = nn.LayerNorm(d, eps=cfg.eps)
        self.attn = ViTAttention(d, cfg.num_heads)
        self.ls1 = LayerScale(d)
        self.norm2 = nn.LayerNorm(d, eps=cfg.eps)
        self.mlp = ViTMlp(d, d * cfg.mlp_ratio)
        self.ls2 = LayerScale(d)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.ls1(self.attn(self.norm1(x)))
        return x + self.ls2(self.mlp(self.norm2(x)))


class DinoV2Encoder(nn.Module):
    """DINOv2 ViT at the fixed input size cfg.height x cfg.width (ImageNet-normalised RGB)."""

    def __init__(self, cfg: ScorerConfig):
        super().__init__()
        if cfg.width % cfg.patch or cfg.height % cfg.patch:
            raise ValueError(f"scorer input {cfg.width}x{cfg.height} must be a multiple of the patch {cfg.patch}")
        self.cfg = cfg
        d = cfg.embed_dim
        # Parameters registered before submodules: state-dict order cls_token, pos_embed, mask_token, ...
        self.cls_token = nn.Parameter(torch.zeros(1, 1, d))
        self.pos_embed = nn.Parameter(torch.zeros(1, 1 + cfg.native_grid ** 2, d))
        self.mask_token = nn.Parameter(torch.zeros(1, d))
        self.patch_embed = PatchEmbed(cfg.patch, d)
        self.blocks = nn.ModuleList(ViTBlock(cfg) for _ in range(cfg.depth))
        self.norm = nn.LayerNorm(d, eps=cfg.eps)
        self.initialize_weights()

    def initialize_weights(self) -> None:
        """Hub init: trunc-normal(0.02) pos_embed and linears, N(0, 1e-6) cls_token, zero biases."""
        nn.init.trunc_normal_(self.pos_embed, std=0.02)
        nn.init.normal_(self.cls_token, std=1e-6)
        for m in self.modules():
            if isinstance(m, nn.Linear):
                nn.init.trunc_normal_(m.weight, std=0.02)
                nn.init.zeros_(m.bias)

    @property
    def grid(self) -> tuple[int, int]:
        """Patch rows and columns of the fixed input."""
        return self.cfg.height // self.cfg.patch, self.cfg.width // self.cfg.patch

    def fixed_pos_embed(self) -> torch.Tensor:
        """pos_embed [1, 1 + rows*cols, d] for the fixed input, by the hub's interpolate_pos_encoding rule.

        Unchanged when the grid is the native square; otherwise the native patch rows are resized bicubically
        (fp32, no antialias) with scale_factor ((rows + offset) / M, (cols + offset) / M), or size= (rows, cols)
        when interpolate_offset is 0.
        """
        rows, cols = self.grid
        M = self.cfg.native_grid
        if rows * cols == M * M and rows == cols:
            return self.pos_embed
        pos = self.pos_embed.float()
        d = pos.shape[-1]
        patch_pos = pos[:, 1:].reshape(1, M, M, d).permute(0, 3, 1, 2)
        offset = self.cfg.interpolate_offset
        if offset:
            kwargs = {"scale_factor": ((rows + offset) / M, (cols + offset) / M)}
        else:
            kwargs = {"size": (rows, cols)}
        patch_pos = F.interpolate(patch_pos, mode="bicubic", antialias=False, **kwargs)
        if tuple(patch_pos.shape[-2:]) != (rows, cols):
            raise ValueError(f"interpolated grid {tuple(patch_pos.shape[-2:])} != {(rows, cols)}")
        patch_pos = patch_pos.permute(0, 2, 3, 1).reshape(1, rows * cols, d)
        return torch.cat([pos[:, :1], patch_pos], dim=1).to(self.pos_embed.dtype)

    def forward_tokens(self, image: torch.Tensor, pos_embed: torch.Tensor | None = None) -> torch.Tensor:
        """Normed tokens [B, 1 + rows*cols, d] (CLS first) of images [B, 3, height, width]."""
        if tuple(image.shape[-2:]) != (self.cfg.height, self.cfg.width):
            raise ValueError(f"scorer image must be {self.cfg.height}x{self.cfg.width} (HxW), got "
                             f"{tuple(image.shape[-2:])}")
        x = self.patch_embed(image)
        x = torch.cat([self.cls_token.expand(x.shape[0], -1, -1), x], dim=1)
        x = x + (self.fixed_pos_embed() if pos_embed is None else pos_embed)
        for block in self.blocks:
            x = block(x)
        return self.norm(x)

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        """The hub's forward(): the normed CLS token [B, d]."""
        return self.forward_tokens(image)[:, 0]


def pooled_feature(tokens: torch.Tensor) -> torch.Tensor:
    """Normed tokens [B, 1 + P, d] -> the image feature [B, 2d] = [CLS, mean patch token]."""
    return torch.cat([tokens[:, 0], tokens[:, 1:].mean(dim=1)], dim=-1)


def trajectory_mlp(cfg: AWAMConfig) -> nn.Sequential:
    """The normalised, flattened plan [.., horizon * action_dim] -> its embedding [.., traj_hidden]."""
    sc, hc = cfg.scorer, cfg.head
    return nn.Sequential(nn.Linear(hc.horizon * hc.action_dim, sc.traj_hidden), nn.GELU(),
                         nn.Linear(sc.traj_hidden, sc.traj_hidden))


def component_head(cfg: AWAMConfig) -> nn.Sequential:
    """concat[image feature, plan embedding] [.., 2 embed_dim + traj_hidden] -> one output [.., 1]."""
    sc = cfg.scorer
    return nn.Sequential(nn.Linear(2 * sc.embed_dim + sc.traj_hidden, sc.head_hidden), nn.GELU(),
                         nn.Linear(sc.head_hidden, 1))


class RatioEPBranch(nn.Module):
    """The blend form's ratio reading of EP: a ratio-form scorer's image encoder, trajectory MLP and EP head,
    with its keys encoder.*, traj_mlp.* and ep_head.* (that scorer's encoder.*, traj_mlp.*, heads.ep.*)."""

    def __init__(self, cfg: AWAMConfig):
        super().__init__()
        self.encoder = DinoV2Encoder(cfg.scorer)
        self.traj_mlp = trajectory_mlp(cfg)
        self.ep_head = component_head(cfg)

    def ep_output(self, feature: torch.Tensor, normed_plans: torch.Tensor) -> torch.Tensor:
        """The EP head's output [B, N] (ratio form: reference progress in REFERENCE_SCALE_M units over the
        plan's own T v) for this branch's image feature [B, 2 embed_dim] and normalised plans [B, N, 24]."""
        n = normed_plans.shape[1]
        joint = torch.cat([feature[:, None, :].expand(-1, n, -1), self.traj_mlp(normed_plans)], dim=-1)
        return self.ep_head(joint)[..., 0]


BLEND_RATIO_WEIGHT = 0.5
"""The blend form's weight on the ratio reading of EP (1 minus it on the logit reading): the plain mean, the
rule fixed before its gate on selection val 0-299 (models/default/experiments.md); a sweep of 0.25-1.0 after
the adoption found no better weight ("The blend's weight on the ratio reading")."""


class TrajectoryScorer(nn.Module):
    """S_phi(I, tau) -> six component logits (order models.config.COMPONENTS); no ego state or command.

    The trajectory [8, 3] (metres/radians) is min-max normalised with the head's NAVSIM statistics,
    flattened to 24 values and embedded by a two-layer MLP; each component has its own two-layer head on
    concat[image feature, trajectory embedding].

    With `scorer.ep_form == "ratio"` the EP head's output o is not a logit: it reads the reference's
    progress ref = T v + REFERENCE_SCALE_M o (m), v = x_1 / dt the plan's start speed from its first pose
    and T the horizon (s), and EP = min(1, max(x_T, 0) / ref) where ref > PROGRESS_THRESHOLD_M, else 1
    (NAVSIM's ratio with the plan's forward progress x_T, its last pose's x, for the route progress).

    With `scorer.ep_form == "blend"` EP is (1 - w) sigmoid(o) + w ratio EP (w = BLEND_RATIO_WEIGHT), the
    ratio EP read from `ratio_branch` (its own encoder, trajectory MLP and EP head); the image feature is
    [this encoder's feature, the branch encoder's feature], width `image_feature_dim` = 2 x `feature_dim`.
    """

    def __init__(self, cfg: AWAMConfig):
        super().__init__()
        sc, hc = cfg.scorer, cfg.head
        self.encoder = DinoV2Encoder(sc)
        self.feature_dim = 2 * sc.embed_dim
        self.traj_mlp = trajectory_mlp(cfg)
        self.heads = nn.ModuleDict({name: component_head(cfg) for name in COMPONENTS})
        self.ep_form = sc.ep_form
        if self.ep_form == "blend":  # built last: every other random-init tensor is the logit form's
            self.ratio_branch = RatioEPBranch(cfg)
        self.image_feature_dim = self.feature_dim * len(self.image_encoders())
        self.register_buffer("norm_min", torch.tensor(hc.norm_min, dtype=torch.float32), persistent=False)
        self.register_buffer("norm_range", torch.tensor(hc.norm_range, dtype=torch.float32), persistent=False)
        self.pose_interval_s = hc.pose_interval_s
        self.horizon_s = hc.horizon * hc.pose_interval_s

    def image_encoders(self) -> list[DinoV2Encoder]:
        """The encoders whose features the image feature holds, in order (two in the blend form)."""
        return [self.encoder] + ([self.ratio_branch.encoder] if self.ep_form == "blend" else [])

    def image_feature(self, image: torch.Tensor, pos_embeds=None) -> torch.Tensor:
        """ImageNet-normalised RGB [B, 3, height, width] -> [B, image_feature_dim]: per encoder [CLS, mean
        patch token]. `pos_embeds`: one fixed positional embedding per encoder (the export), else each
        encoder's own interpolation."""
        encoders = self.image_encoders()
        pos_embeds = [None] * len(encoders) if pos_embeds is None else list(pos_embeds)
        return torch.cat([pooled_feature(encoder.forward_tokens(image, pos))
                          for encoder, pos in zip(encoders, pos_embeds, strict=True)], dim=-1)

    def normed_plans(self, traj: torch.Tensor) -> torch.Tensor:
        """Plans [B, N, 8, 3] -> min-max normalised and flattened [B, N, 24]."""
        return (2 * (traj - self.norm_min) / self.norm_range - 1).flatten(-2)

    def _check(self, feature: torch.Tensor, traj: torch.Tensor) -> None:
        if (traj.dim() != 4 or feature.dim() != 2 or feature.shape[0] != traj.shape[0]
                or feature.shape[1] != self.image_feature_dim):
            raise ValueError(f"scorer: feature {tuple(feature.shape)} and traj {tuple(traj.shape)} must be "
                             f"[B, {self.image_feature_dim}] and [B, N, 8, 3]")

    def score_logits(self, feature: torch.Tensor, traj: torch.Tensor) -> torch.Tensor:
        """Logits [.., 6] for feature [B, F] and traj [B, N, 8, 3], or feature [1, F] / [F] and traj [N, 8, 3]
        (F = image_feature_dim; the heads read this encoder's part, the first feature_dim columns)."""
        if traj.dim() == 3:
            return self.score_logits(feature.reshape(1, -1), traj[None])[0]
        self._check(feature, traj)
        return self._logits(feature, self.normed_plans(traj))

    def _logits(self, feature: torch.Tensor, normed_plans: torch.Tensor) -> torch.Tensor:
        """`score_logits` of checked inputs, the plans already normalised [B, N, 24]."""
        n = normed_plans.shape[1]
        own = feature[:, :self.feature_dim]
        joint = torch.cat([own[:, None, :].expand(-1, n, -1), self.traj_mlp(normed_plans)], dim=-1)
        return torch.cat([head(joint) for head in self.heads.values()], dim=-1)

    def reference_progress(self, ep_output: torch.Tensor, traj: torch.Tensor) -> torch.Tensor:
        """Ratio form: the reference's progress [...] (m) from the EP head's output [...] and the plans
        [..., 8, 3] it scored."""
        start_speed = traj[..., 0, 0] / self.pose_interval_s
        return self.horizon_s * start_speed + REFERENCE_SCALE_M * ep_output

    def ratio_ep(self, reference_m: torch.Tensor, traj: torch.Tensor) -> torch.Tensor:
        """EP [...] in [0, 1] of plans [..., 8, 3] against the reference's progress [...] (m)."""
        progress = traj[..., -1, 0].clamp_min(0.0)
        ratio = (progress / reference_m.clamp_min(PROGRESS_THRESHOLD_M)).clamp_max(1.0)
        return torch.where(reference_m > PROGRESS_THRESHOLD_M, ratio, torch.ones_like(ratio))

    @torch.no_grad()
    def restart_ep_head(self) -> None:
        """Zero the EP head's output layer: in the ratio form it then reads ref = T v (the plan's own start
        speed held over the horizon), the start of a refit that changes the form."""
        self.heads["ep"][-1].weight.zero_()
        self.heads["ep"][-1].bias.zero_()

    def components(self, feature: torch.Tensor, traj: torch.Tensor) -> torch.Tensor:
        """Predicted nc, dac, ddc, ttc, ep, comf in [0, 1]: sigmoid(score_logits), the EP slot read by
        `ratio_ep` in the ratio form and blended with the branch's ratio EP in the blend form. Shapes as
        `score_logits`."""
        if traj.dim() == 3:
            return self.components(feature.reshape(1, -1), traj[None])[0]
        self._check(feature, traj)
        normed = self.normed_plans(traj)  # once: the blend's branch reads it too (the scorer_traj graph)
        out = self._logits(feature, normed)
        probs = torch.sigmoid(out)
        if self.ep_form == "logit":
            return probs
        if self.ep_form == "ratio":
            ep = self.ratio_ep(self.reference_progress(out[..., EP_INDEX], traj), traj)
        else:
            branch = self.ratio_branch.ep_output(feature[:, self.feature_dim:], normed)
            ratio = self.ratio_ep(self.reference_progress(branch, traj), traj)
            ep = (1 - BLEND_RATIO_WEIGHT) * probs[..., EP_INDEX] + BLEND_RATIO_WEIGHT * ratio
        return torch.cat([probs[..., :EP_INDEX], ep[..., None], probs[..., EP_INDEX + 1:]], dim=-1)


def count_params(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())

