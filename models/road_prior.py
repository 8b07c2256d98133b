"""A camera-informed prior for the heads (target "road-mlp-residual"): the ego-status MLP given, beside the
ego state, an estimate of the road ahead that a small readout takes from the head's own exit tokens.

Why (models/default/experiments.md, "What the features lack"): the one thing the ego state lacks that
generalises at 3,000 scenes is the road layout ahead, and a planner that is given a good estimate of it
beats the ego state alone, while heads that read the tokens freely memorise the train scenes. So the prior
is made to read only the road: `RoadReadout` maps the exit tokens to the lane offsets of
`models.feature_probe.layout_offsets` (the 4 lane centrelines nearest the ego at 0, 20 and 40 m, lateral
offset / 5 m, 12 numbers), and the MLP plans from the ego state plus that estimate. The DiT then
denoises only the correction to the prior's plan, inside the prior box (`HeadConfig.prior_residual_*`).

Training (`train_road_prior`, run by the heads stage before the heads train, then frozen by every stage):
1. the readout is fitted `folds` times out of fold on the train scenes, so every train scene gets an
   estimate from a readout that never saw it: as noisy as at test time;
2. the MLP is trained on the ego inputs plus those out-of-fold estimates (standardised, Gaussian noise of
   std `estimate_noise` in training), the ego-status MLP's recipe otherwise;
3. a last readout is fitted on all train scenes; it is the one the head keeps, with the standardisation
   of step 2 folded into its output.

Shapes: exit tokens h [B, L, D] frame-major over the token grid (F, H, W) (models.awam.PrologueState.grid);
estimate [B, ROAD_ESTIMATE_DIM], standardised.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F

from models.feature_probe import LAYOUT_LANES, LAYOUT_X_M, r_squared

ROAD_ESTIMATE_DIM = len(LAYOUT_X_M) * LAYOUT_LANES
"""The lane offsets the readout estimates (models.feature_probe.layout_offsets): 3 stations x 4 lanes."""


STATISTICS = ("_mean", "_std")
"""Name endings of RoadReadout's fixed statistics (its other parameters are the fitted weights)."""


class RoadReadout(nn.Module):
    """Exit tokens [B, L, D] -> standardised road estimate [B, ROAD_ESTIMATE_DIM].

    Tokens are standardised per channel (token_mean / token_std, train statistics), mapped to `channels`
    per token, then one 3 x 3 convolution over each latent frame's (H, W) token grid, and one linear map
    of all F x H x W x channels values (where a lane is in the image is kept). The output is
    (raw - out_mean) / out_std: the MLP's input scale. The four statistics are set by `fit_road_readout` /
    `train_road_prior`, never by a gradient.
    """

    def __init__(self, dim: int, grid: tuple[int, int, int], channels: int, outputs: int = ROAD_ESTIMATE_DIM):
        super().__init__()
        self.grid = tuple(int(g) for g in grid)
        self.token = nn.Linear(dim, channels)
        self.spatial = nn.Conv3d(channels, channels, (1, 3, 3), padding=(0, 1, 1))
        self.out = nn.Linear(channels * math.prod(self.grid), outputs)
        # statistics: parameters that nothing trains (requires_grad False), so a resume point of the heads,
        # which holds their parameters, holds them too
        self.token_mean = nn.Parameter(torch.zeros(dim), requires_grad=False)
        self.token_std = nn.Parameter(torch.ones(dim), requires_grad=False)
        self.out_mean = nn.Parameter(torch.zeros(outputs), requires_grad=False)
        self.out_std = nn.Parameter(torch.ones(outputs), requires_grad=False)

    def raw(self, h: torch.Tensor, dropout: float = 0.0, gen: torch.Generator | None = None) -> torch.Tensor:
        """[B, outputs] before the output standardisation. Fitting only: `dropout` of the values before the
        last map, its mask drawn from `gen`."""
        f, hh, ww = self.grid
        x = F.relu(self.token((h - self.token_mean) / self.token_std))            # [B, L, C]
        x = x.transpose(1, 2).reshape(len(h), -1, f, hh, ww)                      # [B, C, F, H, W]
        x = F.relu(self.spatial(x)).flatten(1)
        if dropout:
            x = x * (torch.rand(x.shape, generator=gen) >= dropout) / (1 - dropout)
        return self.out(x)

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        return (self.raw(h) - self.out_mean) / self.out_std


@dataclass(frozen=True)
class RoadPriorConfig:
    """The readout's fit (AdamW, cosine lr, MSE on the lane offsets) and the prior MLP's estimate noise."""

    steps: int = 2000
    batch: int = 64
    lr: float = 1e-3
    weight_decay: float = 1e-2
    dropout: float = 0.3
    folds: int = 3
    estimate_noise: float = 1.0
    seed: int = 0


