"""Training recipe of the default model: six trajectory heads and the scorer's trajectory part on a frozen base.

The base is `random-init:PRESET:SEED` (models.checkpoint.random_init_model): backbone, image encoder, text
encoder and the scorer's ViT stay at their seeded random init (the paper freezes the base Wan weights and
adapts them with LoRA; we only freeze). Trained: every `heads.N.*` tensor (projection included) and
`scorer.traj_mlp.*`, `scorer.heads.*` (TRAINABLE_PREFIXES).

Because the frozen part is fixed, every scene is pushed through it once (`precompute`): the hidden state
[L, D] after each exit's block count (one backbone pass, the video noise of
`runtime.noise.draw_plan_noise(config, plan_seed(scene))`) and the scorer image feature [F]. Inputs are built
exactly as the runtime builds them (export.reference.frame_inputs: runtime.preprocess, runtime.text).

Actor: sum over exits of `TrajectoryHead.training_loss` (eps MSE, t ~ U{0..train_steps-1}) on the expert
trajectories. Scorer: soft-label BCE-with-logits on the six evaluator components of detached trajectories
(perturbations of the expert and reference candidates, plus head samples drawn at several points of
training), one scorer update after every actor update. Deterministic per seed on one thread.
"""
from __future__ import annotations

import dataclasses
import math
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from models.awam import AdaptiveWAM
from models.config import COMPONENTS
from models.gamma import q_value
from models.head import is_prior_key
from calibration.scorer_quality import (exit_selection_diagnostics, format_exit_selection, scorer_diagnostics,
                                        spearman)
from runtime.noise import scene_seed

TRAINABLE_PREFIXES = ("heads.", "scorer.traj_mlp.", "scorer.heads.")
DEFAULT_BASE = "random-init:tiny:0"


@dataclass(frozen=True)
class TrainConfig:
    steps: int = 3000
    batch: int = 64
    lr: float = 5e-4
    lr_final_fraction: float = 0.1
    """Cosine decay from lr to lr * lr_final_fraction."""
    weight_decay: float = 1e-4
    scorer_lr: float = 1e-3
    scorer_batch: int = 256
    head_sample_points: int = 4
    """Times during training (evenly spaced, the last at the end) that head samples join the scorer pool."""
    head_sample_scenes: int = 400
    """Training scenes whose head samples (all exits) join the pool at each of those points."""
    final_scorer_steps: int = 300
    """Scorer-only steps after the last head samples joined the pool."""
    feature_noise: float = 0.0
    """Gaussian noise added to the frozen exit features of every actor batch, as a multiple of each exit's
    feature std over the training scenes (drawn from the training generator). Regularises the heads: without
    it they memorise scenes by their features (train PDMS 88, val 72 on 1,500 scenes) instead of reading
    the ego state and the scene (`models/default/experiments.md`)."""
    ema_decay: float = 0.0
    """Exponential moving average of the head weights, updated after every actor step (ema <- d ema +
    (1 - d) w, DiT's recipe); with d > 0 the scorer pool's head samples and the written heads are the
    average. 0: the last weights."""
    seed: int = 0

    def __post_init__(self) -> None:
        if not 0 <= self.ema_decay < 1:
            raise ValueError(f"ema_decay must be in [0, 1), got {self.ema_decay}")


def trainable_keys(model: AdaptiveWAM) -> list[str]:
    return [k for k in model.state_dict() if k.startswith(TRAINABLE_PREFIXES)]


def freeze_base(model: AdaptiveWAM) -> list[torch.nn.Parameter]:
    """requires_grad only on the trainable tensors, a head's frozen prior networks (`is_prior_key`) excepted:
    they are written with the heads but never updated. Returns those parameters."""
    params = []
    for name, p in model.named_parameters():
        p.requires_grad_(name.startswith(TRAINABLE_PREFIXES) and not is_prior_key(name))
        if p.requires_grad:
            params.append(p)
    return params


# --------------------------------------------------------------------------------------------------------
# Frozen features
# --------------------------------------------------------------------------------------------------------

