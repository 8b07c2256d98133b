"""The calibration pipeline as functions (used by `awam calibrate` and `awam demo`).

load_scored_trace -> build_table -> choose -> write_eta (+ write_latency_profile, plots, deadline report).
Scores are 0-1 inside; every user-facing score (table, --min-score, --risk, provenance) is x100, the
paper's PDMS scale.
"""
from __future__ import annotations

import datetime as _dt
import hashlib
import json
import math
from dataclasses import dataclass, field

import numpy as np

from calibration import scores as score_sources
from calibration.latency import exit_cost_ms
from calibration.manifest_edit import load_manifest, update_manifest
from calibration.replay import Policy, early_block, format_table, policy_row, sweep
from calibration.scores import JoinReport
from calibration.selection import (NoFeasibleEta, bootstrap_ci, select_for_budget, select_for_min_score,
                                   select_with_risk)
from calibration.traces import Trace, load_trace

ETA_NEVER_STOPS = 101.0
"""What eta = +inf is written as (JSON has no infinity; eta > 100 never stops early, docs/contracts.md)."""


def bundle_identity(manifest: dict) -> str:
    """sha256 of what a trace depends on (model, exits, graphs, preprocessing, noise, gamma, text) and not
    of what calibration edits (eta, latency_profile), so a recalibrated bundle still matches its traces."""
    keys = ("model", "exits", "graphs", "preprocessing", "video_noise", "gamma", "text", "noise_policy")
    body = {k: manifest.get(k) for k in keys}
    return hashlib.sha256(json.dumps(body, sort_keys=True, separators=(",", ":")).encode("utf-8")).hexdigest()


@dataclass
class ScoredTrace:
    trace: Trace
    scores: np.ndarray
    report: JoinReport


def load_scored_trace(trace_path, *, scores_file=None, navsim_csv: dict[int, str] | None = None,
                      strict_csv: bool = False, metric: str = "pdms") -> ScoredTrace:
    """Trace + true scores from a scores file, NAVSIM CSVs ({exit: path}) or the trace's own evaluator
    scores (default), under `metric` ("pdms": NAVSIM v1.1 PDM score, "epdms": v2.2 extended PDM score;
    NAVSIM CSVs must be of that metric's versions). Scenes without a score for every exit are excluded and
    named in the report."""
    trace = load_trace(trace_path)
    if scores_file is not None and navsim_csv:
        raise ValueError("give either a scores file or NAVSIM CSVs, not both")
    if scores_file is not None:
        sub, s, rep = score_sources.from_scores_file(trace, scores_file)
    elif navsim_csv:
        sub, s, rep = score_sources.from_navsim_csvs(trace, navsim_csv, strict=strict_csv, metric=metric)
    else:
        sub, s, rep = score_sources.from_trace(trace, metric)
    if len(sub) == 0:
        raise ValueError(rep.format() + "\nno scene has a true score for every exit; nothing to calibrate")
    return ScoredTrace(sub, s, rep)


@dataclass
class Table:
    exits: list[int]
    by_block: int
    fixed: list[Policy]
    adaptive: list[Policy]

    def rows(self, etas_shown=None) -> list[dict]:
        shown = self.adaptive if etas_shown is None else [p for p in self.adaptive if p.eta in set(etas_shown)]
        return [policy_row(p, self.exits, self.by_block) for p in self.fixed + shown]

    def text(self, etas_shown=None, extra: list[Policy] = ()) -> str:
        rows = self.rows(etas_shown) + [policy_row(p, self.exits, self.by_block) for p in extra]
        return format_table(rows, self.exits, self.by_block)

    def to_json(self) -> dict:
        return {"exits": self.exits, "score_scale": "0-100", "rows": self.rows()}


def build_table(scored: ScoredTrace, etas=None) -> Table:
    fixed, adaptive = sweep(scored.trace, scored.scores, etas)
    return Table(scored.trace.exits, early_block(scored.trace.exits), fixed, adaptive)


@dataclass
class Choice:
    policy: Policy
    mode: str
    stat: str
    request: dict
    ci: dict
    risk_tests: list = field(default_factory=list)

    @property
    def eta(self) -> float:
        return self.policy.eta

    def summary(self) -> str:
        eta = "inf" if math.isinf(self.eta) else f"{self.eta:.6g}"
        s, l = self.ci["score"], self.ci["latency_ms"]
        return (f"chosen eta = {eta} ({self.mode} {self.request}): mean score {100 * self.policy.mean_score:.2f} "
                f"[{100 * s[0]:.2f}, {100 * s[1]:.2f}], {self.stat} latency {self.policy.stat_ms(self.stat):.2f} ms "
                f"[{l[0]:.2f}, {l[1]:.2f}] ({int(100 * self.ci['level'])}% bootstrap CI, {self.ci['n_boot']} resamples)")


def choose(table: Table, *, budget_ms: float | None = None, min_score: float | None = None,
           risk: float | None = None, delta: float = 0.1, stat: str = "mean", risk_reference: str = "full",
           risk_loss: str = "bounded", kappa: float = 0.0, n_boot: int = 1000, seed: int = 0) -> Choice:
    """Exactly one of budget_ms (ms), min_score (0-100) or risk (0-100 score points) selects the mode.
    Raises NoFeasibleEta (naming the closest option) when nothing qualifies."""
    if sum(x is not None for x in (budget_ms, min_score, risk)) != 1:
        raise ValueError("choose exactly one of a latency budget, a minimum score or a risk level")
    tests = []
    if budget_ms is not None:
        policy, mode, request = select_for_budget(table.adaptive, budget_ms, stat), "budget", {"budget_ms": budget_ms}
    elif min_score is not None:
        policy, mode = select_for_min_score(table.adaptive, min_score / 100.0, stat), "min-score"
        request = {"min_score": min_score}
    else:
        if risk_reference == "full":
            ref = table.fixed[-1]
        elif risk_reference == "best-fixed":
            ref = max(table.fixed, key=lambda p: p.mean_score)
        else:
            raise ValueError(f"unknown risk reference '{risk_reference}' (full or best-fixed)")
        policy, tests = select_with_risk(table.adaptive, ref.score, risk / 100.0, delta, stat, risk_loss, kappa / 100.0)
        mode = "risk"
        request = {"risk": risk, "delta": delta, "reference": ref.name, "loss": risk_loss,
                   **({"kappa": kappa} if risk_loss == "zero-one" else {})}
    return Choice(policy, mode, stat, request, bootstrap_ci(policy, stat, n_boot=n_boot, seed=seed), tests)


