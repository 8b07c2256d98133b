"""Head target "road-mlp-residual" (models/road_prior.py): the camera-informed prior reads the road from the
exit tokens, is fitted out of fold and stays frozen in every stage (its export: tests/test_head.py)."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from models.config import tiny
from models.road_prior import (ROAD_ESTIMATE_DIM, RoadPriorConfig, RoadReadout, fit_road_readout, out_of_fold,
                               r_squared, train_road_prior)

SMALL_GRID = (1, 2, 3)  # F, H, W: six tokens


def _tokens(n: int, dim: int = 8, seed: int = 0) -> torch.Tensor:
    return torch.randn(n, 6, dim, generator=torch.Generator().manual_seed(seed))


def _road_cfg():
    cfg = tiny()
    return dataclasses.replace(cfg, head=dataclasses.replace(cfg.head, target="road-mlp-residual"))


def test_fit_road_readout_learns_a_layout_the_tokens_carry():
    h = _tokens(200)
    offsets = torch.stack([h[:, k % 6, k % 8] * (0.5 + 0.1 * k) for k in range(ROAD_ESTIMATE_DIM)], dim=1)
    readout = RoadReadout(8, SMALL_GRID, channels=16)
    before = r_squared(readout.raw(h).detach(), offsets)
    fit_road_readout(readout, h, offsets, RoadPriorConfig(steps=400, dropout=0.0, weight_decay=0.0, lr=3e-3))
    with torch.no_grad():
        after = r_squared(readout.raw(h), offsets)
    assert before < 0.1 and after > 0.9, (before, after)
    torch.testing.assert_close(readout.token_mean, h.mean(dim=(0, 1)))


def test_out_of_fold_estimate_of_a_scene_never_depends_on_its_own_label():
    """Changing the labels of fold 0 leaves fold 0's estimates bit for bit and moves the other folds'."""
    cfg = RoadPriorConfig(steps=20, folds=3)
    h = _tokens(30)
    offsets = torch.randn(30, ROAD_ESTIMATE_DIM, generator=torch.Generator().manual_seed(1))
    template = RoadReadout(8, SMALL_GRID, channels=4)
    first = out_of_fold(template, h, offsets, cfg)
    changed = offsets.clone()
    fold0 = torch.arange(30) % 3 == 0
    changed[fold0] += 5.0
    second = out_of_fold(template, h, changed, cfg)
    assert torch.equal(first[fold0], second[fold0])
    assert not torch.allclose(first[~fold0], second[~fold0])


def test_road_prior_is_installed_standardised_and_reads_the_exit_tokens():
    """train_road_prior sets the readout's output statistics to those of the out-of-fold estimates, the
    head's prior then depends on the tokens, and the sampled correction stays inside the prior box."""
    from models.awam import AdaptiveWAM
    from models.ego_mlp import EgoMLPConfig

    cfg = _road_cfg()
    cfg = dataclasses.replace(cfg, head=dataclasses.replace(cfg.head, plan_fit="none"))  # the box, before any fit
    torch.manual_seed(0)
    model = AdaptiveWAM(cfg).eval()
    head = model.heads[0]
    assert cfg.head.target_box == (cfg.head.prior_residual_min, cfg.head.prior_residual_range)
    g = torch.Generator().manual_seed(2)
    n, dim = 24, cfg.backbone.dim
    h = torch.randn(n, 96, dim, generator=g)
    ego, hist, expert = torch.randn(n, 8, generator=g), torch.randn(n, 12, generator=g), torch.randn(n, 8, 3, generator=g)
    offsets = h[:, :ROAD_ESTIMATE_DIM, 0]
    record = train_road_prior(head, h, offsets, ego, hist, expert, EgoMLPConfig(steps=5),
                              RoadPriorConfig(steps=5, folds=2))
    assert np.isfinite(record["oof_r2"])
    assert float(head.road_readout.out_std.min()) > 0 and not torch.equal(head.road_readout.out_std, torch.ones(12))
    with pytest.raises(ValueError, match="exit tokens"):
        head.prior(ego, hist)
    with torch.no_grad():
        prior = head.prior(ego, hist, h)
        assert not torch.allclose(prior, head.prior(ego, hist, h.roll(1, 0)))
        traj = prior + torch.randn(n, 8, 3, generator=g)
        torch.testing.assert_close(head.denormalize(head.normalize(traj, ego, hist, h), ego, hist, h), traj)
        plan = head.sample(h, ego, hist, 3 * torch.randn(n, 8, 3, generator=g), torch.randn(n, 5, 8, 3, generator=g))
    lo, rng = torch.tensor(cfg.head.prior_residual_min), torch.tensor(cfg.head.prior_residual_range)
    correction = plan - prior
    assert ((correction >= lo - 1e-4) & (correction <= lo + rng + 1e-4)).all()


