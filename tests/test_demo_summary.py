"""The demo's conclusion line is computed from the numbers (calibration.demo.conclusion), not canned."""
from __future__ import annotations

import numpy as np

from calibration.demo import conclusion
from calibration.replay import Policy


def _policy(name, kind, eta, exit_, score, latency_ms):
    n = 4
    return Policy(name, kind, eta, exit_, np.zeros(n, int), np.zeros(n, int), np.full(n, score),
                  np.full(n, latency_ms), latency_ms)


FIXED = [_policy("fixed B5", "fixed", None, 5, 0.60, 50.0), _policy("fixed B9", "fixed", None, 9, 0.70, 80.0),
         _policy("fixed B15", "fixed", None, 15, 0.75, 120.0)]


def test_adaptive_that_beats_the_fixed_exits_within_the_budget_says_so():
    text = conclusion(_policy("a", "adaptive", 80.0, None, 0.72, 95.0), FIXED, 100.0, "mean",
                      {"constant velocity": 71.0})
    assert text.startswith("adaptive eta=80 beats every fixed exit within the 100.0 ms budget")
    assert "fixed B9 70.00 (+2.00, paired 95% CI [+2.00, +2.00])" in text and "above the constant-velocity baseline (71.00)" in text


def test_a_fixed_exit_that_beats_the_chosen_eta_is_named():
    text = conclusion(_policy("a", "adaptive", 60.0, None, 0.65, 95.0), FIXED, 100.0, "mean",
                      {"constant velocity": 80.0}, cross_validated=63.5)
    assert text.startswith("fixed B9 beats the chosen eta=60 within this 100.0 ms budget")
    assert "65.00 (-5.00, paired 95% CI [-5.00, -5.00]; the chosen eta cross-validated: 63.50)" in text and "not above the constant-velocity baseline (80.00)" in text


def test_a_difference_whose_interval_includes_zero_is_not_called_a_win():
    """Per-scene differences of both signs: the paired interval straddles 0, so the higher mean 'scores above'
    and the line says the scenes do not separate the two; a constant difference still 'beats'."""
    chosen = _policy("a", "adaptive", 60.0, None, 0.0, 95.0)
    chosen.score[:] = [0.9, 0.5, 0.9, 0.5]  # mean 0.70
    fixed_b9 = _policy("fixed B9", "fixed", None, 9, 0.0, 80.0)
    fixed_b9.score[:] = [1.0, 0.2, 1.0, 0.2]  # mean 0.60; differences -10, +30, -10, +30 points
    text = conclusion(chosen, [FIXED[0], fixed_b9], 100.0, "mean", {})
    assert text.startswith("adaptive eta=60 scores above every fixed exit within the 100.0 ms budget (mean): 70.00 vs fixed B9 60.00")
    assert text.endswith("the interval includes 0: these 4 scenes do not tell the two apart")
    fixed_b9.score[:] = [1.0, 0.6, 1.0, 0.6]  # mean 0.80, 10 points above the adaptive policy on every scene
    text = conclusion(chosen, [FIXED[0], fixed_b9], 100.0, "mean", {})
    assert text.startswith("fixed B9 beats the chosen eta=60") and "interval includes 0" not in text


def test_no_fixed_exit_within_the_budget():
    text = conclusion(_policy("a", "adaptive", 50.0, None, 0.6, 40.0), FIXED, 45.0, "mean", {})
    assert text.startswith("no fixed exit fits the 45.0 ms budget")


def _rows(scores, totals_ms):
    """`_plan_scenes` rows (scene, result, score 0-1, agrees) with only what the figures read."""
    from types import SimpleNamespace

    return [(None, SimpleNamespace(total_ms=t), s, True) for s, t in zip(scores, totals_ms)]


def test_variant_side_by_side_shows_each_bundles_eta_score_and_latency_with_the_difference():
    from calibration.demo import planned_figures, side_by_side

    parent = planned_figures("fp32", 62.5, "calibration", _rows([0.8, 0.9, 1.0, 0.7], [10.0, 20.0, 30.0, 40.0]))
    assert (round(parent.score_mean, 9), parent.latency_mean_ms, parent.scenes) == (85.0, 25.0, 4)
    assert parent.latency_p95_ms == np.percentile([10.0, 20.0, 30.0, 40.0], 95)
    variant = planned_figures("int8-dynamic", float("inf"), "default", _rows([0.8, 0.8, 1.0, 0.6],
                                                                            [8.0, 16.0, 24.0, 32.0]))
    table = side_by_side(parent, variant).splitlines()
    assert table[0].split() == ["fp32", "int8-dynamic", "variant", "-", "parent"]
    assert table[1].split() == ["chosen", "eta", "62.5", "(calibration)", "inf", "(default)"]
    assert table[2].split() == ["mean", "true", "score", "85.00", "80.00", "-5.00"]
    assert table[3].split() == ["latency", "mean", "(ms)", "25.0", "20.0", "-5.0", "(0.80x)"]
    p95 = np.percentile([8.0, 16.0, 24.0, 32.0], 95)
    assert table[4].split()[3:] == [f"{parent.latency_p95_ms:.1f}", f"{p95:.1f}",
                                    f"{p95 - parent.latency_p95_ms:+.1f}", f"({p95 / parent.latency_p95_ms:.2f}x)"]
