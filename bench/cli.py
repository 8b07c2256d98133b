"""`awam bench BUNDLE`: one ratio table, every figure measured side by side in one run on the same frames.

All arms (runtime full/trace/adaptive/fixed, PyTorch eager per --modes, other thread counts, --variants)
plan the same scene frames in one interleaved loop (bench.timing, order rotating per frame) so that
machine noise hits all alike; each call is timed around the whole plan (preprocessing and noise draws
included on both sides). Prints the per-mode runtime vs PyTorch table, the ratio table (bench.ratios; rows
built in bench.ratio_bench: P1 overhead, P2 vs PyTorch, P3/P4 adaptive vs full/fixed with true scores, P5
video, P6 expected cost, P7 memory, variants, thread scaling), the per-stage medians, and onnxruntime's
per-operator profile of the heaviest graph. A new figure is one more rows_* function in bench.ratio_bench.

`--profile` instead measures the per-stage latency profile on this machine (trace mode over a scene
directory, default the fixtures) and stores it in the bundle's manifest (re-signed), for the runtime's
deadline mode and for calibration.
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

MODES = ("full", "trace", "adaptive")
FIXTURE_SCENES = Path(__file__).resolve().parents[1] / "scenes" / "fixtures"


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
    parser.add_argument("--key", metavar="PRIVATE", help="--profile: re-sign the edited manifest with this key")
    parser.add_argument("--soak", type=int, metavar="N", default=None,
                        help="instead: plan N frames printing RSS, then N repeats of one frame (bench/soak.py)")
    from runtime.trust_cli import add_trust_arguments

    add_trust_arguments(parser)
    parser.add_argument("--cold-start", action="store_true",
                        help="instead: process start to first plan result, saved optimized graphs vs source graphs "
                             "(bench/cold_start.py; --frames runs each)")
    parser.add_argument("--scenes", default=None,
                        help="scenes whose frames are benched, and for --profile (default: the committed fixtures)")
    parser.add_argument("--variants", default=None, metavar="B2,B3",
                        help="variant bundles timed side by side with BUNDLE (latency ratio, true-score difference)")
    parser.add_argument("--thread-scaling", default="1,2", metavar="N,M",
                        help="thread counts of the full-path scaling row (default 1,2)")
    parser.add_argument("--markdown", default=None, metavar="FILE", help="also write the ratio table as Markdown")
    parser.add_argument("--no-pytorch", action="store_true", help="skip the PyTorch arms (P2 says so)")
    parser.add_argument("--no-rss", action="store_true", help="skip the peak-RSS probe (P7)")
    parser.add_argument("--no-op-profile", action="store_true", help="skip the per-operator profile")
    parser.add_argument("--video", action="store_true",
                        help="also time video generation (40 steps x 2 passes) against planning: the table's P5 "
                             "(a bundle exported --with-video)")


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


def _stage_medians(stage_dicts: list[dict]) -> dict[str, float]:
    import numpy as np

    names = list(stage_dicts[0]) if stage_dicts else []
    return {n: float(np.median([d[n] for d in stage_dicts if n in d])) for n in names}


def _bench(args) -> int:
    from bench.ratio_bench import collect, machine, mode_results, ratio_rows
    from bench.ratios import format_markdown, format_text
    from runtime.bundle import load_bundle

    modes = [m.strip() for m in args.modes.split(",") if m.strip()]
    bad = [m for m in modes if m not in MODES]
    if bad or not modes:
        raise ValueError(f"--modes must be a subset of {','.join(MODES)}, got {args.modes!r}")
    if args.frames < 1 or args.warmup < 0:
        raise ValueError("--frames must be >= 1 and --warmup >= 0")
    thread_counts = tuple(int(t) for t in args.thread_scaling.split(",") if t.strip())
    if any(t < 1 for t in thread_counts):
        raise ValueError(f"--thread-scaling takes thread counts >= 1, got {args.thread_scaling!r}")
    variants = [v for v in (args.variants or "").split(",") if v.strip()]
    from runtime.trust_cli import trust_kwargs

    trust = trust_kwargs(args, "awam bench")
    bundle = load_bundle(args.bundle, **trust)
    if args.video and "video" not in bundle.manifest:
        raise ValueError(f"{args.bundle}: --video needs a bundle exported with --with-video")
    model = None
    if not args.no_pytorch:
        import torch

        from export.reference import load_model

        torch.set_num_threads(args.threads)
        model, _ = load_model(_model_source(bundle, args.checkpoint))
    scenes = Path(args.scenes) if args.scenes else FIXTURE_SCENES
    before = machine()
    print(f"bench: {args.frames} frames (+{args.warmup} warm-up) of {scenes}, {args.threads} threads, arms interleaved",
          file=sys.stderr)
    collected = collect(args.bundle, scenes, frames=args.frames, warmup=args.warmup, threads=args.threads,
                        thread_counts=thread_counts, variants=variants, model=model, pytorch_modes=modes,
                        rss=not args.no_rss, op_profile=not args.no_op_profile,
                        progress=lambda text: print(text, file=sys.stderr), trust=trust, video=args.video)
    after = machine()
    results = mode_results(collected, modes)
    rows = ratio_rows(collected)

    print(f"bundle {args.bundle}  model {bundle.manifest['model']['source']}  threads {args.threads}  "
          f"frames {args.frames}  scenes {scenes}")
    print(f"machine {after['cpu']}, {after['cpus']} cpus, onnxruntime {after['onnxruntime']}; load average "
          f"{before['loadavg'][0]:.2f} before, {after['loadavg'][0]:.2f} after (1 min)")
    if results:
        print(f"\n  {'mode':<16} {'runtime med':>12} {'p95':>9} {'pytorch med':>12} {'p95':>9} {'pytorch/runtime':>16}")
    for r in results:
        name = r["mode"] + (f" eta={r['eta']:g}" if r["eta"] is not None else "")
        print(f"  {name:<16} {r['runtime']['median_ms']:>10.1f}ms {r['runtime']['p95_ms']:>7.1f}ms "
              f"{r['pytorch']['median_ms']:>10.1f}ms {r['pytorch']['p95_ms']:>7.1f}ms "
              f"{r['ratio_pytorch_over_runtime']:>15.2f}x")
    print("\n  ratio table (every figure measured side by side, interleaved on the same frames; ms unless marked)")
    print(format_text(rows))
    trace = next((r for r in results if r["mode"] == "trace"), None)
    medians = trace["stage_medians_ms"] if trace else _stage_medians(
        [r.timings_ms for r in collected.samples["rt_trace"].results])
    print("\n  runtime median per-stage times (trace mode)")
    for name, ms in medians.items():
        print(f"  {name:<18} {ms:>8.2f} ms")
    prof = collected.op_profile
    if prof:
        print(f"\n  onnxruntime profiler, heaviest graph {prof['graph']} ({prof['calls']} calls, {prof['threads']} "
              f"threads): top {len(prof['ops'])} op types by kernel time")
        for o in prof["ops"]:
            print(f"  {o['op_type']:<30} {o['ms_per_call']:>8.3f} ms/call {100 * o['share']:>6.1f}%  "
                  f"{o['calls'] // prof['calls']:>4} nodes")
    if args.markdown:
        Path(args.markdown).write_text(
            f"Measured by `awam bench` on {after['cpu']} ({after['cpus']} cpus), {args.threads} onnxruntime threads, "
            f"{args.frames} frames of {scenes.name}, load average {after['loadavg'][0]:.2f}.\n\n"
            + format_markdown(rows) + "\n")
    if args.json_out:
        Path(args.json_out).write_text(json.dumps({
            "bundle": args.bundle, "threads": args.threads, "frames": args.frames, "scenes": str(scenes),
            "machine": {"before": before, "after": after}, "results": results,
            "ratios": [r.to_dict() for r in rows], "op_profile": prof}, indent=1) + "\n")
    return 0


def _profile(args) -> int:
    from runtime.trust_cli import trust_kwargs
    from calibration.latency import profile_from_trace, write_latency_profile
    from calibration.trace_cli import run_trace
    from calibration.traces import load_trace

    scenes = Path(args.scenes) if args.scenes else FIXTURE_SCENES
    with tempfile.TemporaryDirectory() as tmp:
        trace_path = Path(tmp) / "profile.jsonl"
        run_trace(args.bundle, scenes, trace_path, threads=args.threads, evaluate=False,
                  trust=trust_kwargs(args, "awam bench"))
        profile = profile_from_trace(load_trace(trace_path))
    digest = write_latency_profile(args.bundle, profile, signing_key=args.key, trusted_keys=list(args.trusted_key),
                                   allow_unsigned=args.allow_unsigned)
    print(f"latency profile over {profile['source']['scene_count']} scenes ({args.threads} threads), "
          f"stored at {profile['stages_ms_stat']}:")
    for name, s in profile["stages"].items():
        print(f"  {name:<18} p50 {s['p50']:>8.2f} ms   p95 {s['p95']:>8.2f} ms")
    print(f"wrote latency_profile into {Path(args.bundle) / 'manifest.json'} (manifest_sha256 {digest[:16]}...)")
    return 0


def _soak(args) -> int:
    from bench.soak import run_soak
    from runtime.bundle import load_bundle
    from runtime.trust_cli import trust_kwargs

    if args.soak < 1:
        raise ValueError(f"--soak must be >= 1, got {args.soak}")
    rep = run_soak(load_bundle(args.bundle, **trust_kwargs(args, "awam bench")), args.soak, args.threads)
    print(f"soak {rep['frames']} frames in {rep['seconds']:.0f} s: RSS {rep['rss_start_mb']:.1f} MB (after 10%) -> "
          f"{rep['rss_end_mb']:.1f} MB, growth {rep['growth_mb']:+.2f} MB ({rep['growth_pct']:+.2f}%); "
          f"{rep['frames']} repeated plans of one frame: {rep['repeat_mismatches']} differ")
    return 0 if rep["repeat_mismatches"] == 0 else 1


def _cold_start(args) -> int:
    from bench.cold_start import cold_start, format_cold_start

    trust = [a for k in args.trusted_key for a in ("--trusted-key", k)] + (["--allow-unsigned"] if args.allow_unsigned else [])
    if args.release_state:
        trust += ["--release-state", args.release_state]
    result = cold_start(args.bundle, runs=args.frames, threads=1, trust_argv=tuple(trust))
    print(f"bundle {args.bundle}  1 onnxruntime thread per process\n" + format_cold_start(result))
    if args.json_out:
        Path(args.json_out).write_text(json.dumps({"bundle": args.bundle, "cold_start": result}, indent=1) + "\n")
    return 0


def run(args) -> int:
    if args.cold_start:
        return _cold_start(args)
    try:
        if args.soak is not None:
            return _soak(args)
        return _profile(args) if args.profile else _bench(args)
    except ValueError as exc:  # BundleError, ModelSourceError, bad options are ValueErrors with a message
        print(f"awam bench: {exc}", file=sys.stderr)
        return 2
