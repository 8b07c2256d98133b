"""Measure the ratio table of `awam bench` (bench.ratios does the arithmetic, bench.timing the interleaving).

All arms see the same scene frames, in one interleaved loop (bench.timing.interleave): the runtime in full,
trace, adaptive (the manifest's eta) and fixed (exit 15, or the nearest) modes, the PyTorch eager planner
in the `modes` asked for, the runtime at each thread count of `thread_counts`, and every variant bundle in
full and adaptive mode (each at its own manifest eta). Plan noise per frame: runtime.noise.scene_seed,
as `awam trace` draws it. True scores come from scenes.evaluator on the returned trajectories, outside
the timed calls. Then, outside the loop: peak RSS of a fresh planning process (P7) and onnxruntime's
profiler on the heaviest graph (the per-operator table).

Rows are built by small functions `rows_*` from the collected samples, so a new figure (a cold-start
time, a soak run) is one more function and one more line in `ratio_rows`.
"""
from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from bench.ratios import (Row, expected_cost_ms, fraction_row, graph_time_ms, median_p95, missing_row,
                          op_type_profile, overhead_fractions, ratio_row)
from bench.timing import interleave

FIXED_PREFERRED = 15


@dataclass(frozen=True)
class BenchFrame:
    scene: object
    seed: int

    @property
    def scene_id(self) -> str:
        return self.scene.scene_id


def scene_frames(scenes_dir, count: int, base_seed: int = 0) -> list[BenchFrame]:
    """`count` frames from the scenes of `scenes_dir` in order (cycling when there are fewer)."""
    from runtime.noise import scene_seed
    from scenes.io import load_scene, scene_paths

    paths = scene_paths(scenes_dir)
    if not paths:
        raise ValueError(f"{scenes_dir}: no scenes to bench on")
    scenes = [load_scene(p) for p in paths[:count]]
    return [BenchFrame(scenes[k % len(scenes)], scene_seed(scenes[k % len(scenes)].scene_id, base_seed))
            for k in range(count)]


@dataclass
class Collected:
    """What one bench run measured; rows_* read only this."""

    bundle: object
    samples: dict
    scores: dict = field(default_factory=dict)  # arm -> [true score points per timed frame]
    graph_stage_keys: tuple = ()
    fixed_exit: int = 0
    thread_counts: tuple = ()
    threads: int = 1
    variants: list = field(default_factory=list)  # [(label, bundle)]
    video: dict | None = None
    rss: dict | None = None
    op_profile: dict | None = None


def _runtime_arm(runtime, mode, eta=None, exit=None):
    def arm(frame: BenchFrame):
        s = frame.scene
        return runtime.plan(s.camera, s.ego_history, s.command, seed=frame.seed, mode=mode, eta=eta, exit=exit)
    return arm


def _pytorch_arm(model, mode, eta):
    from export.reference import Frame, PlanCase, reference_plan

    case = PlanCase(mode, eta=eta if mode == "adaptive" else None)

    def arm(frame: BenchFrame):
        s = frame.scene
        return reference_plan(model, Frame(s.camera, np.asarray(s.ego_history, np.float32),
                                           np.asarray(s.command, np.float32), frame.seed), case)
    return arm


SCORED_PREFIXES = ("rt_full", "rt_adaptive", "rt_fixed", "var_full:", "var_adaptive:")


def _true_scores(samples: dict, frames: list[BenchFrame]) -> dict:
    """scenes.evaluator score (points) of every scored arm's returned trajectory, per timed frame."""
    from scenes import evaluator

    arms = [a for a in samples if a.startswith(SCORED_PREFIXES) and "@t" not in a]
    out = {a: [] for a in arms}
    if not arms:
        return out
    n = len(samples[arms[0]].results)
    for i in range(n):
        frame = frames[samples[arms[0]].frame_index[i]]
        trajs = np.stack([np.asarray(samples[a].results[i].trajectory, np.float32) for a in arms])
        score = np.asarray(evaluator.evaluate(frame.scene, trajs)["score"], dtype=np.float64)
        for a, v in zip(arms, score):
            out[a].append(100.0 * float(v))
    return out


