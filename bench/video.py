"""Planning vs video generation in one runtime on one machine (the paper's 0.17 s vs 13.22 s on an A100).

`planning_vs_video(bundle_dir, ...)` times, on the same seeded frames and the same onnxruntime sessions,
the planner in `full` mode (every block, the last exit), in `adaptive` mode (the manifest's eta), and the
video generation of a `--with-video` bundle (runtime/video.py: the 40-step sampler with two passes per
step, then the decoder), frames interleaved so machine noise hits all three alike. Returns the medians
and the ratios video / planning, for the bench table (bench/cli.py) to print. onnxruntime only.

`video_generation_arm(bundle, runtime)` is the ratio table's P5 arm (bench.ratio_bench, `awam bench
--video`): one video generation per bench frame on the planner's own sessions and bound buffers, or None
when the bundle has no video graphs (the table then says "not in this bundle").
"""
from __future__ import annotations

import time

import numpy as np


def planning_vs_video(bundle_dir, frames: int = 3, warmup: int = 1, threads: int = 1, seed: int = 0,
                      trust: dict | None = None) -> dict:
    """Median wall ms of plan(full), plan(adaptive) and one video generation; ratios video / planning."""
    from runtime.bundle import load_bundle
    from runtime.planner import Runtime
    from runtime.video import VideoGenerator

    runtime = Runtime(load_bundle(bundle_dir, **(trust or {})), intra_op_threads=threads, inter_op_threads=1)
    video = VideoGenerator(runtime)
    pre = runtime.preprocessing["backbone"]
    rng = np.random.default_rng(seed)
    samples = {"plan_full_ms": [], "plan_adaptive_ms": [], "video_ms": []}
    for k in range(warmup + frames):
        image = rng.integers(0, 256, (int(pre["height"]), int(pre["width"]), 3), dtype=np.uint8)
        history = np.zeros((4, 7), np.float32)
        history[:, 3] = rng.uniform(0, 12)
        command = np.array([0, 1, 0, 0], np.float32)
        timed = {}
        t = time.perf_counter()
        runtime.plan(image, history, command, seed=seed + k, mode="full")
        timed["plan_full_ms"] = (time.perf_counter() - t) * 1e3
        t = time.perf_counter()
        runtime.plan(image, history, command, seed=seed + k, mode="adaptive")
        timed["plan_adaptive_ms"] = (time.perf_counter() - t) * 1e3
        t = time.perf_counter()
        video.generate(image, history, seed=seed + k)
        timed["video_ms"] = (time.perf_counter() - t) * 1e3
        if k >= warmup:
            for key, value in timed.items():
                samples[key].append(value)
    out = {key: round(float(np.median(v)), 2) for key, v in samples.items()}
    out.update({"frames": frames, "threads": threads, "sampling_steps": len(video.timesteps),
                "passes_per_step": 2,
                "video_over_full": round(out["video_ms"] / out["plan_full_ms"], 1),
                "video_over_adaptive": round(out["video_ms"] / out["plan_adaptive_ms"], 1)})
    return out


def format_row(result: dict) -> str:
    return (f"planning full {result['plan_full_ms']:.1f} ms, adaptive {result['plan_adaptive_ms']:.1f} ms; "
            f"video generation ({result['sampling_steps']} steps x {result['passes_per_step']} passes + decode) "
            f"{result['video_ms']:.0f} ms = {result['video_over_full']:.0f}x full, "
            f"{result['video_over_adaptive']:.0f}x adaptive (median of {result['frames']} frames, "
            f"{result['threads']} thread(s))")


def video_generation_arm(bundle, runtime):
    """A bench arm (callable on a bench.ratio_bench.BenchFrame) generating that frame's video with
    `runtime`'s sessions, or None when the bundle was exported without --with-video."""
    if bundle.manifest.get("video") is None:
        return None
    from runtime.video import VideoGenerator

    video = VideoGenerator(runtime)

    def arm(frame):
        s = frame.scene
        with runtime._lock:  # the planner's bound buffers: one user at a time (runtime.planner.Runtime)
            return video.generate(s.camera, s.ego_history, seed=frame.seed)
    return arm
