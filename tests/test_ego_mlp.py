"""The ego-status MLP baseline: it sees only ego_status and history, learns the speed -> distance map of
straight driving, and its file round-trips and refuses a foreign one."""
from __future__ import annotations

import pytest
import torch
from safetensors.torch import save_file

from models.ego_mlp import EgoMLPConfig, EgoStatusMLP, load_ego_mlp, save_ego_mlp, train_ego_mlp

pytestmark = pytest.mark.usefixtures("torch_one_thread")


def _straight(n: int, seed: int):
    g = torch.Generator().manual_seed(seed)
    speed = torch.rand(n, generator=g) * 25
    ego = torch.zeros(n, 8)
    ego[:, 1] = 1.0  # command straight
    ego[:, 4] = speed
    hist = torch.zeros(n, 4, 3)
    hist[:, :, 0] = -speed[:, None] * torch.tensor([1.5, 1.0, 0.5, 0.0])
    times = torch.arange(1, 9) * 0.5
    expert = torch.zeros(n, 8, 3)
    expert[:, :, 0] = speed[:, None] * times
    return ego, hist.reshape(n, 12), expert


def test_mlp_learns_constant_speed_driving_from_ego_state_alone():
    model = train_ego_mlp(*_straight(512, 0), EgoMLPConfig(hidden=64, steps=600, batch=128, lr=3e-3))
    ego, hist, expert = _straight(64, 1)
    with torch.no_grad():
        pred = model(ego, hist)
    final_error = (pred[:, -1, :2] - expert[:, -1, :2]).norm(dim=-1).mean()
    assert float(final_error) < 2.0, float(final_error)  # 0 ... 100 m final distances


def test_file_round_trip_and_refusal(tmp_path):
    model = EgoStatusMLP(32)
    path = save_ego_mlp(model, tmp_path / "ego.safetensors")
    loaded = load_ego_mlp(path)
    x, h = torch.randn(3, 8), torch.randn(3, 12)
    assert torch.equal(loaded(x, h), model.eval()(x, h))
    save_file({"w": torch.zeros(2)}, str(tmp_path / "other.safetensors"), metadata={"format": "something-else"})
    with pytest.raises(ValueError, match="other.safetensors.*format"):
        load_ego_mlp(tmp_path / "other.safetensors")
