"""Planner-only GRPO (the paper's appendix, "Single-trajectory planner optimization" and the GRPO paragraph;
ReCogDrive's DiffGRPO as `reference/recogdrive_head.md` §8 reads it).

One complete 5-step stochastic DDIM chain is one composite action; the evaluator scores its trajectory.
Per training step and exit head, for every scene of the batch:

- G = 8 chains are sampled from the current head (DDIM eta = 1, added-noise std >= 0.04, noise clipped to
  +-5, x0 estimate clamped to [-1, 1]);
- reward r = NC * DAC * (10 EP + 5 TTC + 2 Comf + 0 DDC) / 17 from `scenes.evaluator` (the RL weights, not
  the 5/5/2 evaluation weights);
- advantage A = (r - mean_G r) / (std_G r + 1e-8) within the scene's group;
- per denoising step k (0 = the noisiest), log p = Normal(mean_theta(x_k), max(std_k, 0.1)).log_prob(x_{k+1}),
  clamped to [-5, 2] per element and averaged over the 8 x 3 elements;
- policy loss = -mean_{chains, k}(gamma^(K-1-k) * A * log p_k) with gamma = 0.6 (REINFORCE, no ratio: one
  update per batch of chains, where PPO-clip has the same gradient);
- behaviour cloning: a frozen copy of the imitation head samples one chain per scene; bc = -mean log p of
  that chain under the current head; loss = policy + 0.1 * bc.

Trained: each head's action DiT (`heads.N.*` except `heads.N.proj.*`); the backbone features, the
projection and the scorer are frozen. AdamW 1e-4, betas (0.9, 0.95), weight decay 1e-4, cosine to 0
without warm-up, gradient clip 1.0. All random draws come from one seeded torch.Generator.
"""
from __future__ import annotations

import copy
import dataclasses
import math
from dataclasses import dataclass
from typing import Callable

import numpy as np
import torch

from models.head import PRIOR_PARTS, DDIMStep, TrajectoryHead, ddim_steps, ddim_update

FROZEN_HEAD_PARTS = ("proj.", *PRIOR_PARTS)
"""Head parameters RL leaves as they are: the feature projection and the prior networks."""

REWARD_WEIGHTS = {"ep": 10.0, "ttc": 5.0, "comf": 2.0, "ddc": 0.0}
"""RL reward weights (paper appendix; ReCogDrive `PDMScorerConfig(progress_weight=10, ttc_weight=5,
comfortable_weight=2)`), applied inside the multiplicative NC * DAC."""
ROLLOUT_MIN_STD = 0.04
ROLLOUT_NOISE_CLIP = 5.0
LOGPROB_MIN_STD = 0.1
LOGPROB_CLAMP = (-5.0, 2.0)


@dataclass(frozen=True)
class GRPOConfig:
    steps: int = 200
    scenes_per_step: int = 4
    """Scenes per update; each contributes one group (global batch 4 x 8 = 32 chains, the paper's)."""
    group: int = 8
    gamma: float = 0.6
    bc_weight: float = 0.1
    lr: float = 1e-4
    betas: tuple[float, float] = (0.9, 0.95)
    weight_decay: float = 1e-4
    grad_clip: float = 1.0
    rollout_eta: float = 1.0
    seed: int = 0


def reward(components: np.ndarray) -> np.ndarray:
    """components [..., 6] (nc, dac, ddc, ttc, ep, comf) -> RL reward [...] in [0, 1]."""
    nc, dac, ddc, ttc, ep, comf = (components[..., i] for i in range(6))
    w = REWARD_WEIGHTS
    weighted = w["ep"] * ep + w["ttc"] * ttc + w["comf"] * comf + w["ddc"] * ddc
    return nc * dac * weighted / sum(w.values())


def group_advantages(rewards: torch.Tensor, eps: float = 1e-8, flat: float = 1e-6) -> torch.Tensor:
    """rewards [B, G] -> (r - mean) / (std + eps) per row (population std), in float64. A group whose rewards
    are all equal (std < flat) gets advantage 0: in float32 the mean of eight equal rewards is off by an
    ulp, and dividing that by 1e-8 would turn a no-information group into a +-0.9 advantage."""
    r = rewards.double()
    centred = r - r.mean(dim=1, keepdim=True)
    std = r.std(dim=1, unbiased=False, keepdim=True)
    return torch.where(std < flat, torch.zeros_like(r), centred / (std + eps)).to(rewards.dtype)


