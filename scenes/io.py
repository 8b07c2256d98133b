"""Scene files: one compressed `.npz` per scene, no pickle. Format documented in scenes/README.md.

`save_scene` writes atomically (a hidden temporary file renamed into place); `load_scene` validates
every field (names, dtypes, shapes, finite values, format version, metadata) and raises `SceneFileError`
naming the file and the field.
"""
from __future__ import annotations

import json
import os
import zipfile
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from scenes.scene import COMMANDS, EVAL_STATES, FORMAT_VERSION, FUTURE_POSES, HISTORY_FRAMES, SCENARIOS, Scene

SCENE_SUFFIX = ".npz"
META_FIELD = "meta_json"

# field -> (dtype, shape with symbols); symbols must agree across fields.
ARRAY_FIELDS: dict[str, tuple[np.dtype, tuple]] = {
    "ego_history": (np.dtype(np.float32), (HISTORY_FRAMES, 7)),
    "command": (np.dtype(np.float32), (len(COMMANDS),)),
    "expert_trajectory": (np.dtype(np.float32), (FUTURE_POSES, 3)),
    "expert_states": (np.dtype(np.float32), (EVAL_STATES, 3)),
    "agent_poses": (np.dtype(np.float32), ("A", EVAL_STATES, 3)),
    "agent_size": (np.dtype(np.float32), ("A", 2)),
    "agent_valid": (np.dtype(np.bool_), ("A", EVAL_STATES)),
    "agent_speed_mps": (np.dtype(np.float32), ("A", EVAL_STATES)),
    "lane_points": (np.dtype(np.float32), ("M", 2)),
    "lane_heading_rad": (np.dtype(np.float32), ("M",)),
    "lane_half_width_m": (np.dtype(np.float32), ("M",)),
    "lane_s_m": (np.dtype(np.float32), ("M",)),
    "lane_strip": (np.dtype(np.int32), ("M",)),
    "strip_line_types": (np.dtype(np.int8), ("S", 2)),
    "strip_direction_valid": (np.dtype(np.bool_), ("S",)),
    "strip_on_route": (np.dtype(np.bool_), ("S",)),
    "camera": (np.dtype(np.uint8), ("H", "W", 3)),
    "future_camera": (np.dtype(np.uint8), (FUTURE_POSES, "H", "W", 3)),
    "camera_intrinsics": (np.dtype(np.float32), (3, 3)),
    "camera_to_ego": (np.dtype(np.float32), (4, 4)),
}
META_REQUIRED = {"format_version": int, "scene_id": str, "seed": int, "scenario": str, "split": str}
SPLITS = ("train", "val", "test", "fixtures")


class SceneFileError(ValueError):
    """A scene file is missing, unreadable or malformed; the message names the file and the field."""


def scene_to_arrays(scene: Scene) -> dict[str, np.ndarray]:
    """The arrays written to a scene file, metadata included as UTF-8 JSON bytes (uint8)."""
    meta = dict(scene.meta)
    meta.update(format_version=FORMAT_VERSION, scene_id=scene.scene_id, seed=int(scene.seed),
                scenario=scene.scenario, split=scene.split)
    arrays = {name: np.ascontiguousarray(getattr(scene, name), dtype=dtype) for name, (dtype, _) in ARRAY_FIELDS.items()}
    arrays[META_FIELD] = np.frombuffer(json.dumps(meta, sort_keys=True).encode("utf-8"), dtype=np.uint8)
    return arrays


def save_scene(scene: Scene, path: str | os.PathLike) -> Path:
    """Validate and write `scene` to `path` (a `.npz`), atomically. Returns the path."""
    path = Path(path)
    if path.suffix != SCENE_SUFFIX:
        raise ValueError(f"{path}: scene files end in {SCENE_SUFFIX}")
    arrays = scene_to_arrays(scene)
    _validate_arrays(arrays, str(path))
    tmp = path.with_name(f".{path.name}.partial")
    with open(tmp, "wb") as handle:
        np.savez_compressed(handle, **arrays)
    os.replace(tmp, path)
    return path