def eta_record(choice: Choice, scored: ScoredTrace, cross_validated: dict | None = None) -> dict:
    """The manifest's `eta` object with its provenance. expected_score / expected_latency_ms are in-sample
    (eta chosen and scored on the same scenes); `cross_validated` (calibration.crossval) is the honest one."""
    eta = choice.eta
    prov = {"source": "calibration", "trace_sha256": scored.trace.sha256, "scene_count": len(scored.trace),
            "budget_ms": choice.request.get("budget_ms"), "statistic": choice.stat,
            "date": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
            "expected_score": 100 * choice.policy.mean_score,
            "expected_latency_ms": choice.policy.stat_ms(choice.stat),
            "expected_mean_latency_ms": choice.policy.stat_ms("mean"),
            "score_scale": "0-100", "score_source": scored.report.source, "mode": choice.mode,
            "request": choice.request, "ci": {"level": choice.ci["level"], "n_boot": choice.ci["n_boot"],
                                              "seed": choice.ci["seed"],
                                              "score": [100 * x for x in choice.ci["score"]],
                                              "latency_ms": choice.ci["latency_ms"]},
            "eta_is_inf": math.isinf(eta), "threads": scored.trace.header.get("threads"),
            "host": scored.trace.header.get("host")}
    if cross_validated is not None:
        prov["cross_validated"] = cross_validated
    return {"value": ETA_NEVER_STOPS if math.isinf(eta) else float(eta), "provenance": prov}


def check_trace_matches_bundle(bundle_dir, trace: Trace) -> None:
    manifest = load_manifest(bundle_dir)
    want = trace.header.get("bundle_identity")
    if want is not None and want != bundle_identity(manifest):
        raise ValueError(f"{trace.path} was traced with another bundle (graphs or model differ from {bundle_dir})")
    if list(manifest["exits"]) != trace.exits:
        raise ValueError(f"{trace.path}: exits {trace.exits} differ from the bundle's {manifest['exits']}")


def write_eta(bundle_dir, choice: Choice, scored: ScoredTrace, cross_validated: dict | None = None, **signing) -> str:
    """Write eta with provenance into the manifest and re-sign; returns the new manifest_sha256.
    `signing`: signing_key / trusted_keys / allow_unsigned of calibration.manifest_edit.update_manifest."""
    check_trace_matches_bundle(bundle_dir, scored.trace)
    return update_manifest(bundle_dir, eta=eta_record(choice, scored, cross_validated), **signing)


# --- deadline mode --------------------------------------------------------------------------------------

def replay_deadline(scored: ScoredTrace, eta: float, deadline_ms: float, profile: dict, stat: str = "p95") -> dict:
    """Adaptive planning at `eta` under a per-frame deadline, replayed with measured times.

    Rule (runtime.planner.Runtime.plan): before each exit, if elapsed + predicted cost of the exit
    (profile `stat` of segment + head + scorer_traj) > deadline, flag a deadline hit and return the best
    so far (the first exit runs regardless). Elapsed here is the sum of measured stage times (the
    runtime's clock adds its small bookkeeping). A miss is a replayed latency above the deadline.
    """
    trace, scores = scored.trace, scored.scores
    n, J = trace.q.shape
    pred = np.array([exit_cost_ms(profile, e, stat) for e in trace.exits])
    common = trace.common_total_ms()
    per_exit = trace.exit_total_ms()
    lat, sel, stop, hit = np.zeros(n), np.zeros(n, dtype=int), np.zeros(n, dtype=int), np.zeros(n, dtype=bool)
    for i in range(n):
        elapsed, best = common[i], None
        for j in range(J):
            if elapsed + pred[j] > deadline_ms:
                hit[i] = True
                if j > 0:  # the first exit always runs (flagged), as in runtime.planner
                    break
            elapsed += per_exit[i, j]
            if best is None or trace.q[i, j] > trace.q[i, best]:
                best = j
            stop[i] = j
            if trace.q[i, best] >= eta:
                break
        lat[i], sel[i] = elapsed, best
    return {"eta": None if math.isinf(eta) else eta, "deadline_ms": deadline_ms, "profile_stat": stat,
            "mean_score": float(100 * scores[np.arange(n), sel].mean()), "miss_rate": float(np.mean(lat > deadline_ms)),
            "deadline_hit_rate": float(hit.mean()), "latency_mean_ms": float(lat.mean()),
            "latency_p95_ms": float(np.percentile(lat, 95)), "latency_p99_ms": float(np.percentile(lat, 99)),
            "exit_histogram": {str(e): float(np.mean(stop == j)) for j, e in enumerate(trace.exits)}}


__all__ = ["ScoredTrace", "Table", "Choice", "NoFeasibleEta", "load_scored_trace", "build_table", "choose",
           "write_eta", "eta_record", "replay_deadline", "bundle_identity", "ETA_NEVER_STOPS"]
