"""Validate a bundle's fixtures (fixtures/index.json and every .npz it lists) before any of them is replayed.

`validate_fixtures(bundle)` runs whenever `awam verify` reads fixtures (with or without a checkpoint). It
reads every file once with `np.load(allow_pickle=False)` through `runtime.paths.resolve_inside` (relative,
no '..', no symlink, inside the bundle), and checks against docs/bundle.md "Fixtures" and the manifest:

- index: an object with format 'adaptive-wam-fixtures', `graphs` {graph name: path}, `plans` [case],
  optional `tolerances` {trajectory_m, q_points} finite and > 0; nested at most a few levels;
- graph fixture: `in/<input>` and `out/<output>` of exactly the graph's dtypes and static dims (dynamic
  dims 1..MAX_DYNAMIC_DIM), every float array finite;
- plan case: mode one of the runtime's, eta null or a finite number, exit null or one of the bundle's
  exits (required for 'fixed'), seed a non-negative int; its .npz: image uint8 [H, W, 3] with
  H, W in [1, MAX_IMAGE_SIDE], ego_history float32 [4, 7], command float32 [4], trajectory [8, 3],
  exit_block / selected_exit integer scalars among the exits, attempt_exits int [k] and attempt_q [k].

Any problem raises BundleError "<file>: field '<name>' is <found>, expected <wanted>".
"""
from __future__ import annotations

import math

import numpy as np

from runtime.bundle import BundleError
from runtime.paths import PathEscape, resolve_inside

INDEX = "fixtures/index.json"
INDEX_FORMAT = "adaptive-wam-fixtures"
MAX_INDEX_BYTES = 16 << 20
MAX_FIXTURE_BYTES = 512 << 20
MAX_DYNAMIC_DIM = 4096
MAX_IMAGE_SIDE = 8192
MODES = ("adaptive", "fixed", "full", "trace")
TOLERANCE_KEYS = ("trajectory_m", "q_points")


def _number(value) -> bool:
    return not isinstance(value, bool) and isinstance(value, (int, float)) and math.isfinite(value)


def _int(value) -> bool:
    return not isinstance(value, bool) and isinstance(value, int)


def read_index(root: str) -> dict:
    """fixtures/index.json parsed strictly (no NaN/inf, no deep nesting) and shape-checked."""
    from runtime.manifest import parse_manifest_bytes

    try:
        path = resolve_inside(root, INDEX)
    except PathEscape as exc:
        raise BundleError(f"{INDEX}: {exc}") from None
    with open(path, "rb") as handle:
        raw = handle.read(MAX_INDEX_BYTES + 1)
    try:
        index = parse_manifest_bytes(raw)  # the manifest's strict JSON rules (size, duplicates, depth)
    except ValueError as exc:
        raise BundleError(f"{INDEX}: {exc}") from None
    if index.get("format", INDEX_FORMAT) != INDEX_FORMAT:
        raise BundleError(f"{INDEX}: field 'format' is {index.get('format')!r}, expected {INDEX_FORMAT!r}")
    graphs, plans = index.get("graphs", {}), index.get("plans", [])
    if not isinstance(graphs, dict) or not all(isinstance(v, str) for v in graphs.values()):
        raise BundleError(f"{INDEX}: field 'graphs' is {type(graphs).__name__}, expected an object "
                          "{graph: 'fixtures/<file>.npz'}")
    if not isinstance(plans, list):
        raise BundleError(f"{INDEX}: field 'plans' is {type(plans).__name__}, expected a list")
    tolerances = index.get("tolerances") or {}
    if not isinstance(tolerances, dict):
        raise BundleError(f"{INDEX}: field 'tolerances' is {type(tolerances).__name__}, expected an object")
    for key, value in tolerances.items():
        if key in TOLERANCE_KEYS and not (_number(value) and value > 0):
            raise BundleError(f"{INDEX}: field 'tolerances.{key}' is {value!r}, expected a finite number > 0")
    return index


def load_npz(root: str, rel, where: str) -> dict[str, np.ndarray]:
    """Every array of a fixture .npz, never unpickling; BundleError naming the file otherwise."""
    try:
        path = resolve_inside(root, rel)
    except PathEscape as exc:
        raise BundleError(f"{rel!r}: {exc} (listed in {INDEX} {where})") from None
    import os

    size = os.path.getsize(path)
    if size > MAX_FIXTURE_BYTES:
        raise BundleError(f"{rel}: {size} bytes, more than the {MAX_FIXTURE_BYTES} a fixture may have")
    try:
        with np.load(path, allow_pickle=False) as data:
            return {k: data[k] for k in data.files}
    except Exception as exc:  # noqa: BLE001 - zipfile, format and pickle refusals of an untrusted file
        raise BundleError(f"{rel}: not a readable .npz without pickles ({type(exc).__name__}: {exc})") from None


