"""`awam verify BUNDLE --checkpoint CKPT`: PyTorch against onnxruntime, per graph and end to end.

Per graph (the export.graphs wrapper of the given model against the bundle's ONNX file, on identical
inputs: the recorded fixture inputs, then the chained inputs of N fresh seeded frames), per output:
max abs, max rel (PyTorch is the denominator), mean abs, p99 |d|, cosine similarity, and the minimum atol
that would pass at the manifest's rtol. An output passes when it has the PyTorch shape, is finite, and
every element has |ort - torch| <= atol + rtol * |torch| with the manifest's per-graph tolerance.

Text contexts: when the model has its own text encoder, every caption of the bundle's table is encoded
again and compared with the table (row 'text_contexts' / 'contexts', tolerance 1e-4 abs + 1e-4 rel); the
end-to-end plans below then compare the runtime's table path with the live encoder.

End to end (models.planner.plan against runtime.planner.Runtime.plan on the fixture frames and the fresh
frames, in every mode: adaptive at several eta, fixed at each exit, full, trace): trajectory
displacement in metres (xy, every exit both attempted, and the returned trajectory), Q difference in
points per common exit, and routing agreement (same exit_block, same selected_exit, same attempted
exits). A routing disagreement is forgiven only where it is a tie within the Q tolerance: the PyTorch
run's two best Q are within it of each other, or a decisive best-so-far Q is within it of eta. A
forgiven case returns another exit's trajectory, so its returned trajectory is not compared (the
per-exit trajectories still are). Tolerances: trajectory 0.01 m, Q 0.05 points (overridable).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from runtime.bundle import load_bundle
from runtime.fixtures_check import INDEX, _load_npz, _read_index, routing_flip_excused

FRESH_SEED_BASE = 1000
"""Fresh verify frames use seeds FRESH_SEED_BASE + i (fixture frames start at 0)."""
DEFAULT_TRAJECTORY_TOL_M = 0.01
DEFAULT_Q_TOL_POINTS = 0.05


class VerifyError(ValueError):
    """The bundle and the model cannot be compared (different config, unreadable fixtures, ...)."""


# --------------------------------------------------------------------------------------------------------
# Per-graph comparison
# --------------------------------------------------------------------------------------------------------

@dataclass
class OutputStats:
    """Running comparison of one graph output over several cases (max over cases, mean over elements)."""

    graph: str
    output: str
    atol: float
    rtol: float
    cases: int = 0
    max_abs: float = 0.0
    max_rel: float = 0.0
    sum_abs: float = 0.0
    count: int = 0
    p99_abs: float = 0.0
    cosine: float = 1.0
    min_atol: float = 0.0
    ok: bool = True
    problem: str = ""

    def add(self, ort_value: np.ndarray, torch_value: np.ndarray) -> None:
        self.cases += 1
        a = np.asarray(ort_value, dtype=np.float64)
        r = np.asarray(torch_value, dtype=np.float64)
        if a.shape != r.shape:
            self.ok, self.problem = False, f"shape {list(a.shape)} != PyTorch {list(r.shape)}"
            self.max_abs = self.max_rel = self.min_atol = math.inf
            return
        if not np.all(np.isfinite(a)):
            self.ok, self.problem = False, "onnxruntime output has NaN or inf"
        if a.size == 0:
            return
        d = np.abs(a - r)
        self.max_abs = max(self.max_abs, float(d.max()))
        self.max_rel = max(self.max_rel, float((d / np.maximum(np.abs(r), 2.220446049250313e-16)).max()))
        self.sum_abs += float(d.sum())
        self.count += d.size
        self.p99_abs = max(self.p99_abs, float(np.percentile(d, 99)))
        norm = float(np.linalg.norm(a) * np.linalg.norm(r))
        cosine = float(np.dot(a.ravel(), r.ravel()) / norm) if norm > 0 else (1.0 if d.max() == 0 else 0.0)
        self.cosine = min(self.cosine, cosine)
        self.min_atol = max(self.min_atol, float(np.max(d - self.rtol * np.abs(r)).clip(min=0.0)))
        if not np.all(d <= self.atol + self.rtol * np.abs(r)):
            self.ok = False
            self.problem = self.problem or f"max |d| {self.max_abs:.3g} beyond atol {self.atol:g} + rtol {self.rtol:g}*|ref|"

    def to_dict(self) -> dict:
        return {"graph": self.graph, "output": self.output, "cases": self.cases, "max_abs": self.max_abs,
                "max_rel": self.max_rel, "mean_abs": self.sum_abs / self.count if self.count else 0.0,
                "p99_abs": self.p99_abs, "cosine": self.cosine, "min_atol": self.min_atol, "atol": self.atol,
                "rtol": self.rtol, "ok": self.ok, **({"problem": self.problem} if self.problem else {})}


def _sessions(bundle, providers):
    import onnxruntime as ort

    from runtime.session import session_options

    return {name: ort.InferenceSession(spec.file.path, session_options(None, None, True), providers=list(providers))
            for name, spec in bundle.graphs.items()}


def compare_graphs(bundle, graphs, cases_list, providers=("CPUExecutionProvider",)) -> list[dict]:
    """Parity rows for every graph output over `cases_list` (each {graph: (inputs, torch outputs)})."""
    import torch

    sessions = _sessions(bundle, providers)
    stats: dict[tuple[str, str], OutputStats] = {}
    specs = {g.name: g for g in graphs}
    for cases in cases_list:
        for name, (inputs, torch_out) in cases.items():
            spec = bundle.graphs[name]
            if torch_out is None:
                tensors = {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in inputs.items()}
                torch_out = {k: v.detach().numpy() for k, v in specs[name](tensors).items()}
            ort_out = sessions[name].run([t.name for t in spec.outputs], {t.name: inputs[t.name] for t in spec.inputs})
            atol = spec.atol if spec.atol is not None else 1e-5
            rtol = spec.rtol if spec.rtol is not None else 1e-5
            for t, value in zip(spec.outputs, ort_out):
                row = stats.setdefault((name, t.name), OutputStats(name, t.name, atol, rtol))
                row.add(value, torch_out[t.name])
    return [stats[k].to_dict() for k in sorted(stats)]


TEXT_CONTEXT_TOLERANCE = {"atol": 1e-4, "rtol": 1e-4}


def compare_text_contexts(bundle, model) -> list[dict]:
    """The bundle's text table against the model's text encoder re-run on every caption ([] when the
    model's encoder is external: the table is then the only source)."""
    from export.text_table import model_caption_table

    if model.text_encoder is None:
        return []
    table = bundle.text
    ours = model_caption_table(model)
    row = OutputStats("text_contexts", "contexts", **TEXT_CONTEXT_TOLERANCE)
    if list(ours.captions) != list(table.captions):
        row.ok, row.problem = False, f"{len(table.captions)} captions != the model's {len(ours.captions)}"
        return [row.to_dict()]
    rows = max(ours.contexts.shape[1], table.rows)
    pad = lambda a: np.pad(a, ((0, 0), (0, rows - a.shape[1]), (0, 0)))  # noqa: E731
    row.add(pad(np.asarray(table.contexts)), pad(ours.contexts))
    return [row.to_dict()]


# --------------------------------------------------------------------------------------------------------
# End to end
# --------------------------------------------------------------------------------------------------------

def compare_plan(reference, ours, case, traj_tol_m: float, q_tol: float) -> dict:
    """One frame in one mode: models.planner result vs runtime.planner result."""
    ref_att = {a.exit: a for a in reference.attempts}
    our_att = {a.exit: a for a in ours.attempts}
    common = sorted(set(ref_att) & set(our_att))
    displacement = [np.linalg.norm(np.asarray(our_att[e].trajectory, np.float64)[:, :2]
                                   - np.asarray(ref_att[e].trajectory, np.float64)[:, :2], axis=1) for e in common]
    q_diff = max((abs(our_att[e].q - ref_att[e].q) for e in common), default=0.0)
    routing = (ours.exit_block == reference.exit_block and ours.selected_exit == reference.selected_exit
               and list(our_att) == list(ref_att))
    forgiven = not routing and routing_flip_excused([a.q for a in reference.attempts], case.eta if case.mode == "adaptive" else None, q_tol)
    if routing:
        returned = np.linalg.norm(np.asarray(ours.trajectory, np.float64)[:, :2]
                                  - np.asarray(reference.trajectory, np.float64)[:, :2], axis=1)
        displacement.append(returned)
    all_d = np.concatenate(displacement) if displacement else np.zeros(1)
    row = {"case": case.name, "mode": case.mode, "eta": case.eta, "exit": case.exit,
           "trajectory_max_m": float(all_d.max()), "trajectory_mean_m": float(all_d.mean()),
           "q_max_diff": float(q_diff), "exit_block": [ours.exit_block, reference.exit_block],
           "selected_exit": [ours.selected_exit, reference.selected_exit], "routing_agrees": routing,
           "routing_forgiven": forgiven}
    row["ok"] = bool(all_d.max() <= traj_tol_m and q_diff <= q_tol and (routing or forgiven))
    return row


def _fixture_frames(bundle) -> list:
    """The distinct raw frames of the bundle's end-to-end fixtures (by seed and image bytes)."""
    from export.reference import Frame

    index = _read_index(bundle.root)
    frames, seen = [], set()
    for i, case in enumerate(index.get("plans", [])):
        if not isinstance(case, dict) or "file" not in case:
            raise VerifyError(f"{INDEX}: plans[{i}] has no 'file'")
        data = _load_npz(bundle.root, case["file"])
        try:
            image = np.asarray(data["image"])
            history = np.asarray(data["ego_history"], dtype=np.float32)
            command = np.asarray(data["command"], dtype=np.float32)
        except KeyError as exc:
            raise VerifyError(f"{case['file']}: missing {exc}") from None
        if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3 or history.shape != (4, 7) \
                or command.shape != (4,):
            raise VerifyError(f"{case['file']}: frame arrays have wrong shapes/dtypes "
                              f"(image {image.dtype}{image.shape}, ego_history {history.shape}, command {command.shape})")
        seed = int(case.get("seed", 0))
        key = (seed, image.tobytes(), history.tobytes(), command.tobytes())
        if key not in seen:
            seen.add(key)
            frames.append(Frame(image=image, ego_history=history, command=command, seed=seed))
    return frames


def _fixture_graph_cases(bundle) -> dict:
    index = _read_index(bundle.root)
    cases = {}
    for name, rel in sorted(index.get("graphs", {}).items()):
        if name not in bundle.graphs:
            raise VerifyError(f"{INDEX}: fixture for unknown graph '{name}'")
        data = _load_npz(bundle.root, rel)
        spec = bundle.graphs[name]
        missing = [t.name for t in spec.inputs if f"in/{t.name}" not in data]
        if missing:
            raise VerifyError(f"{rel}: missing recorded inputs {missing} of graph '{name}'")
        cases[name] = ({t.name: data[f"in/{t.name}"] for t in spec.inputs}, None)
    return cases


def verify_bundle(bundle_dir, model, source: str, *, seeds: int = 2, etas=None,
                  traj_tol_m: float = DEFAULT_TRAJECTORY_TOL_M, q_tol: float = DEFAULT_Q_TOL_POINTS,
                  providers=("CPUExecutionProvider",), progress_stream=None, trust: dict | None = None) -> dict:
    """Full PyTorch-vs-onnxruntime report for `model` (an AdaptiveWAM) and the bundle at `bundle_dir`.

    Raises runtime.bundle.BundleError for a bundle the runtime refuses and VerifyError when the model's
    config differs from the manifest's. report['ok'] is the verdict.
    """
    import json

    from export.graphs import build_graphs
    from export.reference import DEFAULT_ETAS, frame_plan_cases, graph_cases, plan_cases, random_frame, reference_plan
    from runtime.planner import Runtime

    from runtime.fixtures_validate import validate_fixtures

    bundle = load_bundle(bundle_dir, **(trust or {}))  # trust: load_bundle's trusted_keys / allow_unsigned
    validate_fixtures(bundle)
    manifest = bundle.manifest_dict()
    if json.loads(json.dumps(model.cfg.to_dict())) != manifest["model"]["config"]:
        raise VerifyError(f"{bundle.root}/manifest.json: model.config differs from the config of {source}; "
                          "verify compares a bundle with the model it was exported from")
    graphs = build_graphs(model, with_video="video" in manifest)
    cfg = model.cfg
    fresh = [random_frame(cfg, FRESH_SEED_BASE + i) for i in range(seeds)]
    fixture_frames = _fixture_frames(bundle)

    steps = ["graphs"] + [f"frame seed {f.seed}" for f in fixture_frames + fresh]
    from awam.progress import bar

    pbar = None if progress_stream is None else bar(len(steps), "verify", progress_stream)

    def tick(label: str) -> None:
        """Show what runs next; the bar counts the steps finished before it."""
        if pbar is not None:
            pbar.set_postfix_str(label, refresh=False)
            pbar.update(min(1, pbar.total - pbar.n) if label != steps[0] else 0)

    tick("graphs")
    cases_list = [_fixture_graph_cases(bundle)] + [graph_cases(graphs, cfg, f, bundle.text) for f in fresh]
    graph_rows = compare_graphs(bundle, graphs, cases_list, providers) + compare_text_contexts(bundle, model)

    runtime = Runtime(bundle, providers=providers)
    cases = plan_cases(cfg.exits, bundle.eta, DEFAULT_ETAS if etas is None else etas)
    plan_rows = []
    for origin, frames in (("fixture", fixture_frames), ("fresh", fresh)):
        for frame in frames:
            tick(f"frame seed {frame.seed}")
            for case in frame_plan_cases(model, frame, cases, bundle.text):
                reference = reference_plan(model, frame, case, bundle.text)
                ours = runtime.plan(frame.image, frame.ego_history, frame.command, seed=frame.seed,
                                    mode=case.mode, eta=case.eta, exit=case.exit)
                row = compare_plan(reference, ours, case, traj_tol_m, q_tol)
                row.update({"frame": origin, "seed": frame.seed})
                plan_rows.append(row)
    if pbar is not None:
        tick("done")
        pbar.close()
    summary = {
        "graph_max_abs": max((r["max_abs"] for r in graph_rows), default=0.0),
        "trajectory_max_m": max((r["trajectory_max_m"] for r in plan_rows), default=0.0),
        "trajectory_mean_m": float(np.mean([r["trajectory_mean_m"] for r in plan_rows])) if plan_rows else 0.0,
        "q_max_diff": max((r["q_max_diff"] for r in plan_rows), default=0.0),
        "routing_agreement": (sum(r["routing_agrees"] for r in plan_rows) / len(plan_rows)) if plan_rows else 1.0,
        "routing_forgiven": sum(r["routing_forgiven"] for r in plan_rows),
        "plans": len(plan_rows), "fixture_frames": len(fixture_frames), "fresh_frames": len(fresh),
    }
    ok = bool(graph_rows) and all(r["ok"] for r in graph_rows) and all(r["ok"] for r in plan_rows)
    return {"bundle": bundle.root, "manifest_sha256": bundle.manifest_sha256, "model": source,
            "manifest_model": manifest["model"]["source"], "same_source": source == manifest["model"]["source"],
            "tolerances": {"trajectory_m": traj_tol_m, "q_points": q_tol}, "graphs": graph_rows,
            "plans": plan_rows, "summary": summary, "ok": ok}


def format_report(report: dict) -> str:
    """Readable tables: one row per graph output, one row per end-to-end case (aggregated over frames)."""
    lines = [f"bundle {report['bundle']}  (manifest {report['manifest_sha256'][:12]}...)",
             f"model  {report['model']}" + ("" if report["same_source"] else
                                            f"  (the bundle says {report['manifest_model']})"), "",
             f"  {'graph':<16} {'output':<14} {'n':>2} {'max_abs':>9} {'max_rel':>9} {'mean_abs':>9} "
             f"{'p99_abs':>9} {'cosine':>10} {'min_atol':>9} {'atol':>8}  ok"]
    for r in report["graphs"]:
        lines.append(f"  {r['graph']:<16} {r['output']:<14} {r['cases']:>2} {r['max_abs']:9.2e} {r['max_rel']:9.2e} "
                     f"{r['mean_abs']:9.2e} {r['p99_abs']:9.2e} {r['cosine']:10.7f} {r['min_atol']:9.2e} "
                     f"{r['atol']:8.1e}  {'yes' if r['ok'] else 'NO ' + r.get('problem', '')}")
    lines.append("  (min_atol: the smallest atol that would pass at the graph's rtol, |d| <= atol + rtol*|ref|)")
    groups: dict[str, list[dict]] = {}
    for r in report["plans"]:
        groups.setdefault(r["case"], []).append(r)
    lines += ["", f"  {'end-to-end case':<22} {'frames':>6} {'traj_max_m':>10} {'traj_mean_m':>11} {'max_dQ':>8} "
              f"{'routing':>8} {'forgiven':>8}  ok"]
    for name, rows in groups.items():
        agree = sum(r["routing_agrees"] for r in rows)
        lines.append(f"  {name:<22} {len(rows):>6} {max(r['trajectory_max_m'] for r in rows):10.2e} "
                     f"{np.mean([r['trajectory_mean_m'] for r in rows]):11.2e} "
                     f"{max(r['q_max_diff'] for r in rows):8.1e} {agree:>4}/{len(rows):<3} "
                     f"{sum(r['routing_forgiven'] for r in rows):>8}  {'yes' if all(r['ok'] for r in rows) else 'NO'}")
    s = report["summary"]
    tol = report["tolerances"]
    lines += ["", f"graphs: max |d| {s['graph_max_abs']:.2e}; end to end over {s['plans']} plans "
              f"({s['fixture_frames']} fixture + {s['fresh_frames']} fresh frames): trajectory max "
              f"{s['trajectory_max_m']:.2e} m / mean {s['trajectory_mean_m']:.2e} m (tol {tol['trajectory_m']} m), "
              f"Q max diff {s['q_max_diff']:.2e} points (tol {tol['q_points']}), routing agreement "
              f"{100 * s['routing_agreement']:.1f}% ({s['routing_forgiven']} forgiven ties)",
              "PASS" if report["ok"] else "FAIL"]
    return "\n".join(lines)