def load_scene(path: str | os.PathLike) -> Scene:
    """Read and validate one scene file. Raises SceneFileError naming the file and the bad field."""
    path = Path(path)
    where = str(path)
    if not path.is_file():
        raise SceneFileError(f"{where}: no such scene file")
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {name: data[name] for name in data.files}
    except (zipfile.BadZipFile, ValueError, OSError, EOFError, KeyError) as exc:
        raise SceneFileError(f"{where}: not a readable .npz scene file ({exc})") from None
    meta = _validate_arrays(arrays, where)
    fields = {name: arrays[name] for name in ARRAY_FIELDS}
    return Scene(scene_id=meta["scene_id"], seed=meta["seed"], scenario=meta["scenario"], split=meta["split"],
                 meta=meta, **fields)


def iter_scenes(directory: str | os.PathLike) -> Iterator[Scene]:
    """Yield every scene in `directory` in sorted file-name order.

    Hidden files (temporary `.name.partial` files of an interrupted run) are skipped; any other file that
    is not a `.npz`, and any subdirectory, is refused with SceneFileError before anything is yielded.
    """
    for path in scene_paths(directory):
        yield load_scene(path)


def scene_paths(directory: str | os.PathLike) -> list[Path]:
    """Sorted scene file paths of `directory`, refusing non-scene entries (see `iter_scenes`)."""
    directory = Path(directory)
    if not directory.is_dir():
        raise SceneFileError(f"{directory}: not a directory of scene files")
    paths = []
    for entry in sorted(directory.iterdir()):
        if entry.name.startswith("."):
            continue
        if not entry.is_file() or entry.suffix != SCENE_SUFFIX:
            raise SceneFileError(f"{entry}: not a scene file (a scene directory holds only *{SCENE_SUFFIX} files)")
        paths.append(entry)
    return paths


def _validate_arrays(arrays: dict[str, np.ndarray], where: str) -> dict:
    meta = _parse_meta(arrays, where)
    unknown = sorted(set(arrays) - set(ARRAY_FIELDS) - {META_FIELD})
    if unknown:
        raise SceneFileError(f"{where}: unexpected field '{unknown[0]}' (format version {FORMAT_VERSION})")
    sizes: dict[str, int] = {}
    for name, (dtype, shape) in ARRAY_FIELDS.items():
        if name not in arrays:
            raise SceneFileError(f"{where}: field '{name}' is missing")
        value = arrays[name]
        if value.dtype != dtype:
            raise SceneFileError(f"{where}: field '{name}' has dtype {value.dtype}, expected {dtype}")
        if value.ndim != len(shape):
            raise SceneFileError(f"{where}: field '{name}' has shape {value.shape}, expected {_shape_text(shape)}")
        for axis, (got, want) in enumerate(zip(value.shape, shape)):
            if isinstance(want, str):
                if sizes.setdefault(want, got) != got:
                    raise SceneFileError(f"{where}: field '{name}' axis {axis} is {got}, but {want} = {sizes[want]} elsewhere")
            elif got != want:
                raise SceneFileError(f"{where}: field '{name}' has shape {value.shape}, expected {_shape_text(shape)}")
        if value.dtype.kind == "f" and not np.all(np.isfinite(value)):
            raise SceneFileError(f"{where}: field '{name}' has non-finite values")
    if sizes["M"] < 1 or sizes["S"] < 1:
        raise SceneFileError(f"{where}: field 'lane_points' has {sizes['M']} points on {sizes['S']} strips; a scene "
                             "needs at least one lane (the evaluator measures against the lanes)")
    if sizes["H"] < 8 or sizes["W"] < 8:
        raise SceneFileError(f"{where}: field 'camera' is {sizes['W']} x {sizes['H']}, at least 8 x 8 expected")
    command = arrays["command"]
    if not (np.all((command == 0) | (command == 1)) and command.sum() == 1):
        raise SceneFileError(f"{where}: field 'command' is not a one-hot vector: {command.tolist()}")
    if np.abs(arrays["ego_history"][-1, :3]).max() > 1e-4:
        raise SceneFileError(f"{where}: field 'ego_history' last row must be the current pose (0, 0, 0)")
    strips = arrays["lane_strip"]
    if strips.size and (strips.min() < 0 or strips.max() >= sizes["S"] or np.any(np.diff(strips) < 0)):
        raise SceneFileError(f"{where}: field 'lane_strip' must be non-decreasing ids in [0, {sizes['S']})")
    line_types = arrays["strip_line_types"]
    if line_types.size and (line_types.min() < 0 or line_types.max() > 3):
        raise SceneFileError(f"{where}: field 'strip_line_types' has values outside 0..3")
    if np.any(arrays["lane_half_width_m"] <= 0) or np.any(arrays["agent_size"] <= 0):
        raise SceneFileError(f"{where}: field 'lane_half_width_m' or 'agent_size' has non-positive sizes")
    return meta


