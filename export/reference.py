"""The PyTorch side of export fixtures and of `awam verify`: model sources, seeded frames, graph inputs.

A model source is either a checkpoint path or `random-init:PRESET:SEED` (the weights that
`AdaptiveWAM(preset)` gets right after `torch.manual_seed(SEED)`; reproducible with the same torch build).

A frame is what the runtime receives: a uint8 RGB image of any size, the ego history [4, 7] and the
one-hot command [4] (docs/contracts.md), plus the noise seed of `runtime.noise.draw_plan_noise`. From a
frame, `graph_cases` runs the bundle's wrapper graphs in PyTorch in run order and records every graph's
inputs and outputs (realistic hidden states for the segments and heads; the prologue's text_context is
the caption's row of the text table, zero-padded); `reference_plans` runs the reference planner
(models.planner.plan) in every mode on it.
"""
from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from models.awam import AdaptiveWAM
from runtime.noise import draw_plan_noise
from runtime.preprocess import preprocess
from runtime.text import build_caption, tokenize

RANDOM_INIT_PREFIX = "random-init:"
DEFAULT_ETAS = (0.0, 50.0, 80.0, 90.0, 101.0)
"""Adaptive-mode thresholds recorded in the fixtures and checked by verify (plus the manifest's eta)."""


class ModelSourceError(ValueError):
    """A --checkpoint value that names no loadable model (the message says which and why)."""


def random_init_spec(preset_name: str, seed: int) -> str:
    return f"{RANDOM_INIT_PREFIX}{preset_name}:{int(seed)}"


def load_model(source: str) -> tuple[AdaptiveWAM, str]:
    """A checkpoint path or 'random-init:PRESET:SEED' -> (model in eval mode, manifest source string).

    The source string is 'checkpoint <sha256 of the file>' or the random-init spec itself.
    """
    from models.checkpoint import CheckpointError, load_checkpoint, parse_random_init, random_init_model

    if source.startswith(RANDOM_INIT_PREFIX):
        try:
            name, seed = parse_random_init(source)
        except ValueError as exc:
            raise ModelSourceError(str(exc)) from None
        return random_init_model(name, seed), random_init_spec(name, seed)

    path = Path(source)
    if not path.is_file():
        raise ModelSourceError(f"{source}: no such checkpoint file (or use random-init:PRESET:SEED)")
    try:
        model = load_checkpoint(path)
    except CheckpointError as exc:
        raise ModelSourceError(str(exc)) from None
    digest = hashlib.sha256(path.read_bytes()).hexdigest()
    return model.eval(), f"checkpoint {digest}"


def preprocessing_spec(cfg) -> dict:
    """The manifest's `preprocessing` block for a config (sizes, colour order, normalisation)."""
    return {
        "backbone": {"width": cfg.camera.width, "height": cfg.camera.height, "color": "RGB",
                     "scale": "x/127.5-1", "interpolation": "area"},
        "scorer": {"width": cfg.scorer.width, "height": cfg.scorer.height, "color": "RGB",
                   "mean": [float(v) for v in cfg.scorer.mean], "std": [float(v) for v in cfg.scorer.std],
                   "interpolation": "area"},
    }


@dataclass(frozen=True)
class Frame:
    image: np.ndarray
    """uint8 [H, W, 3] RGB, any size."""
    ego_history: np.ndarray
    """float32 [4, 7], rows oldest -> current, current rear-axle frame, 2 Hz."""
    command: np.ndarray
    """float32 one-hot [4]: left, straight, right, unknown."""
    seed: int
    """Noise seed (runtime.noise.draw_plan_noise)."""


