"""Does an exit's scene feature say anything about the expert's future that the ego state does not?

Per exit, the ego-status MLP (models/ego_mlp.py: its network, recipe and seed) is trained on the ego
inputs plus that exit's scene tokens mean-pooled ([N, D], standardised by the train scenes' mean and std,
Gaussian noise of std `noise` during training), beside the same MLP on the ego inputs alone. Both are
scored by their val ADE (metres: the xy error averaged over the 8 poses). Features that carry information
about the future lower the val ADE; features that only tell the train scenes apart are memorised (train ADE
falls) and raise it. Seconds per exit, against the half hour a head set takes, so a world-model change
can be judged before heads are trained on it (`awam train --stage probe`).

Two more rows bound and locate what is missing. The *road-layout oracle* gives the same MLP the true
layout of the road ahead from the scene record (`road_layout`: the lane centrelines nearest the ego at 0,
20 and 40 m), privileged information no planner has: how much a perfect perception of the road would
lower the val ADE. The *readout* asks how much of that layout each exit's tokens carry linearly: a ridge
regression from the tokens (each projected onto the train tokens' first `READOUT_PCA` principal axes,
all L kept, so where a lane is in the image survives) to the layout, with R^2 on the val scenes. The same
readout of the camera image itself (downsampled to CAMERA_READOUT_WH, each pixel a 3-channel token) is the
reference: a world model whose tokens give less than its own input pixels has lost road geometry.
"""
from __future__ import annotations

import numpy as np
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


LAYOUT_X_M = (0.0, 20.0, 40.0)
"""Longitudinal stations (ego frame, metres ahead of the rear axle) at which `road_layout` reads lanes."""
LAYOUT_LANES = 4
LAYOUT_WINDOW_M = 3.0
LAYOUT_Y_SCALE_M = 5.0
READOUT_PCA = 8
READOUT_ALPHAS = (1.0, 10.0, 100.0, 1000.0, 10000.0)
CAMERA_READOUT_WH = (32, 16)


def camera_tokens(scene) -> np.ndarray:
    """float32 [H * W, 3]: the t = 0 camera (uint8 RGB) area-downsampled to CAMERA_READOUT_WH, in [0, 1]."""
    import cv2

    small = cv2.resize(np.asarray(scene.camera), CAMERA_READOUT_WH, interpolation=cv2.INTER_AREA)
    return (small.reshape(-1, 3).astype(np.float32) / 255.0)


def road_layout(scene) -> np.ndarray:
    """float32 [len(LAYOUT_X_M) * 2 * LAYOUT_LANES]: per station x0, the lateral offsets y / 5 m of the
    LAYOUT_LANES lane centrelines nearest the ego there (each strip's sample nearest x0 within 3 m; nearest
    |y| first, 0 where fewer lanes), then their presence (1 / 0). Every lane counts, either direction."""
    out = np.zeros((len(LAYOUT_X_M), 2, LAYOUT_LANES), np.float32)
    points, strip = np.asarray(scene.lane_points), np.asarray(scene.lane_strip)
    for k, x0 in enumerate(LAYOUT_X_M):
        near = np.abs(points[:, 0] - x0) < LAYOUT_WINDOW_M
        ys = []
        for s in np.unique(strip[near]):
            rows = np.flatnonzero(near & (strip == s))
            ys.append(points[rows[np.argmin(np.abs(points[rows, 0] - x0))], 1])
        ys = np.array(sorted(ys, key=abs)[:LAYOUT_LANES], np.float32)
        out[k, 0, :len(ys)] = ys / LAYOUT_Y_SCALE_M
        out[k, 1, :len(ys)] = 1.0
    return out.reshape(-1)


def layout_offsets(layout: torch.Tensor) -> torch.Tensor:
    """[N, 3 * LAYOUT_LANES]: the offset half of `road_layout` rows (the readout's R^2 is taken on these)."""
    return layout.view(len(layout), len(LAYOUT_X_M), 2, LAYOUT_LANES)[:, :, 0].reshape(len(layout), -1)


