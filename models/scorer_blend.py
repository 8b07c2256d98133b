"""Compose a blend-form scorer (scorer.ep_form "blend", models/scorer.py) from two checkpoints of one planner.

The logit-form checkpoint gives everything but the ratio branch: the world model, the heads and its scorer
(whose EP head is the logit reading). The ratio-form checkpoint, a scorer refit of the same planner
(`awam train --stage scorer --preset tiny-road-ep-ratio`), gives the branch: its scorer.encoder.*,
scorer.traj_mlp.* and scorer.heads.ep.* become scorer.ratio_branch.encoder.*, .traj_mlp.* and .ep_head.*.
Nothing is trained: the blended EP is the mean of the two readings (BLEND_RATIO_WEIGHT).

Refused (CheckpointError naming the file and the reason): a checkpoint in the wrong form, a preset whose config
differs from a checkpoint's in more than scorer.ep_form, and two checkpoints whose tensors outside scorer.*
differ (they would not be one planner).
"""
from __future__ import annotations

import dataclasses
import os
from pathlib import Path

import torch

from models.awam import AdaptiveWAM
from models.checkpoint import (RANDOM_INIT_PREFIX, CheckpointError, _listing, load_checkpoint, overlay_base,
                               parse_random_init, random_init_model, read_header, refuse_other_config)
from models.config import preset

BRANCH_KEYS = {"scorer.encoder.": "scorer.ratio_branch.encoder.",
               "scorer.traj_mlp.": "scorer.ratio_branch.traj_mlp.",
               "scorer.heads.ep.": "scorer.ratio_branch.ep_head."}
"""A ratio-form checkpoint's key prefix -> the blend checkpoint's."""
DEFAULT_BLEND_PRESET = "tiny-road-ep-blend"


def branch_tensors(ratio_state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """A ratio-form model's state dict -> the blend's scorer.ratio_branch.* tensors (BRANCH_KEYS)."""
    return {new + k[len(old):]: v for k, v in ratio_state.items()
            for old, new in BRANCH_KEYS.items() if k.startswith(old)}


def _check_form(path: Path, preset_name: str, form: str):
    cfg = read_header(path)[0]
    if cfg.scorer.ep_form != form:
        raise CheckpointError(f"{path}: its scorer reads EP in the {cfg.scorer.ep_form!r} form, a blend needs "
                              f"a {form!r}-form checkpoint here")
    target = preset(preset_name)
    if target.scorer.ep_form != "blend":
        raise CheckpointError(f"preset '{preset_name}' reads EP in the {target.scorer.ep_form!r} form, not 'blend'")
    same = dataclasses.replace(target, name=cfg.name, scorer=dataclasses.replace(target.scorer, ep_form=form))
    refuse_other_config(path, preset_name, cfg, same, "scorer.ep_form")


def blend_checkpoints(logit_path: str | os.PathLike, ratio_path: str | os.PathLike,
                      preset_name: str = DEFAULT_BLEND_PRESET) -> tuple[AdaptiveWAM, str, list[str]]:
    """(the blend-form model in eval mode, its base spec "random-init:PRESET:SEED" with the logit checkpoint's
    seed, every state-dict key: all are carried). See the module docstring for what comes from where."""
    logit_path, ratio_path = Path(logit_path), Path(ratio_path)
    _check_form(logit_path, preset_name, "logit")
    _check_form(ratio_path, preset_name, "ratio")
    logit_state = load_checkpoint(logit_path).state_dict()
    ratio_state = load_checkpoint(ratio_path).state_dict()
    planner = [k for k in logit_state if not k.startswith("scorer.")]
    differ = [k for k in planner if not torch.equal(logit_state[k], ratio_state[k])]
    if differ:
        raise CheckpointError(f"{ratio_path}: {len(differ)} tensor(s) outside scorer.* differ from {logit_path}'s "
                              f"({_listing(differ)}); a blend needs two scorers of one planner")
    old_base = overlay_base(logit_path, None)
    seed = parse_random_init(old_base)[1] if old_base else 0
    base = f"{RANDOM_INIT_PREFIX}{preset_name}:{seed}"
    model = random_init_model(preset_name, seed)
    missing, unexpected = model.load_state_dict({**logit_state, **branch_tensors(ratio_state)}, strict=False)
    if missing or unexpected:  # the key maps above cover the branch exactly; a guard against their drift
        raise CheckpointError(f"blend of {logit_path} and {ratio_path}: missing {_listing(missing)}, "
                              f"unexpected {_listing(unexpected)}")
    return model.eval(), base, sorted(model.state_dict())
