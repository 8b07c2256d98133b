"""NAVSIM's "Ego Status MLP" baseline: a plain MLP from the ego state alone to the 8-pose trajectory.

Inputs are exactly what `models.planner.head_inputs` gives a trajectory head, without any camera or
backbone feature: ego_status [B, 8] (command one-hot, velocity_mps (2), acceleration_mps2 (2) of the current
frame) and history [B, 12] ((x_m, y_m, heading_rad) of the 4 history poses, oldest first). Output: the
trajectory [B, 8, 3] in metres / radians, current rear-axle frame. NAVSIM's agent
(`navsim/agents/ego_status_mlp_agent.py`) uses ego velocity, acceleration and command with a 2-hidden-layer
MLP (width 512) and an L1 loss on the 8 x 3 poses; we add the 4-frame history (the issue's definition)
and scale inputs and targets by fixed per-feature constants so one learning rate suits every unit.

It tells whether the camera and the world model add anything: a planner that scores below this MLP on
the same scenes has learned less than the ego state alone gives.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from models.config import EGO_MLP_INPUT_SCALE

INPUT_SCALE = EGO_MLP_INPUT_SCALE
"""Divisors of the 20 inputs (command, velocity_mps, acceleration_mps2, then 4 x (x_m, y_m, heading_rad))."""
TARGET_SCALE = (40.0, 5.0, 0.5)
"""Divisors of the predicted (x_m, y_m, heading_rad): the outputs are poses / TARGET_SCALE."""


@dataclass(frozen=True)
class EgoMLPConfig:
    hidden: int = 512
    steps: int = 3000
    batch: int = 256
    lr: float = 1e-3
    weight_decay: float = 1e-4
    seed: int = 0


class EgoStatusMLP(nn.Module):
    """ego_status [B, 8], history [B, 12] (and `extra` [B, extra] already-scaled inputs, the feature probe's
    scene features; 0 for the baseline) -> trajectory [B, 8, 3] (metres / radians)."""

    def __init__(self, hidden: int = 512, extra: int = 0):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(20 + extra, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(),
                                 nn.Linear(hidden, 24))
        self.register_buffer("in_scale", torch.tensor(INPUT_SCALE, dtype=torch.float32), persistent=False)
        self.register_buffer("out_scale", torch.tensor(TARGET_SCALE, dtype=torch.float32), persistent=False)

    def forward(self, ego_status: torch.Tensor, history: torch.Tensor, extra: torch.Tensor | None = None) -> torch.Tensor:
        x = torch.cat([ego_status, history], dim=-1) / self.in_scale
        if extra is not None:
            x = torch.cat([x, extra], dim=-1)
        return self.net(x).view(-1, 8, 3) * self.out_scale


def train_ego_mlp(ego_status: torch.Tensor, history: torch.Tensor, expert: torch.Tensor,
                  cfg: EgoMLPConfig, extra: torch.Tensor | None = None, extra_noise: float = 0.0) -> EgoStatusMLP:
    """L1 on the scaled poses, AdamW with cosine decay; deterministic per cfg.seed on one thread. `extra`
    [N, F]: more inputs per scene (models.feature_probe), with Gaussian noise of std `extra_noise` added in
    training, drawn from the same generator after each batch's indices."""
    gen = torch.Generator().manual_seed(cfg.seed)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(cfg.seed)
        model = EgoStatusMLP(cfg.hidden, 0 if extra is None else extra.shape[1])
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    scale = model.out_scale
    n = len(expert)
    for step in range(cfg.steps):
        for group in opt.param_groups:
            group["lr"] = cfg.lr * 0.5 * (1 + math.cos(math.pi * step / cfg.steps))
        idx = torch.randint(0, n, (min(cfg.batch, n),), generator=gen)
        more = None
        if extra is not None:
            more = extra[idx]
            if extra_noise:
                more = more + extra_noise * torch.randn(more.shape, generator=gen)
        loss = F.l1_loss(model(ego_status[idx], history[idx], more) / scale, expert[idx] / scale)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
    return model.eval()


def ego_inputs(scenes) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(ego_status [N, 8], history [N, 12], expert [N, 8, 3]) float32 tensors of scenes.Scene records."""
    from models.planner import head_inputs

    rows = [head_inputs(s.ego_history, s.command) for s in scenes]
    expert = np.stack([s.expert_trajectory for s in scenes]).astype(np.float32)
    return (torch.from_numpy(np.stack([r[0] for r in rows])), torch.from_numpy(np.stack([r[1] for r in rows])),
            torch.from_numpy(expert))


@torch.no_grad()
def install_prior(model, mlp: EgoStatusMLP) -> int:
    """Copy the trained baseline into the ego prior (`heads.N.ego_prior.*`) of every head of target
    "ego-mlp-residual"; returns how many heads received it (0 for other targets)."""
    heads = [h for h in model.heads if h.cfg.target == "ego-mlp-residual"]
    for head in heads:
        head.ego_prior.load_state_dict(mlp.state_dict())
    return len(heads)


@torch.no_grad()
def predict(model: EgoStatusMLP, scenes) -> np.ndarray:
    ego, hist, _ = ego_inputs(scenes)
    return model(ego, hist).numpy().astype(np.float32)


FORMAT = "adaptive-wam-ego-status-mlp"


def save_ego_mlp(model: EgoStatusMLP, path):
    """safetensors with metadata {"format": FORMAT, "hidden": str}; tensors net.0/2/4 weight and bias."""
    import os
    from pathlib import Path

    from safetensors.torch import save_file

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".partial")
    hidden = model.net[0].out_features
    save_file({k: v.contiguous() for k, v in model.state_dict().items()}, str(tmp),
              metadata={"format": FORMAT, "hidden": str(hidden)})
    os.replace(tmp, path)
    return path


def load_ego_mlp(path) -> EgoStatusMLP:
    """Refuses (ValueError naming the file) a foreign format or mismatching tensors."""
    from safetensors import safe_open
    from safetensors.torch import load_file

    with safe_open(str(path), framework="pt") as f:
        meta = f.metadata() or {}
    if meta.get("format") != FORMAT or not str(meta.get("hidden", "")).isdigit():
        raise ValueError(f"{path}: metadata format {meta.get('format')!r}, expected {FORMAT!r} with a hidden width")
    model = EgoStatusMLP(int(meta["hidden"]))
    try:
        model.load_state_dict(load_file(str(path)), strict=True)
    except RuntimeError as exc:
        raise ValueError(f"{path}: {exc}") from None
    return model.eval()
