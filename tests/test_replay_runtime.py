"""The key test: offline replay equals Runtime.plan(mode='adaptive', eta) scene by scene, on a real
onnxruntime bundle and real scene files traced with `awam trace` (a subprocess); plus trace resumption
and sharding + merge through the CLI."""
import json
import math
import subprocess
import sys

import numpy as np
import pytest

from calibration.replay import replay_indices
from calibration.traces import load_trace
from runtime.noise import scene_seed

N_SCENES = 10


def _scene(i):
    from scenes.scene import EVAL_STATES, FORMAT_VERSION, Scene

    rng = np.random.default_rng(100 + i)
    A, M, S, H, W = 2, 10, 2, 72, 144
    history = np.zeros((4, 7), np.float32)
    history[:, 0] = [-6.0, -4.0, -2.0, 0.0]
    history[:, 3] = 3.0 + i % 4
    command = np.zeros(4, np.float32)
    command[i % 3] = 1.0
    sid = f"calib{i:03d}"
    return Scene(
        scene_id=sid, seed=i, scenario="highway", split="test", ego_history=history, command=command,
        expert_trajectory=np.stack([np.arange(1, 9) * 2.0, np.zeros(8), np.zeros(8)], 1).astype(np.float32),
        expert_states=np.zeros((EVAL_STATES, 3), np.float32), agent_poses=np.zeros((A, EVAL_STATES, 3), np.float32),
        agent_size=np.ones((A, 2), np.float32), agent_valid=np.zeros((A, EVAL_STATES), bool),
        agent_speed_mps=np.zeros((A, EVAL_STATES), np.float32), lane_points=rng.normal(size=(M, 2)).astype(np.float32),
        lane_heading_rad=np.zeros(M, np.float32), lane_half_width_m=np.ones(M, np.float32),
        lane_s_m=np.arange(M, dtype=np.float32), lane_strip=np.repeat(np.arange(S), M // S).astype(np.int32),
        strip_line_types=np.zeros((S, 2), np.int8), strip_direction_valid=np.ones(S, bool),
        strip_on_route=np.ones(S, bool), camera=rng.integers(0, 256, size=(H, W, 3), dtype=np.uint8),
        future_camera=np.zeros((8, H, W, 3), np.uint8), camera_intrinsics=np.eye(3, dtype=np.float32),
        camera_to_ego=np.eye(4, dtype=np.float32),
        meta={"format_version": FORMAT_VERSION, "scene_id": sid, "seed": i, "scenario": "highway", "split": "test"})


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    from models.config import tiny
    from runtime.fake_bundle import write_fake_bundle
    from scenes.io import save_scene

    root = tmp_path_factory.mktemp("rr")
    bundle = write_fake_bundle(str(root / "bundle"), tiny().to_dict(), 0)
    scenes = root / "scenes"
    scenes.mkdir()
    for i in range(N_SCENES):
        save_scene(_scene(i), scenes / f"calib{i:03d}.npz")
    return root, bundle, scenes


UNSIGNED_OK = ("plan", "verify", "trace", "bench")
"""Subcommands that read an (unsigned, test-made) bundle: they get --allow-unsigned (docs/bundle.md)."""


def _unsigned(args) -> list[str]:
    args = [str(a) for a in args]
    return args + ["--allow-unsigned"] if args and args[0] in UNSIGNED_OK and "--merge" not in args else args


def _awam(*args):
    return subprocess.run([sys.executable, "-m", "awam", *_unsigned(args)], capture_output=True, text=True, timeout=300)


def test_replay_equals_runtime_scene_by_scene(setup):
    from runtime.bundle import load_bundle
    from runtime.planner import Runtime
    from scenes.io import load_scene

    root, bundle, scenes = setup
    out = root / "full.jsonl"
    res = _awam("trace", bundle, "--scenes", scenes, "--out", out, "--threads", 1, "--no-evaluate")
    assert res.returncode == 0, res.stderr
    trace = load_trace(out)
    assert len(trace) == N_SCENES
    rt = Runtime(load_bundle(bundle, allow_unsigned=True), intra_op_threads=1)
    qs = np.unique(trace.q)
    # below, at and between the traced Q values (equality is where a wrong tie rule would show), 0 and inf
    etas = [0.0, float(qs[len(qs) // 4]), float(qs[len(qs) // 2]), float(np.nextafter(qs[len(qs) // 2], 0)),
            float(qs[-2]), float(np.median(qs)), 50.0, math.inf]
    stopped_early = 0
    for eta in etas:
        stop, sel = replay_indices(trace.q, eta)
        for i, sid in enumerate(trace.scene_ids):
            scene = load_scene(scenes / f"{sid}.npz")
            assert trace.seeds[i] == scene_seed(sid, 0)
            r = rt.plan(scene.camera, scene.ego_history, scene.command, seed=int(trace.seeds[i]), mode="adaptive",
                        eta=eta)
            assert r.exit_block == trace.exits[stop[i]], (eta, sid)
            assert r.selected_exit == trace.exits[sel[i]], (eta, sid)
            assert np.array_equal(r.trajectory.astype(np.float64), trace.trajectories[i, sel[i]]), (eta, sid)
            assert [a.q for a in r.attempts] == trace.q[i, : stop[i] + 1].tolist()
            stopped_early += stop[i] < len(trace.exits) - 1
    assert stopped_early > 0  # the test exercises early stops, not only full runs


def test_trace_resumes_and_shards_merge_to_the_full_trace(setup):
    root, bundle, scenes = setup
    part = root / "resume.jsonl"
    first = _awam("trace", bundle, "--scenes", scenes, "--out", part, "--threads", 1, "--no-evaluate", "--limit", 4)
    assert first.returncode == 0, first.stderr
    data = part.read_bytes()
    part.write_bytes(data[:-25])  # tear the last line, as a killed run would
    again = _awam("trace", bundle, "--scenes", scenes, "--out", part, "--threads", 1, "--no-evaluate")
    assert again.returncode == 0, again.stderr
    assert f"{N_SCENES - 3} scene(s)" in again.stdout and "3 already present" in again.stdout
    resumed = load_trace(part)
    assert sorted(resumed.scene_ids) == sorted(f"calib{i:03d}" for i in range(N_SCENES))
    shards = [root / f"shard{k}.jsonl" for k in range(2)]
    for k, path in enumerate(shards):
        r = _awam("trace", bundle, "--scenes", scenes, "--out", path, "--shard", f"{k}/2", "--threads", 1, "--no-evaluate")
        assert r.returncode == 0, r.stderr
    merged = root / "merged.jsonl"
    r = _awam("trace", "--merge", merged, *shards)
    assert r.returncode == 0, r.stderr
    m = load_trace(merged)
    full = load_trace(root / "full.jsonl") if (root / "full.jsonl").exists() else resumed
    order = [m.scene_ids.index(s) for s in full.scene_ids]
    assert sorted(m.scene_ids) == sorted(full.scene_ids)
    assert np.array_equal(m.q[order], full.q) and np.array_equal(m.trajectories[order], full.trajectories)
    dup = _awam("trace", "--merge", root / "dup.jsonl", shards[0], shards[0])
    assert dup.returncode == 2 and "is in both" in dup.stderr
    assert json.loads(merged.read_text().splitlines()[0])["merged_from"] == [str(s) for s in shards]