def peak_rss(bundle_dir: str, threads: int, frames: int = 3, trust: dict | None = None) -> dict:
    """Peak RSS (bytes) of a fresh process that loads the bundle and plans `frames` blank frames in trace
    mode, and of one that only imports the runtime (the interpreter and libraries without a bundle).

    Read from /proc/self/status VmHWM (Linux): getrusage's ru_maxrss survives execve, so a child of a big
    parent would report the parent's peak."""
    script = ("import json, sys\n"
              "from runtime.bundle import load_bundle\nfrom runtime.planner import Runtime\n"
              "if sys.argv[1] != '-':\n"
              "    trust = json.loads(sys.argv[4])\n"
              "    rt = Runtime(load_bundle(sys.argv[1], **trust), intra_op_threads=int(sys.argv[2]))\n"
              "    rt.warm_up(int(sys.argv[3]))\n"
              "hwm = [l for l in open('/proc/self/status') if l.startswith('VmHWM:')][0]\n"
              "print(int(hwm.split()[1]) * 1024)\n")
    root = str(Path(__file__).resolve().parents[1])
    env = dict(os.environ, PYTHONPATH=root + os.pathsep + os.environ.get("PYTHONPATH", ""))
    # the probe runs in the repository root: paths relative to the caller's directory are resolved here
    bundle_dir = str(Path(bundle_dir).resolve())
    trust = dict(trust or {})
    trust["trusted_keys"] = [str(Path(k).resolve()) for k in trust.get("trusted_keys") or []]  # paths (trust_kwargs)

    def run(arg: str) -> int:
        trust_json = json.dumps({k: v for k, v in trust.items() if k in ("trusted_keys", "allow_unsigned")},
                                default=str)
        proc = subprocess.run([sys.executable, "-c", script, arg, str(threads), str(frames), trust_json],
                              capture_output=True,
                              text=True, cwd=root, env=env, timeout=600)
        if proc.returncode != 0:
            raise RuntimeError(f"peak RSS probe failed: {proc.stderr[-500:]}")
        return int(proc.stdout.strip().splitlines()[-1])

    return {"planning_bytes": run(bundle_dir), "imports_only_bytes": run("-")}


def weight_bytes(bundle) -> int:
    return int(sum(g.file.size + sum(e.size for e in g.external_data) for g in bundle.graphs.values()))


def profile_heaviest_graph(bundle, graph: str, scenes_dir, threads: int, calls: int = 10, top: int = 10) -> dict:
    """onnxruntime's profiler on `graph`, fed the inputs it saw on the first scene; top op types."""
    import onnxruntime as ort

    from export.variants import record_graph_feeds
    from runtime.session import session_options

    feeds = record_graph_feeds(bundle, scenes_dir, 1, threads, graphs={graph})[graph][0]
    with tempfile.TemporaryDirectory() as tmp:
        so = session_options(threads, None, True)
        so.enable_profiling = True
        so.profile_file_prefix = str(Path(tmp) / "prof")
        session = ort.InferenceSession(bundle.graphs[graph].session_source(), so, providers=["CPUExecutionProvider"])
        for _ in range(calls):
            session.run(None, feeds)
        with open(session.end_profiling(), encoding="utf-8") as handle:
            events = json.load(handle)
    ops = op_type_profile(events, top)
    return {"graph": graph, "calls": calls, "threads": threads,
            "ops": [o | {"ms_per_call": o["total_us"] / calls / 1e3} for o in ops]}


def collect(bundle_dir, scenes_dir, *, frames: int, warmup: int, threads: int, thread_counts=(1, 2),
            variants=(), model=None, pytorch_modes=("full", "trace", "adaptive"), rss: bool = True,
            op_profile: bool = True, progress=None, trust: dict | None = None, video: bool = False) -> Collected:
    from calibration.replay import early_block
    from runtime.bundle import load_bundle
    from runtime.planner import Runtime

    bundle = load_bundle(bundle_dir, **(trust or {}))
    exits = list(bundle.exits)
    fixed = early_block(exits, FIXED_PREFERRED)
    eta = float(bundle.eta)
    runtime = Runtime(bundle, intra_op_threads=threads)
    arms = {"rt_full": _runtime_arm(runtime, "full"), "rt_trace": _runtime_arm(runtime, "trace"),
            "rt_adaptive": _runtime_arm(runtime, "adaptive", eta=eta),
            "rt_fixed": _runtime_arm(runtime, "fixed", exit=fixed)}
    if model is not None:
        for mode in pytorch_modes:
            arms[f"pt_{mode}"] = _pytorch_arm(model, mode, eta)
    for n in thread_counts:
        if n != threads:
            arms[f"rt_full@t{n}"] = _runtime_arm(Runtime(bundle, intra_op_threads=n), "full")
    loaded_variants = []
    for path in variants:
        vb = load_bundle(path, **(trust or {}))
        if vb.exits != bundle.exits:
            raise ValueError(f"{path}: exits {list(vb.exits)} != {bundle_dir} exits {exits}")
        label = str((vb.manifest.get("variant") or {}).get("name", "fp32")) + f" ({Path(path).name})"
        vrt = Runtime(vb, intra_op_threads=threads)
        arms[f"var_full:{label}"] = _runtime_arm(vrt, "full")
        arms[f"var_adaptive:{label}"] = _runtime_arm(vrt, "adaptive", eta=float(vb.eta))
        loaded_variants.append((label, vb))
    if video:
        from bench.video import video_generation_arm

        arm = video_generation_arm(bundle, runtime)
        if arm is not None:
            arms["video"] = arm
    bench_frames = scene_frames(scenes_dir, warmup + frames)
    samples = interleave(arms, bench_frames, warmup,
                         on_frame=(lambda k: progress(f"bench: frame {k + 1}/{len(bench_frames)}")) if progress else None)
    out = Collected(bundle, samples, _true_scores(samples, bench_frames), tuple(runtime.runner.stages), fixed,
                    tuple(thread_counts), threads, loaded_variants)
    if rss:
        if progress:
            progress("bench: peak RSS of a planning process")
        out.rss = peak_rss(str(bundle_dir), threads, trust=trust) | {"weight_bytes": weight_bytes(bundle)}
    if op_profile:
        medians = _stage_medians([r.timings_ms for r in samples["rt_trace"].results])
        graph_stages = {k: v for k, v in medians.items() if k in runtime.runner.stages}
        heaviest = max(graph_stages, key=graph_stages.get)
        if progress:
            progress(f"bench: onnxruntime profiler on {runtime.runner.stages[heaviest].graph}")
        out.op_profile = profile_heaviest_graph(bundle, runtime.runner.stages[heaviest].graph, scenes_dir, threads)
    return out


