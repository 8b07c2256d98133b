"""models.feature_probe and `awam train --stage probe`: features that carry the future lower the val ADE
of the ego-status MLP; features that only identify the train scenes do not."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from models.ego_mlp import EgoMLPConfig
from models.feature_probe import (LAYOUT_LANES, LAYOUT_X_M, layout_offsets, probe, probe_exits,
                                  readout_r2, road_layout)
from models.train import SceneFeatures
from tests.scene_dirs import fixture_split

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.usefixtures("torch_one_thread")


def _feats(n: int, seed: int, informative: bool) -> SceneFeatures:
    """Straight driving at 10-30 m/s; the expert drifts sideways by z metres at 4 s, z ~ N(0, 3) known only
    to the scene features (exit 0: z itself among noise channels when informative, else noise alone)."""
    g = torch.Generator().manual_seed(seed)
    v = 10 + 20 * torch.rand(n, generator=g)
    z = 3 * torch.randn(n, generator=g)
    t = torch.arange(1, 9, dtype=torch.float32) * 0.5
    expert = torch.stack([v[:, None] * t, z[:, None] * (t / 4) ** 2, torch.zeros(n, 8)], dim=-1)
    ego = torch.zeros(n, 8)
    ego[:, 1], ego[:, 4] = 1.0, v
    history = torch.stack([-v[:, None] * (1.5 - 0.5 * torch.arange(4)), torch.zeros(n, 4), torch.zeros(n, 4)],
                          dim=-1).reshape(n, 12)
    hidden = torch.randn(n, 2, 6, 16, generator=g)
    if informative:
        hidden[:, 0, :, 0] = z[:, None]
    return SceneFeatures(exit_hidden=hidden, scorer_feature=torch.zeros(n, 4), ego_status=ego, history=history,
                         expert=expert, head_noise_init=torch.zeros(n, 2, 8, 3),
                         head_noise_steps=torch.zeros(n, 2, 5, 8, 3), noise_seed=np.arange(n))


def test_informative_features_lower_the_val_ade_and_noise_features_do_not():
    cfg = EgoMLPConfig(steps=400, batch=128)
    table = probe_exits(_feats(800, 0, True), _feats(300, 1, True), [5, 9], cfg, noise=0.1)
    assert set(table) == {"ego_only", "exit 5", "exit 9"}
    ego = table["ego_only"]["val_ade_m"]
    assert table["exit 5"]["val_ade_m"] < 0.6 * ego, table  # exit 0 carries z
    assert table["exit 9"]["val_ade_m"] > 0.9 * ego, table  # exit 1 is noise
    alone = probe(_feats(800, 0, False), _feats(300, 1, False), None, None, cfg, 0.1)
    assert alone == table["ego_only"]  # the same draws: the ego-only arm does not depend on the features


def test_road_layout_reads_the_lane_centrelines_nearest_the_ego_at_each_station():
    from scenes.synthetic import straight_road_scene

    scene = straight_road_scene(lanes=((0.0, 0.0), (4.0, 0.0), (-8.0, 0.0), (12.0, 0.0), (-16.0, 0.0), (20.0, 0.0)))
    layout = road_layout(scene).reshape(len(LAYOUT_X_M), 2, LAYOUT_LANES)
    for station in layout:  # straight lanes: the same at 0, 20 and 40 m; the 4 nearest of 6, nearest first
        np.testing.assert_allclose(station[0], np.array([0.0, 4.0, -8.0, 12.0]) / 5.0)
        np.testing.assert_array_equal(station[1], 1.0)
    two = road_layout(straight_road_scene(lanes=((0.0, 0.0), (-4.0, 0.0)))).reshape(len(LAYOUT_X_M), 2, LAYOUT_LANES)
    np.testing.assert_allclose(two[:, 0], np.tile([0.0, -0.8, 0.0, 0.0], (3, 1)))  # absent lanes: 0, flagged 0
    np.testing.assert_array_equal(two[:, 1], np.tile([1.0, 1.0, 0.0, 0.0], (3, 1)))
    assert layout_offsets(torch.from_numpy(road_layout(scene))[None]).shape == (1, 3 * LAYOUT_LANES)


def test_readout_finds_a_target_one_token_carries_and_not_one_no_token_carries():
    g = torch.Generator().manual_seed(0)
    tokens = torch.randn(900, 6, 16, generator=g)
    target = torch.randn(900, 2, generator=g)
    tokens[:, 3, :2] += 4.0 * target  # one token position carries the target (R^2 at most 16 / 17)
    carried = readout_r2(tokens[:600], tokens[600:], target[:600], target[600:])
    assert carried["val_r2"] > 0.85, carried
    unrelated = torch.randn(900, 2, generator=g)
    missing = readout_r2(tokens[:600], tokens[600:], unrelated[:600], unrelated[600:])
    assert missing["val_r2"] < 0.1 and missing["train_r2"] > missing["val_r2"], missing


@pytest.mark.slow
def test_probe_stage_writes_the_table_for_every_exit(tmp_path):
    train, val = fixture_split(tmp_path, n_train=4)
    out = tmp_path / "probe.safetensors"  # like --stage eval: only the record is written, beside it
    done = subprocess.run([sys.executable, "-m", "awam", "train", "--stage", "probe", "--scenes", str(train),
                           "--val", str(val), "--out", str(out), "--ego-mlp-steps", "5", "--threads", "1"],
                          capture_output=True, text=True, cwd=ROOT, timeout=600,
                          env={"PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1", "PATH": "/usr/bin:/bin"})
    assert done.returncode == 0, done.stderr[-2000:]
    assert not out.exists()
    record = json.loads(out.with_suffix(".json").read_text(encoding="utf-8"))
    from models.config import tiny
    assert set(record["ade_m"]) == {"ego_only"} | {f"exit {b}" for b in tiny().exits}
    assert record["feature_noise"] == 1.0 and record["train_scenes"]["count"] == 4
    assert all(np.isfinite(row["val_ade_m"]) for row in record["ade_m"].values())
    assert np.isfinite(record["road_layout_oracle_ade_m"]["val_ade_m"])
    assert set(record["road_layout_readout"]) == {"camera pixels"} | {f"exit {b}" for b in tiny().exits}
    assert all(set(r) == {"alpha", "train_r2", "val_r2"} for r in record["road_layout_readout"].values())
    assert "ego state + exit 30 tokens" in done.stdout and "true road layout" in done.stdout
