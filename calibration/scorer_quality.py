"""Ranking metrics of the scorer: rank correlation, AUC / Brier per evaluator component, and how its pick
among a scene's exit plans compares with the best of them (the paper's scorer-reliability measures).

Pure numpy (no torch: the runtime-only install runs `awam calibrate`); every function takes arrays and
returns plain floats / dicts, for the training stages' val records and `awam calibrate`'s report.
"""
from __future__ import annotations

import math

import numpy as np

from runtime.gamma import COMPONENTS


def spearman(a: np.ndarray, b: np.ndarray) -> float:
    """Spearman rank correlation with average ranks for ties (nan when either side is constant)."""
    ra, rb = _ranks(a), _ranks(b)
    if ra.std() == 0 or rb.std() == 0:
        return float("nan")
    return float(np.corrcoef(ra, rb)[0, 1])


def auc(score: np.ndarray, positive: np.ndarray) -> float:
    """ROC AUC of `score` for the boolean `positive` (Mann-Whitney with average ranks; nan if one class)."""
    positive = np.asarray(positive, bool)
    n_pos, n_neg = int(positive.sum()), int((~positive).sum())
    if n_pos == 0 or n_neg == 0:
        return float("nan")
    r = _ranks(score)
    return float((r[positive].sum() - n_pos * (n_pos - 1) / 2) / (n_pos * n_neg))


def _ranks(x) -> np.ndarray:
    """0-based ranks with average ranks for ties."""
    x = np.asarray(x, np.float64)
    order = np.argsort(x, kind="stable")
    r = np.empty(len(x))
    r[order] = np.arange(len(x), dtype=np.float64)
    for value in np.unique(x):
        tie = x == value
        if tie.sum() > 1:
            r[tie] = r[tie].mean()
    return r


def scorer_diagnostics(pred: np.ndarray, true: np.ndarray) -> dict:
    """Per component (COMPONENTS order) of predicted probabilities pred [M, 6] against evaluator labels true
    [M, 6]: Brier score mean (p - y)^2, the AUC of p for the label y == 1 (nan where every label is 1 or
    none is), and the share of labels equal to 1."""
    out = {}
    for j, name in enumerate(COMPONENTS):
        p, y = pred[:, j].astype(np.float64), true[:, j].astype(np.float64)
        out[name] = {"brier": float(((p - y) ** 2).mean()), "auc": auc(p, y >= 1.0), "label_one": float((y >= 1.0).mean())}
    return out


