"""Saved onnxruntime-optimized graphs (runtime.optimized, docs/bundle.md "Optimized graphs"): written,
validated like source graphs, used only when this onnxruntime made them, and never when stale; and the
runtime's import path does not import the onnx package (cold start)."""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys

import numpy as np
import onnxruntime as ort
import pytest

from models.config import tiny
from runtime.bundle import BundleError, load_bundle
from runtime.fake_bundle import write_fake_bundle, write_fake_fixtures, write_manifest
from runtime.fixtures_check import check_bundle_fixtures
from runtime.optimized import OPTIMIZED_DIR, save_optimized_graphs
from runtime.planner import Runtime, command_one_hot

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture(scope="module")
def optimized_bundle(tmp_path_factory):
    root = str(tmp_path_factory.mktemp("optimized") / "bundle")
    write_fake_bundle(root, tiny().to_dict(), seed=2, external_data=("segment_5_9",))
    write_fake_fixtures(root, seed=0)
    save_optimized_graphs(root)
    return root


def _edited_copy(src: str, dst, edit) -> str:
    dst = str(dst)
    shutil.copytree(src, dst)
    with open(os.path.join(dst, "manifest.json"), encoding="utf-8") as handle:
        manifest = json.load(handle)
    edit(manifest)
    write_manifest(dst, manifest)
    return dst


def _frame():
    rng = np.random.default_rng(3)
    history = np.zeros((4, 7), np.float32)
    history[:, 0], history[:, 3] = [-3.0, -2.0, -1.0, 0.0], 2.0
    return rng.integers(0, 256, (90, 150, 3), dtype=np.uint8), history, command_one_hot("left")


def test_manifest_records_version_hashes_and_source_binding(optimized_bundle):
    bundle = load_bundle(optimized_bundle, allow_unsigned=True)
    section = bundle.manifest["optimized"]
    assert section["onnxruntime"] == ort.__version__ and section["load_level"] == "disable_all"
    assert set(bundle.optimized) == set(bundle.graphs)
    for name, spec in bundle.optimized.items():
        assert spec.file.rel == f"{OPTIMIZED_DIR}/{name}.onnx"
        assert section["graphs"][name]["source_sha256"] == bundle.graphs[name].file.sha256
    # a graph with external data keeps it external in its optimized copy, hashed in the manifest
    assert [e.rel for e in bundle.optimized["segment_5_9"].external_data] == [f"{OPTIMIZED_DIR}/segment_5_9.onnx.data"]


def test_runtime_uses_them_and_plans_like_the_source_graphs(optimized_bundle):
    bundle = load_bundle(optimized_bundle, allow_unsigned=True)
    fast = Runtime(bundle, intra_op_threads=1)
    slow = Runtime(bundle, intra_op_threads=1, optimized="off")
    assert fast.runner.sources.optimized and fast.runner.sources.level == "disable_all"
    assert not slow.runner.sources.optimized
    a, b = fast.plan(*_frame(), seed=4, mode="trace"), slow.plan(*_frame(), seed=4, mode="trace")
    for x, y in zip(a.attempts, b.attempts):
        np.testing.assert_allclose(x.trajectory, y.trajectory, atol=1e-4)
        assert x.q == pytest.approx(y.q, abs=1e-3)
    report = check_bundle_fixtures(optimized_bundle, trust={"allow_unsigned": True})  # per-graph rows for both copies, plans on the optimized
    assert report["ok"] and any(r["graph"].endswith("(optimized)") for r in report["graphs"])


def test_other_onnxruntime_version_falls_back_or_refuses(optimized_bundle, tmp_path):
    def older(m):
        m["optimized"]["onnxruntime"] = "1.0.0"

    root = _edited_copy(optimized_bundle, tmp_path / "b", older)
    bundle = load_bundle(root, allow_unsigned=True)
    runtime = Runtime(bundle, intra_op_threads=1)
    assert not runtime.runner.sources.optimized
    assert "onnxruntime 1.0.0" in runtime.runner.sources.note and ort.__version__ in runtime.runner.sources.note
    with pytest.raises(BundleError, match="1.0.0"):
        Runtime(bundle, intra_op_threads=1, optimized="require")
    # awam preoptimize rebuilds them for this version
    proc = subprocess.run([sys.executable, "-m", "awam", "preoptimize", root], cwd=REPO, capture_output=True,
                          text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert Runtime(load_bundle(root, allow_unsigned=True), intra_op_threads=1, optimized="require").runner.sources.optimized


def test_stale_or_tampered_optimized_graphs_are_refused(optimized_bundle, tmp_path):
    def stale(m):
        m["optimized"]["graphs"]["head_5"]["source_sha256"] = "0" * 64

    with pytest.raises(BundleError, match="stale optimized graph"):
        load_bundle(_edited_copy(optimized_bundle, tmp_path / "stale", stale), allow_unsigned=True)
    root = _edited_copy(optimized_bundle, tmp_path / "tampered", lambda m: None)
    path = os.path.join(root, OPTIMIZED_DIR, "head_9.onnx")
    raw = bytearray(open(path, "rb").read())
    raw[-1] ^= 1
    open(path, "wb").write(bytes(raw))
    with pytest.raises(BundleError, match="head_9.onnx: sha256"):
        load_bundle(root, allow_unsigned=True)

    def missing_graph(m):
        del m["optimized"]["graphs"]["head_9"]

    with pytest.raises(BundleError, match="optimized.graphs"):
        load_bundle(_edited_copy(optimized_bundle, tmp_path / "missing", missing_graph), allow_unsigned=True)


def test_runtime_import_path_does_not_import_onnx(optimized_bundle):
    code = ("import sys\nfrom runtime.bundle import load_bundle\nfrom runtime.planner import Runtime\n"
            f"Runtime(load_bundle({optimized_bundle!r}, allow_unsigned=True), intra_op_threads=1)\n"
            "import awam.cli, runtime.cli\n"
            "print(sorted(m for m in sys.modules if m == 'onnx' or m.startswith('onnx.') and m != 'onnx.onnx_ml_pb2'))\n")
    proc = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "[]"


def test_cold_start_bench_runs_both_variants_in_fresh_processes(optimized_bundle):
    from bench.cold_start import cold_start, format_cold_start

    result = cold_start(optimized_bundle, runs=1, trust_argv=("--allow-unsigned",))
    assert result["optimized"]["runs"][0]["startup_ms"]["sessions_from"] == "saved optimized graphs"
    assert result["source"]["runs"][0]["startup_ms"]["sessions_from"] == "source graphs"
    assert all(r["first_result_s"] <= r["exit_s"] for v in ("optimized", "source") for r in result[v]["runs"])
    assert "source / optimized:" in format_cold_start(result)
