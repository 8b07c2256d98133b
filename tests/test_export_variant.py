"""`awam export ... --variant NAME`: one command writes a variant bundle, built by the same code as
`awam optimize PARENT --out B2 --variant NAME`, signed with --key as written last."""
from __future__ import annotations

import subprocess
import sys

import pytest

from tests.conftest import ROOT

EXPORT = ["export", "--config", "tiny", "--random-init", "--seed", "0"]


def _awam(*args, timeout=600):
    return subprocess.run([sys.executable, "-m", "awam", *map(str, args)], cwd=ROOT, capture_output=True, text=True,
                          timeout=timeout)


def test_export_refuses_an_unknown_variant_and_bad_variant_options_before_exporting(tmp_path):
    out = tmp_path / "B"
    proc = _awam(*EXPORT, "--out", out, "--variant", "int4")
    assert proc.returncode == 2 and "invalid choice: 'int4'" in proc.stderr
    for name in ("fp32", "fp16", "int8-dynamic", "int8-qdq"):
        assert name in proc.stderr.splitlines()[-1]  # the error line names every valid variant
    proc = _awam(*EXPORT, "--out", out, "--variant", "int8-qdq")
    assert proc.returncode == 2 and "--calibration-scenes" in proc.stderr
    proc = _awam(*EXPORT, "--out", out, "--variant", "int8-dynamic", "--graph", "head_5")
    assert proc.returncode == 2 and "NAME=CHOICE" in proc.stderr
    proc = _awam(*EXPORT, "--out", out, "--graph", "head_*=fp16")  # fp32 (the default) builds no variant
    assert proc.returncode == 2 and "need --variant" in proc.stderr
    assert not out.exists()  # refused before a model was loaded or anything written


@pytest.mark.slow  # one tiny export + an int8-dynamic build and self-verify, then the same build by optimize: ~50 s
def test_export_variant_equals_optimize_of_its_parent_and_its_signature_covers_the_final_bundle(tmp_path):
    import json

    from runtime.bundle import load_bundle
    from runtime.signing import generate_key_pair

    key, pub = tmp_path / "k.key", tmp_path / "k.pub"
    generate_key_pair(key, pub)
    parent, variant, again = tmp_path / "P", tmp_path / "V", tmp_path / "V2"
    proc = _awam(*EXPORT, "--fixtures", "1", "--variant", "int8-dynamic", "--parent-out", parent, "--out", variant,
                 "--key", key)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert "self-verify on the parent's fixtures: PASS" in proc.stdout

    loaded = load_bundle(variant, trusted_keys=[pub])  # the signature verifies over the manifest as written last
    assert loaded.trust.verified
    parent_bundle = load_bundle(parent, trusted_keys=[pub])  # the kept parent is signed too
    assert parent_bundle.manifest.get("variant") is None
    block = loaded.manifest_dict()["variant"]
    assert block["name"] == "int8-dynamic" and block["parent"]["manifest_sha256"] == parent_bundle.manifest_sha256
    assert loaded.manifest["eta"]["provenance"]["source"] == "default"

    proc = _awam("optimize", parent, "--out", again, "--variant", "int8-dynamic", "--trusted-key", pub)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    built = json.loads((again / "manifest.json").read_text())
    assert built["variant"] == block  # same choices, tools, options and tolerances
    assert {n: g["sha256"] for n, g in built["graphs"].items()} == \
        {n: g["sha256"] for n, g in loaded.manifest_dict()["graphs"].items()}
