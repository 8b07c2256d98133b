"""Replay a bundle's own fixtures with onnxruntime only: what `awam verify BUNDLE` (no checkpoint) runs.

fixtures/index.json (read here; written by `awam export`):

    {"format": "adaptive-wam-fixtures", "version": 1,
     "graphs": {"<graph>": "fixtures/<file>.npz", ...},      # keys in/<input>, out/<output>
     "plans": [{"name": str, "file": "fixtures/<file>.npz", "mode": "adaptive"|"fixed"|"full"|"trace",
                "eta": float|null, "exit": int|null, "seed": int}, ...],
     "tolerances": {"trajectory_m": 0.01, "q_points": 0.05}}     # optional, these are the defaults

A plan .npz holds the raw frame (`image` uint8 H x W x 3 RGB, `ego_history` [4, 7], `command` [4]) and the
PyTorch planner's result: `trajectory` [8, 3], `exit_block`, `selected_exit` (int scalars),
`attempt_exits` [k], `attempt_q` [k], `attempt_components` [k, 6], `attempt_trajectories` [k, 8, 3].

Per graph output: max abs and max rel error (reference = the recorded PyTorch output), pass when every
element has |ort - ref| <= atol + rtol * |ref| with the manifest's tolerance, and the minimum atol that
would pass at that rtol. Per plan: trajectory max/mean displacement (m, xy), max |Q| difference per
common exit (points), routing agreement (same exit_block and selected_exit), excused where the recorded
two best Q are within the Q tolerance of each other.
"""
from __future__ import annotations

import json
import math
from typing import Any

import numpy as np

from runtime.bundle import BundleError, load_bundle
from runtime.paths import PathEscape, resolve_inside

INDEX = "fixtures/index.json"
DEFAULT_TOLERANCES = {"trajectory_m": 0.01, "q_points": 0.05}


def _load_npz(root: str, rel: str) -> dict[str, np.ndarray]:
    try:
        path = resolve_inside(root, rel)
    except PathEscape as exc:
        raise BundleError(f"{rel}: {exc} (listed in {INDEX})") from None
    try:
        with np.load(path, allow_pickle=False) as data:
            return {k: data[k] for k in data.files}
    except Exception as exc:  # noqa: BLE001 - zipfile/format errors of an untrusted file
        raise BundleError(f"{rel}: not a readable .npz without pickles ({type(exc).__name__}: {exc})") from None