def _stage_medians(stage_dicts: list[dict]) -> dict[str, float]:
    names = list(stage_dicts[0]) if stage_dicts else []
    return {n: float(np.median([d[n] for d in stage_dicts if n in d])) for n in names}


def _stage_means(stage_dicts: list[dict]) -> dict[str, float]:
    names = {n for d in stage_dicts for n in d}
    return {n: float(np.mean([d[n] for d in stage_dicts if n in d])) for n in names}


# -- rows --------------------------------------------------------------------------------------------------


def _ms(c: Collected, arm: str) -> list[float]:
    return c.samples[arm].ms if arm in c.samples else []


def _mean_score(c: Collected, arm: str) -> float:
    return float(np.mean(c.scores[arm])) if c.scores.get(arm) else float("nan")


def rows_overhead(c: Collected) -> list[Row]:
    rows = []
    for arm, label in (("rt_full", "runtime overhead, full path"), ("rt_trace", "runtime overhead, trace")):
        results = c.samples[arm].results
        fr = overhead_fractions([r.total_ms for r in results],
                                [graph_time_ms(r.timings_ms, c.graph_stage_keys) for r in results])
        rows.append(fraction_row("P1", label, fr, target="<= 1%" if arm == "rt_full" else "",
                                 note="(plan wall - sum of onnxruntime calls) / plan wall"))
    return rows


def rows_pytorch(c: Collected) -> list[Row]:
    rows = []
    for mode in ("full", "trace"):
        if f"pt_{mode}" not in c.samples:
            rows.append(missing_row("P2", f"runtime / PyTorch eager, {mode}", "PyTorch arm not run"))
            continue
        rows.append(ratio_row("P2", f"runtime / PyTorch eager, {mode}", "runtime", _ms(c, f"rt_{mode}"),
                              "pytorch", _ms(c, f"pt_{mode}"), target="<= 0.5" if mode == "full" else ""))
    return rows


def rows_adaptive(c: Collected) -> list[Row]:
    eta = float(c.bundle.eta)
    a, f, x = (_mean_score(c, k) for k in ("rt_adaptive", "rt_full", "rt_fixed"))
    return [ratio_row("P3", f"adaptive (eta {eta:g}) / full path", "adaptive", _ms(c, "rt_adaptive"), "full",
                      _ms(c, "rt_full"), note=f"true score {a:.2f} vs {f:.2f} points",
                      extra={"adaptive_score": a, "full_score": f, "eta": eta}),
            ratio_row("P4", f"adaptive / fixed B{c.fixed_exit}", "adaptive", _ms(c, "rt_adaptive"),
                      f"fixed B{c.fixed_exit}", _ms(c, "rt_fixed"), note=f"true score {a:.2f} vs {x:.2f} points",
                      extra={"adaptive_score": a, "fixed_score": x, "fixed_exit": c.fixed_exit})]


def rows_video(c: Collected) -> list[Row]:
    if "video" not in c.samples:
        return [missing_row("P5", "planning / full video generation", "not measured (needs a --with-video bundle and awam bench --video)")]
    return [ratio_row("P5", "planning / full video generation", "full path", _ms(c, "rt_full"), "video",
                      _ms(c, "video"))]