@dataclass
class SceneFeatures:
    """Per-scene inputs of the trainable parts. N scenes, E exits, L tokens, D backbone width, F feature."""

    exit_hidden: torch.Tensor
    """[N, E, L, D] hidden state after each exit's block count."""
    scorer_feature: torch.Tensor
    """[N, F] scorer image feature."""
    ego_status: torch.Tensor
    """[N, 8]."""
    history: torch.Tensor
    """[N, 12]."""
    expert: torch.Tensor
    """[N, 8, 3] expert trajectory, metres / radians."""
    head_noise_init: torch.Tensor
    """[N, E, 8, 3] the plan noise of each exit (draw_plan_noise with plan_seed(scene))."""
    head_noise_steps: torch.Tensor
    """[N, E, n_steps, 8, 3]."""
    noise_seed: np.ndarray
    """[N] int64 the draw_plan_noise seed (plan_seed(scene))."""

    def __len__(self) -> int:
        return self.exit_hidden.shape[0]


def plan_seed(scene, base_seed: int = 0) -> int:
    """The plan-noise seed of a scene: runtime.noise.scene_seed(scene_id, base_seed), the seed `awam trace
    --seed base_seed` gives it, so the eval stage's plans are that trace's (training uses base 0). Not the
    simulator seed `scene.seed`, whose random stream the video noise would share (runtime.noise.scene_seed
    says why)."""
    return scene_seed(scene.scene_id, base_seed)


@torch.no_grad()
def scene_prologues(model: AdaptiveWAM, scenes, base_seed: int = 0) -> tuple[list, dict[str, list]]:
    """Per scene, the prologue as the planner runs it (export.reference.frame_inputs: runtime.preprocess,
    runtime.text, the plan noise of runtime.noise.draw_plan_noise with plan_seed(scene, base_seed)) and the
    head / scorer inputs. Returns (PrologueStates of batch 1, rows) with rows 'f' scorer feature [F], 'ego'
    [8], 'hist' [12], 'expert' [8, 3], 'ni' [E, 8, 3], 'ns' [E, n_steps, 8, 3] tensors and 'seed' ints, one per scene.
    The blocks treat batch rows independently and every state shares its time rows and RoPE tables, so
    `batch_states` concatenates them into one batch."""
    from export.reference import Frame, frame_inputs

    exits = tuple(model.cfg.exits)
    rows = {k: [] for k in ("f", "ego", "hist", "expert", "ni", "ns", "seed")}
    states = []
    for scene in scenes:
        frame = Frame(image=scene.camera, ego_history=scene.ego_history, command=scene.command,
                      seed=plan_seed(scene, base_seed))
        x = {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in frame_inputs(model.cfg, frame).items()
             if isinstance(v, np.ndarray)}  # 'caption' is the str the token ids were built from
        text = model.text_features(x["token_ids"])
        z0 = model.encode_image(x["backbone_image"])
        states.append(model.prologue(None, x["video_noise"], z0=z0, text_features=text))
        rows["f"].append(model.scorer.image_feature(x["scorer_image"])[0].clone())
        rows["ego"].append(x["ego_status"][0])
        rows["hist"].append(x["history"][0])
        rows["expert"].append(torch.from_numpy(scene.expert_trajectory.astype(np.float32)))
        rows["ni"].append(torch.stack([x[f"head_noise_init/{l}"] for l in exits]))
        rows["ns"].append(torch.stack([x[f"head_noise_steps/{l}"] for l in exits]))
        rows["seed"].append(frame.seed)
    return states, rows


def batch_states(states):
    """PrologueStates of batch 1 -> one state whose tokens [N, L, D] and context [N, n, D] stack them."""
    return dataclasses.replace(states[-1], tokens=torch.cat([s.tokens for s in states]),
                               context=torch.cat([s.context for s in states]))


def exit_hidden_states(model: AdaptiveWAM, state) -> list[torch.Tensor]:
    """The hidden state [B, L, D] after each exit's block count, one backbone pass from state.tokens."""
    hidden, done, h = [], 0, state.tokens
    for l in model.cfg.exits:
        h = model.run_segment(state, h, done, l)
        done = l
        hidden.append(h)
    return hidden


