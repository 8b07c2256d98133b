"""`awam scenes ...` through real subprocesses: deterministic and resumable generation, show, score, errors.

Generation runs real highway-env at a small camera size to stay fast.
"""
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from scenes.dataset import SPLIT_IDS, env_seed
from scenes.io import iter_scenes, load_scene, scene_to_arrays

FIXTURES = Path(__file__).resolve().parents[1] / "scenes" / "fixtures"


def awam(*args, check=True):
    done = subprocess.run([sys.executable, "-m", "awam", "scenes", *map(str, args)], capture_output=True, text=True,
                          timeout=240)
    if check and done.returncode != 0:
        raise AssertionError(f"awam scenes {' '.join(map(str, args))} -> {done.returncode}\n{done.stdout}\n{done.stderr}")
    return done


@pytest.fixture(scope="module")
def generated(tmp_path_factory):
    root = tmp_path_factory.mktemp("gen")
    small = ["--camera-width", 64, "--camera-height", 32]
    first = awam("generate", "--n", 3, "--split", "val", "--seed", 7, "--out", root / "a", "--workers", 2, *small)
    second = awam("generate", "--n", 3, "--split", "val", "--seed", 7, "--out", root / "b", *small)
    resumed = awam("generate", "--n", 3, "--split", "val", "--seed", 7, "--out", root / "a", *small)
    return root, first, second, resumed


def test_generation_is_deterministic_across_processes_and_worker_counts(generated):
    root, first, second, _ = generated
    a, b = list(iter_scenes(root / "a")), list(iter_scenes(root / "b"))
    assert [s.scene_id for s in a] == [s.scene_id for s in b] == [f"val-s7-{i:06d}" for i in range(3)]
    for sa, sb in zip(a, b):
        arrays_a, arrays_b = scene_to_arrays(sa), scene_to_arrays(sb)
        for name in arrays_a:
            np.testing.assert_array_equal(arrays_a[name], arrays_b[name], err_msg=name)
    assert "scenes val [" in first.stderr  # progress bar on stderr


def test_generated_scenes_follow_the_contract(generated):
    root = generated[0]
    for scene in iter_scenes(root / "a"):
        assert scene.camera.shape == (32, 64, 3) and scene.future_camera.shape == (8, 32, 64, 3)
        np.testing.assert_array_equal(scene.ego_history[-1, :3], 0.0)
        assert np.all(np.diff(scene.ego_history[:, 0]) >= -0.05)  # history behind the ego, oldest first
        assert scene.expert_trajectory[-1, 0] > 0.0
        np.testing.assert_allclose(scene.expert_trajectory, scene.expert_states[5::5])
        assert scene.camera.std() > 5 and scene.future_camera.std() > 5  # not blank frames


def test_generation_resumes(generated):
    _, _, _, resumed = generated
    assert "wrote 0 scenes" in resumed.stdout and "(3 already there)" in resumed.stdout


def test_splits_use_disjoint_seeds():
    seeds = {split: {env_seed(split, s, i, a) for s in range(3) for i in range(50) for a in range(8)} for split in SPLIT_IDS}
    splits = list(seeds)
    for i, x in enumerate(splits):
        for y in splits[i + 1:]:
            assert not seeds[x] & seeds[y]


def test_score_and_show(tmp_path):
    scene_path = sorted(FIXTURES.glob("*.npz"))[0]
    done = awam("score", scene_path, "--json")
    table = json.loads(done.stdout)["candidates"]
    assert set(table) == {"expert", "constant-velocity", "hard-brake"}
    assert set(table["expert"]) >= {"no_at_fault_collisions", "drivable_area_compliance", "ego_progress",
                                    "time_to_collision_within_bound", "comfort", "driving_direction_compliance", "score"}
    scene = load_scene(scene_path)
    np.save(tmp_path / "mine.npy", np.stack([scene.expert_trajectory, scene.expert_trajectory * 0.5]))
    done = awam("score", scene_path, "--trajectory", tmp_path / "mine.npy", "--candidates", "", "--bench", 200)
    assert "mine.npy[0]" in done.stdout and "mine.npy[1]" in done.stdout and "candidates/s" in done.stdout
    out = tmp_path / "view.png"
    awam("show", scene_path, "--out", out, "--trajectory", tmp_path / "mine.npy")
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and out.stat().st_size > 10_000


def test_bad_input_is_refused_with_a_message(tmp_path):
    missing = awam("score", tmp_path / "nope.npz", check=False)
    assert missing.returncode == 2 and "nope.npz" in missing.stderr
    scene_path = sorted(FIXTURES.glob("*.npz"))[0]
    np.save(tmp_path / "wrong.npy", np.zeros((6, 3)))
    wrong = awam("score", scene_path, "--trajectory", tmp_path / "wrong.npy", check=False)
    assert wrong.returncode == 2 and "wrong.npy" in wrong.stderr and "[8, 3]" in wrong.stderr
    (tmp_path / "stray.txt").write_text("x")
    stray = awam("score", tmp_path, check=False)
    assert stray.returncode == 2 and "stray.txt" in stray.stderr
    bad_n = awam("generate", "--n", 0, "--out", tmp_path / "g", check=False)
    assert bad_n.returncode == 2 and "--n" in bad_n.stderr
