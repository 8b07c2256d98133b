"""The reference planner: the paper's Algorithm 1 in PyTorch, the oracle the ONNX runtime must match.

One frame: text and image encoders, prologue, scorer image feature (once), then for each exit in order:
run only the backbone blocks not yet run (continuing the cached hidden state), decode one trajectory
with that exit's head, score it, keep the best so far, and stop by the rule of `select_adaptive`
(docs/contracts.md, "Algorithm 1"). All noise comes from the caller (`runtime.noise.draw_plan_noise`).
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
import torch

from models.gamma import q_value

MODES = ("adaptive", "fixed", "full", "trace")


def select_adaptive(qs: list[float], eta: float) -> tuple[int, int]:
    """Algorithm 1 on the Q values of the exits in order -> (stop_index, best_index), 0-based.

    best is replaced only by a strictly greater Q (ties keep the earlier exit); the planner stops at the
    first index whose best-so-far Q >= eta, or at the last index. Reads qs[0..stop_index] only, so it can
    run online. eta = 0 stops at the first exit; eta > 100 (or inf) runs all exits. Pure Python.
    """
    if len(qs) == 0:
        raise ValueError("select_adaptive needs at least one Q value")
    if math.isnan(eta):
        raise ValueError("eta is NaN")
    best = None
    for i, q in enumerate(qs):
        q = float(q)
        if math.isnan(q):
            raise ValueError(f"Q of exit index {i} is NaN")
        if best is None or q > float(qs[best]):
            best = i
        if float(qs[best]) >= eta or i == len(qs) - 1:
            return i, best
    raise AssertionError("unreachable")


def head_inputs(ego_history: np.ndarray, command: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """ego_history [4, 7] (x_m, y_m, heading_rad, vx_mps, vy_mps, ax_mps2, ay_mps2; current row last) and
    command one-hot [4] -> (ego_status [8] = command, velocity, acceleration of the current row,
    history [12] = (x, y, heading) of the 4 rows, oldest first), float32."""
    ego_history = np.asarray(ego_history, dtype=np.float32)
    command = np.asarray(command, dtype=np.float32)
    if ego_history.shape != (4, 7) or command.shape != (4,):
        raise ValueError(f"ego_history must be [4, 7] and command [4], got {ego_history.shape}, {command.shape}")
    ego_status = np.concatenate([command, ego_history[-1, 3:5], ego_history[-1, 5:7]])
    return ego_status.astype(np.float32), ego_history[:, :3].reshape(12).astype(np.float32)


@dataclass
class PlanInputs:
    backbone_image: torch.Tensor
    """RGB [1, 3, H, W] in [-1, 1] at the backbone camera size."""
    scorer_image: torch.Tensor
    """RGB [1, 3, h, w] ImageNet-normalised at the scorer size."""
    token_ids: torch.Tensor
    """Caption tokens int64 [1, n] (runtime.text.tokenize)."""
    ego_history: np.ndarray
    """[4, 7], docs/contracts.md frames."""
    command: np.ndarray
    """One-hot [4]: left, straight, right, unknown."""
    text_context: torch.Tensor | None = None
    """Text-encoder output [1, n, text_dim] to use instead of running the model's text encoder on
    token_ids (a bundle's text table for a preset whose encoder is external)."""


class Attempt(NamedTuple):
    exit: int
    trajectory: np.ndarray
    """[8, 3] float32, metres / radians."""
    components: np.ndarray
    """[6] float32, order nc, dac, ddc, ttc, ep, comf."""
    q: float


@dataclass
class PlanResult:
    trajectory: np.ndarray
    """[8, 3] float32 of the selected exit."""
    exit_block: int
    """Where computation stopped (the last attempted exit)."""
    selected_exit: int
    """Whose trajectory is returned."""
    attempts: list[Attempt]
    timings_ms: dict[str, float] = field(default_factory=dict)
    """Frame stages 'text', 'image_encoder', 'prologue', 'scorer_image', per attempted exit
    'segment@L', 'head@L', 'scorer_traj@L', and 'total'."""

    @property
    def q(self) -> float:
        return next(a.q for a in self.attempts if a.exit == self.selected_exit)


def _noise(noise: dict, key: str, shape: tuple[int, ...]) -> torch.Tensor:
    """One array of a `runtime.noise.draw_plan_noise` dict (keys 'video_noise', 'head_noise_init/<exit>',
    'head_noise_steps/<exit>'; models does not import runtime, the test suite checks the two agree)."""
    if key not in noise:
        raise ValueError(f"noise has no '{key}' (keys: {', '.join(sorted(noise))})")
    value = np.asarray(noise[key], dtype=np.float32)
    if value.shape != shape:
        raise ValueError(f"noise '{key}' has shape {value.shape}, expected {shape}")
    return torch.from_numpy(value)


def _exits_to_run(exits: tuple[int, ...], mode: str, exit: int | None) -> list[int]:
    if mode == "fixed":
        if exit not in exits:
            raise ValueError(f"fixed mode needs exit in {exits}, got {exit}")
        return [exit]
    if mode == "full":
        return [exits[-1]]
    return list(exits)


@torch.inference_mode()
def plan(model, inputs: PlanInputs, noise: dict, mode: str = "adaptive", eta: float | None = None,
         exit: int | None = None) -> PlanResult:
    """Plan one frame with an AdaptiveWAM.

    noise: `runtime.noise.draw_plan_noise` output: 'video_noise' [z, F_lat - 1, h, w],
    'head_noise_init/<exit>' [8, 3], 'head_noise_steps/<exit>' [5, 8, 3] (keyed by exit, so every mode uses
    the same noise for the same exit).
    mode: 'adaptive' (needs eta), 'fixed' (needs exit), 'full' (the last exit), 'trace' (every exit;
    returns the best of all, earliest on ties).
    """
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got '{mode}'")
    if mode == "adaptive" and eta is None:
        raise ValueError("adaptive mode needs eta")
    cfg = model.cfg
    exits = tuple(cfg.exits)
    to_run = _exits_to_run(exits, mode, exit)
    timings: dict[str, float] = {}
    clock = time.perf_counter
    start = clock()

    def lap(name: str, t0: float) -> float:
        now = clock()
        timings[name] = (now - t0) * 1e3
        return now

    t = clock()
    text = inputs.text_context if inputs.text_context is not None else model.text_features(inputs.token_ids)
    t = lap("text", t)
    z0 = model.encode_image(inputs.backbone_image)
    t = lap("image_encoder", t)
    z_h, z_w = cfg.camera.latent_hw
    video_noise = _noise(noise, "video_noise", (cfg.image_encoder.z_dim, cfg.camera.latent_frames - 1, z_h, z_w))
    state = model.prologue(None, video_noise, z0=z0, text_features=text)
    t = lap("prologue", t)
    feature = model.scorer.image_feature(inputs.scorer_image)
    t = lap("scorer_image", t)

    traj_shape = (cfg.head.horizon, cfg.head.action_dim)
    n_steps = len(cfg.head.ddim_timesteps)
    ego_np, hist_np = head_inputs(inputs.ego_history, inputs.command)
    ego_status, history = torch.from_numpy(ego_np)[None], torch.from_numpy(hist_np)[None]

    attempts: list[Attempt] = []
    x, done = state.tokens, 0
    for l in to_run:
        i = exits.index(l)
        t = clock()
        x = model.run_segment(state, x, done, l)
        done = l
        t = lap(f"segment@{l}", t)
        traj = model.heads[i].sample(x, ego_status, history,
                                     _noise(noise, f"head_noise_init/{l}", traj_shape)[None],
                                     _noise(noise, f"head_noise_steps/{l}", (n_steps, *traj_shape))[None])
        t = lap(f"head@{l}", t)
        comps = model.scorer.components(feature, traj)[0]
        q = float(q_value(comps, cfg.gamma))
        lap(f"scorer_traj@{l}", t)
        attempts.append(Attempt(l, traj[0].float().numpy().copy(), comps.float().numpy().copy(), q))
        if mode == "adaptive":
            _, best = select_adaptive([a.q for a in attempts], eta)
            if attempts[best].q >= eta:  # the same rule, online: stop here, skip the deeper blocks
                break
    stop, best = select_adaptive([a.q for a in attempts], eta if mode == "adaptive" else math.inf)
    timings["total"] = (clock() - start) * 1e3
    return PlanResult(trajectory=attempts[best].trajectory, exit_block=attempts[-1].exit,
                      selected_exit=attempts[best].exit, attempts=attempts, timings_ms=timings)