def rollout_steps(head: TrajectoryHead, eta: float) -> tuple[DDIMStep, ...]:
    """The head's visited steps with DDIM eta and the rollout minimum std."""
    return ddim_steps(dataclasses.replace(head.cfg, ddim_eta=eta, min_sampling_std=ROLLOUT_MIN_STD))


def sample_chain(head: TrajectoryHead, h, ego_status, history, steps, gen: torch.Generator) -> torch.Tensor:
    """Stochastic chains [B, K + 1, T, A] in normalised space (x_0 = the start, `TrajectoryHead.start_state`
    of an N(0, I) draw, as in `TrajectoryHead.sample`; x_K = the sample)."""
    b = h.shape[0]
    cfg = head.cfg
    scene = head.encode_scene(h)
    x = head.start_state(torch.randn(b, cfg.horizon, cfg.action_dim, generator=gen))
    chain = [x]
    for step in steps:
        eps = head.denoise_step(x, step.t, scene, ego_status, history)
        noise = torch.randn(x.shape, generator=gen)
        x = ddim_update(x, eps, step, noise, ROLLOUT_NOISE_CLIP)
        chain.append(x)
    return torch.stack(chain, dim=1)


def chain_log_prob(head: TrajectoryHead, h, ego_status, history, chain: torch.Tensor, steps) -> torch.Tensor:
    """[B, K]: per step, the clamped mean element log-prob of x_{k+1} under N(mean_theta(x_k), max(std_k, 0.1))."""
    scene = head.encode_scene(h)
    out = []
    for k, step in enumerate(steps):
        x = chain[:, k]
        eps = head.denoise_step(x, step.t, scene, ego_status, history)
        mean = ddim_update(x, eps, step, None, ROLLOUT_NOISE_CLIP)
        std = max(step.std, LOGPROB_MIN_STD)
        logp = -((chain[:, k + 1] - mean) ** 2) / (2 * std * std) - math.log(std) - 0.5 * math.log(2 * math.pi)
        out.append(logp.clamp(*LOGPROB_CLAMP).mean(dim=(1, 2)))
    return torch.stack(out, dim=1)


def step_weights(k: int, gamma: float) -> torch.Tensor:
    """[K]: gamma^(K-1-k), the last (cleanest) step weight 1."""
    return torch.tensor([gamma ** (k - 1 - i) for i in range(k)], dtype=torch.float32)


def to_trajectory(head: TrajectoryHead, chain: torch.Tensor, ego_status: torch.Tensor,
                  history: torch.Tensor, h: torch.Tensor | None = None) -> torch.Tensor:
    """Metres/radians [B, T, A] of the chains' last states, as `TrajectoryHead.sample` returns them (ego_status
    [B, 8], history [B, 12] and, for "road-mlp-residual", the exit tokens h give the head's prior, ego_status
    its plan fit)."""
    return head.plan(chain[:, -1], ego_status, history, h)


def grpo_loss(head: TrajectoryHead, ref: TrajectoryHead, h, ego_status, history, score: Callable,
              gc: GRPOConfig, gen: torch.Generator) -> tuple[torch.Tensor, dict]:
    """The GRPO loss of one head on B scenes. score(trajs [B, G, 8, 3] numpy) -> rewards [B, G] numpy."""
    b, g = h.shape[0], gc.group
    steps = rollout_steps(head, gc.rollout_eta)
    rep = lambda t: t.repeat_interleave(g, dim=0)  # noqa: E731  scene-major: rows b*G .. b*G + G - 1
    hg, eg, sg = rep(h), rep(ego_status), rep(history)
    with torch.no_grad():
        chain = sample_chain(head, hg, eg, sg, steps, gen)
        trajs = to_trajectory(head, chain, eg, sg, hg).view(b, g, *chain.shape[2:])
        rewards = torch.as_tensor(score(trajs.numpy()), dtype=torch.float32)
        adv = group_advantages(rewards).reshape(-1)
        ref_chain = sample_chain(ref, h, ego_status, history, steps, gen)
    logp = chain_log_prob(head, hg, eg, sg, chain, steps)  # [B*G, K]
    w = step_weights(len(steps), gc.gamma)
    policy = -(logp * w * adv[:, None]).mean()
    bc = -chain_log_prob(head, h, ego_status, history, ref_chain, steps).mean()
    return policy + gc.bc_weight * bc, {"reward": float(rewards.mean()), "policy": float(policy.detach()), "bc": float(bc.detach())}