@torch.inference_mode()
def scene_features(model: AdaptiveWAM, scenes, progress: Callable | None = None, chunk: int = 32,
                   base_seed: int = 0) -> SceneFeatures:
    """The frozen pass of every scene: per-scene prologue (`scene_prologues`, plan noise of base_seed), then
    the backbone blocks batched over `chunk` scenes. progress(iterable, total, label) wraps the chunk loop
    when given."""
    rows = {k: [] for k in ("h", "f", "ego", "hist", "expert", "ni", "ns", "seed")}
    starts = range(0, len(scenes), chunk)
    for start in (progress(starts, len(starts), "features") if progress else starts):
        states, part = scene_prologues(model, scenes[start:start + chunk], base_seed)
        for k, v in part.items():
            rows[k] += v
        rows["h"].append(torch.stack([h.clone() for h in exit_hidden_states(model, batch_states(states))], dim=1))
    return SceneFeatures(exit_hidden=torch.cat(rows["h"]), scorer_feature=torch.stack(rows["f"]),
                         ego_status=torch.stack(rows["ego"]), history=torch.stack(rows["hist"]),
                         expert=torch.stack(rows["expert"]), head_noise_init=torch.stack(rows["ni"]),
                         head_noise_steps=torch.stack(rows["ns"]), noise_seed=np.asarray(rows["seed"], np.int64))


FEATURE_CACHE_FORMAT = "adaptive-wam-scene-features-2"
"""-2: plan noise from plan_seed(scene) (the simulator seed before: caches of that rule are recomputed)."""


def cached_scene_features(model: AdaptiveWAM, scenes, cache: str | None, progress: Callable | None = None,
                          base: str = DEFAULT_BASE, base_seed: int = 0) -> SceneFeatures:
    """`scene_features` (plan noise of base_seed), read from / written to the safetensors file `cache` when
    given. The cache is keyed by the base spec, the plan-noise base seed and the ordered scene ids
    (metadata); a mismatching or unreadable file is recomputed and overwritten, never trusted. Saves the
    frozen pass when a stage is rerun or resumed."""
    import json
    import os
    from pathlib import Path

    from safetensors.torch import load_file, save_file

    key = {"format": FEATURE_CACHE_FORMAT, "base": base, "plan_seed_base": str(base_seed),
           "scene_ids": json.dumps([s.scene_id for s in scenes])}
    if cache and Path(cache).is_file():
        try:
            from safetensors import safe_open
            with safe_open(cache, framework="pt") as f:
                meta = f.metadata() or {}
            if all(meta.get(k) == v for k, v in key.items()):
                t = load_file(cache)
                return SceneFeatures(noise_seed=t.pop("noise_seed").numpy(), **t)
        except Exception:  # noqa: BLE001  a torn or foreign file: recompute
            pass
    feats = scene_features(model, scenes, progress, base_seed=base_seed)
    if cache:
        tensors = {f.name: getattr(feats, f.name).contiguous() for f in dataclasses.fields(SceneFeatures)
                   if f.name != "noise_seed"}
        tensors["noise_seed"] = torch.from_numpy(feats.noise_seed)
        Path(cache).parent.mkdir(parents=True, exist_ok=True)
        tmp = cache + ".partial"
        save_file(tensors, tmp, metadata=key)
        os.replace(tmp, cache)
    return feats


def slim(scene):
    """The scene without its future camera frames (the evaluator never reads them; saves ~0.8 MB each)."""
    return dataclasses.replace(scene, future_camera=scene.future_camera[:0])


# --------------------------------------------------------------------------------------------------------
# Candidates and their evaluator targets
# --------------------------------------------------------------------------------------------------------

def perturbations(scene, rng: np.random.Generator) -> np.ndarray:
    """Reference and perturbed candidates [K, 8, 3] for scorer variety: the expert, constant velocity, hard
    brake, lateral offsets of +-1 / +-2.5 m, the expert at 0.6x / 1.4x pace, and two noisy experts."""
    from scenes.candidates import TIMES_S, constant_velocity, hard_brake, lateral_offset

    expert = scene.expert_trajectory.astype(np.float32)
    out = [expert, constant_velocity(scene), hard_brake(scene)]
    out += [lateral_offset(scene, d) for d in (-2.5, -1.0, 1.0, 2.5)]
    for pace in (0.6, 1.4):
        slow = expert.copy()
        slow[:, :2] *= pace
        out.append(slow)
    for _ in range(2):
        walk = np.cumsum(rng.normal(0.0, 0.35, (8, 3)) * np.array([1.0, 1.0, 0.05]), axis=0)
        out.append(expert + (walk * (TIMES_S[:, None] / TIMES_S[-1])).astype(np.float32))
    return np.stack(out).astype(np.float32)


