"""Choose eta from replayed policies: for a latency budget, for a minimum score, or with a risk guarantee.

All scores here are on the 0-1 scale of the true scores; callers show them x100. Candidates are the
adaptive policies of `replay.sweep` (one per candidate eta). Ties: equal mean score goes to the lower
latency statistic, then to the lower mean latency, then to the larger eta (the more conservative of
two etas that replay identically).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from calibration.replay import Policy, latency_stat

TIE_TOL = 1e-12


class NoFeasibleEta(ValueError):
    """Nothing meets the request; the message names the closest option."""


def _eta_key(p: Policy) -> float:
    return math.inf if p.eta is None else p.eta


def _cheapest(policies: list[Policy], stat: str) -> Policy:
    return min(policies, key=lambda p: (p.stat_ms(stat), p.stat_ms("mean"), -p.mean_score, -_eta_key(p)))


def select_for_budget(policies: list[Policy], budget_ms: float, stat: str) -> Policy:
    """Highest mean score among policies whose latency `stat` <= budget_ms (ties to the cheaper)."""
    if not policies:
        raise NoFeasibleEta("no candidate policies")
    feasible = [p for p in policies if p.stat_ms(stat) <= budget_ms]
    if not feasible:
        c = _cheapest(policies, stat)
        raise NoFeasibleEta(f"no eta meets {stat} latency <= {budget_ms:g} ms; the cheapest option is "
                            f"{c.name} at {stat} {c.stat_ms(stat):.2f} ms (score {100 * c.mean_score:.2f}), "
                            f"so the budget would have to be at least {c.stat_ms(stat):.2f} ms")
    best = max(p.mean_score for p in feasible)
    return _cheapest([p for p in feasible if p.mean_score >= best - TIE_TOL], stat)


def select_for_min_score(policies: list[Policy], min_score: float, stat: str) -> Policy:
    """Cheapest policy (by `stat`) whose mean score >= min_score (0-1 scale)."""
    feasible = [p for p in policies if p.mean_score >= min_score - TIE_TOL]
    if not feasible:
        b = max(policies, key=lambda p: (p.mean_score, -p.stat_ms(stat)))
        raise NoFeasibleEta(f"no eta reaches mean score {100 * min_score:.2f}; the best is {b.name} with "
                            f"{100 * b.mean_score:.2f} at {stat} {b.stat_ms(stat):.2f} ms")
    return _cheapest(feasible, stat)


# --- Learn-then-Test ---------------------------------------------------------------------------------

def binom_cdf(k: int, n: int, p: float) -> float:
    """P(Binomial(n, p) <= k), summed in log space (exact enough for n up to ~1e5)."""
    if k < 0:
        return 0.0
    if k >= n:
        return 1.0
    if p <= 0.0:
        return 1.0
    if p >= 1.0:
        return 0.0
    lp, lq = math.log(p), math.log1p(-p)
    logs = [math.lgamma(n + 1) - math.lgamma(i + 1) - math.lgamma(n - i + 1) + i * lp + (n - i) * lq
            for i in range(k + 1)]
    m = max(logs)
    return min(1.0, math.exp(m) * sum(math.exp(v - m) for v in logs))


def _kl_bernoulli(a: float, b: float) -> float:
    """h(a, b) = a ln(a/b) + (1-a) ln((1-a)/(1-b)), with 0 ln 0 = 0."""
    out = 0.0
    if a > 0:
        out += a * math.log(a / b)
    if a < 1:
        out += (1 - a) * math.log((1 - a) / (1 - b))
    return out


def hb_pvalue(risk_hat: float, n: int, delta: float) -> float:
    """Hoeffding-Bentkus p-value for H: R > delta given the empirical mean loss risk_hat of n losses in
    [0, 1] (LTT, arXiv:2110.01052): min(exp(-n h(min(R, d), d)), e * P(Bin(n, d) <= ceil(n R)))."""
    hoeffding = math.exp(-n * _kl_bernoulli(min(risk_hat, delta), delta))
    bentkus = math.e * binom_cdf(math.ceil(n * risk_hat - 1e-9), n, delta)
    return min(1.0, hoeffding, bentkus)


def binomial_pvalue(failures: int, n: int, delta: float) -> float:
    """Exact p-value for H: P(loss = 1) > delta with 0/1 losses: P(Bin(n, delta) <= failures)."""
    return binom_cdf(failures, n, delta)


@dataclass
class RiskTest:
    """One step of fixed-sequence testing."""

    policy: Policy
    risk_hat: float
    p_value: float
    rejected: bool


def select_with_risk(policies: list[Policy], reference_score: np.ndarray, eps: float, delta: float, stat: str,
                     loss: str = "bounded", kappa: float = 0.0) -> tuple[Policy, list[RiskTest]]:
    """Learn-then-Test: cheapest eta with P(R(eta) <= eps) >= 1 - delta.

    loss 'bounded': l_i = max(0, ref_i - score_i) in [0, 1], Hoeffding-Bentkus p-values; 'zero-one':
    l_i = 1[ref_i - score_i > kappa], exact binomial p-values. H_eta: R(eta) > eps is tested in fixed
    sequence from the strictest eta (+inf, never exits early) down; testing stops at the first
    non-rejection, and the cheapest (by `stat`) rejected eta is returned. Raises NoFeasibleEta when the
    first hypothesis already stands.
    """
    if loss not in ("bounded", "zero-one"):
        raise ValueError(f"unknown risk loss '{loss}' (bounded or zero-one)")
    if not 0 < eps < 1 or not 0 < delta < 1:
        raise ValueError("risk: need 0 < eps < 1 (score scale 0-1) and 0 < delta < 1")
    order = sorted(policies, key=_eta_key, reverse=True)
    tests: list[RiskTest] = []
    for p in order:
        gap = reference_score - p.score
        n = len(gap)
        if loss == "bounded":
            losses = np.clip(gap, 0.0, 1.0)
            r = float(losses.mean())
            pv = hb_pvalue(r, n, eps)
        else:
            failures = int(np.sum(gap > kappa))
            r = failures / n
            pv = binomial_pvalue(failures, n, eps)
        ok = pv <= delta
        tests.append(RiskTest(p, r, pv, ok))
        if not ok:
            break
    rejected = [t.policy for t in tests if t.rejected]
    if not rejected:
        t = tests[0]
        raise NoFeasibleEta(f"risk: not even the strictest eta ({t.policy.name}) is certified: empirical loss "
                            f"{t.risk_hat:.4f}, p-value {t.p_value:.3g} > delta {delta:g}; raise --risk, "
                            f"raise --delta or add scenes")
    return _cheapest(rejected, stat), tests


# --- bootstrap -----------------------------------------------------------------------------------------

def bootstrap_ci(policy: Policy, stat: str, n_boot: int = 1000, level: float = 0.95, seed: int = 0) -> dict:
    """Percentile bootstrap over scenes (seeded) of the mean score (0-1) and the latency `stat`."""
    rng = np.random.default_rng(seed)
    n = len(policy.score)
    idx = rng.integers(0, n, size=(n_boot, n))
    scores = policy.score[idx].mean(axis=1)
    lat = policy.latency_ms[idx]
    if stat == "mean":
        lats = lat.mean(axis=1)
    else:
        lats = np.percentile(lat, float(stat[1:]), axis=1)
    a = (1 - level) / 2
    return {"level": level, "n_boot": n_boot, "seed": seed,
            "score": [float(np.quantile(scores, a)), float(np.quantile(scores, 1 - a))],
            "latency_ms": [float(np.quantile(lats, a)), float(np.quantile(lats, 1 - a))]}


def paired_difference(a: np.ndarray, b: np.ndarray, n_boot: int = 2000, level: float = 0.95, seed: int = 0) -> dict:
    """mean(a - b) of two policies' per-scene scores on the same scenes, with its percentile bootstrap interval
    (scenes resampled together, seeded): the comparison a shared scene set supports, tighter than two
    separate intervals because per-scene difficulty cancels. Same units as a and b."""
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    if a.shape != b.shape or a.ndim != 1 or len(a) == 0:
        raise ValueError(f"paired_difference needs two equal-length score vectors, got {a.shape} and {b.shape}")
    d = a - b
    idx = np.random.default_rng(seed).integers(0, len(d), size=(n_boot, len(d)))
    boot = d[idx].mean(axis=1)
    q = (1 - level) / 2
    return {"mean": float(d.mean()), "ci": [float(np.quantile(boot, q)), float(np.quantile(boot, 1 - q))],
            "level": level, "n_boot": n_boot, "seed": seed}


__all__ = ["NoFeasibleEta", "select_for_budget", "select_for_min_score", "select_with_risk", "bootstrap_ci",
           "paired_difference",
           "hb_pvalue", "binomial_pvalue", "binom_cdf", "latency_stat"]
