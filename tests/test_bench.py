"""`awam bench`: runtime vs PyTorch side by side, and --profile writing a re-signed latency profile."""
from __future__ import annotations

import json
import shutil
import subprocess
import sys

from tests.conftest import ROOT


UNSIGNED_OK = ("plan", "verify", "trace", "bench")
"""Subcommands that read an (unsigned, test-made) bundle: they get --allow-unsigned (docs/bundle.md)."""


def _unsigned(args) -> list[str]:
    args = [str(a) for a in args]
    return args + ["--allow-unsigned"] if args and args[0] in UNSIGNED_OK and "--merge" not in args else args


def _awam(*args, timeout=900):
    return subprocess.run([sys.executable, "-m", "awam", *_unsigned(args)], cwd=ROOT, capture_output=True, text=True,
                          timeout=timeout)


def test_bench_times_both_planners_on_the_same_frames(tiny_bundle, tmp_path):
    out = tmp_path / "bench.json"
    proc = _awam("bench", str(tiny_bundle), "--frames", "2", "--warmup", "1", "--modes", "full,adaptive",
                 "--threads", "1", "--json", str(out))
    assert proc.returncode == 0, proc.stderr
    assert "pytorch/runtime" in proc.stdout and "segment@30" in proc.stdout
    report = json.loads(out.read_text())
    assert [r["mode"] for r in report["results"]] == ["full", "adaptive"]
    for r in report["results"]:
        assert r["runtime"]["n"] == 2 and r["pytorch"]["n"] == 2
        assert r["runtime"]["median_ms"] > 0 and r["pytorch"]["median_ms"] > 0
        assert r["ratio_pytorch_over_runtime"] == r["pytorch"]["median_ms"] / r["runtime"]["median_ms"]
    keys = [r["key"] for r in report["ratios"]]
    assert {"P1", "P2", "P3", "P4", "P5", "P6", "P7", "T"} <= set(keys)  # one table, every figure
    assert next(r for r in report["ratios"] if r["key"] == "P5")["note"].startswith("not measured")
    assert report["op_profile"]["ops"] and report["machine"]["after"]["loadavg"]
    full = report["results"][0]["stage_medians_ms"]
    assert "head@30" in full and "head@5" not in full  # full mode runs every segment, decodes the last exit only


def test_peak_rss_probe_reads_a_bundle_named_relative_to_the_callers_directory(tiny_bundle, monkeypatch):
    """The probe's process runs in the repository root; `awam bench B` from the bundle's parent must still
    find B (it once failed there with 'B: not a bundle directory')."""
    from bench.ratio_bench import peak_rss

    monkeypatch.chdir(tiny_bundle.parent)
    rss = peak_rss(tiny_bundle.name, threads=1, frames=1, trust={"allow_unsigned": True})
    assert rss["planning_bytes"] > rss["imports_only_bytes"] > 0


def test_bench_profile_is_stored_and_the_bundle_still_validates(tiny_bundle, tmp_path):
    from runtime.bundle import load_bundle

    bundle = tmp_path / "B"
    shutil.copytree(tiny_bundle, bundle)
    proc = _awam("bench", str(bundle), "--profile", "--threads", "1")
    assert proc.returncode == 0, proc.stderr
    loaded = load_bundle(bundle, allow_unsigned=True)  # re-signed: the signature check passes
    profile = loaded.manifest["latency_profile"]
    assert profile["source"]["scene_count"] == len(list((ROOT / "scenes" / "fixtures").glob("*.npz")))
    assert all(profile["stages_ms"][f"segment@{b}"] > 0 for b in loaded.exits)


def test_bench_refuses_a_bad_mode_and_a_missing_bundle(tiny_bundle, tmp_path):
    proc = _awam("bench", str(tiny_bundle), "--modes", "fast")
    assert proc.returncode == 2 and "--modes" in proc.stderr
    proc = _awam("bench", str(tmp_path / "nothing"))
    assert proc.returncode == 2 and "nothing" in proc.stderr
