"""Scene files: round trip, malformed files refused naming the field, directory iteration."""
import json
import zipfile

import numpy as np
import pytest

from scenes.io import SceneFileError, iter_scenes, load_scene, save_scene, scene_to_arrays
from scenes.synthetic import straight_road_scene


def write_arrays(path, arrays):
    with open(path, "wb") as handle:
        np.savez_compressed(handle, **arrays)


def test_round_trip(tmp_path):
    scene = straight_road_scene(agents=[{"x": 20.0, "y": 4.0, "heading": 0.0, "speed": 5.0}])
    path = save_scene(scene, tmp_path / "a.npz")
    loaded = load_scene(path)
    assert loaded.scene_id == scene.scene_id and loaded.command_name == "straight"
    for name, value in scene_to_arrays(scene).items():
        if name != "meta_json":
            np.testing.assert_array_equal(getattr(loaded, name), value)
    assert loaded.meta["format_version"] == 1
    assert not list(tmp_path.glob(".*"))  # no temporary file left behind


@pytest.mark.parametrize("field, change, message", [
    ("expert_trajectory", lambda a: a[:7], "expert_trajectory"),
    ("camera", lambda a: a.astype(np.float32), "dtype"),
    ("agent_poses", lambda a: np.where(True, np.nan, a), "non-finite"),
    ("command", lambda a: np.float32([1, 1, 0, 0]), "one-hot"),
    ("lane_strip", lambda a: a[::-1].copy(), "lane_strip"),
    ("future_camera", lambda a: a[:, :, :5], "axis"),
])
def test_malformed_fields_are_refused(tmp_path, field, change, message):
    scene = straight_road_scene(agents=[{"x": 20.0, "y": 4.0, "heading": 0.0, "speed": 5.0}])
    arrays = scene_to_arrays(scene)
    arrays[field] = change(arrays[field])
    write_arrays(tmp_path / "bad.npz", arrays)
    with pytest.raises(SceneFileError, match=message) as info:
        load_scene(tmp_path / "bad.npz")
    assert "bad.npz" in str(info.value)


def test_missing_field_version_and_metadata(tmp_path):
    arrays = scene_to_arrays(straight_road_scene())
    del arrays["lane_points"]
    write_arrays(tmp_path / "missing.npz", arrays)
    with pytest.raises(SceneFileError, match="'lane_points' is missing"):
        load_scene(tmp_path / "missing.npz")
    arrays = scene_to_arrays(straight_road_scene())
    meta = json.loads(arrays["meta_json"].tobytes())
    meta["format_version"] = 99
    arrays["meta_json"] = np.frombuffer(json.dumps(meta).encode(), np.uint8)
    write_arrays(tmp_path / "future.npz", arrays)
    with pytest.raises(SceneFileError, match="format_version 99"):
        load_scene(tmp_path / "future.npz")
    arrays["meta_json"] = np.frombuffer(b"{not json", np.uint8)
    write_arrays(tmp_path / "meta.npz", arrays)
    with pytest.raises(SceneFileError, match="meta_json"):
        load_scene(tmp_path / "meta.npz")


def test_pickled_and_garbage_files_are_refused(tmp_path):
    arrays = scene_to_arrays(straight_road_scene())
    arrays["agent_size"] = np.array([{"evil": 1}], dtype=object)
    np.savez(tmp_path / "pickle.npz", **arrays)
    with pytest.raises(SceneFileError, match="pickle.npz"):
        load_scene(tmp_path / "pickle.npz")
    (tmp_path / "garbage.npz").write_bytes(b"PK\x03\x04 definitely not a zip")
    with pytest.raises(SceneFileError, match="not a readable"):
        load_scene(tmp_path / "garbage.npz")
    full = tmp_path / "full.npz"
    save_scene(straight_road_scene(), full)
    (tmp_path / "truncated.npz").write_bytes(full.read_bytes()[: full.stat().st_size // 2])
    with pytest.raises(SceneFileError):
        load_scene(tmp_path / "truncated.npz")
    with pytest.raises(SceneFileError, match="no such scene file"):
        load_scene(tmp_path / "absent.npz")
    assert zipfile.is_zipfile(full)


def test_iter_scenes_sorted_and_strict(tmp_path):
    for name in ("b.npz", "a.npz", "c.npz"):
        scene = straight_road_scene()
        scene.scene_id = name
        save_scene(scene, tmp_path / name)
    (tmp_path / ".c.npz.partial").write_bytes(b"interrupted")
    assert [s.scene_id for s in iter_scenes(tmp_path)] == ["a.npz", "b.npz", "c.npz"]
    (tmp_path / "notes.txt").write_text("hello")
    with pytest.raises(SceneFileError, match="notes.txt: not a scene file"):
        list(iter_scenes(tmp_path))


def test_scenes_never_imports_torch():
    import subprocess
    import sys

    code = ("import sys, scenes.cli, scenes.io, scenes.evaluator, scenes.simulator, scenes.dataset, scenes.bev, "
            "scenes.camera; print('torch' in sys.modules)")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "False"