def _parse_meta(arrays: dict[str, np.ndarray], where: str) -> dict:
    if META_FIELD not in arrays:
        raise SceneFileError(f"{where}: field '{META_FIELD}' is missing (not a scene file?)")
    raw = arrays[META_FIELD]
    if raw.dtype != np.uint8 or raw.ndim != 1:
        raise SceneFileError(f"{where}: field '{META_FIELD}' must be uint8 [n] UTF-8 JSON, got {raw.dtype} {raw.shape}")
    try:
        meta = json.loads(raw.tobytes().decode("utf-8"))
    except RecursionError:
        raise SceneFileError(f"{where}: field '{META_FIELD}' is nested too deeply to read") from None
    except (UnicodeDecodeError, ValueError) as exc:  # JSONDecodeError, or an int of too many digits
        raise SceneFileError(f"{where}: field '{META_FIELD}' is not valid UTF-8 JSON ({exc})") from None
    if _nesting_depth(meta) > META_MAX_NESTING:
        raise SceneFileError(f"{where}: field '{META_FIELD}' is nested more than {META_MAX_NESTING} levels deep")
    if not isinstance(meta, dict):
        raise SceneFileError(f"{where}: field '{META_FIELD}' must be a JSON object")
    for key, kind in META_REQUIRED.items():
        if not isinstance(meta.get(key), kind) or isinstance(meta.get(key), bool):
            raise SceneFileError(f"{where}: field '{META_FIELD}' key '{key}' must be a {kind.__name__}")
    if meta["format_version"] != FORMAT_VERSION:
        raise SceneFileError(f"{where}: field '{META_FIELD}' format_version {meta['format_version']} is not supported "
                             f"(this code reads version {FORMAT_VERSION})")
    if meta["scenario"] not in SCENARIOS:
        raise SceneFileError(f"{where}: field '{META_FIELD}' scenario '{meta['scenario']}' is unknown ({', '.join(SCENARIOS)})")
    if meta["split"] not in SPLITS:
        raise SceneFileError(f"{where}: field '{META_FIELD}' split '{meta['split']}' is unknown ({', '.join(SPLITS)})")
    for key in ("ego_length_m", "ego_width_m", "rear_axle_to_center_m"):
        if key in meta and not (isinstance(meta[key], (int, float)) and 0 <= meta[key] < 50):
            raise SceneFileError(f"{where}: field '{META_FIELD}' key '{key}' must be a number in [0, 50)")
    return meta


META_MAX_NESTING = 16


def _nesting_depth(value) -> int:
    from runtime.manifest import nesting_depth  # the one non-recursive depth count (numpy/stdlib only)

    return nesting_depth(value)


def _shape_text(shape: tuple) -> str:
    return "[" + ", ".join(str(s) for s in shape) + "]"