def exit_selection_diagnostics(q: np.ndarray, true: np.ndarray, tie: float = 0.05,
                               near_perfect: float = 0.95) -> dict:
    """The argmax-Q pick among each scene's exit plans against the best of them, and the all-pairs Spearman
    split into its parts.

    q [N, E]: predicted Q of each scene's E exit plans (any scale); true [N, E]: their true PDM score in
    [0, 1]. The pick is the first maximum of q (the earliest exit on ties), the trace selection. The paper
    (Sec. "Scorer Reliability and Adaptive Trade-off") reports, on its candidate pool, exact top-score
    selection, tie-aware selection (a pick within 5 % of the true top score counts) and the consequential
    errors (a pick at least 50 % worse than an available near-perfect trajectory; a gap over 20 %), because
    "strict rank correlation is not informative" when most groups are tied. Shares of the N scenes:

    - top_exact: the pick's true score equals the best exit's (to 1e-9)
    - top_within_tie: picked >= (1 - tie) * best
    - gap_over_20: (best - picked) / best > 0.2
    - gap_50_near_perfect: best >= near_perfect and picked <= 0.5 * best
    - tied_top: two or more exits share the best true score (all_equal included)
    - all_equal: every exit's true score is the same
    - top_exact_by_exit, top_within_tie_by_exit, gap_over_20_by_exit, gap_50_near_perfect_by_exit: [E],
      the same four shares for a policy that always takes exit j (what the scorer's pick is read against)

    Spearman: spearman_all_pairs over all N x E (scene, exit) pairs (the issue's figure), and its parts:
    spearman_between_scenes, that of the scene means of q and of true;
    spearman_within_scene_mean the mean over the `within_scene_scenes` scenes where both q and true vary
    across the exits of the per-scene Spearman (nan if there is none)."""
    q = np.asarray(q, np.float64)
    true = np.asarray(true, np.float64)
    if q.ndim != 2 or q.shape != true.shape or q.shape[0] == 0:
        raise ValueError(f"q and true must both be [N, E] with N > 0, got {q.shape} and {true.shape}")
    n = q.shape[0]
    pick = np.argmax(q, axis=1)
    picked = true[np.arange(n), pick]
    best = true.max(axis=1)
    at_best = np.isclose(true, best[:, None], rtol=0.0, atol=1e-9)
    safe_best = np.where(best > 0, best, 1.0)[:, None]
    gaps = np.where(best[:, None] > 0, (best[:, None] - true) / safe_best, 0.0)  # [N, E] every exit's gap
    gap = gaps[np.arange(n), pick]
    near = best >= near_perfect  # [N] an available near-perfect exit
    within = [spearman(q[i], true[i]) for i in range(n) if np.ptp(q[i]) > 0 and np.ptp(true[i]) > 0]
    return {
        "scenes": n,
        "top_exact": float(at_best[np.arange(n), pick].mean()),
        "top_within_tie": float((picked >= (1.0 - tie) * best - 1e-12).mean()),
        "gap_over_20": float((gap > 0.2).mean()),
        "gap_50_near_perfect": float((near & (gap >= 0.5 - 1e-12)).mean()),
        "tied_top": float((at_best.sum(axis=1) >= 2).mean()),
        "all_equal": float(at_best.all(axis=1).mean()),
        "top_exact_by_exit": at_best.mean(axis=0).tolist(),
        "top_within_tie_by_exit": (true >= (1.0 - tie) * best[:, None] - 1e-12).mean(axis=0).tolist(),
        "gap_over_20_by_exit": (gaps > 0.2).mean(axis=0).tolist(),
        "gap_50_near_perfect_by_exit": (near[:, None] & (gaps >= 0.5 - 1e-12)).mean(axis=0).tolist(),
        "tie": tie,
        "near_perfect": near_perfect,
        "spearman_all_pairs": spearman(q.reshape(-1), true.reshape(-1)),
        "spearman_between_scenes": spearman(q.mean(axis=1), true.mean(axis=1)),
        "spearman_within_scene_mean": float(np.mean(within)) if within else float("nan"),
        "within_scene_scenes": len(within),
    }


def json_ready(sel: dict) -> dict:
    """`sel` with every non-finite float (a Spearman of constant inputs) as None, for strict JSON."""
    def clean(v):
        if isinstance(v, list):
            return [clean(x) for x in v]
        return None if isinstance(v, float) and not math.isfinite(v) else v
    return {k: clean(v) for k, v in sel.items()}


def format_exit_selection(sel: dict, exits) -> str:
    """Three lines for a person: the best-Q pick against the best exit, the same for each fixed exit, and the
    Spearman with its parts (`sel` from exit_selection_diagnostics on the exits `exits`, in their order)."""
    tie = f"{100 * sel['tie']:.0f}%"
    fixed = ", ".join(f"B{e} {100 * w:.1f}% / {100 * g:.1f}%"
                      for e, w, g in zip(exits, sel["top_within_tie_by_exit"], sel["gap_over_20_by_exit"]))
    return (f"scorer over {sel['scenes']} scenes: its pick among the exits is the true best in "
            f"{100 * sel['top_exact']:.1f}%, within {tie} of it in {100 * sel['top_within_tie']:.1f}%, more than "
            f"20% below it in {100 * sel['gap_over_20']:.1f}% (exits tied at the top in {100 * sel['tied_top']:.1f}%)\n"
            f"  always one exit, within {tie} / more than 20% below: {fixed}\n"
            f"  Q-vs-true-score Spearman over all (scene, exit) pairs {sel['spearman_all_pairs']:.3f}: between scenes "
            f"{sel['spearman_between_scenes']:.3f}, within a scene {sel['spearman_within_scene_mean']:.3f} "
            f"(mean of {sel['within_scene_scenes']} scenes whose exits differ)")
