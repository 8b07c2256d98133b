"""peft LoRA on the backbone: zero-init adapters change nothing, the merge reproduces the unmerged model with
the base keys only, the adapter is in peft's key format, and the joint loss trains only adapters and heads
and calls the video-loss hook on the same conditional forward."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from models.checkpoint import random_init_model
from models.lora import adapter_state_dict, add_lora, lora_config_for, lora_imitation_loss, merge_lora

pytestmark = pytest.mark.usefixtures("torch_one_thread")
FIXTURES = Path(__file__).resolve().parents[1] / "scenes" / "fixtures"


def _prologue(model):
    g = torch.Generator().manual_seed(0)
    cfg = model.cfg
    z_h, z_w = cfg.camera.latent_hw
    z0 = model.encode_image(torch.rand(1, 3, cfg.camera.height, cfg.camera.width, generator=g) * 2 - 1)
    text = model.text_features(torch.randint(1, 5, (1, cfg.text.n_tokens), generator=g))
    noise = torch.randn(cfg.image_encoder.z_dim, cfg.camera.latent_frames - 1, z_h, z_w, generator=g)
    return model.prologue(None, noise, z0=z0, text_features=text)


def _hidden(model, state):
    return model.run_segment(state, state.tokens, 0, model.cfg.exits[-1])


@torch.no_grad()
def test_zero_init_adapters_leave_the_forward_unchanged_and_the_merge_reproduces_the_adapted_model():
    base = random_init_model("tiny", 0)
    state = _prologue(base)
    ref = _hidden(base, state)
    model = add_lora(random_init_model("tiny", 0), *lora_config_for("tiny")[:2])
    assert torch.equal(_hidden(model, state), ref)
    for name, p in model.named_parameters():
        if "lora_B" in name:
            p.normal_(0.0, 0.05, generator=torch.Generator().manual_seed(len(name)))
    adapted = _hidden(model, state)
    assert float((adapted - ref).abs().max()) > 1e-3
    merged = merge_lora(model)
    assert list(merged.state_dict()) == list(base.state_dict())
    assert torch.allclose(_hidden(merged, state), adapted, atol=1e-5, rtol=1e-5)


def test_adapter_keys_follow_peft_and_cover_q_k_v_o_of_every_block():
    model = add_lora(random_init_model("tiny", 0), 8, 16)
    keys = set(adapter_state_dict(model))
    blocks = model.cfg.backbone.num_layers
    assert len(keys) == blocks * 2 * 4 * 2
    assert "backbone.blocks.29.cross_attn.o.lora_B.weight" in keys
    assert all(k.endswith(("lora_A.weight", "lora_B.weight")) for k in keys)
    rank, alpha, _ = lora_config_for("wan2.2-ti2v-5b")
    assert (rank, alpha) == (32, 64) and lora_config_for("tiny")[1] / lora_config_for("tiny")[0] == alpha / rank


def test_joint_loss_trains_adapters_and_heads_only_and_calls_the_video_hook():
    model = add_lora(random_init_model("tiny", 0), 8, 16)
    for name, p in model.named_parameters():
        p.requires_grad_("lora_" in name or name.startswith("heads."))
    state = _prologue(model)
    calls = []

    def video_loss(m, st, hidden):
        calls.append(len(hidden))
        return hidden[-1].pow(2).mean()

    expert = np.zeros((1, 8, 3), np.float32)
    expert[0, :, 0] = np.arange(1, 9) * 2.5
    batch = {"state": state, "tokens": state.tokens, "ego_status": torch.zeros(1, 8),
             "history": torch.zeros(1, 12), "expert": torch.from_numpy(expert)}
    out = lora_imitation_loss(model, batch, torch.Generator().manual_seed(1), video_loss, video_weight=0.5)
    out["total"].backward()
    assert calls == [len(model.cfg.exits)]
    grads = {n for n, p in model.named_parameters() if p.grad is not None and float(p.grad.abs().sum()) > 0}
    assert any("lora_A" in n for n in grads) or any("lora_B" in n for n in grads)
    assert any(n.startswith("heads.") for n in grads)
    assert all("lora_" in n or n.startswith("heads.") for n in grads)
