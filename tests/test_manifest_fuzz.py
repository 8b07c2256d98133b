"""Seeded fuzz of manifest.json (issue 14): 240 random mutations, each re-signed with a trusted test key.

Every mutated bundle must either be refused by load_bundle with a BundleError, or load and plan one frame
to a finite trajectory and finite Q. Anything else (TypeError, KeyError, RecursionError, a NaN plan)
fails the test with the mutation that caused it. Mutations: type swaps, deletions, out-of-range numbers,
huge strings, deep nesting, each at a random path of the manifest; one to three per bundle.
"""
from __future__ import annotations

import copy
import json
import os
import shutil

import numpy as np
import pytest

from models.config import tiny
from runtime.bundle import BundleError, load_bundle
from runtime.fake_bundle import write_fake_bundle, write_manifest
from runtime.planner import Runtime
from runtime.signing import generate_key_pair, load_private_key, write_signature

CASES = 240
SEED = 14
REPLACEMENTS = (None, True, False, 0, -1, 1, 2**63, -2**63, 1e300, -1e300, 0.5, -0.0, "", "x" * 100000, "../x",
                [], [1, 2, 3], {}, {"a": 1}, [[[[[[[[[[]]]]]]]]]], "NaN", 101, 100.0, 1e-300)


def _paths(value, prefix=()):
    """Every (path) of a nested dict/list, containers included."""
    yield prefix
    if len(prefix) > 12:  # inside a nesting mutation: deeper paths add nothing
        return
    if isinstance(value, dict):
        for k, v in value.items():
            yield from _paths(v, prefix + (k,))
    elif isinstance(value, list):
        for i, v in enumerate(value):
            yield from _paths(v, prefix + (i,))


def _mutate(data: dict, rng: np.random.Generator) -> str:
    paths = [p for p in _paths(data) if p]
    path = paths[int(rng.integers(len(paths)))]
    parent = data
    for key in path[:-1]:
        parent = parent[key]
    last = path[-1]
    kind = int(rng.integers(5))
    if kind == 0 and isinstance(parent, dict):
        del parent[last]
        return f"delete {path}"
    if kind == 1:
        old = parent[last]
        if isinstance(old, bool):
            new = not old
        elif isinstance(old, (int, float)):
            new = type(old)(old * float(rng.choice([-1, 0, 10, 1e6, 1e-6]))) if isinstance(old, float) \
                else int(old * int(rng.choice([-1, 0, 10, 1000000])))
        else:
            new = REPLACEMENTS[int(rng.integers(len(REPLACEMENTS)))]
        parent[last] = new
        return f"scale {path} -> {str(new)[:40]}"
    if kind == 2:
        depth = int(rng.choice([10, 40, 2000]))
        value = []
        for _ in range(depth):
            value = [value]
        parent[last] = value
        return f"nest {path} depth {depth}"
    new = REPLACEMENTS[int(rng.integers(len(REPLACEMENTS)))]
    parent[last] = copy.deepcopy(new)
    return f"replace {path} -> {str(new)[:40]}"


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    base = tmp_path_factory.mktemp("fuzz")
    generate_key_pair(base / "t.key", base / "t.pub")
    root = str(base / "pristine")
    write_fake_bundle(root, tiny().to_dict(), seed=0)
    return base, root


def test_random_manifest_mutations_refused_or_plan_finite(setup):
    base, pristine = setup
    key = load_private_key(base / "t.key")
    with open(os.path.join(pristine, "manifest.json")) as handle:
        original = json.load(handle)
    rng = np.random.default_rng(SEED)
    image = np.zeros((90, 160, 3), np.uint8)
    history = np.zeros((4, 7), np.float32)
    command = np.array([0, 1, 0, 0], np.float32)
    root = str(base / "case")
    shutil.copytree(pristine, root)
    outcomes = {"refused": 0, "planned": 0}
    for case in range(CASES):
        data = copy.deepcopy(original)
        what = "; ".join(_mutate(data, rng) for _ in range(int(rng.integers(1, 4))))
        try:
            signed = write_manifest(root, data)
        except (ValueError, TypeError, RecursionError):
            continue  # not JSON-serialisable as a manifest at all: nothing to load
        write_signature(root, signed, key)
        try:
            bundle = load_bundle(root, trusted_keys=[base / "t.pub"])
        except BundleError:
            outcomes["refused"] += 1
            continue
        except Exception as exc:  # noqa: BLE001 - the failure this test exists for
            pytest.fail(f"case {case} ({what}): load_bundle raised {type(exc).__name__}: {exc}")
        try:
            result = Runtime(bundle, intra_op_threads=1).plan(image, history, command, seed=case)
        except Exception as exc:  # noqa: BLE001
            pytest.fail(f"case {case} ({what}): plan raised {type(exc).__name__}: {exc}")
        assert np.all(np.isfinite(result.trajectory)) and np.isfinite(result.q), f"case {case} ({what})"
        outcomes["planned"] += 1
    assert sum(outcomes.values()) >= 200, outcomes
    assert outcomes["refused"] > 0 and outcomes["planned"] > 0, outcomes
