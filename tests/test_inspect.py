"""`awam inspect` through a real subprocess: reference tables, counts, checkpoints, errors."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
import torch

from tests.reference import DATA

REFERENCE = DATA
AWAM = [sys.executable, "-m", "awam"]


def _inspect(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([*AWAM, "inspect", *args], capture_output=True, text=True, timeout=300)


def _table(name: str) -> str:
    rows = (REFERENCE / name).read_text().splitlines()[1:]
    return "".join("\t".join(row.split("\t")[:2]) + "\n" for row in rows if not row.startswith("#"))


def test_real_preset_backbone_table_equals_reference():
    result = _inspect("wan2.2-ti2v-5b", "--state-dict", "backbone")
    assert result.returncode == 0, result.stderr
    assert result.stdout == _table("wan22_ti2v5b_dit_state_dict.tsv")


def test_tiny_counts_state_dict_and_checkpoint(tmp_path):
    from models.awam import AdaptiveWAM
    from models.checkpoint import save_checkpoint
    from models.config import tiny

    model = AdaptiveWAM(tiny())
    counts = _inspect("tiny")
    assert counts.returncode == 0, counts.stderr
    for name in ("backbone", "image_encoder", "text_encoder", "heads", "scorer"):
        n = sum(p.numel() for p in getattr(model, name).parameters())
        assert f"{name}" in counts.stdout and f"{n:,} parameters" in counts.stdout
    total = sum(p.numel() for p in model.parameters())
    assert f"{total:,} parameters" in counts.stdout.splitlines()[-1]

    expected = "".join(f"{k}\t{'x'.join(map(str, v.shape))}\n" for k, v in model.heads.state_dict().items())

    path = save_checkpoint(model, tmp_path / "tiny.safetensors")
    from_file = _inspect(str(path), "--state-dict", "heads")
    assert from_file.returncode == 0, from_file.stderr
    assert from_file.stdout == expected


def test_missing_component_and_bad_target_are_clear_errors(tmp_path):
    vae = _inspect("wan2.2-ti2v-5b", "--state-dict", "image_encoder")
    assert vae.returncode == 0 and vae.stdout == _table("wan22_vae_full_state_dict.tsv")
    text = _inspect("wan2.2-ti2v-5b", "--state-dict", "text_encoder")
    assert text.returncode == 1 and "external" in text.stderr and not text.stdout
    bad = _inspect("no-such-preset")
    assert bad.returncode == 2 and "neither a preset" in bad.stderr
    junk = tmp_path / "junk.safetensors"
    junk.write_bytes(b"\x00" * 64)
    broken = _inspect(str(junk))
    assert broken.returncode == 2 and "junk.safetensors" in broken.stderr and "Traceback" not in broken.stderr
