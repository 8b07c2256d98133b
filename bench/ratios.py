"""The arithmetic of `awam bench`'s ratio table, free of any timing source (tests feed it fake samples).

Every figure is a ratio of two sample sets measured side by side (interleaved, same frames). A row keeps
both sides' median and p95 and reports `ratio` = median(numerator) / median(denominator) and
`ratio_p95` = p95(numerator) / p95(denominator). Units are whatever the samples are in (ms, bytes).
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import numpy as np


def median_p95(samples) -> tuple[float, float]:
    x = np.asarray(samples, dtype=np.float64).ravel()
    if x.size == 0:
        return math.nan, math.nan
    return float(np.median(x)), float(np.percentile(x, 95))


@dataclass
class Row:
    """One line of the ratio table. `note` says what the figure is or why it is missing."""

    key: str
    label: str
    numerator: str = ""
    denominator: str = ""
    num_median: float = math.nan
    num_p95: float = math.nan
    den_median: float = math.nan
    den_p95: float = math.nan
    ratio: float = math.nan
    ratio_p95: float = math.nan
    unit: str = "ms"
    target: str = ""
    extra: dict = field(default_factory=dict)
    note: str = ""

    def to_dict(self) -> dict:
        return {k: (None if isinstance(v, float) and math.isnan(v) else v) for k, v in asdict(self).items()}


def ratio_row(key: str, label: str, numerator: str, num_samples, denominator: str, den_samples, *, unit="ms",
              target="", note="", extra=None) -> Row:
    nm, n95 = median_p95(num_samples)
    dm, d95 = median_p95(den_samples)
    return Row(key, label, numerator, denominator, nm, n95, dm, d95, _div(nm, dm), _div(n95, d95), unit, target,
               dict(extra or {}), note)


def fraction_row(key: str, label: str, fractions, *, target="", note="", extra=None) -> Row:
    """A row whose per-frame samples are already a fraction (P1): median and p95 of the fractions."""
    m, p = median_p95(fractions)
    return Row(key, label, "", "", ratio=m, ratio_p95=p, unit="fraction", target=target, note=note,
               extra=dict(extra or {}))


def missing_row(key: str, label: str, note: str) -> Row:
    return Row(key, label, note=note)


def _div(a: float, b: float) -> float:
    if math.isnan(a) or math.isnan(b) or b == 0:
        return math.nan
    return a / b


def overhead_fractions(totals_ms, graph_ms) -> np.ndarray:
    """P1 per frame: (plan wall time - sum of the onnxruntime calls) / plan wall time."""
    t = np.asarray(totals_ms, dtype=np.float64)
    g = np.asarray(graph_ms, dtype=np.float64)
    return (t - g) / t


def graph_time_ms(timings_ms: dict, graph_stage_keys) -> float:
    """Sum of a PlanResult's stage times that are graph calls (stage-table keys that ran this frame)."""
    keys = set(graph_stage_keys)
    return float(sum(v for k, v in timings_ms.items() if k in keys))


def expected_cost_ms(exits, stage_mean_ms: dict, common_stages, exit_counts: dict) -> float:
    """The paper's E[C_eta] = sum_j p_j [c_bb(l_j) + sum_{m<=j} (c_G(l_m) + c_S(l_m))] with p_j the observed
    share of frames stopping at exit j and mean stage costs (calibration.replay.CostModel's formula)."""
    from calibration.replay import CostModel

    seg = np.array([stage_mean_ms[f"segment@{e}"] for e in exits])
    c_bb = sum(stage_mean_ms.get(s, 0.0) for s in common_stages) + np.cumsum(seg)
    model = CostModel(c_bb, np.array([stage_mean_ms[f"head@{e}"] for e in exits]),
                      np.array([stage_mean_ms[f"scorer_traj@{e}"] for e in exits]))
    total = sum(exit_counts.values())
    p = np.array([exit_counts.get(e, 0) / total for e in exits]) if total else np.zeros(len(exits))
    return model.adaptive(p)


def op_type_profile(events, top: int = 10) -> list[dict]:
    """onnxruntime profiler events (the JSON list of `end_profiling()`) -> the `top` op types by kernel
    time: {op_type, total_us, share, calls}, share of all node kernel time."""
    total: dict[str, float] = {}
    calls: dict[str, int] = {}
    for e in events:
        if e.get("cat") != "Node" or not str(e.get("name", "")).endswith("_kernel_time"):
            continue
        op = (e.get("args") or {}).get("op_name", "?")
        total[op] = total.get(op, 0.0) + float(e.get("dur", 0))
        calls[op] = calls.get(op, 0) + 1
    grand = sum(total.values()) or 1.0
    ranked = sorted(total.items(), key=lambda kv: -kv[1])[:top]
    return [{"op_type": op, "total_us": us, "share": us / grand, "calls": calls[op]} for op, us in ranked]


# -- formatting ------------------------------------------------------------------------------------------


def _fmt(v: float, unit: str) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "-"
    if unit == "bytes":
        return f"{v / 2**20:.1f}MiB"
    if unit == "fraction":
        return f"{100 * v:.2f}%"
    return f"{v:.1f}"


def _ratio(v: float, unit: str) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "-"
    return f"{100 * v:.2f}%" if unit == "fraction" else f"{v:.3f}"


def format_text(rows: list[Row]) -> str:
    head = f"  {'':<5} {'figure':<46} {'num med':>9} {'p95':>8} {'den med':>9} {'p95':>8} {'ratio':>8} {'p95':>8}  note"
    lines = [head]
    for r in rows:
        lines.append(f"  {r.key:<5} {r.label[:46]:<46} {_fmt(r.num_median, r.unit):>9} {_fmt(r.num_p95, r.unit):>8} "
                     f"{_fmt(r.den_median, r.unit):>9} {_fmt(r.den_p95, r.unit):>8} {_ratio(r.ratio, r.unit):>8} "
                     f"{_ratio(r.ratio_p95, r.unit):>8}  {(r.target + '; ' if r.target else '') + r.note}".rstrip())
    return "\n".join(lines)


def format_markdown(rows: list[Row]) -> str:
    lines = ["| | figure | numerator (median / p95) | denominator (median / p95) | ratio (median / p95) | target | note |",
             "|---|---|---|---|---|---|---|"]
    for r in rows:
        num = "" if math.isnan(r.num_median) else f"{_fmt(r.num_median, r.unit)} / {_fmt(r.num_p95, r.unit)}"
        den = "" if math.isnan(r.den_median) else f"{_fmt(r.den_median, r.unit)} / {_fmt(r.den_p95, r.unit)}"
        lines.append(f"| {r.key} | {r.label} | {num} | {den} | {_ratio(r.ratio, r.unit)} / "
                     f"{_ratio(r.ratio_p95, r.unit)} | {r.target} | {r.note} |")
    return "\n".join(lines)
