"""Per-call cost of the three onnxruntime call styles on one graph of a bundle (default: the first segment).

`python -m runtime.call_overhead BUNDLE [--graph NAME] [--calls N] [--threads K]` prints the median
microseconds per call of: an IOBinding bound once + run_with_iobinding (what runtime.session uses), plain
`run()` with numpy feeds, and `run_with_ort_values`; plus per-stage medians of full plans (mode full and
trace) with --plans M. Timings are medians of N calls after a warm-up.
"""
from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import onnxruntime as ort

from runtime.bundle import load_bundle
from runtime.session import session_options


def _median_us(fn, calls: int) -> float:
    for _ in range(min(50, calls)):
        fn()
    samples = []
    for _ in range(calls):
        t = time.perf_counter()
        fn()
        samples.append(time.perf_counter() - t)
    return statistics.median(samples) * 1e6


def call_styles(bundle, graph: str, calls: int, threads: int) -> dict[str, float]:
    spec = bundle.graphs[graph]
    session = ort.InferenceSession(spec.file.path, session_options(threads, 1, True), providers=["CPUExecutionProvider"])
    rng = np.random.default_rng(0)
    feeds = {t.name: rng.standard_normal([d if isinstance(d, int) else 1 for d in t.shape]).astype(t.dtype)
             for t in spec.inputs}
    values = {k: ort.OrtValue.ortvalue_from_numpy(v) for k, v in feeds.items()}
    names = [t.name for t in spec.outputs]
    binding = session.io_binding()
    for k, v in values.items():
        binding.bind_ortvalue_input(k, v)
    for t in spec.outputs:
        out = ort.OrtValue.ortvalue_from_shape_and_type([d if isinstance(d, int) else 1 for d in t.shape], np.dtype(t.dtype))
        binding.bind_ortvalue_output(t.name, out)
    return {
        "iobinding_bound_once_us": _median_us(lambda: session.run_with_iobinding(binding), calls),
        "run_numpy_us": _median_us(lambda: session.run(names, feeds), calls),
        "run_with_ort_values_us": _median_us(lambda: session.run_with_ort_values(names, values), calls),
    }


def plan_stage_medians(bundle, plans: int, threads: int) -> dict[str, dict[str, float]]:
    from runtime.planner import Runtime, command_one_hot

    runtime = Runtime(bundle, intra_op_threads=threads)
    runtime.warm_up(2)
    image = np.random.default_rng(0).integers(0, 256, (360, 640, 3), dtype=np.uint8)
    history = np.zeros((4, 7), dtype=np.float32)
    history[:, 0], history[:, 3] = [-7.5, -5.0, -2.5, 0.0], 5.0
    out = {}
    for mode in ("full", "trace"):
        results = [runtime.plan(image, history, command_one_hot("straight"), seed=i, mode=mode) for i in range(plans)]
        medians = {k: statistics.median(r.timings_ms[k] for r in results) for k in results[0].timings_ms}
        medians["total"] = statistics.median(r.total_ms for r in results)
        out[mode] = medians
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m runtime.call_overhead", description=__doc__.split("\n")[0])
    parser.add_argument("bundle")
    parser.add_argument("--graph", default=None, help="graph to time (default: the first segment)")
    parser.add_argument("--calls", type=int, default=2000)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--plans", type=int, default=0, help="also time M plans per mode (full, trace)")
    from runtime.trust_cli import add_trust_arguments, trust_kwargs

    add_trust_arguments(parser)
    args = parser.parse_args(argv)
    bundle = load_bundle(args.bundle, **trust_kwargs(args, "runtime.call_overhead"))
    graph = args.graph or bundle.segment(0).name
    print(f"{graph}: median us per call over {args.calls} calls, {args.threads} threads")
    for style, us in call_styles(bundle, graph, args.calls, args.threads).items():
        print(f"  {style:<26} {us:9.1f}")
    if args.plans:
        for mode, medians in plan_stage_medians(bundle, args.plans, args.threads).items():
            print(f"\nmode {mode}: median ms over {args.plans} plans")
            for stage, ms in medians.items():
                print(f"  {stage:<16} {ms:9.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
