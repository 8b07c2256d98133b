"""`awam train --stage lora --init CKPT`: LoRA adaptation of the backbone, trained jointly with the six heads
while Wan's video loss is kept (the paper's imitation stage, appendix "Actor, Scorer, and Gradient
Isolation"); base weights frozen.

Start: --init (the default model or any heads-stage checkpoint carrying a trained world model and heads).
peft LoRA (models/lora.py: rank / alpha / dropout of `lora_config_for`, 8 / 16 / 0.05 for tiny) on q, k,
v, o of every block. Trained: the adapters (lr) and every `heads.N.*` tensor (lr * head_lr_scale); the
rest is frozen (the text encoder, the image encoder and the backbone's own weights included).

One step on a batch of B training scenes:
- actor: the planner's prologue of each scene (cached once: it reads no adapted weight) through the 30
  adapted blocks, then each exit's head `training_loss` (the head's config: cv-residual target, x0
  prediction for tiny) on the expert trajectory, summed over exits; the exit features get Gaussian noise
  of feature_noise x that exit's feature std (measured on the first `feature_std_scenes` training scenes
  at the start, models.train.TrainConfig.feature_noise's rule);
- video: models.video_train.ti2v_loss on the same scenes' latents (t = 0, 2, 4 s) with caption dropout,
  a second backbone pass through the same adapters (the paper shares one forward at the planning index;
  our planner feeds pure noise at t*, so that shared forward has no flow-matching target), weight
  video_weight;
- road layout (opt-in, layout_weight > 0; not the paper's): an auxiliary perception loss in the manner of
  TransFuser's auxiliary BEV losses. A training-only `LayoutReadout` per exit predicts the scene's
  `models.feature_probe.road_layout` (standardised by the training scenes) from that exit's clean tokens;
  its MSE, averaged over exits, times
  layout_weight, trains the adapters to keep the road geometry the probe finds the tokens lack. The
  readouts are trained with the adapters and dropped at the end: the checkpoint and bundle are unchanged.
The loop is models.train_state.run_loop: resumable from `<out>.state.pt` (same config, init file and
scenes, else refused), --stop-after, the stop file `<out>.stop`, tqdm with loss and ETA, deterministic per
seed on one thread (the LoRA dropout draws from the global torch RNG, which every step reseeds from the
loop's generator).

End: the adapter is written unmerged, then merged (W + alpha / r B A); the scorer's trajectory part is
refit briefly on the merged model's head samples (models.scorer_fit.refit_scorer; --final-scorer-steps 0: not refit, the
record says so); val metrics (models.train.validate) and the video val loss before / after. Files
(docs/training.md, "LoRA stage"): `<out>` the merged overlay checkpoint (export it unchanged),
`<out stem>.adapter/` the peft adapter directory, `<out stem>.unmerged.safetensors` the base the adapter
applies to (--init's tensors with the trained heads and scorer: `awam verify B --checkpoint UNMERGED
--adapter DIR`), and the record appended to `<out stem>.json`.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import torch

from models.head import is_prior_key
from models.scorer_fit import refit_scorer


@dataclass(frozen=True)
class LoraStageConfig:
    steps: int = 500
    batch: int = 16
    lr: float = 2e-4
    """Peak learning rate of the adapters (the paper's base learning rate)."""
    head_lr_scale: float = 0.5
    """The heads' learning rate is lr * head_lr_scale (they start trained)."""
    lr_final_fraction: float = 0.1
    warmup_steps: int = 20
    weight_decay: float = 1e-4
    grad_clip: float = 1.0
    rank: int = 8
    alpha: float = 16.0
    dropout: float = 0.05
    video_weight: float = 0.1
    """At the start the summed head loss of the default model is ~0.02 and the TI2V loss ~0.2: 0.1 balances
    the two terms in the adapters' gradient."""
    caption_dropout: float = 0.1
    feature_noise: float = 1.0
    """x each exit's feature std (the default heads were trained with 1.0)."""
    feature_std_scenes: int = 64
    layout_weight: float = 0.0
    """Weight of the auxiliary road-layout loss (0: off, the paper's recipe)."""
    seed: int = 0


def stage_config_record(cfg: LoraStageConfig) -> dict:
    """The config as a resume point and record hold it: without layout_weight while it is 0, so resume
    points written before the auxiliary loss existed still continue."""
    out = dataclasses.asdict(cfg)
    if not out["layout_weight"]:
        del out["layout_weight"]
    return out


def lora_stage_config(preset_name: str, **overrides) -> LoraStageConfig:
    """The stage config of a preset (its LoRA rank / alpha / dropout) with the given non-None overrides."""
    from models.lora import lora_config_for

    rank, alpha, dropout = lora_config_for(preset_name)
    return LoraStageConfig(rank=rank, alpha=float(alpha), dropout=dropout,
                           **{k: v for k, v in overrides.items() if v is not None})


@dataclass
class LoraData:
    """N training scenes: the batched prologue `state` (tokens [N, L, D], context [N, n, D]), the head
    inputs (ego_status [N, 8], history [N, 12], expert [N, 8, 3]) and the video (models.video_train
    .VideoData: latents [N, 3, z, h, w], token_ids [N, n])."""

    state: object
    ego_status: torch.Tensor
    history: torch.Tensor
    expert: torch.Tensor
    video: object
    layout: torch.Tensor
    """[N, 24] models.feature_probe.road_layout of each scene (the auxiliary loss's target)."""

    def __len__(self) -> int:
        return self.expert.shape[0]

    def batch(self, idx: torch.Tensor) -> dict:
        state = dataclasses.replace(self.state, tokens=self.state.tokens[idx], context=self.state.context[idx])
        return {"state": state, "ego_status": self.ego_status[idx], "history": self.history[idx],
                "expert": self.expert[idx]}


def lora_data(model, scenes, frames: np.ndarray, progress=None, chunk: int = 64) -> LoraData:
    """scenes (models.train.slim'd), frames uint8 [N, 3, H, W, 3] (models.video_train.video_frames)."""
    from models.feature_probe import road_layout
    from models.train import batch_states, scene_prologues
    from models.video_train import caption_tokens, encode_scenes

    states, rows = [], {k: [] for k in ("ego", "hist", "expert")}
    starts = range(0, len(scenes), chunk)
    for start in (progress(starts, len(starts), "prologues") if progress else starts):
        part_states, part = scene_prologues(model, scenes[start:start + chunk])
        states.append(batch_states(part_states))
        for k in rows:
            rows[k] += part[k]
    video = encode_scenes(model, frames, np.stack([caption_tokens(model, s) for s in scenes]))
    return LoraData(state=batch_states(states), ego_status=torch.stack(rows["ego"]), history=torch.stack(rows["hist"]),
                    expert=torch.stack(rows["expert"]), video=video,
                    layout=torch.from_numpy(np.stack([road_layout(s) for s in scenes])))


LAYOUT_READOUT_CHANNELS = 8


class LayoutReadout(torch.nn.Module):
    """Training-only: exit tokens [B, L, D] -> road layout [B, T]: a per-token Linear(D, 8), then one
    Linear over the L x 8 values (where a lane is in the image is kept)."""

    def __init__(self, tokens: int, width: int, targets: int):
        super().__init__()
        self.token = torch.nn.Linear(width, LAYOUT_READOUT_CHANNELS)
        self.out = torch.nn.Linear(tokens * LAYOUT_READOUT_CHANNELS, targets)

    def forward(self, hidden: torch.Tensor) -> torch.Tensor:
        return self.out(self.token(hidden).flatten(1))


def layout_readouts(model, data: LoraData, seed: int) -> torch.nn.ModuleList:
    """One LayoutReadout per exit, initialised under torch.manual_seed(seed) without touching the caller's
    global RNG (the other draws of the stage are those of a run without them)."""
    tokens, width = data.state.tokens.shape[1:]
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return torch.nn.ModuleList(LayoutReadout(tokens, width, data.layout.shape[1]) for _ in model.heads)


@torch.no_grad()
def feature_std(model, data: LoraData, n: int) -> torch.Tensor:
    """[E] std over scenes, tokens and channels of each exit's hidden state on the first n scenes."""
    from models.train import exit_hidden_states

    hidden = exit_hidden_states(model, data.batch(torch.arange(min(n, len(data))))["state"])
    return torch.stack([h.std() for h in hidden])


LAYOUT_READOUT_LR_SCALE = 10.0
"""The readouts start untrained: their lr is lr x 10 (2e-3 at the default lr)."""


def layout_loss(readouts, hidden: list[torch.Tensor], layout: torch.Tensor) -> torch.Tensor:
    """Mean over exits of the MSE between readout e of exit e's tokens [B, L, D] and layout [B, T]."""
    return torch.stack([torch.nn.functional.mse_loss(r(h), layout) for r, h in zip(readouts, hidden, strict=True)]).mean()


def trainable(model) -> dict:
    return {n: p for n, p in model.named_parameters()
            if "lora_" in n or (n.startswith("heads.") and not is_prior_key(n))}


def train_lora(model, data: LoraData, cfg: LoraStageConfig, *, run_config: dict, state_file=None,
               save_every: int = 50, stop_after: int | None = None, stop_file=None,
               show_progress: bool = True) -> tuple[list, int]:
    """Train the adapters (already injected, models.lora.add_lora) and the heads of `model` on `data`.
    run_config: the dict the resume point must match (the config plus the init and scene identities).
    Returns (loss log, steps done)."""
    from models.autoencoder import lr_at
    from models.lora import lora_imitation_loss
    from models.train_state import run_loop
    from models.video_train import ti2v_loss

    std = feature_std(model, data, cfg.feature_std_scenes) * cfg.feature_noise if cfg.feature_noise else None
    params = trainable(model)
    readouts = layout_readouts(model, data, cfg.seed) if cfg.layout_weight else None
    if readouts is not None:  # standardised: every entry weighs the same in the MSE
        layout_target = (data.layout - data.layout.mean(0)) / (data.layout.std(0) + 1e-6)
        params.update({f"layout_readout.{n}": p for n, p in readouts.named_parameters()})
    for p in model.parameters():
        p.requires_grad_(False)
    for p in params.values():
        p.requires_grad_(True)
    optimizer = torch.optim.AdamW(
        [{"params": [p for n, p in params.items() if "lora_" in n], "lr_scale": 1.0},
         {"params": [p for n, p in params.items() if n.startswith("heads.")], "lr_scale": cfg.head_lr_scale}]
        + ([{"params": list(readouts.parameters()), "lr_scale": LAYOUT_READOUT_LR_SCALE}] if readouts is not None else []),
        lr=cfg.lr, weight_decay=cfg.weight_decay)

    def loss_fn(step, rng, generator):
        idx = torch.from_numpy(rng.integers(0, len(data), cfg.batch))
        torch.manual_seed(int(torch.randint(0, 2 ** 62, (1,), generator=generator)))  # LoRA dropout's draws

        def video_loss(m, state, hidden):
            return ti2v_loss(m, data.video.latents[idx], data.video.token_ids[idx], generator, m.cfg.noise,
                             cfg.caption_dropout)[0]

        aux = (lambda hidden: layout_loss(readouts, hidden, layout_target[idx])) if readouts is not None else None
        out = lora_imitation_loss(model, data.batch(idx), generator, video_loss if cfg.video_weight else None,
                                  cfg.video_weight, std, layout_loss=aux, layout_weight=cfg.layout_weight)
        return out["total"], {"traj": float(out["traj"].detach()),
                              "video": float(out["video"].detach()) if "video" in out else math.nan,
                              "layout": float(out["layout"].detach()) if "layout" in out else math.nan}

    model.train()
    try:
        return run_loop(stage="lora", config=run_config, steps=cfg.steps, params=params, optimizer=optimizer,
                        seed=cfg.seed, state_file=state_file, save_every=save_every,
                        lr_fn=lambda s: lr_at(s, cfg.steps, cfg.lr, cfg.warmup_steps, cfg.lr_final_fraction),
                        loss_fn=loss_fn, grad_clip=cfg.grad_clip, stop_after=stop_after, stop_file=stop_file,
                        show_progress=show_progress)
    finally:
        model.eval()
        for p in model.parameters():
            p.requires_grad_(False)


# --------------------------------------------------------------------------------------------------------
# The stage
# --------------------------------------------------------------------------------------------------------

def output_paths(out) -> dict[str, Path]:
    """The files of a lora stage run with --out OUT (OUT ends in .safetensors)."""
    out = Path(out)
    stem = out.with_suffix("")
    return {"checkpoint": out, "adapter": Path(f"{stem}.adapter"), "unmerged": Path(f"{stem}.unmerged.safetensors"),
            "record": Path(f"{stem}.json")}


def load_scenes(directory: str, limit: int | None, skip: int, label: str) -> tuple[list, np.ndarray]:
    """(slim scenes, video frames uint8 [N, 3, H, W, 3]) of the scene files of `directory`."""
    from models.train import slim
    from models.video_train import video_frames
    from scenes.io import load_scene, scene_paths
    from scenes.progress import progress

    paths = scene_paths(directory)[skip:][:limit]
    if not paths:
        raise ValueError(f"{directory}: no scene files")
    scenes, frames = [], []
    for path in progress(paths, len(paths), f"load {label}"):
        scene = load_scene(path)
        frames.append(video_frames(scene))
        scenes.append(slim(scene))
    return scenes, np.stack(frames)


def run_lora_stage(args) -> int:
    """The `awam train --stage lora` command (arguments of models/train_cli.py)."""
    import datetime

    from models.checkpoint import (CheckpointError, load_checkpoint, overlay_base, read_header_metadata,
                                   save_overlay_checkpoint, state_dict_sha256)
    from models.lora import add_lora, merge_lora, save_adapter_dir
    from models.stage_cli import overlap_message, run_resumable, scene_summary, stop_file_path
    from models.train import DEFAULT_BASE, format_metrics, scene_features, trainable_keys, validate
    from models.train_state import append_record, command_line, state_path
    from models.video_train import caption_tokens, encode_scenes, validation_loss
    from scenes.io import SceneFileError
    from scenes.progress import progress

    if int(os.environ.get("WORLD_SIZE", "1")) > 1:  # torchrun: the heads stage's DDP does not cover LoRA yet
        print(f"awam train: --stage lora runs in one process (WORLD_SIZE is {os.environ['WORLD_SIZE']})",
              file=sys.stderr)
        return 2
    torch.set_num_threads(args.threads)
    start = time.perf_counter()
    paths = output_paths(args.out)
    try:
        init_keys = sorted(read_header_metadata(args.init)[1])
        model = load_checkpoint(args.init)
        base = overlay_base(args.init, DEFAULT_BASE)  # the random-init base the written overlays sit on
        if not any(k.startswith("heads.") for k in init_keys) or not any(k.startswith("backbone.") for k in init_keys):
            raise ValueError(f"--init {args.init}: holds no trained world model and heads (backbone.*, heads.*)")
        cfg = lora_stage_config(model.cfg.name, steps=args.steps, batch=args.batch, lr=args.lr, seed=args.seed,
                                feature_noise=args.feature_noise, video_weight=args.video_weight,
                                layout_weight=args.layout_weight)
        train, train_frames = load_scenes(args.scenes, args.max_scenes, 0, "train")
        val, val_frames = load_scenes(args.val, args.max_val, args.val_from, "val")
    except (SceneFileError, ValueError, CheckpointError) as exc:
        print(f"awam train: {exc}", file=sys.stderr)
        return 2
    overlap = overlap_message(train, val)
    if overlap:
        print(f"awam train: {overlap}", file=sys.stderr)
        return 2

    def summary(directory, scenes):
        return scene_summary(directory, [SimpleNamespace(scene_id=s.scene_id, split=s.split,
                                                         base_seed=int(s.meta.get("base_seed", -1))) for s in scenes])
    run_config = {**stage_config_record(cfg), "init_sha256": state_dict_sha256(model.state_dict()),
                  "train_scene_ids_sha256": hashlib.sha256(json.dumps([s.scene_id for s in train]).encode()).hexdigest()}
    val_video = encode_scenes(model, val_frames, np.stack([caption_tokens(model, s) for s in val]))
    video_before = validation_loss(model, val_video, model.cfg.noise)
    data = lora_data(model, train, train_frames, progress)
    del train_frames, val_frames
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(cfg.seed)  # peft's kaiming init of lora_A
        add_lora(model, cfg.rank, cfg.alpha, cfg.dropout)
    result, code = run_resumable(state_path(args.out), train_lora, model, data, cfg, run_config=run_config,
                                 state_file=state_path(args.out), save_every=args.save_every,
                                 stop_after=args.stop_after, stop_file=stop_file_path(args.out))
    if code is not None:
        return code
    log, done = result
    del data
    save_adapter_dir(model, paths["adapter"], cfg.rank, cfg.alpha, cfg.dropout)
    merge_lora(model)
    if done < cfg.steps:
        scorer = {"refit": False, "why": f"the run stopped at step {done} of {cfg.steps}"}
    elif args.final_scorer_steps == 0:
        scorer = {"refit": False, "why": "--final-scorer-steps 0: the scorer is --init's"}
    else:
        scorer = refit_scorer(model, train[:args.head_sample_scenes], args.final_scorer_steps, cfg.seed, progress)
    metrics = validate(model, scene_features(model, val, progress), val)
    metrics["video"] = {"before": video_before, "after": validation_loss(model, val_video, model.cfg.noise)}
    keys = set(init_keys) | set(trainable_keys(model))
    merged_path = save_overlay_checkpoint(model, base, keys | {k for k in model.state_dict()
                                                                       if k.startswith("backbone.")}, paths["checkpoint"])
    unmerged = load_checkpoint(args.init)  # --init's backbone, the trained heads and scorer
    unmerged.load_state_dict({k: v for k, v in model.state_dict().items() if k in set(trainable_keys(model))},
                             strict=False)
    save_overlay_checkpoint(unmerged, base, keys, paths["unmerged"])
    record = {
        "stage": "lora", "command": command_line(), "base": base, "init": args.init,
        "init_state_sha256": run_config["init_sha256"], "steps_done": done, "complete": done == cfg.steps,
        "train_scenes": summary(args.scenes, train),
        "val_scenes": {**summary(args.val, val), "from": args.val_from},
        "train_config": dataclasses.asdict(cfg), "lora": {"targets": "q, k, v, o of every block (peft list rule)",
                                                          "r": cfg.rank, "lora_alpha": cfg.alpha,
                                                          "lora_dropout": cfg.dropout},
        "scorer": scorer, "threads": args.threads, "torch": torch.__version__, "loss_log": log,
        "val_metrics": metrics, "files": {k: str(v) for k, v in paths.items()},
        "seconds_this_invocation": round(time.perf_counter() - start, 1),
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "checkpoint_bytes": merged_path.stat().st_size,
    }
    append_record(paths["record"], record)
    print(format_metrics(metrics))
    if log:
        print(f"\nlora: loss {log[0]['loss']:.4f} -> {log[-1]['loss']:.4f} (traj {log[-1]['traj']:.4f}, video "
              f"{log[-1]['video']:.4f}); video val {metrics['video']['before']} -> {metrics['video']['after']}")
    print(f"wrote {merged_path} (merged), {paths['adapter']}/ (peft adapter), {paths['unmerged']} (its base); "
          f"record appended to {paths['record']}")
    if done < cfg.steps:
        print(f"stopped after step {done} of {cfg.steps}; resume point {state_path(args.out)}: remove "
              f"{stop_file_path(args.out)} if present and run the same command to continue")
    return 0
