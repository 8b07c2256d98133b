"""Issue 14: a runtime a vehicle can trust. Signatures, rollback, semantic checks, no silent wrong answers.

Real files and real onnxruntime sessions: a fake bundle with the real layout (runtime.fake_bundle) is
written once, copied per test, edited on disk and re-signed with a test key, so each test isolates the
one check it pins. Every test here failed (wrong answer, traceback or acceptance) before issue 14.
"""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper, numpy_helper

from models.config import tiny
from runtime.bundle import BundleError, load_bundle
from runtime.fake_bundle import file_entry, write_fake_bundle, write_manifest
from runtime.planner import PlanError, Runtime
from runtime.signing import generate_key_pair, load_private_key, write_signature

ROOT = Path(__file__).resolve().parents[1]
IMAGE = np.zeros((90, 160, 3), np.uint8)
HISTORY = np.zeros((4, 7), np.float32)
STRAIGHT = np.array([0, 1, 0, 0], np.float32)


@pytest.fixture(scope="module")
def keys(tmp_path_factory):
    d = tmp_path_factory.mktemp("keys")
    for name in ("a", "b"):
        generate_key_pair(d / f"{name}.key", d / f"{name}.pub")
    return d


@pytest.fixture(scope="module")
def pristine(tmp_path_factory, keys):
    root = str(tmp_path_factory.mktemp("pristine") / "bundle")
    write_fake_bundle(root, tiny().to_dict(), seed=0)
    sign(root, keys / "a.key")
    return root


@pytest.fixture
def bundle(pristine, tmp_path):
    root = str(tmp_path / "bundle")
    shutil.copytree(pristine, root)
    return root


def manifest_of(root) -> dict:
    with open(os.path.join(root, "manifest.json")) as handle:
        return json.load(handle)


def sign(root, key_path) -> None:
    write_signature(root, manifest_of(root), load_private_key(key_path))


def resign(root, edit, key_path) -> None:
    """Edit the manifest, re-hash it and sign it with `key_path` (what someone holding that key can do)."""
    data = manifest_of(root)
    edit(data)
    write_manifest(root, data)
    sign(root, key_path)


def refused(root, keys, *fragments, **kwargs) -> str:
    with pytest.raises(BundleError) as info:
        load_bundle(root, trusted_keys=[keys / "a.pub"], **kwargs)
    message = str(info.value)
    for fragment in fragments:
        assert fragment in message, message
    return message


# -- 1. signatures ---------------------------------------------------------------------------------------

def test_signed_bundle_loads_with_its_key(bundle, keys):
    loaded = load_bundle(bundle, trusted_keys=[keys / "a.pub"])
    assert loaded.trust.verified


def test_bundle_signed_by_key_a_refused_by_runtime_trusting_only_b(bundle, keys):
    with pytest.raises(BundleError, match="unknown key"):
        load_bundle(bundle, trusted_keys=[keys / "b.pub"])


def test_unsigned_bundle_refused_before_any_session(bundle, keys):
    os.remove(os.path.join(bundle, "signature.json"))
    refused(bundle, keys, "signature.json", "unsigned")
    with pytest.raises(BundleError, match="no trusted key"):
        load_bundle(bundle)
    assert not load_bundle(bundle, allow_unsigned=True).trust.verified


def test_swapped_heads_rehashed_without_the_key_refused(bundle, keys):
    """Today's attack: swap two heads and re-record the hashes; manifest_sha256 is then consistent."""
    graphs = os.path.join(bundle, "graphs")
    os.rename(os.path.join(graphs, "head_5.onnx"), os.path.join(graphs, "tmp.onnx"))
    os.rename(os.path.join(graphs, "head_9.onnx"), os.path.join(graphs, "head_5.onnx"))
    os.rename(os.path.join(graphs, "tmp.onnx"), os.path.join(graphs, "head_9.onnx"))
    data = manifest_of(bundle)
    for name in ("head_5", "head_9"):
        data["graphs"][name].update(file_entry(bundle, data["graphs"][name]["file"]))
    write_manifest(bundle, data)  # consistent manifest_sha256, old signature
    refused(bundle, keys, "signature.json", "changed after signing")
    sign(bundle, keys / "b.key")  # re-signed by someone else's key
    refused(bundle, keys, "unknown key")