def test_the_road_prior_is_frozen_in_imitation_rl_and_lora():
    """Neither the readout nor the MLP of the prior is a trainable parameter of any stage."""
    from models.awam import AdaptiveWAM
    from models.grpo import actor_parameters
    from models.head import is_prior_key
    from models.lora_train import trainable
    from models.train import freeze_base

    torch.manual_seed(0)
    model = AdaptiveWAM(_road_cfg())
    prior = {id(p) for n, p in model.named_parameters() if is_prior_key(n)}
    names = {n for n, _ in model.named_parameters() if is_prior_key(n)}
    assert any(".road_readout." in n for n in names) and any(".ego_prior." in n for n in names)
    assert not prior & {id(p) for p in freeze_base(model)}
    assert not prior & {id(p) for head in model.heads for p in actor_parameters(head)}
    assert not prior & {id(p) for p in trainable(model).values()}
    assert not is_prior_key("heads.0.proj.weight") and is_prior_key("road_readout.out.bias")


def test_a_road_prior_head_needs_the_token_grid():
    from models.head import TrajectoryHead

    with pytest.raises(ValueError, match="token grid"):
        TrajectoryHead(tiny().backbone.dim, _road_cfg().head)


def test_install_then_imitation_and_rl_leave_the_road_prior_as_installed():
    """install_road_priors fits every head's prior on real scenes (the layout from the scene records); the
    heads stage (with feature noise: the prior reads the clean tokens) and GRPO then move the action DiTs
    and leave every prior tensor, statistics included, as installed."""
    from pathlib import Path

    from models.awam import AdaptiveWAM
    from models.ego_mlp import EgoMLPConfig
    from models.grpo import GRPOConfig, train_grpo
    from models.road_prior import install_road_priors
    from models.train import TrainConfig, scene_features, slim, train
    from scenes.io import load_scene, scene_paths

    fixtures = Path(__file__).resolve().parents[1] / "scenes" / "fixtures"
    scenes = [slim(load_scene(p)) for p in scene_paths(fixtures)[:2]]
    torch.manual_seed(0)
    model = AdaptiveWAM(_road_cfg()).eval()
    feats = scene_features(model, scenes)
    fresh = {k: v.clone() for k, v in model.state_dict().items() if ".road_readout." in k}
    table = install_road_priors(model, feats, scenes, EgoMLPConfig(steps=3), RoadPriorConfig(steps=3, folds=2),
                                val=(feats, scenes))
    assert list(table) == [f"exit {b}" for b in model.cfg.exits]
    assert all(set(row) == {"oof_r2", "val_r2"} for row in table.values())
    installed = {k: v.clone() for k, v in model.state_dict().items() if ".road_readout." in k or ".ego_prior." in k}
    assert any(not torch.equal(installed[k], fresh[k]) for k in fresh)
    dit = model.state_dict()["heads.0.model.final_layer.linear.weight"].clone()
    train(model, feats, scenes, TrainConfig(steps=3, batch=4, head_sample_points=1, head_sample_scenes=1,
                                            final_scorer_steps=1, feature_noise=1.0))
    train_grpo(model, feats, scenes, GRPOConfig(steps=1, scenes_per_step=2))
    state = model.state_dict()
    assert not torch.equal(state["heads.0.model.final_layer.linear.weight"], dit)
    for k, v in installed.items():
        assert torch.equal(state[k], v), k
