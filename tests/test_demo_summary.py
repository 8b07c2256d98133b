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
    assert "fixed B9 70.00 (+2.00)" in text and "above the constant-velocity baseline (71.00)" in text


def test_a_fixed_exit_that_beats_the_chosen_eta_is_named():
    text = conclusion(_policy("a", "adaptive", 60.0, None, 0.65, 95.0), FIXED, 100.0, "mean",
                      {"constant velocity": 80.0}, cross_validated=63.5)
    assert text.startswith("fixed B9 beats the chosen eta=60 within this 100.0 ms budget")
    assert "65.00 (-5.00; the chosen eta cross-validated: 63.50)" in text and "not above the constant-velocity baseline (80.00)" in text


def test_no_fixed_exit_within_the_budget():
    text = conclusion(_policy("a", "adaptive", 50.0, None, 0.6, 40.0), FIXED, 45.0, "mean", {})
    assert text.startswith("no fixed exit fits the 45.0 ms budget")
