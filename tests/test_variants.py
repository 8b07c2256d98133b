"""`awam optimize` variants: each builds with onnxruntime's tools, loads, self-verifies on its parent's
fixtures, and passes `awam verify B2 --against B` on fixture scenes within the tolerances it carries.

The fp16 build here keeps the heads fp32 (`--graph 'head_*=fp32'`): converting the five-step unrolled heads
is the slow part of an fp16 build, and the override path is what this exercises besides fp16 itself.
"""
from __future__ import annotations

import json
import shutil
import subprocess
import sys

import pytest

from tests.conftest import ROOT

pytestmark = pytest.mark.slow  # three variant builds and their replays: ~2.5 min on 2 idle cores (see the note)

FIXTURE_SCENES = ROOT / "scenes" / "fixtures"
VARIANTS = {
    "int8-dynamic": [],
    "int8-qdq": ["--calibration-scenes", str(FIXTURE_SCENES), "--calibration-frames", "1"],
    "fp16": ["--graph", "head_*=fp32"],
}


def _awam(*args, timeout=600):
    """The CLI on the session's unsigned test bundles (--allow-unsigned: development mode)."""
    return subprocess.run([sys.executable, "-m", "awam", *map(str, args), "--allow-unsigned"], cwd=ROOT,
                          capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def variants(tiny_bundle, tmp_path_factory):
    root = tmp_path_factory.mktemp("variants")
    out = {}
    for name, extra in VARIANTS.items():
        proc = _awam("optimize", tiny_bundle, "--out", root / name, "--variant", name, *extra)
        assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
        assert "self-verify on the parent's fixtures: PASS" in proc.stdout
        out[name] = root / name
    return out


@pytest.mark.parametrize("name", list(VARIANTS))
def test_variant_manifest_records_the_choices_and_carries_no_parent_eta(variants, tiny_bundle, name):
    from calibration.calibrate import bundle_identity
    from export.variants import PLANS
    from runtime.bundle import load_bundle

    parent, bundle = load_bundle(tiny_bundle, allow_unsigned=True), load_bundle(variants[name], allow_unsigned=True)
    variant = bundle.manifest["variant"]
    assert variant["name"] == name and variant["parent"]["manifest_sha256"] == parent.manifest_sha256
    assert set(variant["graphs"]) == set(parent.graphs)  # every graph of the manifest, none named in code
    for graph, spec in parent.graphs.items():
        want = "fp32" if (name == "fp16" and spec.kind == "head") else PLANS[name].get(spec.kind, "fp32")
        assert variant["graphs"][graph]["choice"] == want, graph
        changed = bundle.graphs[graph].file.sha256 != spec.file.sha256
        assert changed == (want != "fp32"), graph
    assert bundle.manifest["eta"]["provenance"]["source"] == "default"
    assert bundle.manifest["latency_profile"] is None
    assert bundle_identity(bundle.manifest_dict()) != bundle_identity(parent.manifest_dict())  # parent traces refused
    assert (variant["calibration"] is not None) == (name == "int8-qdq")


@pytest.mark.parametrize("name", list(VARIANTS))
def test_variant_self_verifies_and_passes_verify_against_its_parent(variants, tiny_bundle, name):
    if name == "int8-dynamic":  # optimize already replayed every variant's fixtures (its PASS line); once by the CLI
        proc = _awam("verify", variants[name])
        assert proc.returncode == 0, proc.stdout[-3000:]
    proc = _awam("verify", variants[name], "--against", tiny_bundle, "--scenes", FIXTURE_SCENES, "--limit", "3",
                 "--json")
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-2000:]
    report = json.loads(proc.stdout)
    assert report["variant"] == name and report["scenes"] == 3 and report["ok"]
    assert {c["check"] for c in report["checks"]} == {"trajectory_p99_m", "q_p99_points", "routing_agreement_min",
                                                      "score_mean_abs_points"}
    assert 0 < report["trajectory_m"]["max"]  # the variant computes something different, and says how much


def test_verify_against_fails_beyond_the_manifest_tolerance_and_prints_the_minimum_passing(variants, tiny_bundle,
                                                                                           tmp_path):
    from runtime.manifest import sign

    strict = tmp_path / "strict"
    shutil.copytree(variants["int8-dynamic"], strict)
    manifest = json.loads((strict / "manifest.json").read_text())
    manifest["variant"]["tolerances"]["trajectory_p99_m"] = 0.0
    (strict / "manifest.json").write_text(json.dumps(sign(manifest), indent=1, sort_keys=True))
    proc = _awam("verify", strict, "--against", tiny_bundle, "--scenes", FIXTURE_SCENES, "--limit", "2")
    assert proc.returncode == 1, proc.stdout[-2000:] + proc.stderr[-2000:]
    line = next(l for l in proc.stdout.splitlines() if l.strip().startswith("trajectory_p99_m"))
    measured, tolerance, min_passing = (float(x) for x in line.split()[1:4])
    assert tolerance == 0.0 and min_passing == measured > 0 and line.rstrip().endswith("NO")
    assert proc.stdout.rstrip().endswith("FAIL")


def test_optimize_refuses_a_variant_parent_qdq_without_scenes_and_an_unknown_graph(variants, tiny_bundle, tmp_path):
    proc = _awam("optimize", variants["int8-dynamic"], "--out", tmp_path / "x", "--variant", "fp16")
    assert proc.returncode == 2 and "already the int8-dynamic variant" in proc.stderr
    proc = _awam("optimize", tiny_bundle, "--out", tmp_path / "y", "--variant", "int8-qdq")
    assert proc.returncode == 2 and "--calibration-scenes" in proc.stderr
    proc = _awam("optimize", tiny_bundle, "--out", tmp_path / "z", "--variant", "fp16", "--graph", "nope_*=fp32")
    assert proc.returncode == 2 and "nope_*" in proc.stderr
