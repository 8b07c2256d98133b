"""Selection (budget, min-score, Learn-then-Test), bootstrap, p-values, manifest writes and the CLI."""
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from calibration.calibrate import build_table, choose, load_scored_trace
from calibration.replay import Policy
from calibration.selection import (NoFeasibleEta, binomial_pvalue, bootstrap_ci, hb_pvalue, select_for_budget,
                                   select_for_min_score, select_with_risk)
from calibration.synthetic import write_synthetic_trace


def _policy(name, eta, score, lat):
    n = len(score)
    z = np.zeros(n, dtype=int)
    return Policy(name, "adaptive", eta, None, z, z, np.asarray(score, float), np.asarray(lat, float), 0.0)


def test_budget_selection_ties_and_refusals():
    a = _policy("a", 10.0, [0.5, 0.5], [10, 10])
    b = _policy("b", 50.0, [0.9, 0.7], [20, 40])  # mean 0.8, mean 30 ms
    c = _policy("c", 60.0, [0.8, 0.8], [25, 25])  # mean 0.8 too, cheaper
    d = _policy("d", 90.0, [1.0, 1.0], [100, 100])
    assert select_for_budget([a, b, c, d], 99, "mean") is c  # tie on score -> cheaper
    assert select_for_budget([a, b, c, d], 100, "mean") is d
    assert select_for_budget([a, b, c, d], 24.9, "mean") is a
    # identical replays: the larger (more conservative) eta
    c2 = _policy("c2", 65.0, [0.8, 0.8], [25, 25])
    assert select_for_budget([c, c2], 30, "mean") is c2
    with pytest.raises(NoFeasibleEta, match=r"no eta meets mean latency <= 5 ms; the cheapest option is a at mean "
                                            r"10.00 ms \(score 50.00\), so the budget would have to be at least 10.00"):
        select_for_budget([a, b, c, d], 5, "mean")
    with pytest.raises(NoFeasibleEta, match="no candidate"):
        select_for_budget([], 5, "mean")
    assert select_for_min_score([a, b, c, d], 0.8, "mean") is c
    with pytest.raises(NoFeasibleEta, match=r"no eta reaches mean score 100.50; the best is d with 100.00"):
        select_for_min_score([a, b, c, d], 1.005, "mean")


def test_tail_statistic_changes_the_choice():
    steady = _policy("steady", 80.0, [0.7] * 100, [30.0] * 100)
    spiky = _policy("spiky", 70.0, [0.9] * 100, [10.0] * 94 + [200.0] * 6)  # mean 21.4, p95 200
    assert select_for_budget([steady, spiky], 35, "mean") is spiky
    assert select_for_budget([steady, spiky], 35, "p95") is steady


def test_pvalues_match_the_reference_numbers():
    # reference/early_exit_calibration.md: n=500, delta=0.05: 10 failures p=4.6e-4, 15 failures p=0.020
    assert binomial_pvalue(10, 500, 0.05) == pytest.approx(4.6e-4, rel=0.05)
    assert binomial_pvalue(15, 500, 0.05) == pytest.approx(0.020, rel=0.05)
    # minimum n with no failures: delta 0.10, eps 0.10 -> 22; delta 0.05, eps 0.05 -> 59
    assert binomial_pvalue(0, 22, 0.10) <= 0.10 < binomial_pvalue(0, 21, 0.10)
    assert binomial_pvalue(0, 59, 0.05) <= 0.05 < binomial_pvalue(0, 58, 0.05)
    assert hb_pvalue(0.0, 1000, 0.05) < 1e-20 and hb_pvalue(0.06, 1000, 0.05) == 1.0
    assert hb_pvalue(0.03, 1000, 0.05) < hb_pvalue(0.04, 1000, 0.05) < 0.5


def _risk_trace(path):
    """Known answer: exit B5 is wrong (score 0) exactly on the scenes with Q_5 = 50, right elsewhere;
    B30 has Q = 100 and score 1. So loss(eta) = 0 for eta > 50 and 0.25 for eta <= 50."""
    n = 1000
    q5 = np.array([30.0, 50.0, 70.0, 90.0])[np.arange(n) % 4]
    q = np.stack([q5, np.full(n, 100.0)], axis=1)
    true = np.stack([np.where(q5 == 50.0, 0.0, 1.0), np.ones(n)], axis=1)
    write_synthetic_trace(path, q, true, exits=(5, 30), exit_ms=[[5.0, 1.0, 1.0], [20.0, 1.0, 1.0]])