def fit_road_readout(readout: RoadReadout, hidden: torch.Tensor, offsets: torch.Tensor,
                     cfg: RoadPriorConfig) -> RoadReadout:
    """Fit `readout` in place on exit tokens [N, L, D] -> lane offsets [N, ROAD_ESTIMATE_DIM]; sets its token
    statistics from `hidden`, leaves its output statistics as they are. Deterministic per cfg.seed."""
    with torch.no_grad():
        readout.token_mean.copy_(hidden.mean(dim=(0, 1)))
        readout.token_std.copy_(hidden.std(dim=(0, 1)) + 1e-6)
    weights = [p for n, p in readout.named_parameters() if not n.endswith(STATISTICS)]
    for p in weights:
        p.requires_grad_(True)
    opt = torch.optim.AdamW(weights, lr=cfg.lr, weight_decay=cfg.weight_decay)
    gen = torch.Generator().manual_seed(cfg.seed)
    for step in range(cfg.steps):
        for group in opt.param_groups:
            group["lr"] = cfg.lr * 0.5 * (1 + math.cos(math.pi * step / cfg.steps))
        idx = torch.randint(0, len(hidden), (min(cfg.batch, len(hidden)),), generator=gen)
        loss = F.mse_loss(readout.raw(hidden[idx], cfg.dropout, gen), offsets[idx])
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
    for p in weights:
        p.requires_grad_(False)
    return readout.eval()


def new_readout(template: RoadReadout, seed: int) -> RoadReadout:
    """A fresh readout of template's shape, initialised under torch.manual_seed(seed)."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return RoadReadout(template.token.in_features, template.grid, template.token.out_features,
                           template.out.out_features)


def out_of_fold(template: RoadReadout, hidden: torch.Tensor, offsets: torch.Tensor,
                cfg: RoadPriorConfig) -> torch.Tensor:
    """[N, outputs] raw estimates, scene i's from a readout fitted on the other folds (fold = i mod folds)."""
    fold = torch.arange(len(hidden)) % cfg.folds
    out = torch.zeros(len(hidden), template.out.out_features)
    for k in range(cfg.folds):
        r = fit_road_readout(new_readout(template, cfg.seed + 1 + k), hidden[fold != k], offsets[fold != k], cfg)
        with torch.no_grad():
            out[fold == k] = r.raw(hidden[fold == k])
    return out


def train_road_prior(head, hidden: torch.Tensor, offsets: torch.Tensor, ego_status: torch.Tensor,
                     history: torch.Tensor, expert: torch.Tensor, ego_cfg, cfg: RoadPriorConfig) -> dict:
    """Train and install the frozen prior of one "road-mlp-residual" head (`head.road_readout`,
    `head.ego_prior`) on the train scenes: hidden [N, L, D] its exit tokens, offsets [N, 12] the true lane
    offsets, ego_status [N, 8], history [N, 12], expert [N, 8, 3]. Returns {"oof_r2": the out-of-fold
    estimates' R^2 on train}."""
    from models.ego_mlp import train_ego_mlp

    oof = out_of_fold(head.road_readout, hidden, offsets, cfg)
    mean, std = oof.mean(0), oof.std(0) + 1e-6
    mlp = train_ego_mlp(ego_status, history, expert, ego_cfg, extra=(oof - mean) / std, extra_noise=cfg.estimate_noise)
    final = fit_road_readout(new_readout(head.road_readout, cfg.seed), hidden, offsets, cfg)
    with torch.no_grad():
        final.out_mean.copy_(mean)
        final.out_std.copy_(std)
        head.road_readout.load_state_dict(final.state_dict())
        head.ego_prior.load_state_dict(mlp.state_dict())
    return {"oof_r2": r_squared(oof, offsets)}


def install_road_priors(model, feats, scenes, ego_cfg, cfg: RoadPriorConfig = RoadPriorConfig(),
                        val: tuple | None = None, progress=None) -> dict:
    """Train the prior of every head of target "road-mlp-residual" on the train scenes (`feats`: their
    models.train.SceneFeatures, `scenes`: their records, for the true road layout); `val` (SceneFeatures,
    scenes) adds each readout's val R^2. Returns {"exit L": {"oof_r2", "val_r2"?}} ({} for other targets)."""
    from models.feature_probe import layout_offsets, scene_layouts

    heads = [(e, block) for e, block in enumerate(model.cfg.exits) if model.heads[e].cfg.target == "road-mlp-residual"]
    if not heads:
        return {}
    train_offsets = layout_offsets(scene_layouts(scenes))
    val_offsets = layout_offsets(scene_layouts(val[1])) if val is not None else None
    out = {}
    for e, block in (progress(heads, len(heads), "road prior") if progress else heads):
        head = model.heads[e]
        row = train_road_prior(head, feats.exit_hidden[:, e], train_offsets, feats.ego_status, feats.history,
                               feats.expert, ego_cfg, cfg)
        if val is not None:
            with torch.no_grad():
                row["val_r2"] = r_squared(head.road_readout.raw(val[0].exit_hidden[:, e]), val_offsets)
        out[f"exit {block}"] = row
    return out