def test_forged_signature_bytes_refused(bundle, keys):
    path = os.path.join(bundle, "signature.json")
    record = json.load(open(path))
    raw = bytearray(__import__("base64").b64decode(record["signature"]))
    raw[0] ^= 1
    record["signature"] = __import__("base64").b64encode(bytes(raw)).decode()
    json.dump(record, open(path, "w"))
    refused(bundle, keys, "bad signature")


def test_runtime_refuses_a_bundle_not_from_load_bundle(bundle, keys):
    import dataclasses

    loaded = load_bundle(bundle, trusted_keys=[keys / "a.pub"])
    with pytest.raises(BundleError, match="load_bundle"):
        Runtime(dataclasses.replace(loaded, trust=None))


def test_cli_keygen_sign_plan_with_trusted_key(tmp_path, pristine, keys):
    root = tmp_path / "b"
    shutil.copytree(pristine, root)
    os.remove(root / "signature.json")

    def awam(*args):
        return subprocess.run([sys.executable, "-m", "awam", *map(str, args)], cwd=ROOT, capture_output=True,
                              text=True, timeout=300)

    assert awam("keygen", "--out", tmp_path / "k").returncode == 0
    assert (os.stat(tmp_path / "k.key").st_mode & 0o777) == 0o600
    proc = awam("sign", root, "--key", tmp_path / "k.key", "--release", 3)
    assert proc.returncode == 0, proc.stderr
    import cv2

    cv2.imwrite(str(tmp_path / "f.png"), IMAGE)
    plan = ["plan", root, "--image", tmp_path / "f.png", "--speed", 5, "--command", "straight", "--json"]
    ok = awam(*plan, "--trusted-key", tmp_path / "k.pub", "--release-state", tmp_path / "state.json")
    assert ok.returncode == 0, ok.stderr
    assert json.load(open(tmp_path / "state.json"))["release"] == 3
    other = awam(*plan, "--trusted-key", keys / "b.pub")
    assert other.returncode == 2 and "unknown key" in other.stderr and "Traceback" not in other.stderr
    none = awam(*plan)
    assert none.returncode == 2 and "no trusted key" in none.stderr
    loud = awam(*plan, "--allow-unsigned")
    assert loud.returncode == 0 and "NOT checked" in loud.stderr


# -- 2. rollback -----------------------------------------------------------------------------------------

def test_older_release_refused_naming_both_versions(bundle, keys, tmp_path):
    state = tmp_path / "state.json"
    resign(bundle, lambda d: d.update(release={"version": 7}), keys / "a.key")
    Runtime(load_bundle(bundle, trusted_keys=[keys / "a.pub"], release_state=state), intra_op_threads=1)
    assert json.load(open(state))["release"] == 7
    resign(bundle, lambda d: d.update(release={"version": 6}), keys / "a.key")
    refused(bundle, keys, "release 6 is older than release 7", release_state=state)
    resign(bundle, lambda d: d.update(release={"version": 7}, eta={"value": 12.0, "provenance": {"source": "x"}}),
           keys / "a.key")
    refused(bundle, keys, "release 7 was already run", release_state=state)
    resign(bundle, lambda d: d.update(release={"version": 8}), keys / "a.key")
    load_bundle(bundle, trusted_keys=[keys / "a.pub"], release_state=state)


# -- 3. semantic validation (re-signed with the trusted key: only the semantic check can refuse) ------------

def _profile(stages_ms):
    return {"version": 1, "unit": "ms", "stages_ms": stages_ms, "stages": {}}


SEMANTIC_CASES = {
    "eta_negative": (lambda d: d["eta"].update(value=-1.0), "eta.value"),
    "eta_huge": (lambda d: d["eta"].update(value=1e300), "eta.value"),
    "latency_negative": (lambda d: d.update(latency_profile=_profile({"prologue": -3.0})), "stages_ms.prologue"),
    "latency_as_list": (lambda d: d.update(latency_profile=_profile([1.0, 2.0])), "latency_profile.stages_ms"),
    "gamma_zero_weights": (lambda d: d["gamma"].update(weighted=[["ep", 0.0], ["ttc", 0.0]]), "gamma.weighted"),
    "camera_size": (lambda d: d["preprocessing"]["backbone"].update(width=320), "preprocessing.backbone"),
    "scorer_size": (lambda d: d["preprocessing"]["scorer"].update(height=120), "preprocessing.scorer"),
    "text_tokens": (lambda d: d["text"].update(n_tokens=15), "text.n_tokens"),
    "ddim_steps": (lambda d: d["model"]["config"]["head"].update(ddim_timesteps=[80, 40, 0]), "ddim_timesteps"),
    "caption_bands": (lambda d: d["model"]["config"].update(caption_speed_bands_mps=[3.0, 1.0]), "caption"),
}


