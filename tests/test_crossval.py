"""Cross-validated estimate of a calibrated eta (calibration.crossval): each scene is scored by an eta
chosen without it, and `awam calibrate` prints it beside the in-sample figure and records it."""
from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from calibration.calibrate import build_table, choose, load_scored_trace
from calibration.crossval import cross_validate, splits
from calibration.replay import candidate_etas, replay_adaptive
from calibration.synthetic import write_synthetic_trace

GRID = np.arange(0.0, 101.0, 5.0)


@pytest.fixture(scope="module")
def trace_path(tmp_path_factory):
    """Q carries no information about the true scores (pure noise): any eta that looks better than
    another in-sample is fitting noise, so the in-sample score of the chosen eta is optimistic."""
    rng = np.random.default_rng(11)
    n, J = 60, 6
    q = rng.uniform(0, 100, (n, J))
    scores = rng.uniform(0, 1, (n, J))
    path = tmp_path_factory.mktemp("cv") / "t.jsonl"
    write_synthetic_trace(path, q, scores, exit_ms=[2.0, 1.0, 0.5])
    return path


def test_splits_partition_the_scenes_and_holdout_holds_out_a_fraction():
    method, parts = splits(23, 5, None, seed=3)
    assert method == "5-fold" and sorted(np.concatenate(parts).tolist()) == list(range(23))
    method, parts = splits(20, None, 0.25, seed=3)
    assert method == "holdout 0.25" and len(parts) == 1 and len(parts[0]) == 5
    with pytest.raises(ValueError, match="--folds"):
        splits(6, 4, None, 0)


def test_each_scene_is_scored_by_an_eta_chosen_without_it(trace_path):
    scored = load_scored_trace(trace_path)
    request = {"budget_ms": 10.0, "stat": "mean"}
    cv = cross_validate(scored, request, GRID, folds=4, seed=1)
    _, parts = splits(len(scored.trace), 4, None, 1)
    pooled = []
    for test, eta in zip(parts, cv.split_etas):
        train = np.setdiff1d(np.arange(len(scored.trace)), test)
        sub = type(scored)(scored.trace.subset(train), scored.scores[train], scored.report)
        assert choose(build_table(sub, candidate_etas(sub.trace.q, GRID)), **request, n_boot=1).eta == eta
        pooled.append(replay_adaptive(scored.trace.subset(test), scored.scores[test], eta).score)
    assert cv.mean_score == pytest.approx(100 * np.concatenate(pooled).mean())
    in_sample = choose(build_table(scored, candidate_etas(scored.trace.q, GRID)), **request, n_boot=1)
    assert cv.mean_score < 100 * in_sample.policy.mean_score  # noise-fitting shows up out of sample


def test_calibrate_prints_both_and_records_the_cross_validated_estimate(trace_path, tmp_path):
    from models.config import tiny
    from runtime.fake_bundle import write_fake_bundle

    bundle = write_fake_bundle(str(tmp_path / "bundle"), tiny().to_dict(), 0)
    out = tmp_path / "c.json"
    proc = subprocess.run([sys.executable, "-m", "awam", "calibrate", bundle, "--traces", str(trace_path),
                           "--budget-ms", "10", "--holdout", "0.3", "--json", str(out), "--bootstrap", "50"],
                          capture_output=True, text=True, timeout=300)
    assert "in-sample" in proc.stdout and "cross-validated (holdout 0.3" in proc.stdout, proc.stdout + proc.stderr
    assert "provenance records the in-sample figures" in proc.stdout
    report = json.loads(out.read_text())
    assert report["cross_validated"]["method"] == "holdout 0.3" and report["cross_validated"]["scenes"] == 18
    assert proc.returncode == 0, proc.stderr
    manifest = json.loads((tmp_path / "bundle" / "manifest.json").read_text())
    assert manifest["eta"]["provenance"]["cross_validated"]["method"] == "holdout 0.3"
    assert not math.isnan(report["cross_validated"]["mean_score"])