def _read_index(root: str) -> dict:
    try:
        path = resolve_inside(root, INDEX)
    except PathEscape as exc:
        raise BundleError(f"{INDEX}: {exc}") from None
    try:
        with open(path, "rb") as handle:
            index = json.loads(handle.read(16 << 20).decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise BundleError(f"{INDEX}: not valid JSON ({exc})") from None
    if not isinstance(index, dict) or not isinstance(index.get("graphs", {}), dict) \
            or not isinstance(index.get("plans", []), list):
        raise BundleError(f"{INDEX}: expected an object with 'graphs' (object) and 'plans' (list)")
    return index


def compare_arrays(actual: np.ndarray, reference: np.ndarray, atol: float, rtol: float) -> dict:
    """max_abs, max_rel, min_atol (the smallest atol passing at this rtol) and ok for one output."""
    actual = np.asarray(actual, dtype=np.float64)
    reference = np.asarray(reference, dtype=np.float64)
    if actual.shape != reference.shape:
        return {"max_abs": math.inf, "max_rel": math.inf, "min_atol": math.inf, "ok": False,
                "problem": f"shape {list(actual.shape)} != recorded {list(reference.shape)}"}
    if actual.size == 0:
        return {"max_abs": 0.0, "max_rel": 0.0, "min_atol": 0.0, "ok": True}
    diff = np.abs(actual - reference)
    finite = bool(np.all(np.isfinite(actual)))
    rel = diff / np.maximum(np.abs(reference), np.finfo(np.float64).tiny)
    min_atol = float(np.max(diff - rtol * np.abs(reference)).clip(min=0.0))
    return {"max_abs": float(diff.max()), "max_rel": float(rel.max()), "min_atol": min_atol,
            "ok": finite and bool(np.all(diff <= atol + rtol * np.abs(reference)))}


def _check_graphs(bundle, index: dict, providers) -> list[dict]:
    import onnxruntime as ort

    from runtime.optimized import ort_level, session_sources
    from runtime.session import session_options

    sources = session_sources(bundle, tuple(providers))
    rows = []
    for name, rel in sorted(index.get("graphs", {}).items()):
        if name not in bundle.graphs:
            raise BundleError(f"{INDEX}: fixture for unknown graph '{name}'")
        spec = bundle.graphs[name]
        data = _load_npz(bundle.root, rel)
        feeds = {t.name: data.get(f"in/{t.name}") for t in spec.inputs}
        missing = [k for k, v in feeds.items() if v is None] + \
                  [t.name for t in spec.outputs if f"out/{t.name}" not in data]
        if missing:
            raise BundleError(f"{rel}: missing recorded tensors {missing} for graph '{name}'")
        atol = spec.atol if spec.atol is not None else 1e-5
        rtol = spec.rtol if spec.rtol is not None else 1e-5
        # the source graph, and the saved optimized copy the runtime builds sessions from when it can
        for label, source, level in [(name, spec.session_source(), "all")] + (
                [(f"{name} (optimized)", sources.sources[name], sources.level)] if sources.optimized else []):
            options = session_options(None, None, True)
            options.graph_optimization_level = ort_level(level)
            session = ort.InferenceSession(source, options, providers=list(providers))
            outputs = session.run([t.name for t in spec.outputs], feeds)
            for t, value in zip(spec.outputs, outputs):
                row = {"graph": label, "output": t.name, "atol": atol, "rtol": rtol}
                row.update(compare_arrays(value, data[f"out/{t.name}"], atol, rtol))
                rows.append(row)
    return rows


def routing_flip_excused(reference_qs, eta: float | None, q_tol: float) -> bool:
    """Is a routing disagreement explained by the reference run's Q values (points, exits in order)?

    Yes when its two best Q are within q_tol of each other (a tie either side may win), or, in adaptive
    mode (eta finite), when its best-so-far Q comes within q_tol of eta at some exit (the stop decision
    may flip). The one rule for `awam verify` with and without a checkpoint.
    """
    qs = [float(q) for q in reference_qs]
    ordered = sorted(qs, reverse=True)
    if len(ordered) >= 2 and ordered[0] - ordered[1] <= q_tol:
        return True
    if eta is not None and math.isfinite(eta):
        best = -math.inf
        for q in qs:
            best = max(best, q)
            if abs(best - eta) <= q_tol:
                return True
    return False


def _check_plans(bundle, index: dict, tolerances: dict, providers, threads) -> list[dict]:
    from runtime.planner import Runtime

    if not index.get("plans"):
        return []  # a Runtime builds every graph's session: 20 GB for the real fp16 bundle on a CPU
    runtime = Runtime(bundle, providers=providers, intra_op_threads=threads)
    rows = []
    for i, case in enumerate(index.get("plans", [])):
        if not isinstance(case, dict) or "file" not in case or "mode" not in case:
            raise BundleError(f"{INDEX}: plans[{i}] needs at least 'file' and 'mode'")
        data = _load_npz(bundle.root, case["file"])
        need = ("image", "ego_history", "command", "trajectory", "exit_block", "selected_exit", "attempt_exits",
                "attempt_q")
        missing = [k for k in need if k not in data]
        if missing:
            raise BundleError(f"{case['file']}: missing recorded arrays {missing}")
        result = runtime.plan(data["image"], data["ego_history"], data["command"], seed=int(case.get("seed", 0)),
                              mode=case["mode"], eta=case.get("eta"), exit=case.get("exit"))
        ref_traj = np.asarray(data["trajectory"], dtype=np.float64)
        disp = np.linalg.norm(result.trajectory[:, :2].astype(np.float64) - ref_traj[:, :2], axis=1)
        ref_q = {int(e): float(q) for e, q in zip(data["attempt_exits"], data["attempt_q"])}
        ours_q = {a.exit: a.q for a in result.attempts}
        common = sorted(set(ref_q) & set(ours_q))
        q_diff = max((abs(ours_q[e] - ref_q[e]) for e in common), default=0.0)
        same_exit = result.exit_block == int(data["exit_block"])
        same_selected = result.selected_exit == int(data["selected_exit"])
        routing_ok = same_exit and same_selected and set(ref_q) == set(ours_q)
        eta = case.get("eta") if case["mode"] == "adaptive" else None
        excused = not routing_ok and routing_flip_excused(data["attempt_q"], eta, tolerances["q_points"])
        # an excused routing flip returns another exit's trajectory: compare only the values that must match
        traj_ok = bool(disp.max() <= tolerances["trajectory_m"]) or excused
        row = {"case": case.get("name", f"plan[{i}]"), "mode": case["mode"], "eta": case.get("eta"),
               "exit": case.get("exit"), "seed": case.get("seed", 0),
               "trajectory_max_m": float(disp.max()), "trajectory_mean_m": float(disp.mean()),
               "q_max_diff": float(q_diff), "exit_block": [result.exit_block, int(data["exit_block"])],
               "selected_exit": [result.selected_exit, int(data["selected_exit"])],
               "routing_agrees": routing_ok, "routing_excused": excused}
        row["ok"] = traj_ok and q_diff <= tolerances["q_points"] and (routing_ok or excused)
        rows.append(row)
    return rows


def check_bundle_fixtures(bundle_dir: str, json: bool = False, providers=("CPUExecutionProvider",),
                          threads: int | None = None, trust: dict | None = None) -> dict[str, Any]:
    """Validate the bundle, replay its fixtures, and return the report (dict; with json=True also
    JSON-serialisable as is). report['ok'] is the verdict. Raises BundleError for an unreadable bundle or
    fixture set (a refusal, not a numeric failure). `trust`: load_bundle keyword arguments (trusted_keys,
    allow_unsigned, release_state)."""
    from runtime.fixtures_validate import validate_fixtures

    bundle = load_bundle(bundle_dir, **(trust or {}))
    validate_fixtures(bundle)  # every fixture file read and checked once before any is replayed
    index = _read_index(bundle.root)
    tolerances = dict(DEFAULT_TOLERANCES)
    tolerances.update({k: float(v) for k, v in (index.get("tolerances") or {}).items() if k in tolerances})
    graphs = _check_graphs(bundle, index, providers)
    plans = _check_plans(bundle, index, tolerances, providers, threads)
    report = {"bundle": bundle.root, "manifest_sha256": bundle.manifest_sha256, "tolerances": tolerances,
              "graphs": graphs, "plans": plans,
              "ok": bool(graphs or plans) and all(r["ok"] for r in graphs) and all(r["ok"] for r in plans)}
    if not graphs and not plans:
        report["problem"] = f"{INDEX} lists no fixtures"
    return report


def format_report(report: dict) -> str:
    """A readable table of a check_bundle_fixtures report."""
    lines = [f"bundle {report['bundle']}", "", f"  {'graph':<26} {'output':<14} {'max_abs':>10} {'max_rel':>10} "
             f"{'min_atol':>10} {'atol':>8}  ok"]
    for r in report["graphs"]:
        lines.append(f"  {r['graph']:<26} {r['output']:<14} {r['max_abs']:10.2e} {r['max_rel']:10.2e} "
                     f"{r['min_atol']:10.2e} {r['atol']:8.1e}  {'yes' if r['ok'] else 'NO'}")
    lines += ["", f"  {'plan':<28} {'traj_max_m':>10} {'traj_mean_m':>11} {'dQ':>8} {'exit':>9} {'selected':>9}  ok"]
    for r in report["plans"]:
        lines.append(f"  {r['case']:<28} {r['trajectory_max_m']:10.2e} {r['trajectory_mean_m']:11.2e} "
                     f"{r['q_max_diff']:8.1e} {r['exit_block'][0]:>4}/{r['exit_block'][1]:<4} "
                     f"{r['selected_exit'][0]:>4}/{r['selected_exit'][1]:<4}  "
                     f"{'yes' if r['ok'] else 'NO'}{' (excused tie)' if r['routing_excused'] else ''}")
    lines += ["", "PASS" if report["ok"] else f"FAIL{': ' + report['problem'] if 'problem' in report else ''}"]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """`python -m runtime.fixtures_check BUNDLE [--json]` (awam verify BUNDLE calls check_bundle_fixtures)."""
    import argparse
    import json as json_module
    import sys

    parser = argparse.ArgumentParser(prog="python -m runtime.fixtures_check", description=__doc__.split("\n")[0])
    parser.add_argument("bundle")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    try:
        report = check_bundle_fixtures(args.bundle, json=args.json)
    except BundleError as exc:
        print(f"bad bundle {args.bundle}: {exc}", file=sys.stderr)
        return 2
    print(json_module.dumps(report) if args.json else format_report(report))
    return 0 if report["ok"] else 1


if __name__ == "__main__":
    raise SystemExit(main())