@pytest.mark.parametrize("case", sorted(SEMANTIC_CASES))
def test_semantic_mismatch_refused_at_load(bundle, keys, case):
    edit, fragment = SEMANTIC_CASES[case]
    resign(bundle, edit, keys / "a.key")
    message = refused(bundle, keys, "manifest.json", fragment)
    assert "Traceback" not in message


def test_declared_shapes_bounded_by_memory_limit(bundle, keys):
    refused(bundle, keys, "memory limit", memory_limit_bytes=64 * 1024)
    load_bundle(bundle, trusted_keys=[keys / "a.pub"], memory_limit_bytes=1 << 30)


# -- 0. named errors instead of tracebacks at load ----------------------------------------------------------

def test_manifest_nested_200000_deep_refused(bundle, keys):
    path = os.path.join(bundle, "manifest.json")
    text = open(path).read()
    open(path, "w").write(text[:-2] + ', "deep": ' + "[" * 200000 + "]" * 200000 + "}")
    refused(bundle, keys, "nested")


def test_manifest_number_1e400_refused(bundle, keys):
    path = os.path.join(bundle, "manifest.json")
    text = open(path).read()
    open(path, "w").write(text.replace('"opset": 18', '"opset": 1e400'))
    refused(bundle, keys, "out of the float range")


def test_null_graph_entry_refused(bundle, keys):
    resign(bundle, lambda d: d["graphs"].update(head_5=None), keys / "a.key")
    refused(bundle, keys, "graphs.head_5", "expected an object")


def test_zero_byte_graph_named(bundle, keys):
    rel = "graphs/head_9.onnx"
    open(os.path.join(bundle, rel), "wb").close()
    resign(bundle, lambda d: d["graphs"]["head_9"].update(file_entry(bundle, rel)), keys / "a.key")
    message = refused(bundle, keys, rel, "not an ONNX model")
    assert "opset None" not in message


# -- 4. external data in every tensor -----------------------------------------------------------------------

def _external(tensor: TensorProto, location: str) -> None:
    tensor.ClearField("raw_data")
    tensor.ClearField("float_data")
    tensor.data_location = TensorProto.EXTERNAL
    for key, value in (("location", location), ("offset", "0"), ("length", "32")):
        entry = tensor.external_data.add()
        entry.key, entry.value = key, value


def _add_constant_node(model: onnx.ModelProto, tensor_name: str, location: str, kind: str) -> None:
    """A node whose tensor points at `location`, feeding nothing the outputs need (a dangling value)."""
    value = numpy_helper.from_array(np.zeros(8, np.float32), tensor_name)
    _external(value, location)
    if kind == "constant":
        model.graph.node.append(helper.make_node("Constant", [], [f"{tensor_name}_out"], value=value))
    elif kind == "sparse":
        indices = numpy_helper.from_array(np.arange(8, dtype=np.int64), f"{tensor_name}_idx")
        sparse = helper.make_sparse_tensor(value, indices, [8])
        model.graph.sparse_initializer.append(sparse)
    elif kind == "subgraph":
        inner = helper.make_graph([helper.make_node("Constant", [], ["branch_out"], value=value)], "branch", [],
                                  [helper.make_tensor_value_info("branch_out", TensorProto.FLOAT, [8])])
        cond = numpy_helper.from_array(np.array(True), f"{tensor_name}_cond")
        model.graph.initializer.append(cond)
        model.graph.node.append(helper.make_node("If", [f"{tensor_name}_cond"], [f"{tensor_name}_if"],
                                                 then_branch=inner, else_branch=inner))


@pytest.mark.parametrize("kind", ["constant", "sparse", "subgraph"])
@pytest.mark.parametrize("location", ["../../outside.bin", "/etc/hostname", "link.bin"])
def test_external_data_anywhere_must_stay_inside(bundle, keys, tmp_path, kind, location):
    (tmp_path / "outside.bin").write_bytes(b"\x00" * 64)
    graphs = os.path.join(bundle, "graphs")
    os.symlink(tmp_path / "outside.bin", os.path.join(graphs, "link.bin"))
    rel = "graphs/head_5.onnx"
    model = onnx.load(os.path.join(bundle, rel), load_external_data=False)
    _add_constant_node(model, "evil", location, kind)
    onnx.save(model, os.path.join(bundle, rel))
    resign(bundle, lambda d: d["graphs"]["head_5"].update(file_entry(bundle, rel)), keys / "a.key")
    refused(bundle, keys, rel, "external")