def test_risk_mode_known_answer(tmp_path):
    _risk_trace(tmp_path / "t.jsonl")
    scored = load_scored_trace(tmp_path / "t.jsonl")
    table = build_table(scored, etas=[0, 10, 30, 40, 50, 55, 60, 70, 80, 90, 95, 100, math.inf])
    ref = table.fixed[-1].score
    chosen, tests = select_with_risk(table.adaptive, ref, 0.05, 0.1, "mean")
    # cheapest certified: any eta in (50, 70] stops B5 on half the scenes with zero loss; ties -> larger eta
    assert chosen.eta == 70.0
    assert [t.policy.eta for t in tests] == [math.inf, 100, 95, 90, 80, 70, 60, 55, 50]
    assert all(t.rejected for t in tests[:-1]) and not tests[-1].rejected and tests[-1].risk_hat == 0.25
    z_chosen, _ = select_with_risk(table.adaptive, ref, 0.05, 0.1, "mean", loss="zero-one", kappa=0.5)
    assert z_chosen.eta == 70.0
    # only etas <= 50 on offer: the first test already fails
    with pytest.raises(NoFeasibleEta, match="not even the strictest eta"):
        select_with_risk(table.adaptive[:5], ref, 0.05, 0.1, "mean")


def test_bootstrap_is_seeded_and_brackets_the_estimate():
    rng = np.random.default_rng(1)
    p = _policy("p", 50.0, rng.uniform(size=400), rng.gamma(4.0, 5.0, size=400))
    a, b = bootstrap_ci(p, "p95", seed=3), bootstrap_ci(p, "p95", seed=3)
    assert a == b
    assert a["score"][0] < p.mean_score < a["score"][1]
    assert a["latency_ms"][0] < p.stat_ms("p95") < a["latency_ms"][1]


@pytest.fixture(scope="module")
def bundle(tmp_path_factory):
    from models.config import tiny
    from runtime.fake_bundle import write_fake_bundle

    return write_fake_bundle(str(tmp_path_factory.mktemp("b") / "bundle"), tiny().to_dict(), 0)


def _awam(*args):
    return subprocess.run([sys.executable, "-m", "awam", *map(str, args)], capture_output=True, text=True, timeout=120)


def test_cli_writes_eta_with_provenance_and_refuses(tmp_path, bundle):
    from runtime.bundle import load_bundle

    rng = np.random.default_rng(0)
    n = 80
    q = np.sort(rng.uniform(40, 100, size=(n, 6)), axis=1)
    true = np.clip(q / 100 + rng.normal(0, 0.05, size=(n, 6)), 0, 1)
    trace = tmp_path / "t.jsonl"
    write_synthetic_trace(trace, q, true, exit_ms=[[3.0, 1.0, 0.5]] * 6)
    budget = 20.0
    res = _awam("calibrate", bundle, "--traces", trace, "--budget-ms", budget, "--stat", "p95", "--plots",
                tmp_path / "plots", "--json", tmp_path / "out.json", "--write-profile", "--deadline-ms", 15)
    assert res.returncode == 0, res.stderr
    assert "fixed B15" in res.stdout and "full path" in res.stdout and "chosen eta" in res.stdout
    assert "deadline 15 ms" in res.stdout
    out = json.loads((tmp_path / "out.json").read_text())
    assert out["choice"]["latency_ms"] <= budget
    b = load_bundle(bundle, allow_unsigned=True)  # re-signed: the runtime accepts it
    manifest = json.loads((Path(bundle) / "manifest.json").read_text())
    prov = manifest["eta"]["provenance"]
    assert manifest["eta"]["value"] == out["choice"]["eta"] == b.eta
    assert prov["source"] == "calibration" and prov["scene_count"] == n and prov["budget_ms"] == budget
    assert prov["statistic"] == "p95" and prov["expected_latency_ms"] <= budget and len(prov["trace_sha256"]) == 64
    assert manifest["latency_profile"]["stages_ms"]["segment@5"] == pytest.approx(3.0)
    assert (tmp_path / "plots" / "frontier.png").stat().st_size > 10_000
    refused = _awam("calibrate", bundle, "--traces", trace, "--budget-ms", 1.0)
    assert refused.returncode == 1 and "the cheapest option is" in refused.stderr
    bad = _awam("calibrate", bundle, "--traces", trace, "--navsim-csv", "fifteen.csv", "--budget-ms", 10)
    assert bad.returncode == 2 and "EXIT=FILE" in bad.stderr


