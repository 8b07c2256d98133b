"""`awam train` under torchrun: two gloo CPU processes on half batches take the same steps as one process on
the whole batch (DistributedDataParallel averages the gradients; every rank draws the same global batch)."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from safetensors.torch import load_file

from models.checkpoint import random_init_model
from tests.scene_dirs import fixture_split

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_two_torchrun_processes_give_the_weights_of_one_process_on_the_combined_batch(tmp_path):
    train, val = fixture_split(tmp_path)
    common = ["-m", "awam", "train", "--scenes", str(train), "--val", str(val), "--steps", "4", "--batch", "8",
              "--head-sample-points", "1", "--head-sample-scenes", "2", "--final-scorer-steps", "2",
              "--ego-mlp-steps", "5", "--road-prior-steps", "5", "--threads", "1"]
    one = tmp_path / "one.safetensors"
    two = tmp_path / "two.safetensors"
    runs = [[sys.executable, *common, "--out", str(one)],
            [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
             *common, "--out", str(two)]]
    for cmd in runs:
        done = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=300,
                              env={"PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1", "PATH": "/usr/bin:/bin"})
        assert done.returncode == 0, done.stderr[-2000:]
    a, b = load_file(str(one)), load_file(str(two))
    assert set(a) == set(b) and any(k.startswith("heads.") for k in a)
    base = random_init_model("tiny", 0).state_dict()
    moved = max(float((a[k] - base[k]).abs().max()) for k in a)
    worst = max(float((a[k] - b[k]).abs().max()) for k in a)
    assert moved > 1e-3 and worst < 1e-5, (moved, worst)
    record = json.loads((tmp_path / "two.json").read_text(encoding="utf-8"))
    assert record["world_size"] == 2
