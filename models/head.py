"""Trajectory head of one exit: projection P_l + ReCogDrive-style action DiT + 5-step DDIM sampler.

Key names follow the ReCogDrive small planner (`reference/recogdrive_head.md` §2), with `proj` in the slot
of its `feature_encoder`. Deterministic tables (the diffusion schedule, the RoPE frequencies) are
non-persistent buffers computed from the config, so the state dict holds learned weights only (the
reference stores `ddpm_*`, `ddim_*`, `rotary_embedder.inv_freq` and `eta.eta_logit`; we do not).

Shapes (B batch, L scene tokens, D backbone width, E = cfg.width, T = horizon = 8, A = action_dim = 3):
  scene tokens h [B, L, D] -> SceneCache (projected tokens [B, L, E], their mean [B, 1, E], per
  cross-attention block (k, v) [B, heads, L, E/heads]).
  ego_status [B, 8] = command one-hot (4), velocity_mps (2), acceleration_mps2 (2) of the current frame.
  history [B, 12] = (x_m, y_m, heading_rad) of the 4 history poses, oldest first (current pose last).
  trajectories [B, T, A] in metres / radians, current rear-axle frame; the DiT works on the min-max
  normalised values in [-1, 1] of the poses (cfg.target "absolute", ReCogDrive), of the poses minus the
  constant-velocity extrapolation of ego_status's velocity ("cv-residual"), or of the poses minus the plan of
  the head's frozen ego-status MLP (`ego_prior`, "ego-mlp-residual"), or of the poses minus the plan of its
  frozen camera-informed prior ("road-mlp-residual": `ego_prior` given `road_readout`'s estimate of the road
  ahead from h, models/road_prior.py). The sampler returns the plan
  after cfg.plan_fit (the tiny preset: its kinematic cubic fit, a fixed linear map inside the graph).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from models.config import HeadConfig

TIMESTEP_FREQ_DIM = 256
"""Width of the diffusers `Timesteps` sinusoid of the DiT's conditioning path (fixed in ReCogDrive)."""
RMS_EPS = 1e-6
"""RMSNorm epsilon of the action DiT (the reference leaves it unverified; diffusers-style default)."""
ROPE_THETA = 10000.0
EGO_PRIOR = "ego_prior."
"""Key prefix (inside a head) of the frozen ego-status MLP of targets "ego-mlp-residual" and "road-mlp-residual"."""
PRIOR_PARTS = (EGO_PRIOR, "road_readout.")
"""Key prefixes (inside a head) of the frozen prior networks: no stage trains them after they are installed."""


def is_prior_key(name: str) -> bool:
    """Whether a model or head key (e.g. "heads.2.road_readout.out.weight") belongs to a frozen prior."""
    return any(f".{part}" in f".{name}" for part in PRIOR_PARTS)


def least_squares_fit(times: np.ndarray, powers: tuple[int, ...]) -> np.ndarray:
    """[T, T] float64 projection onto span{t^p : p in powers} at times [T]: y_fit = P @ y (P @ P == P)."""
    basis = np.stack([times ** p for p in powers], axis=1)
    return basis @ np.linalg.pinv(basis)


# --------------------------------------------------------------------------------------------------------
# Diffusion schedule
# --------------------------------------------------------------------------------------------------------

def cosine_alphas_cumprod(train_steps: int, s: float = 0.008, max_beta: float = 0.999) -> np.ndarray:
    """iDDPM cosine schedule as ReCogDrive builds it: grid linspace(0, T+1, T+1) / (T+1), betas <= 0.999.

    Returns alpha-bar [T] in float64 (alpha-bar_0 = 0.99937, _20 = 0.88910, _80 = 0.08515 for T = 100).
    """
    steps = train_steps + 1
    grid = np.linspace(0.0, steps, steps)
    f = np.cos(((grid / steps) + s) / (1 + s) * math.pi * 0.5) ** 2
    f = f / f[0]
    betas = np.clip(1.0 - f[1:] / f[:-1], 0.0, max_beta)
    return np.cumprod(1.0 - betas)