def evaluate_components(scene, trajectories: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(components [K, 6] float32 in COMPONENTS order, PDM score [K] float64) from scenes.evaluator. The
    scene's lane map and rasters are released afterwards: training holds thousands of scenes, and at
    ~36 MB each the cached geometry of 3,000 scenes does not fit in 24 GB."""
    from scenes.evaluator import components, evaluate, release_geometry

    result = evaluate(scene, trajectories)
    release_geometry(scene)
    return components(result), np.asarray(result["score"], np.float64)


@dataclass
class ScorerPool:
    """Detached trajectories with their evaluator components; scene index into the SceneFeatures."""

    scene: list[np.ndarray] = field(default_factory=list)
    traj: list[np.ndarray] = field(default_factory=list)
    target: list[np.ndarray] = field(default_factory=list)

    def add(self, scene_index: int, traj: np.ndarray, target: np.ndarray) -> None:
        self.scene.append(np.full(len(traj), scene_index, np.int64))
        self.traj.append(np.asarray(traj, np.float32))
        self.target.append(np.asarray(target, np.float32))

    def add_tensors(self, scene: torch.Tensor, traj: torch.Tensor, target: torch.Tensor) -> None:
        """Rows as `tensors()` returns them (a restored pool)."""
        self.scene.append(scene.numpy().astype(np.int64))
        self.traj.append(traj.numpy().astype(np.float32))
        self.target.append(target.numpy().astype(np.float32))

    def tensors(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        return (torch.from_numpy(np.concatenate(self.scene)), torch.from_numpy(np.concatenate(self.traj)),
                torch.from_numpy(np.concatenate(self.target)))


@torch.no_grad()
def sample_exits(model: AdaptiveWAM, feats: SceneFeatures, index: torch.Tensor, chunk: int = 256) -> torch.Tensor:
    """Head trajectories [len(index), E, 8, 3] with each scene's plan noise (what plan() decodes)."""
    out = []
    for start in range(0, len(index), chunk):
        idx = index[start:start + chunk]
        per_exit = [head.sample(feats.exit_hidden[idx, i], feats.ego_status[idx], feats.history[idx],
                                feats.head_noise_init[idx, i], feats.head_noise_steps[idx, i])
                    for i, head in enumerate(model.heads)]
        out.append(torch.stack(per_exit, dim=1))
    return torch.cat(out)


# --------------------------------------------------------------------------------------------------------
# Training
# --------------------------------------------------------------------------------------------------------

@dataclass
class StepLog:
    step: int
    actor_loss: float
    exit_losses: list[float]
    scorer_loss: float | None


class ActorObjective(nn.Module):
    """The heads' imitation loss as one module, so DistributedDataParallel can wrap it (its forward is the
    call DDP hooks). forward(h [B, E, L, D], ego_status [B, 8], history [B, 12], expert [B, 8, 3],
    t int64 [E, B], noise [E, B, 8, 3], clean [B, E, L, D] or None: h before the training's feature noise,
    what a head's prior reads) -> per-exit eps MSE [E]."""

    def __init__(self, heads: nn.ModuleList):
        super().__init__()
        self.heads = heads

    def forward(self, h, ego_status, history, expert, t, noise, clean=None) -> torch.Tensor:
        return torch.stack([head.training_loss(h[:, i], ego_status, history, expert, t[i], noise[i],
                                               None if clean is None else clean[:, i])
                            for i, head in enumerate(self.heads)])


def component_weight_table(weights: dict[str, float] | None) -> dict[str, float] | None:
    """The full per-component weight table {name: w} in COMPONENTS order, components not named weighing 1
    (what a record holds). None or {} -> None. Names outside COMPONENTS and weights that are not finite
    and > 0 are refused."""
    if not weights:
        return None
    unknown = sorted(set(weights) - set(COMPONENTS))
    if unknown:
        raise ValueError(f"scorer component weight: unknown component(s) {unknown}; known: {list(COMPONENTS)}")
    bad = {k: v for k, v in weights.items() if not (math.isfinite(v) and v > 0)}
    if bad:
        raise ValueError(f"scorer component weight: weights must be finite and > 0, got {bad}")
    return {name: float(weights.get(name, 1.0)) for name in COMPONENTS}


def component_weight_vector(weights: dict[str, float] | None) -> torch.Tensor | None:
    """float32 [6] (COMPONENTS order) of component_weight_table's weights scaled to mean 1, so the loss
    keeps its size. None or {} -> None (the plain mean BCE)."""
    table = component_weight_table(weights)
    if table is None:
        return None
    w = torch.tensor(list(table.values()), dtype=torch.float32)
    return w / w.mean()


def scorer_bce(logits: torch.Tensor, target: torch.Tensor, weight: torch.Tensor | None = None) -> torch.Tensor:
    """Soft-label BCE-with-logits over [.., 6] component logits, each component weighted by `weight` [6]
    (component_weight_vector; None: the plain mean)."""
    return F.binary_cross_entropy_with_logits(logits, target, weight=weight)


class ScorerObjective(nn.Module):
    """Soft-label BCE-with-logits of the scorer's trajectory part on detached candidates (DDP-wrappable);
    `weight` [6] weighs the components (scorer_bce)."""

    def __init__(self, scorer: nn.Module, weight: torch.Tensor | None = None):
        super().__init__()
        if getattr(scorer, "ep_form", "logit") == "ratio":  # a blend's score_logits are its logit reading's
            raise ValueError(f"the joint scorer objective trains the logit-form EP only (scorer.ep_form "
                             f"{scorer.ep_form!r}); refit that scorer with `awam train --stage scorer`")
        self.scorer = scorer
        self.weight = weight

    def forward(self, feature, traj, target) -> torch.Tensor:
        logits = self.scorer.score_logits(feature, traj[:, None])[:, 0]
        return scorer_bce(logits, target, self.weight)


def draw_actor_noise(model: AdaptiveWAM, b: int, gen: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """(t int64 [E, b], noise [E, b, 8, 3]): per exit, t ~ U{0..train_steps-1} then the eps target."""
    cfg = model.cfg.head
    ts, noises = [], []
    for _ in model.heads:
        ts.append(torch.randint(0, cfg.train_steps, (b,), generator=gen))
        noises.append(torch.randn(b, cfg.horizon, cfg.action_dim, generator=gen))
    return torch.stack(ts), torch.stack(noises)


def actor_loss(model: AdaptiveWAM, feats: SceneFeatures, idx: torch.Tensor, gen: torch.Generator) -> torch.Tensor:
    """[E] per-exit eps MSE on a batch of scenes; t and noise drawn from gen."""
    t, noise = draw_actor_noise(model, len(idx), gen)
    return ActorObjective(model.heads)(feats.exit_hidden[idx], feats.ego_status[idx], feats.history[idx],
                                       feats.expert[idx], t, noise)


def scorer_loss(model: AdaptiveWAM, feats: SceneFeatures, pool: tuple, idx: torch.Tensor) -> torch.Tensor:
    scene, traj, target = (t[idx] for t in pool)
    return ScorerObjective(model.scorer)(feats.scorer_feature[scene], traj, target)


def world() -> tuple[int, int]:
    """(world size, rank) of the initialised torch.distributed group, (1, 0) without one."""
    import torch.distributed as dist
    if dist.is_available() and dist.is_initialized():
        return dist.get_world_size(), dist.get_rank()
    return 1, 0


@contextmanager
def averaged_heads(heads: nn.Module, average: dict[str, torch.Tensor]):
    """Inside the block the heads carry the averaged weights `average` ({name: tensor}, as
    heads.named_parameters()); their own weights are put back after. No-op for an empty `average`."""
    if not average:
        yield
        return
    live = {k: p.detach().clone() for k, p in heads.named_parameters()}
    heads.load_state_dict(average, strict=False)
    try:
        yield
    finally:
        heads.load_state_dict(live, strict=False)


def grow_pool(model, feats, scenes, pool: ScorerPool, gen: torch.Generator, n_scenes: int) -> None:
    """Head samples of n_scenes random training scenes (all exits), evaluated, join the pool."""
    idx = torch.randperm(len(feats), generator=gen)[:n_scenes]
    trajs = sample_exits(model, feats, idx).numpy()
    for j, i in enumerate(idx.tolist()):
        comps, _ = evaluate_components(scenes[i], trajs[j])
        pool.add(i, trajs[j], comps)


class TrainingPaused(Exception):
    """`train` ended before tc.steps (stop_after or the stop file); its resume point is `state_file`."""

    def __init__(self, step: int, state_file):
        super().__init__(f"stopped after step {step}; resume point {state_file}")
        self.step, self.state_file = step, state_file


def train(model: AdaptiveWAM, feats: SceneFeatures, scenes, tc: TrainConfig,
          on_step: Callable[[StepLog], None] | None = None, on_phase: Callable[[str], None] | None = None,
          progress: Callable | None = None, *, state_file=None, resume_key: str = "", save_every: int = 200,
          stop_after: int | None = None, stop_file=None) -> list[StepLog]:
    """Train the heads and the scorer's trajectory part in place (alternating updates); returns the log
    (one entry every 50 steps and the last). scenes[i] is the Scene of feats row i (for the evaluator).

    Resumable: with `state_file` the resume point (models.train_state format, stage "heads": the trained
    tensors, both optimizers, the generator, the scorer pool, the log) is written every `save_every` steps
    and where the run stops; a run started with the same tc and `resume_key` (the caller's identity of the
    features and scenes) continues from it, bit for bit on one thread; another config is refused
    (TrainStateError). `stop_after` N (or the appearance of `stop_file`) ends the run after N steps with
    TrainingPaused. The final scorer-only steps are redone from the last resume point.

    Under an initialised torch.distributed group (torchrun) every rank holds all features and draws the same
    global batch, scene indices and noise from the same generator; rank r trains on rows r, r + W, ...
    through DistributedDataParallel, which averages the gradients, so W processes take the steps one
    process takes on the whole batch (batch and scorer_batch must divide by W). The scorer pool is built
    identically on every rank (same weights after every all-reduce, same generator)."""
    n_ranks, rank = world()
    for name in ("batch", "scorer_batch"):
        if getattr(tc, name) % n_ranks:
            raise ValueError(f"{name} {getattr(tc, name)} does not divide by the world size {n_ranks}")
    rows = slice(rank, None, n_ranks)
    torch.manual_seed(tc.seed)
    gen = torch.Generator().manual_seed(tc.seed)
    rng = np.random.default_rng(tc.seed)
    freeze_base(model)
    model.train()
    head_params = [p for p in model.heads.parameters() if p.requires_grad]
    scorer_params = [p for n, p in model.scorer.named_parameters() if not n.startswith("encoder.")]
    opt_actor = torch.optim.AdamW(head_params, lr=tc.lr, weight_decay=tc.weight_decay)
    opt_scorer = torch.optim.AdamW(scorer_params, lr=tc.scorer_lr, weight_decay=tc.weight_decay)
    actor, scorer = ActorObjective(model.heads), ScorerObjective(model.scorer)
    if n_ranks > 1:
        from torch.nn.parallel import DistributedDataParallel as DDP
        actor, scorer = DDP(actor), DDP(scorer)

    def scorer_step(pool_t) -> torch.Tensor:
        sidx = torch.randint(0, len(pool_t[0]), (tc.scorer_batch,), generator=gen)[rows]
        scene, traj, target = (t[sidx] for t in pool_t)
        s_loss = scorer(feats.scorer_feature[scene], traj, target)
        opt_scorer.zero_grad(set_to_none=True)
        s_loss.backward()
        opt_scorer.step()
        return _mean_over_ranks(s_loss.detach(), n_ranks)

    def lr_at(step: int) -> float:
        warm = min(1.0, (step + 1) / 100)
        cos = 0.5 * (1 + math.cos(math.pi * step / max(1, tc.steps)))
        return tc.lr * warm * (tc.lr_final_fraction + (1 - tc.lr_final_fraction) * cos)

    from models.train_state import OptimizerGroup, load_state, restore, save_state

    trained = {f"heads.{k}": p for k, p in model.heads.named_parameters()}
    trained.update({f"scorer.{k}": p for k, p in model.scorer.named_parameters() if not k.startswith("encoder.")})
    average = ({k: p.detach().clone() for k, p in model.heads.named_parameters()} if tc.ema_decay else {})
    trained.update({f"ema.heads.{k}": v for k, v in average.items()})
    optimizers = OptimizerGroup(actor=opt_actor, scorer=opt_scorer)
    resume_config = {**dataclasses.asdict(tc), "resume_key": resume_key, "scenes": len(scenes)}
    resume = load_state(Path(state_file), stage="heads", config=resume_config) if state_file else None
    pool = ScorerPool()
    start, log = 0, []
    if resume is not None:
        start, entries = restore(resume, state_file, trained, optimizers, gen)
        pool.add_tensors(*(resume["model"][f"pool.{k}"] for k in ("scene", "traj", "target")))
        log = [StepLog(**e) for e in entries]
        if on_phase:
            on_phase(f"resumed at step {start} from {state_file}")
    else:
        if on_phase:
            on_phase("scoring perturbation candidates")
        items = progress(range(len(scenes)), len(scenes), "candidates") if progress else range(len(scenes))
        for i in items:
            trajs = perturbations(scenes[i], rng)
            pool.add(i, trajs, evaluate_components(scenes[i], trajs)[0])
    pool_t = pool.tensors()

    def save(step: int) -> None:
        if state_file is None or rank != 0:
            return
        tensors = dict(trained)
        tensors.update({f"pool.{k}": v for k, v in zip(("scene", "traj", "target"), pool_t)})
        save_state(Path(state_file), stage="heads", config=resume_config, step=step, model_state=tensors,
                   optimizer=optimizers, generator=gen, rng=None, log=[dataclasses.asdict(e) for e in log])
    feature_std = feats.exit_hidden[:512].std(dim=(0, 2, 3)) if tc.feature_noise else None  # [E], first <= 512 scenes
    sample_at = {round(tc.steps * (k + 1) / tc.head_sample_points) for k in range(tc.head_sample_points)}
    n = len(feats)
    end = tc.steps if stop_after is None else min(tc.steps, int(stop_after))
    steps = progress(range(start, end), end - start, "train") if progress else range(start, end)
    for step in steps:
        if stop_file is not None and Path(stop_file).exists():
            end = step
            break
        for group in opt_actor.param_groups:
            group["lr"] = lr_at(step)
        idx = torch.randint(0, n, (tc.batch,), generator=gen)
        t, noise = draw_actor_noise(model, tc.batch, gen)
        hidden = clean = feats.exit_hidden[idx]
        if tc.feature_noise:
            hidden = hidden + tc.feature_noise * feature_std[None, :, None, None] * torch.randn(hidden.shape, generator=gen)
        idx, t, noise, hidden, clean = idx[rows], t[:, rows], noise[:, rows], hidden[rows], clean[rows]
        losses = actor(hidden, feats.ego_status[idx], feats.history[idx], feats.expert[idx], t, noise, clean)
        opt_actor.zero_grad(set_to_none=True)
        losses.sum().backward()
        opt_actor.step()
        if average:
            with torch.no_grad():
                for k, p in model.heads.named_parameters():
                    average[k].lerp_(p, 1 - tc.ema_decay)
        losses = _mean_over_ranks(losses.detach(), n_ranks)
        s_loss = scorer_step(pool_t)

        if step % 50 == 0 or step == tc.steps - 1:
            entry = StepLog(step, float(losses.sum().detach()), [float(v) for v in losses.detach()], float(s_loss.detach()))
            log.append(entry)
            if on_step:
                on_step(entry)
        if step + 1 in sample_at:
            model.eval()
            with averaged_heads(model.heads, average):
                grow_pool(model, feats, scenes, pool, gen, min(tc.head_sample_scenes, n))
            pool_t = pool.tensors()
            model.train()
        if (step + 1) % save_every == 0:
            save(step + 1)
    if start < end or resume is None:
        save(end)
    if end < tc.steps:
        model.eval()
        raise TrainingPaused(end, state_file)
    if average:  # the written heads are the average
        model.heads.load_state_dict(average, strict=False)
    for _ in range(tc.final_scorer_steps):
        s_loss = scorer_step(pool_t)
    if tc.final_scorer_steps:
        log.append(StepLog(tc.steps + tc.final_scorer_steps, log[-1].actor_loss if log else float("nan"),
                           log[-1].exit_losses if log else [], float(s_loss.detach())))
    model.eval()
    for p in model.parameters():
        p.requires_grad_(False)
    return log


def _mean_over_ranks(value: torch.Tensor, n_ranks: int) -> torch.Tensor:
    """The mean of a detached value over all ranks (the loss of the whole global batch), for the log."""
    if n_ranks > 1:
        import torch.distributed as dist
        value = value.clone()
        dist.all_reduce(value)
        value /= n_ranks
    return value


# --------------------------------------------------------------------------------------------------------
# Validation
# --------------------------------------------------------------------------------------------------------

@torch.no_grad()
def validate(model: AdaptiveWAM, feats: SceneFeatures, scenes, baselines: dict[str, np.ndarray] | None = None) -> dict:
    """Val metrics (PDM scores x 100). Per exit: mean true score of the head trajectory (plan noise, DDIM
    eta from the config), its mean Q, the Q-vs-score Spearman and the scorer diagnostics on that exit's
    trajectories; the expert, constant velocity, hard brake and any `baselines` (name -> trajectories
    [N, 8, 3], e.g. the ego-status MLP) on the same scenes; trace selection (argmax Q, earliest on ties) and
    the oracle best exit; Spearman of Q vs true score over all (scene, exit) pairs."""
    from scenes.candidates import constant_velocity, hard_brake

    model.eval()
    exits = list(model.cfg.exits)
    baselines = dict(baselines or {})
    trajs = sample_exits(model, feats, torch.arange(len(feats)))
    comps_pred = model.scorer.components(feats.scorer_feature, trajs)  # [N, E, 6]
    q = q_value(comps_pred, model.cfg.gamma).numpy()
    n = len(feats)
    true = np.zeros((n, len(exits)))
    comps_true = np.zeros((n, len(exits), len(COMPONENTS)), np.float32)
    refs = {"expert": np.zeros(n), "constant_velocity": np.zeros(n), "hard_brake": np.zeros(n)}
    refs.update({name: np.zeros(n) for name in baselines})
    for i, scene in enumerate(scenes):
        extra = [scene.expert_trajectory.astype(np.float32), constant_velocity(scene), hard_brake(scene)]
        extra += [np.asarray(baselines[name][i], np.float32) for name in baselines]
        cand = np.concatenate([trajs[i].numpy(), np.stack(extra)])
        comps, score = evaluate_components(scene, cand)
        true[i], comps_true[i] = score[:len(exits)], comps[:len(exits)]
        for k, name in enumerate(refs):
            refs[name][i] = score[len(exits) + k]
    pick = np.argmax(q, axis=1)  # first maximum: earliest exit on ties
    selection = exit_selection_diagnostics(q, true)
    pred_np = comps_pred.numpy()
    rows = {f"exit {l}": {"score": 100 * float(true[:, j].mean()), "q_mean": float(q[:, j].mean()),
                          "q_spearman": spearman(q[:, j], true[:, j]),
                          "scorer": scorer_diagnostics(pred_np[:, j], comps_true[:, j])}
            for j, l in enumerate(exits)}
    return {
        "scenes": n,
        "per_exit": rows,
        **{name: 100 * float(v.mean()) for name, v in refs.items()},
        "baselines": ["expert", "constant_velocity", "hard_brake", *baselines],
        "best_fixed_exit": max(rows, key=lambda k: rows[k]["score"]),
        "best_q_exit": 100 * float(true[np.arange(n), pick].mean()),
        "best_q_exit_histogram": {str(l): int((pick == j).sum()) for j, l in enumerate(exits)},
        "oracle_exit": 100 * float(true.max(axis=1).mean()),
        "q_spearman_all": selection["spearman_all_pairs"],
        "exit_selection": selection,
        "scorer_all": scorer_diagnostics(pred_np.reshape(-1, len(COMPONENTS)), comps_true.reshape(-1, len(COMPONENTS))),
        "q_range": [float(q.min()), float(q.max())],
        "components": list(COMPONENTS),
    }


def format_metrics(metrics: dict) -> str:
    lines = [f"val scenes: {metrics['scenes']}", f"{'trajectory':<22}{'PDM':>8}{'mean Q':>9}{'Spearman':>10}"]
    for name, row in metrics["per_exit"].items():
        lines.append(f"{name:<22}{row['score']:>8.2f}{row['q_mean']:>9.2f}{row['q_spearman']:>10.3f}")
    for name in metrics.get("baselines", ["expert", "constant_velocity"]):
        lines.append(f"{name.replace('_', ' '):<22}{metrics[name]:>8.2f}")
    lines.append(f"{'best-Q exit (trace)':<22}{metrics['best_q_exit']:>8.2f}   picks {metrics['best_q_exit_histogram']}")
    lines.append(f"{'oracle exit':<22}{metrics['oracle_exit']:>8.2f}")
    lines.append(f"Q vs score Spearman (all scene x exit pairs): {metrics['q_spearman_all']:.3f}; "
                 f"Q range {metrics['q_range'][0]:.1f} .. {metrics['q_range'][1]:.1f}")
    if "exit_selection" in metrics:
        exits = [int(name.split()[-1]) for name in metrics["per_exit"]]  # "exit 5" -> 5
        lines.append(format_exit_selection(metrics["exit_selection"], exits))
    if "scorer_all" in metrics:
        lines.append("scorer (all exits): " + ", ".join(
            f"{k} AUC {v['auc']:.2f} Brier {v['brier']:.3f}" for k, v in metrics["scorer_all"].items()))
    return "\n".join(lines)


def elapsed_s(start: float) -> float:
    return round(time.perf_counter() - start, 1)