def actor_parameters(head: TrajectoryHead) -> list[torch.nn.Parameter]:
    """The action DiT: every head parameter except the feature projection and the frozen prior networks."""
    return [p for n, p in head.named_parameters() if not n.startswith(FROZEN_HEAD_PARTS)]


def train_grpo(model, feats, scenes, gc: GRPOConfig, on_log: Callable[[dict], None] | None = None,
               progress: Callable | None = None, *, state_file=None, resume_key: str = "", save_every: int = 20,
               stop_after: int | None = None, stop_file=None, on_phase: Callable[[str], None] | None = None) -> list[dict]:
    """GRPO on every exit head in place (same scenes and budget per exit); feats / scenes as models.train.train.
    Returns the log (one entry per 10 steps and the last).

    Resumable as models.train.train (stage "grpo"): the resume point holds the action DiTs, the optimizer,
    the generator and the log; the behaviour-cloning references are the heads `model` arrives with (the
    --init checkpoint), so a resumed run must start from the same model (part of the caller's resume_key).
    stop_after / stop_file end the run with models.train.TrainingPaused."""
    from pathlib import Path

    from models.train import TrainingPaused, evaluate_components
    from models.train_state import load_state, restore, save_state

    gen = torch.Generator().manual_seed(gc.seed)
    for p in model.parameters():
        p.requires_grad_(False)
    refs = [copy.deepcopy(head).eval() for head in model.heads]
    params = []
    for head in model.heads:
        head.train()
        for p in actor_parameters(head):
            p.requires_grad_(True)
            params.append(p)
    opt = torch.optim.AdamW(params, lr=gc.lr, betas=gc.betas, weight_decay=gc.weight_decay)
    trained = {f"heads.{e}.{k}": p for e, head in enumerate(model.heads) for k, p in head.named_parameters()
               if not k.startswith(FROZEN_HEAD_PARTS)}
    config = {**dataclasses.asdict(gc), "resume_key": resume_key, "scenes": len(scenes)}
    resume = load_state(Path(state_file), stage="grpo", config=config) if state_file else None
    start, log = 0, []
    if resume is not None:
        start, log = restore(resume, state_file, trained, opt, gen)
        if on_phase:
            on_phase(f"resumed at step {start} from {state_file}")

    def save(step: int) -> None:
        if state_file is not None:
            save_state(Path(state_file), stage="grpo", config=config, step=step, model_state=trained, optimizer=opt,
                       generator=gen, rng=None, log=log)

    n = len(feats)
    end = gc.steps if stop_after is None else min(gc.steps, int(stop_after))
    steps = progress(range(start, end), end - start, "grpo") if progress else range(start, end)
    for step in steps:
        if stop_file is not None and Path(stop_file).exists():
            end = step
            break
        for group in opt.param_groups:
            group["lr"] = gc.lr * 0.5 * (1 + math.cos(math.pi * step / gc.steps))
        idx = torch.randint(0, n, (gc.scenes_per_step,), generator=gen)

        def score(trajs: np.ndarray) -> np.ndarray:
            return np.stack([reward(evaluate_components(scenes[i], trajs[j])[0]) for j, i in enumerate(idx.tolist())])

        total, stats = 0.0, []
        for e, (head, ref) in enumerate(zip(model.heads, refs)):
            loss, info = grpo_loss(head, ref, feats.exit_hidden[idx, e], feats.ego_status[idx], feats.history[idx],
                                   score, gc, gen)
            total = total + loss
            stats.append(info)
        opt.zero_grad(set_to_none=True)
        total.backward()
        torch.nn.utils.clip_grad_norm_(params, gc.grad_clip)
        opt.step()
        if step % 10 == 0 or step == gc.steps - 1:
            entry = {"step": step, "loss": float(total.detach()), "reward": [s["reward"] for s in stats],
                     "bc": [s["bc"] for s in stats]}
            log.append(entry)
            if on_log:
                on_log(entry)
        if (step + 1) % save_every == 0:
            save(step + 1)
    if start < end or resume is None:
        save(end)
    model.eval()
    for p in model.parameters():
        p.requires_grad_(False)
    if end < gc.steps:
        raise TrainingPaused(end, state_file)
    return log