@dataclass(frozen=True)
class DDIMStep:
    """Constants of one DDIM update from step t to the next visited step (alpha-bar 1.0 after the last)."""

    t: int
    abar: float
    abar_prev: float
    sigma: float
    std: float
    """Standard deviation of the added noise: 0 when eta == 0 (deterministic), else max(sigma, min std)."""


def ddim_steps(cfg: HeadConfig) -> tuple[DDIMStep, ...]:
    """The visited steps (cfg.ddim_timesteps, e.g. 80, 60, 40, 20, 0) with their float64 constants."""
    abar = cosine_alphas_cumprod(cfg.train_steps)
    ts = list(cfg.ddim_timesteps)
    out = []
    for i, t in enumerate(ts):
        a = float(abar[t])
        a_prev = float(abar[ts[i + 1]]) if i + 1 < len(ts) else 1.0
        sigma = cfg.ddim_eta * math.sqrt((1 - a_prev) / (1 - a) * (1 - a / a_prev))
        sigma = max(sigma, 1e-10)
        std = 0.0 if cfg.ddim_eta == 0 else max(sigma, cfg.min_sampling_std)
        out.append(DDIMStep(t=t, abar=a, abar_prev=a_prev, sigma=sigma, std=std))
    return tuple(out)


def ddim_update(x: torch.Tensor, eps: torch.Tensor, step: DDIMStep, noise: torch.Tensor | None,
                noise_clip: float) -> torch.Tensor:
    """One DDIM update in normalised space: x0 estimate clamped to [-1, 1], eps recomputed from it."""
    sa, s1a = math.sqrt(step.abar), math.sqrt(1 - step.abar)
    x0 = ((x - s1a * eps) / sa).clamp(-1.0, 1.0)
    eps = (x - sa * x0) / s1a
    mean = math.sqrt(step.abar_prev) * x0 + math.sqrt(max(0.0, 1 - step.abar_prev - step.sigma ** 2)) * eps
    if step.std == 0.0 or noise is None:
        return mean
    return mean + step.std * noise.clamp(-noise_clip, noise_clip)


# --------------------------------------------------------------------------------------------------------
# Building blocks
# --------------------------------------------------------------------------------------------------------

