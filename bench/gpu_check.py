"""What bench/gpu_check.sh runs on a GPU machine: fixture self-test and per-stage latency, runtime only.

    python -m bench.gpu_check verify B [--provider CUDAExecutionProvider]
    python -m bench.gpu_check bench B [--frames 10] [--peak-tflops X]

`verify` replays the bundle's own fixtures (runtime.fixtures_check) on the provider. `bench` plans seeded
frames in full mode, fixed at exit 15 (B15) and adaptive at the manifest's eta, and prints the median
per-stage and total latency next to the paper's A100 figures (full 320 ms, fixed-B15 190 ms, adaptive
170 ms) and the FLOP floor of the backbone: the multiply-adds of every DiT block at the bundle's token
count, divided by the GPU's dense fp16 tensor-core peak. Torch-free.
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys

import numpy as np

PAPER_A100_MS = {"full": 320.0, "fixed@15": 190.0, "adaptive": 170.0}
"""Paper, Table (latency on an A100): full 30-block path, fixed exit at block 15, adaptive."""
DENSE_FP16_TFLOPS = {"A100": 312.0, "H100": 989.0, "H200": 989.0, "L40S": 362.0, "L4": 121.0, "A10": 125.0}
"""Dense fp16/bf16 tensor-core peaks (vendor data sheets, SXM parts; no sparsity)."""


def backbone_flops(config: dict, blocks: int | None = None) -> float:
    """FLOPs (2 per multiply-add) of `blocks` DiT blocks (default all) for one frame of the bundle's config:
    self-attention q/k/v/o and core on L tokens, cross-attention (q/o on L, k/v on text_len rows, core),
    FFN. Elementwise work (norms, modulation, RoPE, softmax) is left out: a floor, not an estimate."""
    bb, cam = config["backbone"], config["camera"]
    d, f, t = bb["dim"], bb["ffn_dim"], bb["text_len"]
    pt, ph, pw = bb["patch_size"]
    frames = 1 + (cam["num_frames"] - 1) // cam["vae_stride"][0]
    tokens = (frames // pt) * (cam["height"] // cam["vae_stride"][1] // ph) * (cam["width"] // cam["vae_stride"][2] // pw)
    per_block = (2 * tokens * 4 * d * d + 4 * tokens * tokens * d            # self-attention
                 + 2 * tokens * 2 * d * d + 2 * t * 2 * d * d + 4 * tokens * t * d  # cross-attention
                 + 2 * 2 * tokens * d * f)                                  # FFN
    return float(per_block * (bb["num_layers"] if blocks is None else blocks))


def gpu_peak_tflops(name: str) -> float | None:
    for key, value in DENSE_FP16_TFLOPS.items():
        if key in name.upper():
            return value
    return None


def _frames(config: dict, count: int):
    rng = np.random.default_rng(20260)
    cam = config["camera"]
    for k in range(count):
        image = rng.integers(0, 256, (cam["height"], cam["width"], 3), dtype=np.uint8)
        speed = float(rng.uniform(0.0, 14.0))
        history = np.zeros((4, 7), dtype=np.float32)
        history[:, 0] = speed * np.array([-1.5, -1.0, -0.5, 0.0])
        history[:, 3] = speed
        command = np.eye(4, dtype=np.float32)[k % 3]
        yield image, history, command, k


def bench(bundle_dir: str, provider: str, frames: int, warmup: int, peak_tflops: float | None, gpu_name: str,
          trust: dict | None = None) -> dict:
    from runtime.bundle import load_bundle
    from runtime.planner import Runtime

    bundle = load_bundle(bundle_dir, **(trust or {}))
    config = bundle.manifest["model"]["config"]
    runtime = Runtime(bundle, providers=list(dict.fromkeys([provider, "CPUExecutionProvider"])))
    exits = list(bundle.manifest["exits"])
    modes = [("full", {"mode": "full"})]
    if 15 in exits:
        modes.append(("fixed@15", {"mode": "fixed", "exit": 15}))
    modes.append(("adaptive", {"mode": "adaptive"}))
    results = {}
    for label, kwargs in modes:
        for image, history, command, seed in _frames(config, warmup):
            runtime.plan(image, history, command, seed=seed, **kwargs)
        totals, stages, exit_blocks = [], {}, []
        for image, history, command, seed in _frames(config, frames):
            result = runtime.plan(image, history, command, seed=seed, **kwargs)
            totals.append(result.total_ms)
            exit_blocks.append(result.exit_block)
            for key, value in result.timings_ms.items():
                stages.setdefault(key, []).append(value)
        results[label] = {"median_ms": statistics.median(totals), "stages_ms": {k: statistics.median(v)
                          for k, v in stages.items()}, "exit_blocks": exit_blocks}
    flops = backbone_flops(config)
    floor = None if peak_tflops is None else flops / (peak_tflops * 1e12) * 1e3
    return {"bundle": bundle_dir, "provider": provider, "gpu": gpu_name, "dtype": bundle.manifest["model"].get("dtype"),
            "backbone_tflop": flops / 1e12, "peak_tflops": peak_tflops, "flop_floor_ms": floor, "modes": results}


def format_bench(report: dict) -> str:
    lines = [f"bundle {report['bundle']} ({report['dtype'] or 'fp32'}) on {report['gpu']} via {report['provider']}",
             f"backbone: {report['backbone_tflop']:.2f} TFLOP per frame (all blocks); FLOP floor "
             + (f"{report['flop_floor_ms']:.1f} ms at {report['peak_tflops']:.0f} TFLOP/s dense fp16"
                if report["flop_floor_ms"] is not None else "unknown (pass --peak-tflops)"),
             "", f"  {'mode':<10} {'median ms':>10} {'paper A100 ms':>14}  exits"]
    for label, row in report["modes"].items():
        lines.append(f"  {label:<10} {row['median_ms']:10.1f} {PAPER_A100_MS.get(label, float('nan')):14.0f}  "
                     f"{sorted(set(row['exit_blocks']))}")
    lines += ["", "  per-stage medians (ms), full mode:"]
    for key, value in report["modes"]["full"]["stages_ms"].items():
        lines.append(f"    {key:<22} {value:9.2f}")
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.gpu_check", description=__doc__.split("\n")[0])
    parser.add_argument("command", choices=("verify", "bench"))
    parser.add_argument("bundle")
    parser.add_argument("--provider", default="CUDAExecutionProvider")
    parser.add_argument("--frames", type=int, default=10)
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--peak-tflops", type=float, default=None, help="dense fp16 peak (default: by GPU name)")
    parser.add_argument("--gpu-name", default="", help="GPU name for the peak table (nvidia-smi --query-gpu=name)")
    parser.add_argument("--json", default=None, help="also write the report here")
    from runtime.trust_cli import add_trust_arguments, trust_kwargs

    add_trust_arguments(parser)
    args = parser.parse_args(argv)
    trust = trust_kwargs(args, "gpu_check")
    import onnxruntime as ort

    if args.provider not in ort.get_available_providers():
        print(f"gpu_check: {args.provider} not available (onnxruntime {ort.__version__} has "
              f"{ort.get_available_providers()})", file=sys.stderr)
        return 2
    if args.command == "verify":
        from runtime.fixtures_check import check_bundle_fixtures, format_report

        report = check_bundle_fixtures(args.bundle, providers=tuple(dict.fromkeys((args.provider, "CPUExecutionProvider"))),
                                       trust=trust)
        print(format_report(report))
        ok = report["ok"]
    else:
        peak = args.peak_tflops if args.peak_tflops is not None else gpu_peak_tflops(args.gpu_name)
        report = bench(args.bundle, args.provider, args.frames, args.warmup, peak, args.gpu_name or "unknown GPU",
                       trust=trust)
        print(format_bench(report))
        ok = True
    if args.json:
        with open(args.json, "w", encoding="utf-8") as handle:
            json.dump(report, handle, indent=1, default=str)
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