def random_frame(cfg, seed: int) -> Frame:
    """A seeded plausible frame: a smooth random image at 0.75x-1.5x the camera size, a constant-curvature
    history at 0-14 m/s, a random command; the noise seed is `seed` itself."""
    rng = np.random.default_rng([20260, int(seed)])
    height = int(cfg.camera.height * rng.uniform(0.75, 1.5))
    width = int(cfg.camera.width * rng.uniform(0.75, 1.5))
    coarse = rng.integers(0, 256, (max(height // 8, 2), max(width // 8, 2), 3)).astype(np.float32)
    ys = np.linspace(0, coarse.shape[0] - 1, height)
    xs = np.linspace(0, coarse.shape[1] - 1, width)
    smooth = coarse[np.round(ys).astype(int)][:, np.round(xs).astype(int)]
    image = np.clip(smooth + rng.normal(0, 12, smooth.shape), 0, 255).astype(np.uint8)

    speed_mps = rng.uniform(0.0, 14.0)
    curvature = rng.uniform(-0.04, 0.04)
    t = np.array([-1.5, -1.0, -0.5, 0.0])
    s = speed_mps * t
    history = np.zeros((4, 7), dtype=np.float32)
    history[:, 2] = curvature * s
    history[:, 0] = s
    history[:, 1] = 0.5 * curvature * s**2
    history[:, 3] = speed_mps * np.cos(history[:, 2])
    history[:, 4] = speed_mps * np.sin(history[:, 2])
    history[:, 5:7] = rng.normal(0.0, 0.5, (4, 2))
    history[-1, :3] = 0.0
    command = np.zeros(4, dtype=np.float32)
    command[rng.integers(0, 4)] = 1.0
    return Frame(image=image, ego_history=history, command=command, seed=int(seed))


def frame_inputs(cfg, frame: Frame) -> dict[str, np.ndarray]:
    """Everything the graphs read for one frame, as the runtime builds it: 'backbone_image', 'scorer_image'
    (runtime.preprocess), 'caption' (str) and its 'token_ids' [1, n] (runtime.text), 'ego_status' [1, 8],
    'history' [1, 12], and the noise arrays of runtime.noise.draw_plan_noise."""
    from models.planner import head_inputs

    config = cfg.to_dict()
    backbone_image, scorer_image = preprocess(frame.image, preprocessing_spec(cfg))
    caption = build_caption(frame.ego_history, config)
    ego_status, history = head_inputs(frame.ego_history, frame.command)
    out = {"backbone_image": backbone_image, "scorer_image": scorer_image, "caption": caption,
           "token_ids": tokenize(caption, cfg.text.n_tokens)[None], "ego_status": ego_status[None],
           "history": history[None]}
    out.update(draw_plan_noise(config, frame.seed))
    return out


def text_context(table, caption: str, n_tokens: int) -> np.ndarray:
    """float32 [1, n_tokens, text_dim]: the caption's table row zero-padded, as the runtime writes it.
    `table` has lookup(caption) -> [R, text_dim] (export.text_table.CaptionTable, runtime TextContexts)."""
    rows = np.asarray(table.lookup(caption), dtype=np.float32)
    out = np.zeros((1, n_tokens, rows.shape[1]), dtype=np.float32)
    out[0, :rows.shape[0]] = rows
    return out


def graph_cases(graphs, cfg, frame: Frame, table) -> dict[str, tuple[dict[str, np.ndarray], dict[str, np.ndarray]]]:
    """Run every wrapper graph (export.graphs.build_graphs output) in PyTorch on one frame, chained as the
    runtime chains them -> {graph name: (inputs, outputs)} as float32/int64 numpy arrays (batch 1;
    scorer_traj gets the trajectories of every exit, N = number of exits). `table`: the text contexts."""
    specs = {g.name: g for g in graphs}
    x = frame_inputs(cfg, frame)
    cases = {}

    def run(name: str, inputs: dict) -> dict:
        tensors = {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in inputs.items()}
        outputs = {k: v.detach().numpy().copy() for k, v in specs[name](tensors).items()}
        cases[name] = ({k: np.asarray(v) for k, v in inputs.items()}, outputs)
        return outputs

    latent = run("image_encoder", {"image": x["backbone_image"]})["latent"]
    caption_context = text_context(table, x["caption"], cfg.text.n_tokens)
    prologue = run("prologue", {"latent": latent, "video_noise": x["video_noise"], "text_context": caption_context})
    feature = run("scorer_image", {"image": x["scorer_image"]})["image_feature"]
    hidden, previous, trajectories = prologue["hidden"], 0, []
    for exit_block in cfg.exits:
        hidden = run(f"segment_{previous}_{exit_block}", {"hidden": hidden, "e0": prologue["e0"],
                                                           "context": prologue["context"]})["hidden_out"]
        trajectory = run(f"head_{exit_block}", {
            "hidden": hidden, "ego_status": x["ego_status"], "history": x["history"],
            "noise_init": x[f"head_noise_init/{exit_block}"][None],
            "noise_steps": x[f"head_noise_steps/{exit_block}"][None]})["trajectory"]
        trajectories.append(trajectory[0])
        previous = exit_block
    run("scorer_traj", {"image_feature": feature, "trajectories": np.stack(trajectories)})
    if "video_prologue" in specs:  # the first sampler step on the plan's noise, through all segments
        from models.flow_matching import sampling_schedule

        timestep = np.array([float(sampling_schedule(cfg.noise)[0][0])], dtype=np.float32)
        video = run("video_prologue", {"latent": latent, "video_latent": x["video_noise"],
                                       "text_context": caption_context, "timestep": timestep})
        hidden, previous = video["hidden"], 0
        for exit_block in cfg.exits:
            segment = specs[f"segment_{previous}_{exit_block}"]
            hidden = segment({k: torch.from_numpy(v) for k, v in (("hidden", hidden), ("e0", video["e0"]),
                                                                    ("context", video["context"]))})
            hidden, previous = hidden["hidden_out"].numpy().copy(), exit_block
        run("video_head", {"hidden": hidden, "e": video["e"]})
        run("image_decoder", {"latent": latent})
    return cases


@dataclass(frozen=True)
class PlanCase:
    """One end-to-end case: a mode with its eta or exit."""

    mode: str
    eta: float | None = None
    exit: int | None = None

    @property
    def name(self) -> str:
        return self.mode + (f" eta={self.eta:g}" if self.eta is not None else "") + \
            (f" exit={self.exit}" if self.exit is not None else "")


def plan_cases(exits, manifest_eta: float, etas=DEFAULT_ETAS) -> list[PlanCase]:
    """adaptive at each eta (and the manifest's), fixed at every exit, full, trace."""
    values = sorted(set(float(e) for e in etas) | {float(manifest_eta)})
    return ([PlanCase("adaptive", eta=e) for e in values] + [PlanCase("fixed", exit=int(b)) for b in exits]
            + [PlanCase("full"), PlanCase("trace")])


def stopping_eta(trace_qs, margin: float = 0.01) -> float | None:
    """An eta at which adaptive mode stops strictly between the first and the last exit, for a frame whose
    trace gave `trace_qs` (Q per exit, in exit order): the midpoint of the largest rise of the best-so-far Q
    after the first exit, if that rise exceeds 2 * margin points (so no Q lies within margin of eta);
    None when the best-so-far never rises enough (e.g. the first exit is already the best)."""
    best, rises = None, []
    for i, q in enumerate(float(q) for q in trace_qs):
        if best is not None and q > best:
            rises.append((q - best, i, best, q))
        best = q if best is None or q > best else best
    rises = [r for r in rises if r[1] < len(trace_qs) - 1 and r[0] > 2 * margin] or \
        [r for r in rises if r[0] > 2 * margin]
    if not rises:
        return None
    _, _, low, high = max(rises)
    return round((low + high) / 2, 3)


def frame_plan_cases(model, frame: Frame, cases: list[PlanCase], table=None) -> list[PlanCase]:
    """`cases` plus, when the frame's trace allows one, adaptive at a `stopping_eta` (stops mid-way)."""
    eta = stopping_eta([a.q for a in reference_plan(model, frame, PlanCase("trace"), table).attempts])
    if eta is None or any(c.mode == "adaptive" and c.eta == eta for c in cases):
        return list(cases)
    return list(cases) + [PlanCase("adaptive", eta=eta)]


def reference_plan(model, frame: Frame, case: PlanCase, table=None):
    """models.planner.plan on a frame preprocessed exactly as the runtime does -> models.planner.PlanResult.

    The text context comes from the model's own text encoder (so the runtime's table path is compared
    with the live encoder), or from `table` when the model has none (umT5-XXL is external)."""
    from models.planner import PlanInputs, plan

    cfg = model.cfg
    x = frame_inputs(cfg, frame)
    context = None
    if model.text_encoder is None:
        if table is None:
            raise ValueError(f"preset '{cfg.name}' has an external text encoder: reference_plan needs the text table")
        context = torch.from_numpy(text_context(table, x["caption"], cfg.text.n_tokens))
    inputs = PlanInputs(backbone_image=torch.from_numpy(x["backbone_image"]),
                        scorer_image=torch.from_numpy(x["scorer_image"]),
                        token_ids=torch.from_numpy(x["token_ids"]), ego_history=frame.ego_history,
                        command=frame.command, text_context=context)
    noise = draw_plan_noise(cfg.to_dict(), frame.seed)
    return plan(model, inputs, noise, mode=case.mode, eta=case.eta, exit=case.exit)