class Mlp(nn.Module):
    """timm `Mlp` with a norm layer: fc1 -> GELU (exact) -> LayerNorm -> fc2."""

    def __init__(self, in_dim: int, hidden: int, out_dim: int):
        super().__init__()
        self.fc1 = nn.Linear(in_dim, hidden)
        self.act = nn.GELU()
        self.norm = nn.LayerNorm(hidden)
        self.fc2 = nn.Linear(hidden, out_dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(self.norm(self.act(self.fc1(x))))


class RMSNorm(nn.Module):
    def __init__(self, dim: int, eps: float = RMS_EPS):
        super().__init__()
        self.eps = eps
        self.weight = nn.Parameter(torch.ones(dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * torch.rsqrt(x.pow(2).mean(-1, keepdim=True) + self.eps) * self.weight


def sin_first_embedding(t: torch.Tensor, dim: int) -> torch.Tensor:
    """ActionEncoder sinusoid: [sin, cos] with freq_j = exp(-ln(10000) j / (dim/2)). t [...] -> [..., dim]."""
    half = dim // 2
    freqs = torch.exp(-math.log(10000.0) * torch.arange(half, dtype=torch.float32, device=t.device) / half)
    args = t.float()[..., None] * freqs
    return torch.cat([torch.sin(args), torch.cos(args)], dim=-1)


def cos_first_embedding(t: torch.Tensor, dim: int = TIMESTEP_FREQ_DIM) -> torch.Tensor:
    """diffusers Timesteps(dim, flip_sin_to_cos=True, downscale_freq_shift=1): [cos, sin], /(dim/2 - 1)."""
    half = dim // 2
    freqs = torch.exp(-math.log(10000.0) * torch.arange(half, dtype=torch.float32, device=t.device) / (half - 1))
    args = t.float()[..., None] * freqs
    return torch.cat([torch.cos(args), torch.sin(args)], dim=-1)


class ActionEncoder(nn.Module):
    """Noisy normalised actions [B, T, A] and the integer step t [B] -> tokens [B, T, E]."""

    def __init__(self, action_dim: int, width: int):
        super().__init__()
        self.width = width
        self.fc1 = nn.Linear(action_dim, width)
        self.fc2 = nn.Linear(2 * width, width)
        self.fc3 = nn.Linear(width, width)

    def forward(self, actions: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        a = self.fc1(actions)
        tau = sin_first_embedding(t, self.width)[:, None, :].expand(-1, actions.shape[1], -1)
        return self.fc3(F.silu(self.fc2(torch.cat([a, tau], dim=-1))))


class TimestepEmbedding(nn.Module):
    """diffusers TimestepEmbedding: linear_1 -> SiLU -> linear_2."""

    def __init__(self, in_dim: int, width: int):
        super().__init__()
        self.linear_1 = nn.Linear(in_dim, width)
        self.linear_2 = nn.Linear(width, width)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.linear_2(F.silu(self.linear_1(x)))


class TimestepEncoder(nn.Module):
    def __init__(self, width: int):
        super().__init__()
        self.timestep_embedder = TimestepEmbedding(TIMESTEP_FREQ_DIM, width)

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        return self.timestep_embedder(cos_first_embedding(t, TIMESTEP_FREQ_DIM))


def rotate_half(x: torch.Tensor) -> torch.Tensor:
    x1, x2 = x.chunk(2, dim=-1)
    return torch.cat([-x2, x1], dim=-1)


def apply_rope(x: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
    """Rotate-half (Llama) RoPE. x [B, heads, T, d]; cos/sin [T, d]."""
    return x * cos + rotate_half(x) * sin


class Attention(nn.Module):
    """Multi-head attention with per-head q/k RMSNorm; RoPE on q always, on k only in self-attention."""

    def __init__(self, width: int, num_heads: int):
        super().__init__()
        self.num_heads = num_heads
        self.head_dim = width // num_heads
        self.to_q = nn.Linear(width, width)
        self.to_k = nn.Linear(width, width)
        self.to_v = nn.Linear(width, width)
        self.q_norm = RMSNorm(self.head_dim)
        self.k_norm = RMSNorm(self.head_dim)
        self.to_out = nn.ModuleList([nn.Linear(width, width), nn.Dropout(0.0)])

    def _heads(self, x: torch.Tensor) -> torch.Tensor:
        b, n, _ = x.shape
        return x.view(b, n, self.num_heads, self.head_dim).transpose(1, 2)

    def key_value(self, ctx: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Un-rotated keys (RMS-normed per head) and values of a context [B, n, E] -> [B, heads, n, d] each."""
        return self.k_norm(self._heads(self.to_k(ctx))), self._heads(self.to_v(ctx))

    def forward(self, x: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor,
                kv: tuple[torch.Tensor, torch.Tensor] | None = None) -> torch.Tensor:
        """Self-attention over x [B, T, E] when kv is None, else cross-attention to the cached (k, v)."""
        q = apply_rope(self.q_norm(self._heads(self.to_q(x))), cos, sin)
        if kv is None:
            k, v = self.key_value(x)
            k = apply_rope(k, cos, sin)
        else:
            k, v = kv
        out = F.scaled_dot_product_attention(q, k, v)
        b, _, n, _ = out.shape
        return self.to_out[0](out.transpose(1, 2).reshape(b, n, -1))


class SwiGLU(nn.Module):
    """w3(silu(y1) * y2) with (y1, y2) = chunk2(w12(y)); hidden width = E."""

    def __init__(self, width: int):
        super().__init__()
        self.w12 = nn.Linear(width, 2 * width)
        self.w3 = nn.Linear(width, width)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y1, y2 = self.w12(x).chunk(2, dim=-1)
        return self.w3(F.silu(y1) * y2)


def modulate(x: torch.Tensor, shift: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    return x * (1 + scale[:, None, :]) + shift[:, None, :]


class DiTBlock(nn.Module):
    """LightningDiT block: adaLN(c) -> attention (self or cross) -> adaLN -> SwiGLU, gated residuals."""

    def __init__(self, width: int, num_heads: int, cross: bool):
        super().__init__()
        self.cross = cross
        self.norm1 = RMSNorm(width)
        self.attn = Attention(width, num_heads)
        self.norm2 = RMSNorm(width)
        self.ffn = SwiGLU(width)
        self.adaLN_modulation = nn.Sequential(nn.SiLU(), nn.Linear(width, 6 * width))

    def forward(self, x: torch.Tensor, c: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor,
                kv: tuple[torch.Tensor, torch.Tensor] | None) -> torch.Tensor:
        shift_a, scale_a, gate_a, shift_f, scale_f, gate_f = self.adaLN_modulation(c).chunk(6, dim=-1)
        x = x + gate_a[:, None, :] * self.attn(modulate(self.norm1(x), shift_a, scale_a), cos, sin, kv)
        return x + gate_f[:, None, :] * self.ffn(modulate(self.norm2(x), shift_f, scale_f))


class FinalLayer(nn.Module):
    def __init__(self, width: int, out_dim: int):
        super().__init__()
        self.norm_final = RMSNorm(width)
        self.linear = nn.Linear(width, out_dim)
        self.modulation_proj = nn.Sequential(nn.SiLU(), nn.Linear(width, 2 * width))

    def forward(self, x: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        shift, scale = self.modulation_proj(c).chunk(2, dim=-1)
        return self.linear(modulate(self.norm_final(x), shift, scale))


class LightningDiT(nn.Module):
    """Interleaved blocks: even indices self-attention over the T action tokens, odd ones cross-attention."""

    def __init__(self, cfg: HeadConfig):
        super().__init__()
        self.timestep_encoder = TimestepEncoder(cfg.width)
        self.transformer_blocks = nn.ModuleList(
            DiTBlock(cfg.width, cfg.num_heads, cross=(i % 2 == 1)) for i in range(cfg.num_layers))
        self.final_layer = FinalLayer(cfg.width, cfg.dit_output_dim)


# --------------------------------------------------------------------------------------------------------
# The head
# --------------------------------------------------------------------------------------------------------

@dataclass
class SceneCache:
    """Everything of one exit's scene tokens that the DDIM steps reuse; built once by `encode_scene`."""

    tokens: torch.Tensor
    """Projected scene tokens [B, L, E]."""
    mean: torch.Tensor
    """Mean over all L tokens [B, 1, E] (the fusion input)."""
    kv: list[tuple[torch.Tensor, torch.Tensor]]
    """(k, v) [B, heads, L, d] of every cross-attention block, in block order."""


class TrajectoryHead(nn.Module):
    """P_l + action DiT of one exit. All noise is an explicit argument; nothing here draws random numbers."""

    def __init__(self, backbone_dim: int, cfg: HeadConfig, token_grid: tuple[int, int, int] | None = None):
        """token_grid (F, H, W) of the exit tokens: needed by target "road-mlp-residual" (its readout)."""
        super().__init__()
        if cfg.width % cfg.num_heads or (cfg.width // cfg.num_heads) % 2:
            raise ValueError(f"head width {cfg.width} must split into {cfg.num_heads} heads of even width")
        self.cfg = cfg
        E = cfg.width
        self.proj = nn.Linear(backbone_dim, E)
        self.his_traj_encoder = Mlp(cfg.history_frames * cfg.action_dim, cfg.mlp_hidden, E)
        self.ego_status_encoder = Mlp(cfg.ego_status_dim, cfg.mlp_hidden, E)
        self.action_encoder = ActionEncoder(cfg.action_dim, E)
        self.position_embedding = nn.Embedding(cfg.horizon, E)
        self.fusion_projector = nn.Linear(3 * E, E)
        self.model = LightningDiT(cfg)
        self.action_decoder = Mlp(cfg.dit_output_dim, cfg.mlp_hidden, cfg.action_dim)

        head_dim = E // cfg.num_heads
        inv_freq = ROPE_THETA ** (-torch.arange(0, head_dim, 2, dtype=torch.float64) / head_dim)
        angles = torch.arange(cfg.horizon, dtype=torch.float64)[:, None] * inv_freq
        angles = torch.cat([angles, angles], dim=-1)
        self.register_buffer("rope_cos", angles.cos().float(), persistent=False)
        self.register_buffer("rope_sin", angles.sin().float(), persistent=False)
        self.register_buffer("alphas_cumprod", torch.tensor(cosine_alphas_cumprod(cfg.train_steps),
                                                             dtype=torch.float32), persistent=False)
        box_min, box_range = cfg.target_box
        self.register_buffer("norm_min", torch.tensor(box_min, dtype=torch.float32), persistent=False)
        self.register_buffer("norm_range", torch.tensor(box_range, dtype=torch.float32), persistent=False)
        pose_times = torch.arange(1, cfg.horizon + 1, dtype=torch.float32) * cfg.pose_interval_s
        self.register_buffer("pose_times", pose_times, persistent=False)
        times = np.arange(1, cfg.horizon + 1, dtype=np.float64) * cfg.pose_interval_s
        self.register_buffer("fit_position", torch.tensor(least_squares_fit(times, (2, 3)), dtype=torch.float32),
                             persistent=False)
        self.register_buffer("fit_heading", torch.tensor(least_squares_fit(times, (1, 2, 3)), dtype=torch.float32),
                             persistent=False)
        self.register_buffer("ego_scale", torch.tensor(cfg.ego_status_scale, dtype=torch.float32), persistent=False)
        self.register_buffer("history_scale", torch.tensor(cfg.history_scale, dtype=torch.float32), persistent=False)
        self.steps = ddim_steps(cfg)
        self.initialize_weights()
        if cfg.target == "ego-mlp-residual":  # set by models.ego_mlp.install_prior, frozen from then on
            from models.ego_mlp import EgoStatusMLP
            with torch.random.fork_rng(devices=[]):  # the other weights draw what they draw without it
                self.ego_prior = EgoStatusMLP(cfg.prior_hidden)
        if cfg.target == "road-mlp-residual":  # set by models.road_prior.train_road_prior, frozen from then on
            from models.ego_mlp import EgoStatusMLP
            from models.road_prior import ROAD_ESTIMATE_DIM, RoadReadout
            if token_grid is None or math.prod(token_grid) < 1:
                raise ValueError('head target "road-mlp-residual" needs the exit token grid (F, H, W)')
            with torch.random.fork_rng(devices=[]):
                self.road_readout = RoadReadout(backbone_dim, token_grid, cfg.road_readout_channels)
                self.ego_prior = EgoStatusMLP(cfg.prior_hidden, extra=ROAD_ESTIMATE_DIM)

    def initialize_weights(self) -> None:
        """Xavier linears, N(0, 0.02) positions, zero adaLN / final modulation (DiT convention)."""
        for m in self.modules():
            if isinstance(m, nn.Linear):
                nn.init.xavier_uniform_(m.weight)
                nn.init.zeros_(m.bias)
        nn.init.normal_(self.position_embedding.weight, std=0.02)
        for block in self.model.transformer_blocks:
            nn.init.zeros_(block.adaLN_modulation[1].weight)
            nn.init.zeros_(block.adaLN_modulation[1].bias)
        nn.init.zeros_(self.model.final_layer.modulation_proj[1].weight)
        nn.init.zeros_(self.model.final_layer.modulation_proj[1].bias)

    # --- normalisation -----------------------------------------------------------------------------
    def prior(self, ego_status: torch.Tensor, history: torch.Tensor, h: torch.Tensor | None = None) -> torch.Tensor:
        """[B, T, A] the part of the trajectory the DiT does not denoise (metres / radians): zeros for target
        "absolute"; for "cv-residual" the constant-velocity poses (vx t_k, vy t_k, 0) of ego_status[:, 4:6]
        (m/s, current frame) at t_k = k * pose_interval_s; for "ego-mlp-residual" the plan of `ego_prior`
        from ego_status [B, 8] and history [B, 12]; for "road-mlp-residual" its plan given also
        `road_readout(h)`, the road estimate from the exit tokens h [B, L, D] (clean ones: no training noise)."""
        b = ego_status.shape[0]
        if self.cfg.target == "absolute":
            return ego_status.new_zeros(b, self.cfg.horizon, self.cfg.action_dim)
        if self.cfg.target == "ego-mlp-residual":
            return self.ego_prior(ego_status, history)
        if self.cfg.target == "road-mlp-residual":
            if h is None:
                raise ValueError('head target "road-mlp-residual": the prior needs the exit tokens h')
            return self.ego_prior(ego_status, history, self.road_readout(h))
        xy = ego_status[:, None, 4:6] * self.pose_times[None, :, None]
        return F.pad(xy, (0, self.cfg.action_dim - 2))

    def normalize(self, traj: torch.Tensor, ego_status: torch.Tensor, history: torch.Tensor,
                  h: torch.Tensor | None = None) -> torch.Tensor:
        """Metres/radians [B, T, 3] -> the DiT's space: (traj - prior) min-max mapped to [-1, 1] (not clamped)."""
        return 2 * (traj - self.prior(ego_status, history, h) - self.norm_min) / self.norm_range - 1

    def denormalize(self, x: torch.Tensor, ego_status: torch.Tensor, history: torch.Tensor,
                    h: torch.Tensor | None = None) -> torch.Tensor:
        return (x + 1) / 2 * self.norm_range + self.norm_min + self.prior(ego_status, history, h)

    def fit_plan(self, traj: torch.Tensor, ego_status: torch.Tensor) -> torch.Tensor:
        """cfg.plan_fit of a plan [B, T, 3] in metres/radians: itself ("none"), or for "kinematic-cubic" the
        least-squares fit of (x, y) - v t by {t^2, t^3} plus v t, v = ego_status[:, 4:6], and of the heading
        by {t, t^2, t^3}."""
        if self.cfg.plan_fit == "none":
            return traj
        cv = ego_status[:, None, 4:6] * self.pose_times[None, :, None]
        xy = cv + torch.matmul(self.fit_position, traj[..., :2] - cv)
        return torch.cat([xy, torch.matmul(self.fit_heading, traj[..., 2:])], dim=-1)

    def plan(self, x: torch.Tensor, ego_status: torch.Tensor, history: torch.Tensor,
             h: torch.Tensor | None = None) -> torch.Tensor:
        """The plan [B, T, 3] (metres/radians) of a final denoised state x [B, T, 3]: clamped to the box,
        denormalised (h: the exit tokens, for the prior of "road-mlp-residual"), then fitted (cfg.plan_fit)."""
        return self.fit_plan(self.denormalize(x.clamp(-1.0, 1.0), ego_status, history, h), ego_status)

    # --- conditioning ------------------------------------------------------------------------------
    def encode_scene(self, h: torch.Tensor) -> SceneCache:
        """Exit hidden tokens [B, L, D] -> SceneCache; the cross-attention K/V are computed here, once."""
        tokens = self.proj(h)
        kv = [block.attn.key_value(tokens) for block in self.model.transformer_blocks if block.cross]
        return SceneCache(tokens=tokens, mean=tokens.mean(dim=1, keepdim=True), kv=kv)

    def _dit(self, x_t: torch.Tensor, t: torch.Tensor, scene: SceneCache, ego_emb: torch.Tensor,
             his_emb: torch.Tensor) -> torch.Tensor:
        """The raw DiT output [B, T, A] (eps or x0, cfg.prediction) from the embedded ego state and history."""
        T = x_t.shape[1]
        act = self.action_encoder(x_t, t) + self.position_embedding.weight[:T]
        fused = torch.cat([his_emb[:, None, :].expand(-1, T, -1), scene.mean.expand(-1, T, -1), act], dim=-1)
        x = self.fusion_projector(fused)
        c = self.model.timestep_encoder(t) + ego_emb
        cos, sin = self.rope_cos[:T], self.rope_sin[:T]
        cross_kv = iter(scene.kv)
        for block in self.model.transformer_blocks:
            x = block(x, c, cos, sin, next(cross_kv) if block.cross else None)
        return self.action_decoder(self.model.final_layer(x, c))

    def embed_state(self, ego_status: torch.Tensor, history: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(ego embedding [B, E], history embedding [B, E]) of ego_status [B, 8] and history [B, 12], each
        divided by its cfg scale first."""
        return self.ego_status_encoder(ego_status / self.ego_scale), self.his_traj_encoder(history / self.history_scale)

    def dit_output(self, x_t: torch.Tensor, t: torch.Tensor, scene: SceneCache, ego_status: torch.Tensor,
                   history: torch.Tensor) -> torch.Tensor:
        """The raw DiT output [B, T, A] for normalised noisy actions x_t at int64 steps t [B]."""
        return self._dit(x_t, t, scene, *self.embed_state(ego_status, history))

    def denoise_step(self, x_t: torch.Tensor, t: torch.Tensor | int, scene: SceneCache,
                     ego_status: torch.Tensor, history: torch.Tensor) -> torch.Tensor:
        """Predicted epsilon [B, T, A] for normalised noisy actions x_t [B, T, A] at integer step t."""
        t = self._step_tensor(t, x_t)
        return self.as_eps(x_t, self.dit_output(x_t, t, scene, ego_status, history), t)

    def as_eps(self, x_t: torch.Tensor, out: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """The DiT output [B, T, A] as eps: itself for prediction "eps"; for "sample" (out = x0 estimate)
        eps = (x_t - sqrt(abar_t) x0) / sqrt(1 - abar_t)."""
        if self.cfg.prediction == "eps":
            return out
        abar = self.alphas_cumprod[t][:, None, None]
        return (x_t - abar.sqrt() * out) / (1 - abar).sqrt()

    @staticmethod
    def _step_tensor(t: torch.Tensor | int, x_t: torch.Tensor) -> torch.Tensor:
        if isinstance(t, torch.Tensor) and t.dim() == 1:
            return t.to(x_t.device)
        return torch.full((x_t.shape[0],), int(t), dtype=torch.int64, device=x_t.device)

    # --- sampling and training ---------------------------------------------------------------------
    def start_state(self, noise_init: torch.Tensor) -> torch.Tensor:
        """The DDIM start x_T [B, T, A] of a standard normal draw noise_init [B, T, A]: cfg.start_noise_scale
        times it (`sample` and GRPO's rollouts both start here)."""
        return self.cfg.start_noise_scale * noise_init

    def sample(self, h: torch.Tensor, ego_status: torch.Tensor, history: torch.Tensor,
               noise_init: torch.Tensor, noise_steps: torch.Tensor) -> torch.Tensor:
        """One trajectory per sample [B, T, A] in metres/radians.

        h [B, L, D]; ego_status [B, 8]; history [B, 12]; noise_init [B, T, A] ~ N(0, I) (the start, times
        cfg.start_noise_scale);
        noise_steps [B, n_steps, T, A] ~ N(0, I), clamped to +-noise_clip and used only when ddim_eta > 0.
        Traceable as one graph: the step loop is over the fixed config steps, no value-dependent branches.
        """
        scene = self.encode_scene(h)
        ego_emb, his_emb = self.embed_state(ego_status, history)
        x = self.start_state(noise_init)
        for i, step in enumerate(self.steps):
            t = torch.full((x.shape[0],), step.t, dtype=torch.int64, device=x.device)
            eps = self.as_eps(x, self._dit(x, t, scene, ego_emb, his_emb), t)
            x = ddim_update(x, eps, step, noise_steps[:, i], self.cfg.noise_clip)
        return self.plan(x, ego_status, history, h)

    def training_loss(self, h: torch.Tensor, ego_status: torch.Tensor, history: torch.Tensor,
                      target: torch.Tensor, t: torch.Tensor, noise: torch.Tensor,
                      prior_h: torch.Tensor | None = None) -> torch.Tensor:
        """MSE of the DiT output against eps (prediction "eps") or the normalised target x0 ("sample").
        target [B, T, A] metres/radians; t int64 [B] in [0, train_steps); noise [B, T, A] ~ N(0, I).
        x_t = sqrt(abar_t) x0 + sqrt(1 - abar_t) noise with x0 the normalised target (`normalize`: minus
        the prior of cfg.target). prior_h: the tokens the prior reads when h carries training noise (the
        clean ones, as at test time); default h."""
        abar = self.alphas_cumprod[t][:, None, None]
        x0 = self.normalize(target, ego_status, history, h if prior_h is None else prior_h)
        x_t = abar.sqrt() * x0 + (1 - abar).sqrt() * noise
        out = self.dit_output(x_t, self._step_tensor(t, x_t), self.encode_scene(h), ego_status, history)
        return F.mse_loss(out, noise if self.cfg.prediction == "eps" else x0)
