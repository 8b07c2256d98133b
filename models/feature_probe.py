"""Does an exit's scene feature say anything about the expert's future that the ego state does not?

Per exit, the ego-status MLP (models/ego_mlp.py: its network, recipe and seed) is trained on the ego
inputs plus that exit's scene tokens mean-pooled ([N, D], standardised by the train scenes' mean and std,
Gaussian noise of std `noise` during training), beside the same MLP on the ego inputs alone. Both are
scored by their val ADE (metres: the xy error averaged over the 8 poses). Features that carry information
about the future lower the val ADE; features that only tell the train scenes apart are memorised (train ADE
falls) and raise it. Seconds per exit, against the half hour a head set takes, so a world-model change
can be judged before heads are trained on it (`awam train --stage probe`).
"""
from __future__ import annotations

import torch

from models.ego_mlp import EgoMLPConfig, train_ego_mlp
from models.train import SceneFeatures


def pooled_tokens(feats: SceneFeatures, exit_index: int) -> torch.Tensor:
    """[N, D]: the mean over the L tokens of exit `exit_index`'s hidden states."""
    return feats.exit_hidden[:, exit_index].mean(dim=1)


def ade_m(pred: torch.Tensor, expert: torch.Tensor) -> float:
    """Mean xy distance in metres between [N, 8, 3] trajectories."""
    return float((pred[..., :2] - expert[..., :2]).norm(dim=-1).mean())


@torch.no_grad()
def _ades(model, feats: SceneFeatures, extra) -> float:
    return ade_m(model(feats.ego_status, feats.history, extra), feats.expert)


def probe(train: SceneFeatures, val: SceneFeatures, train_extra: torch.Tensor | None,
          val_extra: torch.Tensor | None, cfg: EgoMLPConfig, noise: float) -> dict:
    """{"train_ade_m", "val_ade_m"} of the MLP on the ego inputs plus `*_extra` [N, F] (None: ego alone)."""
    if train_extra is not None:
        mean, std = train_extra.mean(0), train_extra.std(0) + 1e-6
        train_extra, val_extra = (train_extra - mean) / std, (val_extra - mean) / std
    model = train_ego_mlp(train.ego_status, train.history, train.expert, cfg, train_extra, noise)
    return {"train_ade_m": _ades(model, train, train_extra), "val_ade_m": _ades(model, val, val_extra)}


def probe_exits(train: SceneFeatures, val: SceneFeatures, exits, cfg: EgoMLPConfig, noise: float,
                progress=None) -> dict:
    """{"ego_only": probe(...), "exit L": probe(... pooled exit tokens ...) for each exit block L}."""
    out = {"ego_only": probe(train, val, None, None, cfg, noise)}
    items = list(enumerate(exits))
    for e, block in (progress(items, len(items), "probe") if progress else items):
        out[f"exit {block}"] = probe(train, val, pooled_tokens(train, e), pooled_tokens(val, e), cfg, noise)
    return out
