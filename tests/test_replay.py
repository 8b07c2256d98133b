"""Offline replay of Algorithm 1 on scripted traces: hand-worked answers, the tie rule, the cost formula."""
import math

import numpy as np
import pytest

from calibration.replay import (CostModel, candidate_etas, policy_row, replay_adaptive, replay_fixed,
                                replay_indices, sweep)
from calibration.synthetic import write_synthetic_trace
from calibration.traces import load_trace

EXITS = (5, 9, 15)
Q = np.array([[50.0, 80.0, 80.0],   # A: tie at 80 keeps exit 9
              [90.0, 60.0, 95.0],   # B
              [70.0, 70.0, 70.0]])  # C: all tied
TRUE = np.array([[0.5, 0.9, 0.7], [0.8, 0.2, 1.0], [0.6, 0.7, 0.8]])
EXIT_MS = [[2.0, 1.0, 0.5], [3.0, 1.0, 0.5], [4.0, 1.0, 0.5]]  # segment, head, scorer_traj per exit


@pytest.fixture(scope="module")
def trace(tmp_path_factory):
    path = tmp_path_factory.mktemp("replay") / "t.jsonl"
    write_synthetic_trace(path, Q, TRUE, exits=EXITS, exit_ms=EXIT_MS, common_ms=1.0)
    return load_trace(path)


@pytest.mark.parametrize("eta, stops, selected", [
    (0.0, [0, 0, 0], [0, 0, 0]),
    (70.0, [1, 0, 0], [1, 0, 0]),
    (71.0, [1, 0, 2], [1, 0, 0]),
    (90.0, [2, 0, 2], [1, 0, 0]),
    (92.0, [2, 2, 2], [1, 2, 0]),
    (math.inf, [2, 2, 2], [1, 2, 0]),
])
def test_hand_worked_stops_and_selection(eta, stops, selected):
    stop, sel = replay_indices(Q, eta)
    assert stop.tolist() == stops and sel.tolist() == selected


def test_hand_worked_scores_latency_and_expected_cost(trace):
    p = replay_adaptive(trace, TRUE, 90.0)
    # A: stop B15, returns B9 (0.9); B: stop B5 (0.8); C: stop B15, returns B5 (0.6)
    assert p.score.tolist() == [0.9, 0.8, 0.6]
    # common 5 x 1 ms; attempted exits cost 3.5, 4.5, 5.5 ms -> 18.5, 8.5, 18.5
    assert p.latency_ms.tolist() == [18.5, 8.5, 18.5]
    assert p.expected_ms == pytest.approx((8.5 + 2 * 18.5) / 3)
    fixed9 = replay_fixed(trace, TRUE, 1)
    assert fixed9.latency_ms.tolist() == [11.5, 11.5, 11.5]  # 5 + (2 + 3) + 1 + 0.5
    assert fixed9.score.tolist() == [0.9, 0.2, 0.7]
    assert replay_fixed(trace, TRUE, 2).kind == "full"
    row = policy_row(p, list(EXITS), 15)
    assert row["exit_histogram"] == {"5": pytest.approx(1 / 3), "9": 0.0, "15": pytest.approx(2 / 3)}
    assert row["mean_score"] == pytest.approx(100 * 2.3 / 3)


def _contract_loop(q_row, eta):
    """docs/contracts.md pseudo-code, literally."""
    best = None
    for j, q in enumerate(q_row):
        if best is None or q > q_row[best]:
            best = j
        if q_row[best] >= eta or j == len(q_row) - 1:
            return j, best


def test_vectorized_replay_equals_contract_loop_on_random_ties():
    rng = np.random.default_rng(3)
    q = rng.integers(60, 100, size=(300, 6)).astype(float)  # many ties
    for eta in candidate_etas(q, grid=[0, 55, 77.5, 100, 150]):
        stop, sel = replay_indices(q, eta)
        for i in range(len(q)):
            assert (stop[i], sel[i]) == _contract_loop(q[i], eta)


def test_candidates_cover_grid_distinct_q_and_inf():
    etas = candidate_etas(Q, grid=[0, 50, 100])
    assert etas[-1] == math.inf
    assert set(etas[:-1]) == {0.0, 50.0, 60.0, 70.0, 80.0, 90.0, 95.0, 100.0}
    assert etas[:-1] == sorted(etas[:-1])


def test_cost_model_differs_from_measured_mean_when_times_vary(tmp_path):
    rng = np.random.default_rng(0)
    n = 50
    q = rng.uniform(50, 100, size=(n, 3))
    ex = rng.uniform(1, 5, size=(n, 3, 3))
    path = tmp_path / "t.jsonl"
    write_synthetic_trace(path, q, rng.uniform(size=(n, 3)), exits=EXITS, exit_ms=ex)
    t = load_trace(path)
    fixed, adaptive = sweep(t, t.true_score)
    cm = CostModel.from_trace(t)
    # fixed full path: the formula is the mean of the measured latency exactly (linear in stage means)
    assert fixed[-1].expected_ms == pytest.approx(fixed[-1].stat_ms("mean"))
    assert cm.c_bb.shape == (3,) and np.all(np.diff(cm.c_bb) > 0)
    mid = [p for p in adaptive if 0 < np.mean(p.stop == 0) < 1]
    assert mid and any(abs(p.expected_ms - p.stat_ms("mean")) > 1e-6 for p in mid)
