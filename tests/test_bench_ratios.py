"""The ratio table's arithmetic on a fake timing source (bench.timing, bench.ratios): no onnxruntime here."""
from __future__ import annotations

import math

import numpy as np
import pytest

from bench.ratios import (expected_cost_ms, format_markdown, format_text, fraction_row, graph_time_ms,
                          missing_row, op_type_profile, overhead_fractions, ratio_row)
from bench.timing import interleave


class FakeClock:
    """A clock the arms advance by known amounts (seconds)."""

    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


def test_interleave_times_every_arm_on_every_frame_in_rotating_order_and_drops_warmup():
    clock = FakeClock()
    calls = []

    def arm(name, ms_for_frame):
        def run(frame):
            calls.append((frame, name))
            clock.now += ms_for_frame(frame) / 1e3
            return f"{name}:{frame}"
        return run

    arms = {"a": arm("a", lambda f: 10.0 + f), "b": arm("b", lambda f: 20.0), "c": arm("c", lambda f: 5.0 * (f + 1))}
    out = interleave(arms, [0, 1, 2, 3], warmup=1, clock=clock)
    assert [n for f, n in calls if f == 0] == ["a", "b", "c"]
    assert [n for f, n in calls if f == 1] == ["b", "c", "a"]  # rotated by one per frame
    assert [n for f, n in calls if f == 2] == ["c", "a", "b"]
    assert out["a"].ms == pytest.approx([11.0, 12.0, 13.0])
    assert out["b"].ms == pytest.approx([20.0, 20.0, 20.0])
    assert out["c"].ms == pytest.approx([10.0, 15.0, 20.0])
    assert out["a"].results == ["a:1", "a:2", "a:3"] and out["a"].frame_index == [1, 2, 3]


def test_ratio_row_is_median_over_median_and_p95_over_p95():
    num = [10.0, 20.0, 30.0, 40.0, 1000.0]
    den = [20.0, 40.0, 60.0, 80.0, 100.0]
    row = ratio_row("P2", "runtime / pytorch", "runtime", num, "pytorch", den)
    assert row.num_median == 30.0 and row.den_median == 60.0 and row.ratio == 0.5
    assert row.num_p95 == pytest.approx(np.percentile(num, 95))
    assert row.ratio_p95 == pytest.approx(np.percentile(num, 95) / np.percentile(den, 95))
    assert math.isnan(ratio_row("x", "y", "a", [], "b", [1.0]).ratio)
    assert ratio_row("x", "y", "a", [1.0], "b", [0.0]).to_dict()["ratio"] is None  # no division by zero


def test_overhead_is_wall_minus_graph_calls_over_wall_per_frame():
    stage_keys = ("image_encoder", "segment@5", "head@5")
    timings = [{"preprocess": 1.0, "image_encoder": 2.0, "segment@5": 5.0, "head@5": 2.0},
               {"preprocess": 3.0, "image_encoder": 2.0, "segment@5": 4.0, "head@5": 1.0}]
    graph = [graph_time_ms(t, stage_keys) for t in timings]
    assert graph == [9.0, 7.0]  # preprocess is not a graph call
    fr = overhead_fractions([10.0, 10.0], graph)
    assert fr == pytest.approx([0.1, 0.3])
    row = fraction_row("P1", "overhead", fr)
    assert row.ratio == pytest.approx(0.2) and row.unit == "fraction"


def test_expected_cost_follows_the_paper_formula():
    exits = [5, 9]
    means = {"preprocess": 1.0, "prologue": 2.0, "segment@5": 10.0, "head@5": 3.0, "scorer_traj@5": 1.0,
             "segment@9": 6.0, "head@9": 4.0, "scorer_traj@9": 0.5}
    # stop at exit 5: 3 + 10 + (3 + 1) = 17; at exit 9: 3 + 16 + (3 + 1) + (4 + 0.5) = 27.5
    got = expected_cost_ms(exits, means, ("preprocess", "prologue"), {5: 3, 9: 1})
    assert got == pytest.approx(0.75 * 17.0 + 0.25 * 27.5)


def test_op_profile_ranks_op_types_by_kernel_time():
    events = [{"cat": "Node", "name": "a_kernel_time", "dur": 30, "args": {"op_name": "Gemm"}},
              {"cat": "Node", "name": "b_kernel_time", "dur": 50, "args": {"op_name": "Gemm"}},
              {"cat": "Node", "name": "c_kernel_time", "dur": 20, "args": {"op_name": "Mul"}},
              {"cat": "Node", "name": "c_fence_before", "dur": 999, "args": {"op_name": "Mul"}},
              {"cat": "Session", "name": "model_run", "dur": 5000}]
    ops = op_type_profile(events, top=1)
    assert ops == [{"op_type": "Gemm", "total_us": 80.0, "share": 0.8, "calls": 2}]


def test_table_formats_carry_every_row_and_say_why_a_figure_is_missing():
    rows = [ratio_row("P2", "runtime / pytorch, full", "runtime", [1.0], "pytorch", [4.0], target="<= 0.5"),
            missing_row("P5", "planning / video", "not in this bundle")]
    text, md = format_text(rows), format_markdown(rows)
    assert "0.250" in text and "not in this bundle" in text
    assert md.count("\n") == 3 and "| P5 |" in md and "<= 0.5" in md
