"""An honest estimate of a calibrated eta: choose it without the scenes it is scored on.

`awam calibrate` chooses eta on all N traced scenes and reports that eta's score and latency on the same
N scenes (in-sample), which is optimistic: the choice has seen the noise of those scenes. Here the same
request (budget, minimum score or risk level, same statistic and eta grid) is repeated on the training
part of each split, the eta it picks is replayed on the held-out part only, and the held-out scenes'
scores and latencies of every split are pooled: each scene is scored by an eta chosen without it.

Splits: k folds (a seeded permutation cut into k near-equal parts), or one holdout split (a seeded
FRACTION of the scenes held out). A split whose training part has no feasible eta is counted and left out
of the pooled estimate (its scenes are then not covered; the report says how many).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from calibration.replay import candidate_etas, latency_stat, replay_adaptive
from calibration.selection import NoFeasibleEta


@dataclass
class CrossValidation:
    method: str                  # "5-fold" or "holdout 0.2"
    stat: str
    scenes: int                  # scenes covered by held-out estimates
    total_scenes: int
    mean_score: float            # 0-100
    latency_ms: float            # `stat` over the pooled held-out latencies
    split_etas: list = field(default_factory=list)   # eta chosen per split (None: infeasible, inf as None+flag)
    infeasible_splits: int = 0

    def to_json(self) -> dict:
        return {"method": self.method, "stat": self.stat, "scenes": self.scenes, "total_scenes": self.total_scenes,
                "mean_score": self.mean_score, "latency_ms": self.latency_ms,
                "split_etas": [None if e is None or math.isinf(e) else e for e in self.split_etas],
                "split_eta_is_inf": [e is not None and math.isinf(e) for e in self.split_etas],
                "infeasible_splits": self.infeasible_splits}


def splits(n: int, folds: int | None, holdout: float | None, seed: int) -> tuple[str, list[np.ndarray]]:
    """(method name, held-out index arrays)."""
    order = np.random.default_rng(seed).permutation(n)
    if holdout is not None:
        if not 0 < holdout < 1:
            raise ValueError(f"--holdout must be a fraction in (0, 1), got {holdout}")
        k = int(round(holdout * n))
        if k < 1 or k > n - 2:
            raise ValueError(f"--holdout {holdout} of {n} scenes leaves {k} held out and {n - k} to choose on; "
                             "need at least 1 and 2")
        return f"holdout {holdout:g}", [np.sort(order[:k])]
    folds = 5 if folds is None else int(folds)
    if folds < 2 or folds > n // 2:
        raise ValueError(f"--folds must be between 2 and {n // 2} for {n} scenes (at least 2 scenes per fold), "
                         f"got {folds}")
    return f"{folds}-fold", [np.sort(part) for part in np.array_split(order, folds)]


def cross_validate(scored, choose_kwargs: dict, grid, *, folds: int | None = None, holdout: float | None = None,
                   seed: int = 0) -> CrossValidation:
    """Out-of-sample score and latency of the request in `choose_kwargs` (calibration.calibrate.choose's
    keywords: budget_ms | min_score | risk, stat, ...); `grid` the eta grid added to each split's Q."""
    from calibration.calibrate import ScoredTrace, build_table, choose

    trace, scores = scored.trace, scored.scores
    n = len(trace)
    method, held_out = splits(n, folds, holdout, seed)
    stat = choose_kwargs.get("stat", "mean")
    pooled_scores, pooled_latency, etas, infeasible = [], [], [], 0
    for test in held_out:
        train = np.setdiff1d(np.arange(n), test)
        part = ScoredTrace(trace.subset(train), scores[train], scored.report)
        table = build_table(part, candidate_etas(part.trace.q, grid))
        try:
            choice = choose(table, **{**choose_kwargs, "n_boot": 1})
        except NoFeasibleEta:
            infeasible += 1
            etas.append(None)
            continue
        etas.append(choice.eta)
        policy = replay_adaptive(trace.subset(test), scores[test], choice.eta)
        pooled_scores.append(policy.score)
        pooled_latency.append(policy.latency_ms)
    if not pooled_scores:
        return CrossValidation(method, stat, 0, n, math.nan, math.nan, etas, infeasible)
    s, lat = np.concatenate(pooled_scores), np.concatenate(pooled_latency)
    return CrossValidation(method, stat, len(s), n, 100 * float(s.mean()), latency_stat(lat, stat), etas, infeasible)


def format_comparison(choice, cv: CrossValidation, n_scenes: int) -> str:
    """Two lines: in-sample vs cross-validated, and what the provenance records."""
    eta = "inf" if math.isinf(choice.eta) else f"{choice.eta:.6g}"
    etas = ", ".join("-" if e is None else ("inf" if math.isinf(e) else f"{e:.4g}") for e in cv.split_etas)
    lines = [f"estimate of the chosen eta = {eta}:",
             f"  in-sample       (chosen on and scored on all {n_scenes} scenes): mean score "
             f"{100 * choice.policy.mean_score:.2f}, {choice.stat} latency {choice.policy.stat_ms(choice.stat):.2f} ms"]
    if cv.scenes:
        lines.append(f"  cross-validated ({cv.method}: eta re-chosen without the scenes it is scored on, "
                     f"{cv.scenes}/{cv.total_scenes} scenes): mean score {cv.mean_score:.2f}, {cv.stat} latency "
                     f"{cv.latency_ms:.2f} ms; etas per split: {etas}")
    else:
        lines.append(f"  cross-validated ({cv.method}): no split had a feasible eta, no estimate")
    if cv.infeasible_splits:
        lines.append(f"  ({cv.infeasible_splits} split(s) had no feasible eta on their training scenes; their "
                     "held-out scenes are not in the estimate)")
    lines.append("  the manifest's eta.provenance records the in-sample figures as expected_score / "
                 "expected_latency_ms and this estimate as cross_validated")
    return "\n".join(lines)
