"""Deterministic, resumable generation of scene directories (one `.npz` per scene).

Seeds: scene `index` of split `split` with base seed `seed` uses env seeds
`((seed * 1_000_000 + index) * MAX_ATTEMPTS + attempt) * 4 + SPLIT_IDS[split]`, so the splits never share
an env seed, and a scene depends only on (split, seed, index), never on the worker or the order. Attempts
> 0 replace scenes where the expert crashed (those are dropped and counted). The scenario of an index is
drawn from (split, seed, index) alone, so dropping does not skew the mix.
"""
from __future__ import annotations

import multiprocessing
import os
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from scenes.camera import CameraModel
from scenes.io import SCENE_SUFFIX, SceneFileError, load_scene, save_scene
from scenes.scene import SCENARIOS

SPLIT_IDS = {"train": 0, "val": 1, "test": 2, "fixtures": 3}
MAX_ATTEMPTS = 8
MAX_INDEX = 1_000_000


def env_seed(split: str, seed: int, index: int, attempt: int) -> int:
    if not (0 <= index < MAX_INDEX and 0 <= attempt < MAX_ATTEMPTS and seed >= 0):
        raise ValueError(f"index {index}, attempt {attempt} or seed {seed} out of range")
    return ((seed * MAX_INDEX + index) * MAX_ATTEMPTS + attempt) * len(SPLIT_IDS) + SPLIT_IDS[split]


def scenario_for(split: str, seed: int, index: int, cycle: bool = False) -> str:
    """The scenario of one index: drawn from the weights, or cycling through all for fixtures."""
    if cycle:
        return SCENARIOS[index % len(SCENARIOS)]
    from scenes.simulator import choose_scenario

    return choose_scenario(np.random.default_rng([SPLIT_IDS[split], seed, index]))


def scene_file_name(split: str, index: int) -> str:
    return f"{split}-{index:06d}{SCENE_SUFFIX}"


def scene_id(split: str, seed: int, index: int) -> str:
    return f"{split}-s{seed}-{index:06d}"


@dataclass
class GenerationSummary:
    written: int = 0
    skipped_existing: int = 0
    dropped: int = 0
    failed_indices: list[int] = field(default_factory=list)
    scenarios: Counter = field(default_factory=Counter)
    dropped_by_scenario: Counter = field(default_factory=Counter)
    commands: Counter = field(default_factory=Counter)
    wall_s: float = 0.0

    def to_dict(self) -> dict:
        attempts = self.written + self.dropped
        return {"written": self.written, "skipped_existing": self.skipped_existing, "dropped": self.dropped,
                "dropped_share": self.dropped / attempts if attempts else 0.0, "failed_indices": self.failed_indices,
                "scenarios": dict(sorted(self.scenarios.items())),
                "dropped_by_scenario": dict(sorted(self.dropped_by_scenario.items())),
                "commands": dict(sorted(self.commands.items())), "wall_s": round(self.wall_s, 2)}


@dataclass(frozen=True)
class _Job:
    out: str
    split: str
    seed: int
    index: int
    camera: CameraModel
    cycle: bool


_SIMULATOR = None


def _generate_one(job: _Job) -> dict:
    """Worker: write one scene unless a valid one is there. Returns what happened."""
    global _SIMULATOR
    path = Path(job.out) / scene_file_name(job.split, job.index)
    wanted_id = scene_id(job.split, job.seed, job.index)
    if path.exists():
        try:
            existing = load_scene(path)
            if existing.scene_id == wanted_id and existing.camera.shape[:2] == (job.camera.height, job.camera.width):
                return {"index": job.index, "status": "skipped", "scenario": existing.scenario, "dropped": 0,
                        "command": existing.command_name}
        except SceneFileError:
            pass  # unreadable or stale: regenerate
    from scenes.simulator import SceneDropped, SceneRequest, SceneSimulator

    if _SIMULATOR is None:
        _SIMULATOR = SceneSimulator()
    scenario = scenario_for(job.split, job.seed, job.index, job.cycle)
    dropped = 0
    for attempt in range(MAX_ATTEMPTS):
        request = SceneRequest(scene_id=wanted_id, split=job.split, scenario=scenario,
                               env_seed=env_seed(job.split, job.seed, job.index, attempt), camera=job.camera)
        try:
            scene = _SIMULATOR.generate(request)
        except SceneDropped:
            dropped += 1
            continue
        scene.meta.update(base_seed=job.seed, index=job.index, attempt=attempt)
        save_scene(scene, path)
        return {"index": job.index, "status": "written", "scenario": scenario, "dropped": dropped,
                "command": scene.command_name}
    return {"index": job.index, "status": "failed", "scenario": scenario, "dropped": dropped, "command": None}


def _die_with_parent(parent_pid: int) -> None:
    """Pool initializer: the kernel sends this worker SIGKILL when the parent dies (Linux prctl
    PR_SET_PDEATHSIG), so killing `awam scenes generate` never leaves workers running. Where prctl is
    not available a watcher thread polls the parent instead."""
    import ctypes
    import signal
    import threading

    try:
        libc = ctypes.CDLL(None, use_errno=True)
        if libc.prctl(1, int(signal.SIGKILL), 0, 0, 0) == 0:  # 1 = PR_SET_PDEATHSIG
            if os.getppid() != parent_pid:  # the parent died before prctl took effect
                os._exit(1)
            return
    except (OSError, AttributeError):
        pass

    def watch() -> None:
        while os.getppid() == parent_pid:
            time.sleep(1.0)
        os._exit(1)

    threading.Thread(target=watch, daemon=True).start()


def generate(out: str | os.PathLike, n: int, split: str, seed: int, workers: int = 1,
             camera: CameraModel | None = None, cycle_scenarios: bool = False, show_progress: bool = True,
             first_index: int = 0) -> GenerationSummary:
    """Write scenes first_index ... first_index + n - 1 of (split, seed) into `out` (created if needed)."""
    from scenes.progress import progress

    if split not in SPLIT_IDS:
        raise ValueError(f"unknown split '{split}' (choose from {', '.join(SPLIT_IDS)})")
    if n < 1 or workers < 1:
        raise ValueError("n and workers must be at least 1")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    camera = camera or CameraModel()
    jobs = [_Job(str(out), split, seed, i, camera, cycle_scenarios) for i in range(first_index, first_index + n)]
    summary = GenerationSummary()
    start = time.monotonic()
    label = f"scenes {split}"
    if workers == 1:
        results = map(_generate_one, jobs)
        _collect(summary, results, len(jobs), label, show_progress, progress)
    else:
        with multiprocessing.get_context("fork").Pool(workers, initializer=_die_with_parent,
                                                      initargs=(os.getpid(),)) as pool:
            _collect(summary, pool.imap_unordered(_generate_one, jobs), len(jobs), label, show_progress, progress)
    summary.wall_s = time.monotonic() - start
    summary.failed_indices.sort()
    return summary


def _collect(summary, results, total, label, show_progress, progress) -> None:
    iterator = progress(results, total, label) if show_progress else results
    for result in iterator:
        summary.dropped += result["dropped"]
        summary.dropped_by_scenario[result["scenario"]] += result["dropped"]
        if result["status"] == "failed":
            summary.failed_indices.append(result["index"])
            continue
        summary.written += result["status"] == "written"
        summary.skipped_existing += result["status"] == "skipped"
        summary.scenarios[result["scenario"]] += 1
        summary.commands[result["command"]] += 1
