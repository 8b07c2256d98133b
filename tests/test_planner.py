"""Reference planner: Algorithm 1 on scripted scores, and every mode on a random-init tiny model."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from models.awam import AdaptiveWAM
from models.config import tiny
from models.planner import PlanInputs, head_inputs, plan, select_adaptive
from runtime.noise import draw_plan_noise
from runtime.text import build_caption, tokenize

EXITS = (5, 9, 15, 18, 22, 30)


# --- Algorithm 1 on scripted scores -------------------------------------------------------------------

def test_early_exit_at_first_exit_reaching_eta():
    assert select_adaptive([40.0, 85.0, 95.0, 99.0, 99.0, 99.0], 80.0) == (1, 1)
    assert select_adaptive([81.0, 85.0], 80.0) == (0, 0)


def test_fall_through_to_last_exit_returns_best_of_all():
    qs = [40.0, 70.0, 55.0, 79.0, 20.0, 60.0]
    assert select_adaptive(qs, 80.0) == (5, 3)
    assert select_adaptive(qs, math.inf) == (5, 3)


def test_best_so_far_can_stop_with_an_earlier_trajectory():
    # The best accumulated Q decides; stop only when it reaches eta (here exit 3 reaches it itself).
    assert select_adaptive([60.0, 50.0, 90.0, 10.0, 10.0, 10.0], 60.0) == (0, 0)
    assert select_adaptive([59.0, 50.0, 61.0, 10.0, 10.0, 10.0], 60.0) == (2, 2)


def test_ties_keep_the_earlier_exit():
    assert select_adaptive([70.0, 70.0, 70.0, 70.0, 70.0, 70.0], 101.0) == (5, 0)
    assert select_adaptive([50.0, 70.0, 70.0, 60.0, 70.0, 69.0], 101.0) == (5, 1)
    assert select_adaptive([50.0, 80.0, 80.0], 80.0) == (1, 1)


def test_eta_zero_and_eta_hundred():
    qs = [0.0, 12.0, 99.9, 100.0, 3.0, 100.0]
    assert select_adaptive(qs, 0.0) == (0, 0)
    assert select_adaptive(qs, 100.0) == (3, 3)  # Q = 100 reaches eta = 100 (>=)
    assert select_adaptive([99.0] * 6, 100.0) == (5, 0)
    assert select_adaptive(qs, 100.5) == (5, 3)


def test_select_adaptive_refuses_nan_and_empty():
    with pytest.raises(ValueError, match="NaN"):
        select_adaptive([1.0, float("nan")], 101.0)
    with pytest.raises(ValueError, match="NaN"):
        select_adaptive([1.0], float("nan"))
    with pytest.raises(ValueError, match="at least one"):
        select_adaptive([], 50.0)


def test_head_inputs_follow_the_contract():
    hist = np.arange(28, dtype=np.float32).reshape(4, 7)
    command = np.array([0, 0, 1, 0], np.float32)
    ego, history = head_inputs(hist, command)
    np.testing.assert_array_equal(ego, [0, 0, 1, 0, 24, 25, 26, 27])
    np.testing.assert_array_equal(history, [0, 1, 2, 7, 8, 9, 14, 15, 16, 21, 22, 23])
    with pytest.raises(ValueError):
        head_inputs(hist[:3], command)


# --- the planner on a random-init tiny model -----------------------------------------------------------

@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    m = AdaptiveWAM(tiny()).eval()
    with torch.no_grad():  # zero-init adaLN hides the cross-attention; give the heads some modulation
        for name, p in m.heads.named_parameters():
            if "adaLN_modulation" in name or "modulation_proj" in name:
                p.normal_(0, 0.05)
    return m


@pytest.fixture(scope="module")
def inputs():
    cfg = tiny()
    g = torch.Generator().manual_seed(5)
    hist = np.zeros((4, 7), np.float32)
    hist[:, 0] = [-6.0, -4.0, -2.0, 0.0]
    hist[:, 3] = 4.0
    ids = torch.from_numpy(tokenize(build_caption(hist, cfg.to_dict()), cfg.text.n_tokens))[None]
    return PlanInputs(backbone_image=torch.rand(1, 3, 128, 256, generator=g) * 2 - 1,
                      scorer_image=torch.randn(1, 3, 112, 224, generator=g), token_ids=ids,
                      ego_history=hist, command=np.array([0, 1, 0, 0], np.float32))


@pytest.fixture(scope="module")
def noise():
    return draw_plan_noise(tiny().to_dict(), seed=11)


@pytest.fixture(scope="module")
def traced(model, inputs, noise):
    return plan(model, inputs, noise, mode="trace")


def test_trace_attempts_every_exit_and_equals_fixed_mode_per_exit(model, inputs, noise, traced):
    assert [a.exit for a in traced.attempts] == list(EXITS)
    assert traced.exit_block == 30
    qs = [a.q for a in traced.attempts]
    assert traced.selected_exit == EXITS[select_adaptive(qs, math.inf)[1]]
    np.testing.assert_array_equal(traced.trajectory, traced.attempts[EXITS.index(traced.selected_exit)].trajectory)
    for attempt in traced.attempts:
        assert attempt.trajectory.shape == (8, 3) and attempt.trajectory.dtype == np.float32
        assert attempt.components.shape == (6,) and np.all((attempt.components > 0) & (attempt.components < 1))
        assert 0.0 <= attempt.q <= 100.0
    for l in (5, 30):
        fixed = plan(model, inputs, noise, mode="fixed", exit=l)
        assert (fixed.exit_block, fixed.selected_exit, len(fixed.attempts)) == (l, l, 1)
        ref = traced.attempts[EXITS.index(l)]
        np.testing.assert_allclose(fixed.trajectory, ref.trajectory, atol=1e-5)
        np.testing.assert_allclose(fixed.attempts[0].components, ref.components, atol=1e-6)
    # different exits give different trajectories (independent heads, different depth)
    assert not np.allclose(traced.attempts[0].trajectory, traced.attempts[-1].trajectory)


def test_full_mode_is_fixed_at_the_last_exit(model, inputs, noise, traced):
    full = plan(model, inputs, noise, mode="full")
    assert (full.exit_block, full.selected_exit) == (30, 30)
    np.testing.assert_allclose(full.trajectory, traced.attempts[-1].trajectory, atol=1e-5)


def test_adaptive_follows_algorithm_1_against_the_trace(model, inputs, noise, traced):
    qs = [a.q for a in traced.attempts]
    for eta in (0.0, sorted(qs)[2], sorted(qs)[4], max(qs), 101.0):
        result = plan(model, inputs, noise, mode="adaptive", eta=eta)
        stop, best = select_adaptive(qs, eta)
        assert result.exit_block == EXITS[stop] and result.selected_exit == EXITS[best], eta
        assert [a.exit for a in result.attempts] == list(EXITS[:stop + 1])
        np.testing.assert_allclose(result.trajectory, traced.attempts[best].trajectory, atol=1e-5)
        assert result.q == pytest.approx(qs[best], abs=1e-4)
    with pytest.raises(ValueError, match="eta"):
        plan(model, inputs, noise, mode="adaptive")


def test_deterministic_with_fixed_noise_and_sensitive_to_it(model, inputs, noise, traced):
    again = plan(model, inputs, noise, mode="trace")
    for a, b in zip(traced.attempts, again.attempts):
        np.testing.assert_array_equal(a.trajectory, b.trajectory)
        assert a.q == b.q
    other = plan(model, inputs, draw_plan_noise(tiny().to_dict(), seed=12), mode="fixed", exit=5)
    assert not np.allclose(other.trajectory, traced.attempts[0].trajectory)


def test_timings_name_every_stage(model, inputs, noise, traced):
    expected = {"text", "image_encoder", "prologue", "scorer_image", "total"}
    expected |= {f"{stage}@{l}" for l in EXITS for stage in ("segment", "head", "scorer_traj")}
    assert set(traced.timings_ms) == expected
    assert all(v >= 0 for v in traced.timings_ms.values())
    assert set(plan(model, inputs, noise, mode="fixed", exit=9).timings_ms) == {
        "text", "image_encoder", "prologue", "scorer_image", "total", "segment@9", "head@9", "scorer_traj@9"}


def test_each_block_runs_once_per_plan_and_resuming_equals_uninterrupted(model, inputs, noise):
    calls = [0] * len(model.backbone.blocks)
    hooks = [block.register_forward_hook(lambda *_, i=i: calls.__setitem__(i, calls[i] + 1))
             for i, block in enumerate(model.backbone.blocks)]
    try:
        plan(model, inputs, noise, mode="trace")
        assert calls == [1] * 30
        calls[:] = [0] * 30
        plan(model, inputs, noise, mode="adaptive", eta=0.0)
        assert calls == [1] * 5 + [0] * 25
    finally:
        for h in hooks:
            h.remove()
    with torch.no_grad():
        state = model.prologue(inputs.backbone_image, torch.from_numpy(noise["video_noise"]), inputs.token_ids)
        whole = model.run_segment(state, state.tokens, 0, 30)
        x, done = state.tokens, 0
        for l in EXITS:
            x, done = model.run_segment(state, x, done, l), l
        torch.testing.assert_close(x, whole, rtol=0, atol=1e-5)


def test_bad_mode_exit_and_noise_are_refused(model, inputs, noise):
    with pytest.raises(ValueError, match="mode"):
        plan(model, inputs, noise, mode="fast")
    with pytest.raises(ValueError, match="exit"):
        plan(model, inputs, noise, mode="fixed", exit=7)
    broken = dict(noise)
    broken["head_noise_init/5"] = np.zeros((8, 2), np.float32)
    with pytest.raises(ValueError, match="head_noise_init/5"):
        plan(model, inputs, broken, mode="fixed", exit=5)
