"""Task-level parity of a variant against its fp32 parent on scenes: `awam verify B2 --against B --scenes DIR`.

Torch-free (runtime, calibration replay and scenes only), so a vehicle-side CI can run it. Both bundles plan
every scene in trace mode with the same noise (runtime.noise.scene_seed(scene_id, base_seed), as
`awam trace` draws it); from the traced Q values Algorithm 1 is replayed at one eta for both
(calibration.replay.replay_indices, the runtime's own rule), by default the parent's manifest eta, the
operating point the car runs. Reported:

- trajectory displacement (m, xy) between the two bundles' trajectories of the same exit, over every
  exit and pose of every scene: mean, p99, max;
- Q difference (points) over every exit of every scene: mean, p99, max;
- routing agreement: the fraction of scenes where both stop at the same exit and return the same
  candidate (exit), and each of the two separately;
- true score (scenes.evaluator) of the returned trajectory, variant minus parent: mean and the worst
  scene; the same for the full path (last exit).

Tolerances come from the candidate manifest's `variant.tolerances` (export.variants.TASK_TOLERANCES);
each check also reports the minimum tolerance that would pass (the measured value).
"""
from __future__ import annotations

import sys
import time

import numpy as np

FP32_TOLERANCES = {"trajectory_p99_m": 0.01, "q_p99_points": 0.05, "routing_agreement_min": 0.99,
                   "score_mean_abs_points": 0.05}
"""For a candidate without a variant block (an fp32 re-export): the fixtures' end-to-end tolerances."""


def _stats(x) -> dict:
    x = np.asarray(x, dtype=np.float64).ravel()
    if x.size == 0:
        return {"mean": 0.0, "p99": 0.0, "max": 0.0}
    return {"mean": float(x.mean()), "p99": float(np.percentile(x, 99)), "max": float(x.max())}


def compare_scene(parent_result, variant_result, exits, eta: float) -> dict:
    """Per-scene comparison of two trace-mode PlanResults (exits in order)."""
    from calibration.replay import replay_indices

    p = {a.exit: a for a in parent_result.attempts}
    v = {a.exit: a for a in variant_result.attempts}
    tp = np.stack([p[e].trajectory for e in exits]).astype(np.float64)
    tv = np.stack([v[e].trajectory for e in exits]).astype(np.float64)
    qp = np.array([p[e].q for e in exits], dtype=np.float64)
    qv = np.array([v[e].q for e in exits], dtype=np.float64)
    stop, sel = replay_indices(np.stack([qp, qv]), eta)
    return {"displacement_m": np.linalg.norm(tv[:, :, :2] - tp[:, :, :2], axis=-1),  # [J, 8]
            "q_diff": np.abs(qv - qp), "stop": (int(stop[0]), int(stop[1])), "selected": (int(sel[0]), int(sel[1])),
            "trajectories": (tp, tv)}


