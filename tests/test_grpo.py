"""Planner-only GRPO as the paper's appendix gives it: RL reward weights, per-group advantages, the gamma
discount over denoising steps, the log-prob clamp, and a real update that touches only the action DiTs."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from models.checkpoint import random_init_model
from models.grpo import (GRPOConfig, chain_log_prob, group_advantages, reward, rollout_steps, sample_chain,
                         step_weights, train_grpo)
from models.train import scene_features, slim
from scenes.io import load_scene, scene_paths

pytestmark = pytest.mark.usefixtures("torch_one_thread")
FIXTURES = Path(__file__).resolve().parents[1] / "scenes" / "fixtures"


def test_reward_uses_the_rl_weights_inside_the_multiplicative_terms():
    # columns nc, dac, ddc, ttc, ep, comf
    comps = np.array([[1, 1, 0, 1, 1, 1],      # DDC has weight 0
                      [1, 1, 1, 0, 1, 1],      # TTC missing: (10 + 2) / 17
                      [1, 1, 1, 1, 0, 1],      # EP missing: (5 + 2) / 17
                      [0, 1, 1, 1, 1, 1],      # a collision zeroes it
                      [1, 0.5, 1, 1, 1, 0]], np.float64)
    np.testing.assert_allclose(reward(comps), [1.0, 12 / 17, 7 / 17, 0.0, 0.5 * 15 / 17])


def test_advantages_are_standardised_within_each_group_and_steps_discounted_by_gamma():
    r = torch.tensor([[0.1, 0.2, 0.3, 0.4], [5.0, 5.0, 5.0, 7.0]])
    a = group_advantages(r)
    torch.testing.assert_close(a.mean(1), torch.zeros(2), atol=1e-6, rtol=0)
    torch.testing.assert_close(a.std(1, unbiased=False), torch.ones(2), atol=1e-5, rtol=0)
    assert torch.equal(group_advantages(torch.full((1, 8), 0.7)), torch.zeros(1, 8))
    torch.testing.assert_close(step_weights(5, 0.6), torch.tensor([0.1296, 0.216, 0.36, 0.6, 1.0]))


def test_log_prob_is_clamped_to_minus_five_two_and_averaged_per_step():
    head = random_init_model("tiny", 0).heads[0]
    steps = rollout_steps(head, 1.0)
    h, ego, hist = torch.zeros(2, 4, 128), torch.zeros(2, 8), torch.zeros(2, 12)
    chain = sample_chain(head, h, ego, hist, steps, torch.Generator().manual_seed(0))
    assert chain.shape == (2, len(steps) + 1, 8, 3)
    logp = chain_log_prob(head, h, ego, hist, chain, steps)
    assert logp.shape == (2, len(steps)) and bool((logp <= 2.0).all()) and bool((logp >= -5.0).all())
    far = chain.clone()
    far[:, 1:] += 100.0
    assert torch.equal(chain_log_prob(head, h, ego, hist, far, steps), torch.full((2, len(steps)), -5.0))


def test_a_grpo_step_updates_only_the_action_dits():
    scenes = [slim(load_scene(p)) for p in scene_paths(FIXTURES)[:2]]
    model = random_init_model("tiny", 0)
    feats = scene_features(model, scenes)
    before = {k: v.clone() for k, v in model.state_dict().items()}
    log = train_grpo(model, feats, scenes, GRPOConfig(steps=2, scenes_per_step=2))
    assert len(log) == 2 and len(log[0]["reward"]) == len(model.cfg.exits)
    changed = {k for k, v in model.state_dict().items() if not torch.equal(v, before[k])}
    assert changed and all(k.startswith("heads.") and ".proj." not in k and ".ego_prior." not in k for k in changed)
    assert not any(p.requires_grad for p in model.parameters())


def test_grpo_resumed_from_its_state_gives_the_weights_of_an_uninterrupted_run(tmp_path):
    """The behaviour-cloning references are the heads the run starts from, so a resumed run that starts
    from the same checkpoint continues bit for bit (one thread); another resume key is refused."""
    from models.train import TrainingPaused
    from models.train_state import TrainStateError

    torch.set_num_threads(1)
    scenes = [slim(load_scene(p)) for p in scene_paths(FIXTURES)[:2]]
    feats = scene_features(random_init_model("tiny", 0), scenes)
    gc = GRPOConfig(steps=3, scenes_per_step=1, lr=1e-3)
    straight = random_init_model("tiny", 0)
    train_grpo(straight, feats, scenes, gc)
    state = tmp_path / "rl.safetensors.state.pt"
    with pytest.raises(TrainingPaused):
        train_grpo(random_init_model("tiny", 0), feats, scenes, gc, state_file=state, stop_after=2, resume_key="k")
    phases = []
    resumed = random_init_model("tiny", 0)
    train_grpo(resumed, feats, scenes, gc, state_file=state, resume_key="k", on_phase=phases.append)
    assert phases == [f"resumed at step 2 from {state}"]
    a, b, init = straight.state_dict(), resumed.state_dict(), random_init_model("tiny", 0).state_dict()
    assert any(not torch.equal(a[k], init[k]) for k in a)
    for name in a:
        assert torch.equal(a[name], b[name]), name
    with pytest.raises(TrainStateError, match="another config"):
        train_grpo(random_init_model("tiny", 0), feats, scenes, gc, state_file=state, resume_key="other")


def test_imitation_and_rl_leave_the_ego_prior_of_target_ego_mlp_residual_as_installed():
    """Heads of target "ego-mlp-residual" get the trained baseline as their prior (models.ego_mlp.install_prior);
    the heads stage (models.train.train) and GRPO then move their action DiTs and never the prior."""
    import dataclasses

    from models.awam import AdaptiveWAM
    from models.config import tiny
    from models.ego_mlp import EgoMLPConfig, ego_inputs, install_prior, train_ego_mlp
    from models.train import TrainConfig, train

    scenes = [slim(load_scene(p)) for p in scene_paths(FIXTURES)[:2]]
    cfg = tiny()
    cfg = dataclasses.replace(cfg, head=dataclasses.replace(cfg.head, target="ego-mlp-residual"))
    torch.manual_seed(0)
    model = AdaptiveWAM(cfg).eval()
    baseline = train_ego_mlp(*ego_inputs(scenes), EgoMLPConfig(steps=5))
    assert install_prior(model, baseline) == len(model.heads)
    installed = {k: v.clone() for k, v in model.state_dict().items() if ".ego_prior." in k}
    assert len(installed) == 6 * len(model.heads)
    for k, v in installed.items():
        assert torch.equal(v, baseline.state_dict()[k.split(".ego_prior.")[1]]), k
    feats = scene_features(model, scenes)
    dit = model.state_dict()["heads.0.model.final_layer.linear.weight"].clone()
    train(model, feats, scenes, TrainConfig(steps=3, batch=4, head_sample_points=1, head_sample_scenes=1,
                                            final_scorer_steps=1))
    after_imitation = model.state_dict()["heads.0.model.final_layer.linear.weight"].clone()
    train_grpo(model, feats, scenes, GRPOConfig(steps=2, scenes_per_step=2))
    state = model.state_dict()
    assert not torch.equal(after_imitation, dit)
    assert not torch.equal(state["heads.0.model.final_layer.linear.weight"], after_imitation)
    for k, v in installed.items():
        assert torch.equal(state[k], v), k
