"""Offline replay of Algorithm 1 (docs/contracts.md) on traced Q values, for any eta, and the policy table.

The rule, exactly as the runtime applies it: exits are tried in increasing order; the best-so-far is
replaced only by a strictly greater Q (ties keep the earlier exit); the planner stops at the first exit
where the best-so-far Q >= eta, or at the last exit. Latency of a replayed plan = the common stages +
(segment + head + scorer_traj) of every attempted exit, from the times measured in the trace.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from calibration.traces import Trace


def first_argmax_prefix(q: np.ndarray) -> np.ndarray:
    """[n, J] -> [n, J]: index of the best exit among the first j+1, earliest on ties (strict > update)."""
    n, J = q.shape
    best = np.zeros((n, J), dtype=np.int64)
    cur = np.zeros(n, dtype=np.int64)
    for j in range(1, J):
        cur = np.where(q[:, j] > q[np.arange(n), cur], j, cur)
        best[:, j] = cur
    return best


def replay_indices(q: np.ndarray, eta: float) -> tuple[np.ndarray, np.ndarray]:
    """Algorithm 1 on Q [n, J] for one eta -> (stop index [n], selected index [n]), 0-based exit positions.

    eta = +inf (or any eta > max Q) runs every exit; eta <= the first Q stops at the first exit.
    """
    q = np.asarray(q, dtype=np.float64)
    n, J = q.shape
    best = first_argmax_prefix(q)
    best_q = np.maximum.accumulate(q, axis=1)
    reached = best_q >= eta
    reached[:, J - 1] = True
    stop = np.argmax(reached, axis=1)
    return stop, best[np.arange(n), stop]


def candidate_etas(q: np.ndarray, grid=None) -> list[float]:
    """The grid (default 0, 5, ..., 100) plus every distinct Q value plus +inf, ascending and distinct."""
    grid = np.arange(0.0, 100.0 + 1e-9, 5.0) if grid is None else np.asarray(grid, dtype=np.float64)
    values = np.unique(np.concatenate([grid, np.asarray(q, dtype=np.float64).ravel()]))
    return [float(v) for v in values] + [math.inf]


@dataclass
class Policy:
    """One row of the table. kind 'fixed' (exit), 'full' (last exit), 'adaptive' (eta).

    stop [n] and selected [n] are 0-based exit positions; score [n] the true score (0-1) of the returned
    trajectory; latency_ms [n] the replayed latency; expected_ms the paper's expected-cost formula.
    """

    name: str
    kind: str
    eta: float | None
    exit: int | None
    stop: np.ndarray
    selected: np.ndarray
    score: np.ndarray
    latency_ms: np.ndarray
    expected_ms: float

    def stat_ms(self, stat: str) -> float:
        return latency_stat(self.latency_ms, stat)

    @property
    def mean_score(self) -> float:
        return float(np.mean(self.score)) if len(self.score) else math.nan


def latency_stat(latency_ms: np.ndarray, stat: str) -> float:
    """'mean' or 'pNN' (numpy linear-interpolation percentile) of a latency sample."""
    if stat == "mean":
        return float(np.mean(latency_ms))
    if stat.startswith("p") and stat[1:].replace(".", "", 1).isdigit():
        return float(np.percentile(latency_ms, float(stat[1:])))
    raise ValueError(f"unknown latency statistic '{stat}' (use mean, p50, p95, p99, ...)")


@dataclass
class CostModel:
    """Mean stage costs (ms) for the paper's formula, per exit position j (0-based):

    c_bb[j] = common stages + segments up to exit j (cumulative backbone cost), c_g[j] head, c_s[j]
    scorer_traj. E[C_eta] = sum_j p_j * (c_bb[j] + sum_{m<=j} (c_g[m] + c_s[m])).
    """

    c_bb: np.ndarray
    c_g: np.ndarray
    c_s: np.ndarray

    @classmethod
    def from_trace(cls, trace: Trace) -> "CostModel":
        mean_exit = trace.exit_ms.mean(axis=0)  # [J, 3] segment, head, scorer_traj
        c_bb = float(trace.common_total_ms().mean()) + np.cumsum(mean_exit[:, 0])
        return cls(c_bb, mean_exit[:, 1].copy(), mean_exit[:, 2].copy())

    def adaptive(self, p: np.ndarray) -> float:
        per_exit = self.c_bb + np.cumsum(self.c_g + self.c_s)
        return float(np.sum(np.asarray(p) * per_exit))

    def fixed(self, j: int) -> float:
        return float(self.c_bb[j] + self.c_g[j] + self.c_s[j])


def replay_adaptive(trace: Trace, scores: np.ndarray, eta: float, cost: CostModel | None = None) -> Policy:
    """Algorithm 1 at `eta` on every scene; scores [n, J] true scores (0-1) aligned with the trace."""
    stop, sel = replay_indices(trace.q, eta)
    n, J = trace.q.shape
    rows = np.arange(n)
    latency = trace.common_total_ms() + np.cumsum(trace.exit_total_ms(), axis=1)[rows, stop]
    cost = cost or CostModel.from_trace(trace)
    p = np.bincount(stop, minlength=J) / max(n, 1)
    name = "adaptive eta=inf" if math.isinf(eta) else f"adaptive eta={eta:.4g}"
    return Policy(name, "adaptive", float(eta), None, stop, sel, scores[rows, sel], latency, cost.adaptive(p))


def replay_fixed(trace: Trace, scores: np.ndarray, j: int, cost: CostModel | None = None) -> Policy:
    """Fixed mode at exit position j: segments up to j, head and scorer_traj at j only."""
    n, J = trace.q.shape
    stop = np.full(n, j, dtype=np.int64)
    latency = (trace.common_total_ms() + trace.exit_ms[:, : j + 1, 0].sum(axis=1)
               + trace.exit_ms[:, j, 1] + trace.exit_ms[:, j, 2])
    cost = cost or CostModel.from_trace(trace)
    kind = "full" if j == J - 1 else "fixed"
    name = "full path" if kind == "full" else f"fixed B{trace.exits[j]}"
    return Policy(name, kind, None, trace.exits[j], stop, stop.copy(), scores[:, j], latency, cost.fixed(j))


def sweep(trace: Trace, scores: np.ndarray, etas=None) -> tuple[list[Policy], list[Policy]]:
    """(fixed rows incl. the full path, adaptive rows for every candidate eta ascending)."""
    if len(trace) == 0:
        raise ValueError("replay: no scenes with true scores for every exit")
    cost = CostModel.from_trace(trace)
    fixed = [replay_fixed(trace, scores, j, cost) for j in range(len(trace.exits))]
    etas = candidate_etas(trace.q) if etas is None else list(etas)
    return fixed, [replay_adaptive(trace, scores, e, cost) for e in etas]


def early_block(exits: list[int], preferred: int = 15) -> int:
    """The 'exit by B15' column's block: 15 if it is an exit, else the middle exit."""
    return preferred if preferred in exits else exits[(len(exits) - 1) // 2]


def policy_row(policy: Policy, exits: list[int], by_block: int) -> dict:
    """JSON-ready summary of one policy (score on the 100-point scale, as the paper reports PDMS)."""
    J = len(exits)
    hist = np.bincount(policy.stop, minlength=J) / max(len(policy.stop), 1)
    by = sum(hist[j] for j, e in enumerate(exits) if e <= by_block)
    return {
        "policy": policy.name, "kind": policy.kind,
        "eta": None if policy.eta is None else (None if math.isinf(policy.eta) else policy.eta),
        "eta_is_inf": policy.eta is not None and math.isinf(policy.eta),
        "exit": policy.exit, "mean_score": 100.0 * policy.mean_score,
        f"exit_by_b{by_block}": float(by),
        "exit_histogram": {str(e): float(hist[j]) for j, e in enumerate(exits)},
        "latency_mean_ms": policy.stat_ms("mean"), "latency_p50_ms": policy.stat_ms("p50"),
        "latency_p95_ms": policy.stat_ms("p95"), "latency_p99_ms": policy.stat_ms("p99"),
        "expected_cost_ms": policy.expected_ms,
    }


def format_table(rows: list[dict], exits: list[int], by_block: int) -> str:
    """The paper's table as fixed-width text: one line per policy."""
    hist_head = " ".join(f"{'B' + str(e):>5}" for e in exits)
    w = max([22] + [len(r["policy"]) for r in rows])
    head = (f"{'policy':<{w}} {'score':>7} {'by B' + str(by_block):>8} | {hist_head} | "
            f"{'mean':>8} {'p50':>8} {'p95':>8} {'p99':>8} {'E[C]':>8}")
    lines = [head, "-" * len(head)]
    for r in rows:
        hist = " ".join(f"{100 * r['exit_histogram'][str(e)]:5.1f}" for e in exits)
        lines.append(f"{r['policy']:<{w}} {r['mean_score']:7.2f} {100 * r[f'exit_by_b{by_block}']:7.1f}% | {hist} | "
                     f"{r['latency_mean_ms']:8.2f} {r['latency_p50_ms']:8.2f} {r['latency_p95_ms']:8.2f} "
                     f"{r['latency_p99_ms']:8.2f} {r['expected_cost_ms']:8.2f}")
    lines.append("score: mean true score x100; histogram: % of scenes stopping at each exit; latency in ms "
                 "(replayed from measured stage times); E[C]: the paper's expected-cost formula from mean stage costs")
    return "\n".join(lines)