def rows_expected_cost(c: Collected) -> list[Row]:
    from calibration.traces import COMMON_STAGES

    profile = c.bundle.manifest.get("latency_profile") or {}
    stages = profile.get("stages") or {}
    if stages:
        means = {k: float(v["mean"]) for k, v in stages.items()}
        source = "manifest latency_profile means"
    else:
        means = _stage_means([r.timings_ms for r in c.samples["rt_trace"].results])
        source = "this run's trace-mode stage means (no latency_profile in the manifest)"
    results = c.samples["rt_adaptive"].results
    counts: dict[int, int] = {}
    for r in results:
        counts[r.exit_block] = counts.get(r.exit_block, 0) + 1
    expected = expected_cost_ms(list(c.bundle.exits), means, COMMON_STAGES, counts)
    measured = float(np.mean(_ms(c, "rt_adaptive")))
    row = ratio_row("P6", "expected-cost formula / measured adaptive mean", "E[C_eta]", [expected],
                    "measured mean", [measured], note=source,
                    extra={"exit_counts": {str(k): v for k, v in sorted(counts.items())}})
    return [row]


def rows_memory(c: Collected) -> list[Row]:
    if not c.rss:
        return [missing_row("P7", "peak RSS of planning / bundle weight bytes", "not measured (--no-rss)")]
    r = c.rss
    return [ratio_row("P7", "peak RSS of planning / bundle weight bytes", "peak RSS", [r["planning_bytes"]],
                      "weights", [r["weight_bytes"]], unit="bytes",
                      note=f"an import-only process peaks at {r['imports_only_bytes'] / 2**20:.0f} MiB", extra=r)]


def rows_variants(c: Collected) -> list[Row]:
    rows = []
    f_score, a_score = _mean_score(c, "rt_full"), _mean_score(c, "rt_adaptive")
    for label, vb in c.variants:
        fs, as_ = _mean_score(c, f"var_full:{label}"), _mean_score(c, f"var_adaptive:{label}")
        rows.append(ratio_row("V", f"{label} / fp32, full path", label, _ms(c, f"var_full:{label}"), "fp32",
                              _ms(c, "rt_full"), target="int8 <= 0.6" if "int8" in label else "",
                              note=f"true score diff full {fs - f_score:+.2f}, adaptive (own eta {vb.eta:g}) "
                                   f"{as_ - a_score:+.2f} points",
                              extra={"full_score_diff": fs - f_score, "adaptive_score_diff": as_ - a_score}))
        rows.append(ratio_row("V", f"{label} / fp32, adaptive (each its own eta)", label,
                              _ms(c, f"var_adaptive:{label}"), "fp32", _ms(c, "rt_adaptive")))
    return rows


def rows_threads(c: Collected) -> list[Row]:
    counts = sorted(c.thread_counts)
    if len(counts) < 2:
        return []
    arm = {n: ("rt_full" if n == c.threads else f"rt_full@t{n}") for n in counts}
    return [ratio_row("T", f"threads {counts[0]} / {n}, full path", f"{counts[0]} thread(s)", _ms(c, arm[counts[0]]),
                      f"{n} threads", _ms(c, arm[n])) for n in counts[1:]]


ROW_BUILDERS = (rows_overhead, rows_pytorch, rows_adaptive, rows_video, rows_expected_cost, rows_memory,
                rows_variants, rows_threads)


def ratio_rows(c: Collected) -> list[Row]:
    return [row for build in ROW_BUILDERS for row in build(c)]


def mode_results(c: Collected, modes) -> list[dict]:
    """The per-mode runtime vs PyTorch table (the JSON 'results' of the side-by-side bench)."""
    out = []
    for mode in modes:
        if f"pt_{mode}" not in c.samples:
            continue
        rt_m, rt95 = median_p95(_ms(c, f"rt_{mode}"))
        pt_m, pt95 = median_p95(_ms(c, f"pt_{mode}"))
        stats = lambda xs, m, p: {"median_ms": m, "p95_ms": p, "min_ms": float(min(xs)), "n": len(xs)}  # noqa: E731
        out.append({"mode": mode, "eta": float(c.bundle.eta) if mode == "adaptive" else None,
                    "runtime": stats(_ms(c, f"rt_{mode}"), rt_m, rt95), "pytorch": stats(_ms(c, f"pt_{mode}"), pt_m, pt95),
                    "ratio_pytorch_over_runtime": pt_m / rt_m,
                    "stage_medians_ms": _stage_medians([r.timings_ms for r in c.samples[f"rt_{mode}"].results])})
    return out


def machine() -> dict:
    import onnxruntime

    return {"host": platform.node(), "cpu": platform.processor() or platform.machine(), "cpus": os.cpu_count(),
            "loadavg": list(os.getloadavg()), "onnxruntime": onnxruntime.__version__, "python": platform.python_version()}
