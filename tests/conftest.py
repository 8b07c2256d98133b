"""Shared, session-scoped artefacts that are slow to build: one exported tiny bundle for read-only use."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
TINY_SOURCE = "random-init:tiny:0"


@pytest.fixture(scope="session")
def tiny_export(tmp_path_factory) -> subprocess.CompletedProcess:
    """`awam export --config tiny --random-init --seed 0 --fixtures 1` through the real CLI, once per test
    session (an export is the slowest step of the suite); `.args[-3]` is the bundle, stdout/stderr are the
    CLI's (its summary table and progress bar, for tests of the export command itself)."""
    out = tmp_path_factory.mktemp("tiny_bundle") / "B"
    proc = subprocess.run([sys.executable, "-m", "awam", "export", "--config", "tiny", "--random-init", "--seed", "0",
                           "--out", str(out), "--fixtures", "1", "--with-video"], cwd=ROOT, capture_output=True, text=True, timeout=1200)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    return proc


@pytest.fixture(scope="session")
def tiny_bundle(tiny_export) -> Path:
    """The bundle of `tiny_export`. Read-only: a test that edits a bundle copies it first (shutil.copytree)."""
    return Path(tiny_export.args[tiny_export.args.index("--out") + 1])


@pytest.fixture(scope="module")
def torch_one_thread():
    """One torch intra-op thread for a module: on a shared 2-core machine OpenMP spinning makes two threads
    up to 10x slower. Use with `pytestmark = pytest.mark.usefixtures("torch_one_thread")`."""
    import torch

    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)