def _check_array(rel: str, key: str, value: np.ndarray, dtype, shape) -> None:
    """dtype equal, ndim equal, int dims equal, other dims (None or a name) in 1..MAX_DYNAMIC_DIM."""
    if value.dtype != np.dtype(dtype):
        raise BundleError(f"{rel}: field '{key}' has dtype {value.dtype}, expected {np.dtype(dtype)}")
    ok = value.ndim == len(shape) and all(
        got == want if isinstance(want, int) else 1 <= got <= MAX_DYNAMIC_DIM for got, want in zip(value.shape, shape))
    if not ok:
        raise BundleError(f"{rel}: field '{key}' has shape {list(value.shape)}, expected {list(shape)}")
    if value.dtype.kind == "f" and not np.all(np.isfinite(value)):
        raise BundleError(f"{rel}: field '{key}' has NaN or infinite values")


def validate_graph_fixture(bundle, name: str, rel: str) -> dict[str, np.ndarray]:
    if name not in bundle.graphs:
        raise BundleError(f"{INDEX}: field 'graphs' names graph {name!r}, which the bundle does not have")
    data = load_npz(bundle.root, rel, f"graphs.{name}")
    spec = bundle.graphs[name]
    for side, tensors in (("in", spec.inputs), ("out", spec.outputs)):
        for t in tensors:
            key = f"{side}/{t.name}"
            if key not in data:
                raise BundleError(f"{rel}: field '{key}' is missing (graph '{name}' {t.dtype}{list(t.shape)})")
            _check_array(rel, key, data[key], t.dtype, t.shape)
    return data


def validate_plan_case(bundle, i: int, case) -> dict[str, np.ndarray]:
    where = f"plans[{i}]"
    if not isinstance(case, dict):
        raise BundleError(f"{INDEX}: field '{where}' is {type(case).__name__}, expected an object")
    mode, eta, exit_block, seed = case.get("mode"), case.get("eta"), case.get("exit"), case.get("seed", 0)
    if mode not in MODES:
        raise BundleError(f"{INDEX}: field '{where}.mode' is {mode!r}, expected one of {list(MODES)}")
    if eta is not None and not _number(eta):
        raise BundleError(f"{INDEX}: field '{where}.eta' is {eta!r}, expected null or a finite number")
    if exit_block is not None and not (_int(exit_block) and exit_block in bundle.exits):
        raise BundleError(f"{INDEX}: field '{where}.exit' is {exit_block!r}, expected null or one of "
                          f"{list(bundle.exits)}")
    if mode == "fixed" and exit_block is None:
        raise BundleError(f"{INDEX}: field '{where}.exit' is null, expected one of {list(bundle.exits)} "
                          "for mode 'fixed'")
    if not (_int(seed) and 0 <= seed < 2**63):
        raise BundleError(f"{INDEX}: field '{where}.seed' is {seed!r}, expected a non-negative int")
    rel = case.get("file")
    data = load_npz(bundle.root, rel, where)
    image = data.get("image")
    if image is None:
        raise BundleError(f"{rel}: field 'image' is missing")
    _check_array(rel, "image", image, np.uint8, (None, None, 3))
    if max(image.shape[:2]) > MAX_IMAGE_SIDE:
        raise BundleError(f"{rel}: field 'image' is {list(image.shape)}, sides at most {MAX_IMAGE_SIDE} expected")
    for key, dtype, shape in (("ego_history", np.float32, (4, 7)), ("command", np.float32, (4,)),
                              ("trajectory", np.float32, (8, 3))):
        if key not in data:
            raise BundleError(f"{rel}: field '{key}' is missing")
        _check_array(rel, key, data[key], dtype, shape)
    for key in ("exit_block", "selected_exit"):
        value = data.get(key)
        if value is None or value.shape != () or value.dtype.kind not in "iu" or int(value) not in bundle.exits:
            raise BundleError(f"{rel}: field '{key}' is {None if value is None else value.tolist()!r}, expected an "
                              f"integer scalar among the exits {list(bundle.exits)}")
    exits, qs = data.get("attempt_exits"), data.get("attempt_q")
    if exits is None or qs is None or exits.ndim != 1 or exits.dtype.kind not in "iu" or qs.shape != exits.shape \
            or qs.dtype.kind != "f" or not 1 <= exits.size <= len(bundle.exits) \
            or not set(int(e) for e in exits) <= set(bundle.exits) or not np.all(np.isfinite(qs)):
        raise BundleError(f"{rel}: fields 'attempt_exits' / 'attempt_q' are "
                          f"{None if exits is None else (exits.dtype.name, list(exits.shape))} / "
                          f"{None if qs is None else (qs.dtype.name, list(qs.shape))}, expected int [k] and finite "
                          f"float [k], k in 1..{len(bundle.exits)}, exits among {list(bundle.exits)}")
    return data


def validate_fixtures(bundle) -> dict:
    """Read and check the index and every fixture file; returns the index. Raises BundleError."""
    index = read_index(bundle.root)
    for name, rel in sorted(index.get("graphs", {}).items()):
        validate_graph_fixture(bundle, name, rel)
    for i, case in enumerate(index.get("plans", [])):
        validate_plan_case(bundle, i, case)
    return index