def verify_against(candidate_dir, parent_dir, scenes_dir, *, eta: float | None = None, threads: int | None = 1,
                   base_seed: int = 0, limit: int | None = None, evaluate: bool = True,
                   progress_stream=sys.stderr, trust: dict | None = None) -> dict:
    """The report (JSON-serialisable); report['ok'] is the verdict. Raises BundleError / SceneFileError.
    trust: load_bundle keyword arguments (trusted_keys, allow_unsigned) for both bundles."""
    from runtime.noise import scene_seed
    from runtime.bundle import BundleError, load_bundle
    from runtime.planner import Runtime
    from scenes.io import load_scene, scene_paths

    t0 = time.monotonic()
    candidate, parent = load_bundle(candidate_dir, **(trust or {})), load_bundle(parent_dir, **(trust or {}))
    if candidate.exits != parent.exits:
        raise BundleError(f"{candidate_dir}: exits {list(candidate.exits)} != {parent_dir} exits {list(parent.exits)}")
    variant = dict(candidate.manifest.get("variant") or {})
    declared_parent = (variant.get("parent") or {}).get("manifest_sha256")
    if declared_parent is not None and declared_parent != parent.manifest_sha256 \
            and dict(variant.get("parent") or {}).get("source") != parent.manifest["model"]["source"]:
        raise BundleError(f"{candidate_dir}: variant.parent is a bundle of model "
                          f"{variant['parent'].get('source')}, not {parent.manifest['model']['source']} ({parent_dir})")
    tolerances = dict(variant.get("tolerances") or FP32_TOLERANCES)
    eta = float(parent.eta if eta is None else eta)
    exits = list(parent.exits)
    evaluator = None
    if evaluate:
        from scenes import evaluator
    rt_parent = Runtime(parent, intra_op_threads=threads)
    rt_cand = Runtime(candidate, intra_op_threads=threads)
    paths = scene_paths(scenes_dir)[:limit] if limit else scene_paths(scenes_dir)
    if not paths:
        raise BundleError(f"{scenes_dir}: no scenes")
    disp, qd, same_exit, same_sel, score_diff, full_diff, ids = [], [], [], [], [], [], []
    for i, path in enumerate(paths):
        scene = load_scene(path)
        seed = scene_seed(scene.scene_id, base_seed)
        rp = rt_parent.plan(scene.camera, scene.ego_history, scene.command, seed=seed, mode="trace")
        rv = rt_cand.plan(scene.camera, scene.ego_history, scene.command, seed=seed, mode="trace")
        c = compare_scene(rp, rv, exits, eta)
        disp.append(c["displacement_m"])
        qd.append(c["q_diff"])
        same_exit.append(c["stop"][0] == c["stop"][1])
        same_sel.append(c["selected"][0] == c["selected"][1])
        ids.append(scene.scene_id)
        if evaluator is not None:
            tp, tv = c["trajectories"]
            picks = np.stack([tp[c["selected"][0]], tv[c["selected"][1]], tp[-1], tv[-1]]).astype(np.float32)
            s = np.asarray(evaluator.evaluate(scene, picks)["score"], dtype=np.float64)
            score_diff.append(100.0 * (s[1] - s[0]))
            full_diff.append(100.0 * (s[3] - s[2]))
        if progress_stream is not None and ((i + 1) % 25 == 0 or i + 1 == len(paths)):
            progress_stream.write(f"verify --against: {i + 1}/{len(paths)} scenes\n")
            progress_stream.flush()
    both = np.logical_and(same_exit, same_sel)
    report = {"candidate": candidate.root, "parent": parent.root, "variant": variant.get("name", "fp32"),
              "scenes": len(paths), "scenes_dir": str(scenes_dir), "eta": eta, "tolerances": tolerances,
              "trajectory_m": _stats(disp), "q_points": _stats(qd),
              "routing": {"agreement": float(both.mean()), "same_exit": float(np.mean(same_exit)),
                          "same_selected": float(np.mean(same_sel)),
                          "disagreeing_scenes": [s for s, ok in zip(ids, both) if not ok][:20]},
              "seconds": time.monotonic() - t0}
    if score_diff:
        worst = int(np.argmin(score_diff))
        wfull = int(np.argmin(full_diff))
        report["true_score_points"] = {
            "adaptive_mean_diff": float(np.mean(score_diff)), "adaptive_worst_diff": float(score_diff[worst]),
            "adaptive_worst_scene": ids[worst], "full_mean_diff": float(np.mean(full_diff)),
            "full_worst_diff": float(full_diff[wfull]), "full_worst_scene": ids[wfull]}
    checks = []

    def check(name, measured, limit_value, upper=True):
        ok = measured <= limit_value + 1e-12 if upper else measured >= limit_value - 1e-12
        checks.append({"check": name, "measured": float(measured), "tolerance": float(limit_value),
                       "min_passing_tolerance": float(measured), "ok": bool(ok)})

    if "trajectory_p99_m" in tolerances:
        check("trajectory_p99_m", report["trajectory_m"]["p99"], tolerances["trajectory_p99_m"])
    if "q_p99_points" in tolerances:
        check("q_p99_points", report["q_points"]["p99"], tolerances["q_p99_points"])
    if "routing_agreement_min" in tolerances:
        check("routing_agreement_min", report["routing"]["agreement"], tolerances["routing_agreement_min"], upper=False)
    if "score_mean_abs_points" in tolerances and score_diff:
        check("score_mean_abs_points", abs(report["true_score_points"]["adaptive_mean_diff"]),
              tolerances["score_mean_abs_points"])
    report["checks"] = checks
    report["ok"] = all(c["ok"] for c in checks)
    return report


def format_against(report: dict) -> str:
    t, q, r = report["trajectory_m"], report["q_points"], report["routing"]
    lines = [f"{report['variant']} {report['candidate']}", f"  against {report['parent']}",
             f"  {report['scenes']} scenes of {report['scenes_dir']}, routing replayed at eta {report['eta']:g}", "",
             f"  trajectory displacement (m, every exit and pose)  mean {t['mean']:.4f}  p99 {t['p99']:.4f}  "
             f"max {t['max']:.4f}",
             f"  Q difference (points, every exit)                mean {q['mean']:.3f}  p99 {q['p99']:.3f}  "
             f"max {q['max']:.3f}",
             f"  routing agreement {100 * r['agreement']:.1f}%  (same exit {100 * r['same_exit']:.1f}%, "
             f"same returned candidate {100 * r['same_selected']:.1f}%)"]
    s = report.get("true_score_points")
    if s:
        lines.append(f"  true score variant - parent (points): adaptive mean {s['adaptive_mean_diff']:+.3f}, worst "
                     f"{s['adaptive_worst_diff']:+.2f} ({s['adaptive_worst_scene']}); full path mean "
                     f"{s['full_mean_diff']:+.3f}, worst {s['full_worst_diff']:+.2f} ({s['full_worst_scene']})")
    lines += ["", f"  {'check':<24} {'measured':>10} {'tolerance':>10} {'min passing':>12}  ok"]
    for c in report["checks"]:
        lines.append(f"  {c['check']:<24} {c['measured']:>10.4f} {c['tolerance']:>10.4f} "
                     f"{c['min_passing_tolerance']:>12.4f}  {'yes' if c['ok'] else 'NO'}")
    lines += ["", "PASS" if report["ok"] else "FAIL"]
    return "\n".join(lines)
