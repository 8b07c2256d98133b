"""Per-stage latency profile from traces, stored in the bundle manifest's `latency_profile`.

Profile v1 (all times in ms, per stage name as in PlanResult.timings_ms: the common stages and
`segment@<exit>`, `head@<exit>`, `scorer_traj@<exit>`):

  {"version": 1, "unit": "ms", "source": {"trace_sha256", "scene_count", "threads", "host", "date"},
   "stages_ms": {"<stage>": ms at `stages_ms_stat`}, "stages_ms_stat": "p95",
   "stages": {"<stage>": {"n", "mean", "std", "min", "p50", "p90", "p95", "p99", "max",
                          "quantiles": [21 values at q = 0, 0.05, ..., 1]}}}

The runtime's deadline mode reads `stages_ms` (runtime.planner.LatencyProfile: predicted cost of an
exit = the segments not yet run + head + scorer_traj); `stages` keeps the distributions.
"""
from __future__ import annotations

import datetime as _dt

import numpy as np

from calibration.manifest_edit import update_manifest
from calibration.traces import EXIT_STAGES, Trace

PROFILE_VERSION = 1
QUANTILE_LEVELS = tuple(round(0.05 * i, 2) for i in range(21))


def summarize(samples_ms: np.ndarray) -> dict:
    x = np.asarray(samples_ms, dtype=np.float64)
    q = np.quantile(x, QUANTILE_LEVELS)
    return {"n": int(x.size), "mean": float(x.mean()), "std": float(x.std()), "min": float(x.min()),
            "p50": float(np.percentile(x, 50)), "p90": float(np.percentile(x, 90)),
            "p95": float(np.percentile(x, 95)), "p99": float(np.percentile(x, 99)), "max": float(x.max()),
            "quantiles": [float(v) for v in q]}


def stage_samples(trace: Trace) -> dict[str, np.ndarray]:
    """{stage name: [n] samples in ms} for every common and per-exit stage of the trace."""
    out = {s: trace.common_ms[:, i] for i, s in enumerate(trace.stages)}
    for j, e in enumerate(trace.exits):
        for k, s in enumerate(EXIT_STAGES):
            out[f"{s}@{e}"] = trace.exit_ms[:, j, k]
    return out


def profile_from_trace(trace: Trace, stat: str = "p95") -> dict:
    """Distributions of every stage, and `stages_ms` at `stat` for the runtime's deadline rule."""
    if len(trace) == 0:
        raise ValueError(f"{trace.path}: no scenes, cannot build a latency profile")
    stages = {name: summarize(x) for name, x in stage_samples(trace).items()}
    return {"version": PROFILE_VERSION, "unit": "ms", "stages_ms_stat": stat,
            "stages_ms": {name: s[stat] for name, s in stages.items()},
            "source": {"trace_sha256": trace.sha256, "scene_count": len(trace),
                       "threads": trace.header.get("threads"), "host": trace.header.get("host"),
                       "date": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")},
            "stages": stages}


def validate_profile(profile: dict, exits) -> None:
    if not isinstance(profile, dict) or profile.get("version") != PROFILE_VERSION or profile.get("unit") != "ms":
        raise ValueError("latency profile: expected version 1 in ms")
    stages = profile.get("stages")
    need = [f"{s}@{e}" for e in exits for s in EXIT_STAGES]
    if not isinstance(stages, dict) or any(n not in stages for n in need) or not isinstance(profile.get("stages_ms"), dict):
        raise ValueError(f"latency profile: needs per-exit stages {need}")


def exit_cost_ms(profile: dict, exit_block: int, stat: str = "p95") -> float:
    """Predicted cost of attempting one exit: segment + head + scorer_traj at `stat`."""
    return float(sum(profile["stages"][f"{s}@{exit_block}"][stat] for s in EXIT_STAGES))


def write_latency_profile(bundle_dir, profile: dict, **signing) -> str:
    """Store `profile` as the manifest's latency_profile and re-hash; returns the new manifest_sha256.
    `signing`: signing_key / trusted_keys / allow_unsigned of calibration.manifest_edit.update_manifest."""
    from calibration.manifest_edit import load_manifest

    validate_profile(profile, load_manifest(bundle_dir)["exits"])
    return update_manifest(bundle_dir, latency_profile=profile, **signing)
