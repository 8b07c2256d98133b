"""`awam bench BUNDLE`: onnxruntime runtime vs the PyTorch reference planner, side by side in one run.

Both planners see the same seeded frames (`export.reference.random_frame`) and are called alternately,
frame by frame, so that machine noise hits both alike; each call is timed around the whole plan
(preprocessing and noise draws included on both sides). Reports per mode the median and p95 wall time of
each and the ratio PyTorch / runtime, plus the runtime's median per-stage times in trace mode.

`--profile` instead measures the per-stage latency profile on this machine (trace mode over a scene
directory, default the fixtures) and stores it in the bundle's manifest (re-signed), for the runtime's
deadline mode and for calibration.
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

MODES = ("full", "trace", "adaptive")


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("bundle", help="bundle directory written by 'awam export'")
    parser.add_argument("--checkpoint", default=None,
                        help="the PyTorch model of the bundle (default: the manifest's random-init source)")
    parser.add_argument("--frames", type=int, default=10, help="timed frames per mode (default 10)")
    parser.add_argument("--warmup", type=int, default=2, help="untimed frames per mode first (default 2)")
    parser.add_argument("--threads", type=int, default=2, help="threads for torch and onnxruntime (default 2)")
    parser.add_argument("--modes", default=",".join(MODES), help=f"comma-separated subset of {','.join(MODES)}")
    parser.add_argument("--json", dest="json_out", default=None, help="also write the results as JSON here")
    parser.add_argument("--profile", action="store_true",
                        help="measure the per-stage latency profile and store it in the bundle instead")
    parser.add_argument("--scenes", default=None, help="scenes for --profile (default: the committed fixtures)")
    parser.add_argument("--video", action="store_true",
                        help="also time video generation (40 steps x 2 passes) against planning (--with-video bundle)")


def _stats(samples_ms) -> dict:
    import numpy as np

    x = np.asarray(samples_ms, dtype=np.float64)
    return {"median_ms": float(np.median(x)), "p95_ms": float(np.percentile(x, 95)), "min_ms": float(x.min()), "n": int(x.size)}


def _model_source(bundle, override: str | None) -> str:
    if override:
        return override
    source = str(bundle.manifest["model"]["source"])
    if source.startswith("random-init:"):
        return source
    raise ValueError(f"the bundle was exported from '{source}': pass that file with --checkpoint")


def _side_by_side(runtime, model, frames, mode: str, eta: float, warmup: int) -> dict:
    from export.reference import PlanCase, reference_plan

    case = PlanCase(mode, eta=eta if mode == "adaptive" else None)
    kwargs = {"mode": mode, "eta": case.eta}
    rt_ms, pt_ms, stages = [], [], []
    for k, frame in enumerate(frames):
        t = time.perf_counter()
        result = runtime.plan(frame.image, frame.ego_history, frame.command, seed=frame.seed, **kwargs)
        rt = (time.perf_counter() - t) * 1e3
        t = time.perf_counter()
        reference_plan(model, frame, case)
        pt = (time.perf_counter() - t) * 1e3
        if k >= warmup:
            rt_ms.append(rt)
            pt_ms.append(pt)
            stages.append(result.timings_ms)
    rt_s, pt_s = _stats(rt_ms), _stats(pt_ms)
    return {"mode": mode, "eta": case.eta, "runtime": rt_s, "pytorch": pt_s,
            "ratio_pytorch_over_runtime": pt_s["median_ms"] / rt_s["median_ms"], "stages": stages}


def _stage_medians(stage_dicts: list[dict]) -> dict[str, float]:
    import numpy as np

    names = list(stage_dicts[0]) if stage_dicts else []
    return {n: float(np.median([d[n] for d in stage_dicts if n in d])) for n in names}


def _bench(args) -> int:
    import torch

    from export.reference import load_model, random_frame
    from runtime.bundle import load_bundle
    from runtime.planner import Runtime

    modes = [m.strip() for m in args.modes.split(",") if m.strip()]
    bad = [m for m in modes if m not in MODES]
    if bad or not modes:
        raise ValueError(f"--modes must be a subset of {','.join(MODES)}, got {args.modes!r}")
    if args.frames < 1 or args.warmup < 0:
        raise ValueError("--frames must be >= 1 and --warmup >= 0")
    bundle = load_bundle(args.bundle)
    torch.set_num_threads(args.threads)
    model, _ = load_model(_model_source(bundle, args.checkpoint))
    runtime = Runtime(bundle, intra_op_threads=args.threads)
    frames = [random_frame(model.cfg, 5000 + k) for k in range(args.warmup + args.frames)]
    results = []
    for mode in modes:
        print(f"bench: {mode} x {args.frames} frames (+{args.warmup} warm-up), {args.threads} threads", file=sys.stderr)
        results.append(_side_by_side(runtime, model, frames, mode, float(bundle.eta), args.warmup))

    print(f"bundle {args.bundle}  model {bundle.manifest['model']['source']}  threads {args.threads}  "
          f"frames {args.frames}")
    print(f"\n  {'mode':<16} {'runtime med':>12} {'p95':>9} {'pytorch med':>12} {'p95':>9} {'pytorch/runtime':>16}")
    for r in results:
        name = r["mode"] + (f" eta={r['eta']:g}" if r["eta"] is not None else "")
        print(f"  {name:<16} {r['runtime']['median_ms']:>10.1f}ms {r['runtime']['p95_ms']:>7.1f}ms "
              f"{r['pytorch']['median_ms']:>10.1f}ms {r['pytorch']['p95_ms']:>7.1f}ms "
              f"{r['ratio_pytorch_over_runtime']:>15.2f}x")
    trace = next((r for r in results if r["mode"] == "trace"), results[0])
    medians = _stage_medians(trace["stages"])
    print(f"\n  runtime median per-stage times ({trace['mode']} mode)")
    for name, ms in medians.items():
        print(f"  {name:<18} {ms:>8.2f} ms")
    video = None
    if args.video:  # planning vs video generation in this runtime (bench/video.py)
        if "video" not in bundle.manifest:
            raise ValueError(f"{args.bundle}: --video needs a bundle exported with --with-video")
        from bench.video import format_row, planning_vs_video

        print("bench: video generation x 1 frame (+1 warm-up)", file=sys.stderr)
        video = planning_vs_video(args.bundle, frames=1, warmup=1, threads=args.threads)
        print(f"\n  {format_row(video)}")
    if args.json_out:
        out = [{k: v for k, v in r.items() if k != "stages"} | {"stage_medians_ms": _stage_medians(r["stages"])}
               for r in results]
        Path(args.json_out).write_text(json.dumps({"bundle": args.bundle, "threads": args.threads,
                                                   "frames": args.frames, "results": out, "video": video},
                                                  indent=1) + "\n")
    return 0


def _profile(args) -> int:
    from calibration.latency import profile_from_trace, write_latency_profile
    from calibration.trace_cli import run_trace
    from calibration.traces import load_trace

    scenes = Path(args.scenes) if args.scenes else Path(__file__).resolve().parents[1] / "scenes" / "fixtures"
    with tempfile.TemporaryDirectory() as tmp:
        trace_path = Path(tmp) / "profile.jsonl"
        run_trace(args.bundle, scenes, trace_path, threads=args.threads, evaluate=False)
        profile = profile_from_trace(load_trace(trace_path))
    digest = write_latency_profile(args.bundle, profile)
    print(f"latency profile over {profile['source']['scene_count']} scenes ({args.threads} threads), "
          f"stored at {profile['stages_ms_stat']}:")
    for name, s in profile["stages"].items():
        print(f"  {name:<18} p50 {s['p50']:>8.2f} ms   p95 {s['p95']:>8.2f} ms")
    print(f"wrote latency_profile into {Path(args.bundle) / 'manifest.json'} (manifest_sha256 {digest[:16]}...)")
    return 0


def run(args) -> int:
    try:
        return _profile(args) if args.profile else _bench(args)
    except ValueError as exc:  # BundleError, ModelSourceError, bad options are ValueErrors with a message
        print(f"awam bench: {exc}", file=sys.stderr)
        return 2