# -- 0. frames and outputs ---------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def runtime(pristine, keys):
    return Runtime(load_bundle(pristine, trusted_keys=[keys / "a.pub"]), intra_op_threads=1)


@pytest.mark.parametrize("history, command, what", [
    (HISTORY, np.array([0.5, 0.5, 0, 0], np.float32), "one-hot"),
    (HISTORY, np.array([0, 2, 0, 0], np.float32), "one-hot"),
    (HISTORY, np.zeros(4, np.float32), "one-hot"),
    (np.vstack([HISTORY[:3], [[1.0, 0, 0, 5, 0, 0, 0]]]).astype(np.float32), STRAIGHT, "origin"),
    (np.vstack([HISTORY[:3], [[0, 0, 0.3, 5, 0, 0, 0]]]).astype(np.float32), STRAIGHT, "origin"),
])
def test_bad_frame_refused(runtime, history, command, what):
    with pytest.raises(PlanError, match=what):
        runtime.plan(IMAGE, history, command, seed=0)


def test_nan_noise_refused(runtime):
    from runtime.noise import draw_plan_noise

    noise = draw_plan_noise(runtime.config, 0)
    noise["head_noise_init/9"][0, 0] = np.nan
    with pytest.raises(PlanError, match="head_noise_init/9"):
        runtime.plan(IMAGE, HISTORY, STRAIGHT, noise=noise, mode="trace")


def test_float_exit_and_string_deadline_are_named_errors(runtime):
    with pytest.raises(PlanError, match="fixed mode"):
        runtime.plan(IMAGE, HISTORY, STRAIGHT, seed=0, mode="fixed", exit=5.0)
    with pytest.raises(PlanError, match="deadline_ms"):
        runtime.plan(IMAGE, HISTORY, STRAIGHT, seed=0, deadline_ms="10")


def _nan_output(bundle, keys, name) -> None:
    """Graph `name` multiplies its (first) output by NaN; re-hashed and re-signed with the trusted key."""
    rel = f"graphs/{name}.onnx"
    model = onnx.load(os.path.join(bundle, rel), load_external_data=False)
    out = model.graph.output[0].name
    for node in model.graph.node:
        node.output[:] = [f"{o}_pre" if o == out else o for o in node.output]
    model.graph.initializer.append(numpy_helper.from_array(np.array(np.nan, np.float32), "nan_scale"))
    model.graph.node.append(helper.make_node("Mul", [f"{out}_pre", "nan_scale"], [out]))
    onnx.save(model, os.path.join(bundle, rel))
    resign(bundle, lambda d: d["graphs"][name].update(file_entry(bundle, rel)), keys / "a.key")


@pytest.mark.parametrize("graph, stage", [("head_9", "head@9"), ("segment_5_9", "segment@9"),
                                          ("prologue", "prologue"), ("scorer_image", "scorer_image")])
def test_non_finite_output_is_an_error_naming_the_stage(bundle, keys, graph, stage):
    """A graph whose weights make NaN: the plan is refused naming the stage, instead of returning NaN."""
    _nan_output(bundle, keys, graph)
    rt = Runtime(load_bundle(bundle, trusted_keys=[keys / "a.pub"]), intra_op_threads=1)
    if stage not in ("prologue", "scorer_image"):
        rt.plan(IMAGE, HISTORY, STRAIGHT, seed=0, mode="fixed", exit=5)  # the exit before still plans
    with pytest.raises(PlanError, match=f"stage '{stage}'"):
        rt.plan(IMAGE, HISTORY, STRAIGHT, seed=0, mode="trace")


def test_plan_from_threads_equals_sequential(runtime):
    """Concurrent plans on one Runtime are serialised: every thread gets exactly its sequential result."""
    seeds = list(range(24))
    expected = {s: runtime.plan(IMAGE, HISTORY, STRAIGHT, seed=s, mode="trace").trajectory for s in seeds}
    got, errors = {}, []

    def worker(mine):
        try:
            for s in mine:
                got[s] = runtime.plan(IMAGE, HISTORY, STRAIGHT, seed=s, mode="trace").trajectory
        except Exception as exc:  # noqa: BLE001 - collected and asserted below
            errors.append(exc)

    threads = [threading.Thread(target=worker, args=(seeds[k::6],)) for k in range(6)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors
    assert all(np.array_equal(got[s], expected[s]) for s in seeds)
