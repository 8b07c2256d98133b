"""`awam bench B --soak N`: N plans in a row on one runtime, resident memory sampled as they run, then N
repeated plans of one frame that must be bit-identical.

Frames: seeded `runtime`-side frames (a smooth random image at the camera size, a straight history at
0-14 m/s, a random command; noise seed = frame index), so no torch is needed. RSS is read from
/proc/self/status (VmRSS, Linux) every N/20 plans; growth is reported from the RSS after the first 10% of
the plans (warm-up allocations, opencv and onnxruntime arenas, the caption cache filling) to the RSS
after the last, in MB and %. Repetition: plan frame 0 with seed 0 N times and compare each
trajectory, components and Q with the first bit for bit.
"""
from __future__ import annotations

import sys
import time


def rss_mb() -> float:
    with open("/proc/self/status") as handle:
        for line in handle:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    raise OSError("no VmRSS in /proc/self/status")


def soak_frame(config: dict, k: int):
    import numpy as np

    rng = np.random.default_rng([14, k])
    h, w = int(config["camera"]["height"]), int(config["camera"]["width"])
    image = np.clip(rng.normal(128, 40, (h, w, 3)), 0, 255).astype(np.uint8)
    speed = float(rng.uniform(0, 14))
    history = np.zeros((4, 7), np.float32)
    history[:, 0] = [-1.5 * speed, -1.0 * speed, -0.5 * speed, 0.0]
    history[:, 3] = speed
    command = np.zeros(4, np.float32)
    command[int(rng.integers(4))] = 1.0
    return image, history, command


def run_soak(bundle, frames: int, threads: int, stream=sys.stdout) -> dict:
    import numpy as np

    from runtime.planner import Runtime

    runtime = Runtime(bundle, intra_op_threads=threads)
    runtime.warm_up()
    every = max(frames // 20, 1)
    samples, t0 = [], time.monotonic()
    for k in range(frames):
        runtime.plan(*soak_frame(runtime.config, k), seed=k, mode="adaptive")
        if k % every == 0 or k == frames - 1:
            samples.append((k + 1, rss_mb()))
            print(f"  soak {k + 1:>7}/{frames}  RSS {samples[-1][1]:8.1f} MB  {time.monotonic() - t0:7.1f} s",
                  file=stream, flush=True)
    # growth from the end of the first 10% of the frames (one-time allocations done) to the last frame
    start_mb = next(mb for k, mb in samples if k >= max(frames // 10, 1))
    end_mb = samples[-1][1]
    frame = soak_frame(runtime.config, 0)
    first = runtime.plan(*frame, seed=0, mode="trace")
    mismatches = 0
    for _ in range(frames):
        again = runtime.plan(*frame, seed=0, mode="trace")
        same = all(np.array_equal(a.trajectory, b.trajectory) and np.array_equal(a.components, b.components)
                   and a.q == b.q for a, b in zip(first.attempts, again.attempts))
        mismatches += not same or len(first.attempts) != len(again.attempts)
    return {"frames": frames, "rss_start_mb": start_mb, "rss_end_mb": end_mb, "growth_mb": end_mb - start_mb,
            "growth_pct": 100.0 * (end_mb - start_mb) / start_mb, "repeat_mismatches": mismatches,
            "seconds": time.monotonic() - t0, "samples": samples}