def test_show_eta_replays_any_eta_and_the_bundles_own(tmp_path):
    """--show-eta rows are Algorithm 1 at exactly the requested eta, also between the table's candidates
    (the grid and the distinct Qs), and 'bundle' is the eta the manifest holds: how a calibrated eta does on
    new traces. Known answer from a hand replay; bad values are refused by name."""
    from models.config import tiny
    from runtime.fake_bundle import write_fake_bundle

    bundle = write_fake_bundle(str(tmp_path / "bundle"), tiny().to_dict(), 0, eta=57.3)
    q = np.array([[50.0, 56.0, 58.0, 40.0, 99.0, 10.0],    # 57.3 first reached at B15 -> picks B15
                  [56.0, 20.0, 30.0, 40.0, 50.0, 61.0],    # reached only at B30 -> picks B30
                  [56.0, 57.0, 57.1, 57.2, 57.25, 57.29]])  # never reached -> best of all (B30)
    true = np.array([[0.1, 0.2, 0.9, 0.4, 0.5, 0.6],
                     [0.7, 0.1, 0.1, 0.1, 0.1, 0.3],
                     [0.0, 0.0, 0.0, 0.0, 0.0, 0.8]])
    trace = tmp_path / "t.jsonl"
    write_synthetic_trace(trace, q, true, exit_ms=[[3.0, 1.0, 0.5]] * 6)
    res = _awam("calibrate", bundle, "--traces", trace, "--min-score", 0, "--show-eta", "bundle,57.3", "--dry-run",
                "--json", tmp_path / "out.json", "--folds", 2, "--allow-unsigned")
    assert res.returncode == 0, res.stderr
    shown = json.loads((tmp_path / "out.json").read_text())["shown"]
    assert [r["policy"] for r in shown] == ["adaptive eta=57.3 (bundle)", "adaptive eta=57.3"]
    for row in shown:
        assert row["eta"] == 57.3 and row["mean_score"] == pytest.approx(100 * (0.9 + 0.3 + 0.8) / 3)
        assert row["exit_histogram"] == {"5": 0.0, "9": 0.0, "15": 1 / 3, "18": 0.0, "22": 0.0, "30": 2 / 3}
        # 5 common stages of 1 ms, then 4.5 ms per attempted exit: stop at B15 (3 exits) or B30 (6)
        assert row["latency_mean_ms"] == pytest.approx((5 + 3 * 4.5 + 2 * (5 + 6 * 4.5)) / 3)
    assert "adaptive eta=57.3 (bundle)" in res.stdout
    # the best fixed exit on this trace is the full path (B30: 0.6, 0.3, 0.8); adaptive differs on scene 0 only
    vs = shown[0]["vs_best_fixed"]
    assert vs["name"] == "full path" and vs["score"] == pytest.approx(100 * 1.7 / 3)
    assert vs["mean"] == pytest.approx(10.0) and vs["ci"] == pytest.approx([0.0, 30.0])
    assert "adaptive eta=57.3 (bundle) vs the best fixed exit here, full path (56.67): +10.00 [+0.00, +30.00]" in res.stdout
    # the scorer report: argmax Q picks B22 (0.5 of a best 0.9), B30 (0.3 of 0.7) and B30 (0.8, the best)
    scorer = json.loads((tmp_path / "out.json").read_text())["scorer"]
    assert scorer["scenes"] == 3 and scorer["top_exact"] == pytest.approx(1 / 3)
    assert scorer["top_within_tie"] == pytest.approx(1 / 3) and scorer["gap_over_20"] == pytest.approx(2 / 3)
    assert scorer["gap_50_near_perfect"] == 0.0 and scorer["top_within_tie_by_exit"][-1] == pytest.approx(1 / 3)
    assert "its pick among the exits is the true best in 33.3%, within 5% of it in 33.3%" in res.stdout
    for bad, message in (("fifty", "'fifty' is not a number"), ("150", "outside [0, 100]"), ("nan", "outside")):
        refused = _awam("calibrate", bundle, "--traces", trace, "--min-score", 0, "--show-eta", bad, "--dry-run")
        assert refused.returncode == 2 and message in refused.stderr, refused.stderr
        assert "true scores from" not in refused.stdout  # refused before the trace is read


def test_paired_difference_known_answers():
    from calibration.selection import paired_difference

    b = np.array([0.2, 0.9, 0.5, 0.0])
    same = paired_difference(b + 0.1, b)
    assert same["mean"] == pytest.approx(0.1) and same["ci"] == pytest.approx([0.1, 0.1])
    d = paired_difference(np.array([1.0, 0.0]), np.array([0.0, 0.0]), n_boot=4000, seed=1)
    assert d["mean"] == 0.5 and d["ci"] == [0.0, 1.0]  # resamples of two scenes: 0, 0.5 or 1
    with pytest.raises(ValueError, match="equal-length"):
        paired_difference(np.zeros(3), np.zeros(4))