def scene_layouts(scenes) -> torch.Tensor:
    """[N, 24] float32: `road_layout` of each scene record."""
    return torch.from_numpy(np.stack([road_layout(s) for s in scenes]))


def r_squared(pred: torch.Tensor, target: torch.Tensor) -> float:
    """1 - SSE / SST pooled over all entries of [N, T], SST about the per-column mean of target."""
    return float(1 - ((pred - target) ** 2).sum() / ((target - target.mean(0)) ** 2).sum())


def _ridge(x: torch.Tensor, y: torch.Tensor, alpha: float) -> tuple[torch.Tensor, torch.Tensor]:
    w = torch.linalg.solve(x.T @ x + alpha * torch.eye(x.shape[1], dtype=x.dtype), x.T @ (y - y.mean(0)))
    return w, y.mean(0)


def readout_r2(train_tokens: torch.Tensor, val_tokens: torch.Tensor, train_target: torch.Tensor,
               val_target: torch.Tensor) -> dict:
    """Linear readout of `*_target` [N, T] from `*_tokens` [N, L, D]: tokens projected onto the train
    tokens' first min(READOUT_PCA, D) principal axes ([N, L * READOUT_PCA], standardised by train), ridge with the
    alpha of READOUT_ALPHAS that fits the first 5/6 of train best on its last 1/6, refit on all of train.
    {"alpha", "train_r2", "val_r2"}, R^2 pooled over the T targets. float64 throughout."""
    tt, vt = train_tokens.double(), val_tokens.double()
    flat = tt.reshape(-1, tt.shape[-1])
    mean = flat.mean(0)
    _, _, vh = torch.linalg.svd(flat[:: max(1, len(flat) // 20000)] - mean, full_matrices=False)
    axes = vh[:READOUT_PCA].T
    xt, xv = ((tt - mean) @ axes).flatten(1), ((vt - mean) @ axes).flatten(1)
    mu, sd = xt.mean(0), xt.std(0) + 1e-6
    xt, xv = (xt - mu) / sd, (xv - mu) / sd
    yt, yv = train_target.double(), val_target.double()

    def r2(x, y, fit):
        w, b = fit
        return r_squared(x @ w + b, y)

    cut = len(xt) - max(1, len(xt) // 6)
    alpha = max(READOUT_ALPHAS, key=lambda a: r2(xt[cut:], yt[cut:], _ridge(xt[:cut], yt[:cut], a)))
    fit = _ridge(xt, yt, alpha)
    return {"alpha": alpha, "train_r2": r2(xt, yt, fit), "val_r2": r2(xv, yv, fit)}


def probe_road_layout(train: SceneFeatures, val: SceneFeatures, train_layout: torch.Tensor,
                      val_layout: torch.Tensor, exits, cfg: EgoMLPConfig, noise: float, progress=None,
                      camera: tuple[torch.Tensor, torch.Tensor] | None = None) -> dict:
    """`*_layout` [N, 24]: `road_layout` of each scene; `camera`: (train, val) `camera_tokens` stacks.
    {"oracle": probe(...) of the MLP given the true layout, "readout": {"camera pixels": readout_r2(the
    camera -> the layout's offsets) if camera is given, "exit L": readout_r2(exit L's tokens -> ...)}}."""
    out = {"oracle": probe(train, val, train_layout, val_layout, cfg, noise), "readout": {}}
    targets = layout_offsets(train_layout), layout_offsets(val_layout)
    if camera is not None:
        out["readout"]["camera pixels"] = readout_r2(*camera, *targets)
    items = list(enumerate(exits))
    for e, block in (progress(items, len(items), "readout") if progress else items):
        out["readout"][f"exit {block}"] = readout_r2(train.exit_hidden[:, e], val.exit_hidden[:, e], *targets)
    return out
