"""The scorer's ranking metrics on hand-made arrays whose answers can be counted by eye."""
import math

import numpy as np
import pytest

from calibration.scorer_quality import (auc, exit_selection_diagnostics, format_exit_selection, json_ready,
                                        spearman)


def test_spearman_uses_average_ranks_and_auc_counts_pairs():
    assert spearman(np.array([1.0, 2.0, 3.0]), np.array([10.0, 20.0, 30.0])) == pytest.approx(1.0)
    assert spearman(np.array([1.0, 2.0, 3.0]), np.array([3.0, 2.0, 1.0])) == pytest.approx(-1.0)
    assert math.isnan(spearman(np.array([1.0, 1.0]), np.array([1.0, 2.0])))
    # positives 0.9 and 0.4 against negatives 0.5 and 0.1: 3 of the 4 pairs are ordered right
    assert auc(np.array([0.9, 0.4, 0.5, 0.1]), np.array([True, True, False, False])) == pytest.approx(0.75)


def test_exit_selection_counts_picks_gaps_and_ties():
    q = np.array([
        [90, 80, 70],   # picks exit 0, the true best: exact
        [60, 95, 70],   # picks exit 1 at 0.97 of a best 1.0: within 5 %, not exact
        [99, 50, 50],   # picks exit 0 at 0.4 of a near-perfect 1.0: both large-gap errors
        [80, 80, 10],   # q tied: the first maximum (exit 0) is taken; it trails the best 0.9 by 1/3
        [50, 60, 70],   # every exit scores 0: exact (a tie at the top), no gap
    ], dtype=np.float64)
    true = np.array([
        [1.0, 0.5, 0.2],
        [1.0, 0.97, 0.0],
        [0.4, 1.0, 1.0],
        [0.6, 0.9, 0.8],
        [0.0, 0.0, 0.0],
    ])
    sel = exit_selection_diagnostics(q, true)
    assert sel["scenes"] == 5
    assert sel["top_exact"] == pytest.approx(2 / 5)
    assert sel["top_within_tie"] == pytest.approx(3 / 5)
    assert sel["gap_over_20"] == pytest.approx(2 / 5)  # scenes 2 (0.6) and 3 (1/3)
    assert sel["gap_50_near_perfect"] == pytest.approx(1 / 5)  # scene 2: 0.4 against an available 1.0
    assert sel["tied_top"] == pytest.approx(2 / 5) and sel["all_equal"] == pytest.approx(1 / 5)
    assert sel["top_exact_by_exit"] == pytest.approx([3 / 5, 3 / 5, 2 / 5])
    assert sel["top_within_tie_by_exit"] == pytest.approx([3 / 5, 4 / 5, 2 / 5])
    # gaps of always exit 0: 0, 0, 0.6, 1/3, 0; exit 1: 0.5, 0.03, 0, 0, 0; exit 2: 0.8, 1.0, 0, 1/9, 0
    assert sel["gap_over_20_by_exit"] == pytest.approx([2 / 5, 1 / 5, 2 / 5])
    assert sel["gap_50_near_perfect_by_exit"] == pytest.approx([1 / 5, 1 / 5, 2 / 5])
    # within a scene (average ranks): +1, -0.5, -1, 0 (the tie in q); scene 4 has no spread in true: left out
    assert sel["within_scene_scenes"] == 4
    expected = np.mean([1.0, -0.5, -1.0, 0.0])
    assert sel["spearman_within_scene_mean"] == pytest.approx(expected)
    assert sel["spearman_between_scenes"] == pytest.approx(spearman(q.mean(1), true.mean(1)))
    assert sel["spearman_all_pairs"] == pytest.approx(spearman(q.reshape(-1), true.reshape(-1)))
    text = format_exit_selection(sel, [5, 9, 15])
    assert "true best in 40.0%, within 5% of it in 60.0%, more than 20% below it in 40.0%" in text
    assert "B9 80.0% / 20.0%" in text and "mean of 4 scenes whose exits differ" in text


def test_json_ready_replaces_the_nan_of_a_constant_ranking():
    """One scene whose exits all score the same: no within-scene Spearman (nan), which strict JSON
    (`awam calibrate --json`, allow_nan=False) cannot hold; json_ready writes None there."""
    import json

    sel = exit_selection_diagnostics(np.array([[1.0, 2.0]]), np.array([[0.5, 0.5]]))
    assert math.isnan(sel["spearman_within_scene_mean"]) and sel["within_scene_scenes"] == 0
    clean = json_ready(sel)
    assert clean["spearman_within_scene_mean"] is None and clean["top_exact"] == 1.0
    json.dumps(clean, allow_nan=False)


def test_exit_selection_refuses_mismatched_shapes():
    with pytest.raises(ValueError, match=r"\[N, E\]"):
        exit_selection_diagnostics(np.zeros((3, 6)), np.zeros((3, 5)))
    with pytest.raises(ValueError, match=r"\[N, E\]"):
        exit_selection_diagnostics(np.zeros((0, 6)), np.zeros((0, 6)))
