"""Cold start: wall time from launching `awam plan` in a fresh process to its first plan result.

Each run starts `python -m awam plan BUNDLE --image IMG --speed 5 --command straight --warm-up 0 --json` and
stops the clock when the JSON line (printed once the first plan's result exists) arrives on its stdout;
interpreter start, imports, bundle validation, session building and the first frame are all inside.
Variants run alternately, run by run, so machine load hits them alike: 'optimized' (sessions from the
bundle's saved optimized graphs) and 'source' (`--optimized off`: the source graphs, optimised at load, as
before optimized graphs existed). The child's own breakdown (`startup_ms` of the JSON) comes along.
One onnxruntime thread per child by default. No torch.
"""
from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
EXAMPLE_IMAGE = REPO / "docs" / "example" / "camera.png"
VARIANTS = {"optimized": ["--optimized", "auto"], "source": ["--optimized", "off"]}


def plan_argv(bundle, image, threads: int | None, extra: list[str]) -> list[str]:
    argv = [sys.executable, "-m", "awam", "plan", str(bundle), "--image", str(image), "--speed", "5",
            "--command", "straight", "--warm-up", "0", "--json"]
    if threads is not None:
        argv += ["--threads", str(threads)]
    return argv + extra


def time_first_result(argv: list[str], env: dict | None = None, cwd=None, timeout_s: float = 600.0) -> dict:
    """Run `argv`; seconds until its first stdout line (the plan's JSON) and until it exits."""
    start = time.perf_counter()
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=cwd)
    line = proc.stdout.readline()
    first = time.perf_counter() - start
    rest, err = proc.communicate(timeout=timeout_s)
    total = time.perf_counter() - start
    if proc.returncode != 0 or not line.strip():
        raise RuntimeError(f"{' '.join(argv)} exited {proc.returncode}: {err.strip()[-500:]}")
    try:
        startup = json.loads(line).get("startup_ms")
    except json.JSONDecodeError:
        startup = None
    return {"first_result_s": first, "exit_s": total, "startup_ms": startup}


def cold_start(bundle, runs: int = 3, threads: int | None = 1, image=EXAMPLE_IMAGE,
               variants: dict | None = None, trust_argv: tuple = ()) -> dict:
    """{variant: {"runs": [...], "median_first_result_s": s}} and 'ratio' = source / optimized medians.

    variants: name -> {"argv": [...]} (a full command line) or {"extra": [...]} (options after the
    standard plan command line); default VARIANTS. trust_argv: the plan command's trust options
    (e.g. ["--trusted-key", PUB] or ["--allow-unsigned"]). Environment: this one, with OMP_NUM_THREADS=1.
    """
    variants = variants or {name: {"extra": extra} for name, extra in VARIANTS.items()}
    env = dict(os.environ, OMP_NUM_THREADS="1")
    env["PYTHONPATH"] = os.pathsep.join([str(REPO)] + ([env["PYTHONPATH"]] if env.get("PYTHONPATH") else []))
    out: dict = {name: {"runs": []} for name in variants}
    for _ in range(runs):
        for name, spec in variants.items():
            argv = spec.get("argv") or plan_argv(bundle, image, threads, list(spec.get("extra", [])) + list(trust_argv))
            out[name]["runs"].append(time_first_result(argv, env=spec.get("env", env), cwd=spec.get("cwd", REPO)))
    for name in variants:
        out[name]["median_first_result_s"] = statistics.median(r["first_result_s"] for r in out[name]["runs"])
    if "optimized" in out and "source" in out:
        out["ratio_source_over_optimized"] = out["source"]["median_first_result_s"] / out["optimized"]["median_first_result_s"]
    return out


def format_cold_start(result: dict) -> str:
    lines = [f"  {'cold start':<12} {'first result':>13} {'min':>7} {'max':>7}   child breakdown (median ms)"]
    for name, r in result.items():
        if not isinstance(r, dict):
            continue
        times = [x["first_result_s"] for x in r["runs"]]
        parts = ""
        starts = [x["startup_ms"] for x in r["runs"] if x["startup_ms"]]
        if starts:
            keys = [k for k in starts[0] if isinstance(starts[0][k], (int, float))]
            parts = ", ".join(f"{k.removesuffix('_ms')} {statistics.median(s[k] for s in starts):.0f}" for k in keys)
        lines.append(f"  {name:<12} {r['median_first_result_s']:>11.2f} s {min(times):>6.2f}s {max(times):>6.2f}s   {parts}")
    if "ratio_source_over_optimized" in result:
        lines.append(f"  source / optimized: {result['ratio_source_over_optimized']:.2f}x "
                     f"(process start to first plan result, {len(result['optimized']['runs'])} runs each, alternating)")
    return "\n".join(lines)
