"""LoRA on the Wan backbone with peft: adapters on q, k, v, o of every block's self- and cross-attention.

The paper's configuration (appendix, "Shared Wan-LoRA backbone-adaptation configuration"): rank 32,
alpha 64 (alpha = 2 rank), dropout 0.05 on q, k, v, o; base Wan weights frozen. The tiny preset keeps
the ratio at rank 8, alpha 16 (`lora_config_for`). peft owns the modules, the scaling alpha / r and the
merge; we wrap it in three calls:

- `add_lora(model, rank, alpha)` injects the adapters in place (`peft.inject_adapter_in_model`); B starts
  at zero, so the model computes exactly what the base computes until it trains;
- `adapter_state_dict` / `save_adapter` write the adapter in peft's key format
  (`backbone.blocks.N.self_attn.q.lora_A.weight`, ...) to safetensors, so either side can read it;
- `merge_lora(model)` folds W + (alpha / r) B A into each base Linear (peft's merge) and drops the adapter
  modules (peft's `merge_and_unload` on a LoraModel does the same), so export and the runtime never see
  LoRA. `awam verify` then compares the merged bundle to the unmerged module (tests/test_lora.py pins the
  merged and unmerged forwards to each other).

Joint training (`lora_imitation_loss`): the backbone runs with the adapters (no cached features), the six
heads' eps losses are summed, and the video-diffusion term comes from a caller-supplied `video_loss`
(h9's flow-matching module); we do not write a video loss here.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Callable

import torch

TARGET_MODULES = r"backbone\.blocks\.\d+\.(self_attn|cross_attn)\.(q|k|v|o)"
"""peft regex target: full-name match of every block's attention projections."""
PAPER_RANK, PAPER_ALPHA, PAPER_DROPOUT = 32, 64, 0.05
ADAPTER_FORMAT = "adaptive-wam-lora-adapter"


def lora_config_for(preset_name: str) -> tuple[int, int, float]:
    """(rank, alpha, dropout): the paper's 32 / 64 / 0.05 for the real preset; 8 / 16 / 0.05 (same ratio)
    for the 128-wide tiny backbone."""
    if preset_name == "tiny":
        return 8, 16, PAPER_DROPOUT
    return PAPER_RANK, PAPER_ALPHA, PAPER_DROPOUT


def add_lora(model, rank: int, alpha: int, dropout: float = 0.0):
    """Inject LoRA adapters in place into `model` (an AdaptiveWAM); returns the model. Only the adapter
    parameters are left trainable in the backbone."""
    from peft import LoraConfig, inject_adapter_in_model

    config = LoraConfig(r=rank, lora_alpha=alpha, lora_dropout=dropout, target_modules=TARGET_MODULES, bias="none")
    inject_adapter_in_model(config, model)
    for name, p in model.backbone.named_parameters():
        p.requires_grad_("lora_" in name)
    return model


def adapter_state_dict(model) -> dict[str, torch.Tensor]:
    """The adapter tensors in peft's key format (`...q.lora_A.weight`, no adapter name)."""
    from peft import get_peft_model_state_dict

    return {k: v.detach().contiguous().clone() for k, v in get_peft_model_state_dict(model).items()}


def save_adapter(model, path: str | os.PathLike, rank: int, alpha: int) -> Path:
    from safetensors.torch import save_file

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".partial")
    save_file(adapter_state_dict(model), str(tmp), metadata={"format": ADAPTER_FORMAT, "r": str(rank),
                                                             "lora_alpha": str(alpha),
                                                             "target_modules": TARGET_MODULES})
    os.replace(tmp, path)
    return path


def merge_lora(model):
    """Fold every adapter into its base Linear (W + alpha / r * B A, peft's merge) and replace the LoRA
    wrapper by the plain Linear, in place; returns the model (its state dict has the base keys again)."""
    from peft.tuners.lora import LoraLayer

    targets = [(name, module) for name, module in model.named_modules() if isinstance(module, LoraLayer)]
    for name, module in targets:
        module.merge()
        parent_name, _, child = name.rpartition(".")
        setattr(model.get_submodule(parent_name), child, module.get_base_layer())
    return model


def lora_imitation_loss(model, batch: dict, gen: torch.Generator,
                        video_loss: Callable | None = None, video_weight: float = 1.0) -> dict[str, torch.Tensor]:
    """The joint actor loss of one batch with the backbone in the graph (LoRA trains through it):
    sum over exits of the heads' eps MSE, plus video_weight * video_loss(model, state, hidden) when given.

    batch: 'tokens' [B, L, D] prologue tokens and the PrologueState fields shared by the batch ('state'),
    'ego_status' [B, 8], 'history' [B, 12], 'expert' [B, 8, 3]. Returns {'traj': ..., 'video': ...,
    'total': ...} (video absent without a video_loss).
    """
    from models.train import draw_actor_noise

    state = batch["state"]
    x, done, hidden = batch["tokens"], 0, []
    for l in model.cfg.exits:
        x = model.run_segment(state, x, done, l)
        done = l
        hidden.append(x)
    t, noise = draw_actor_noise(model, x.shape[0], gen)
    traj = sum(head.training_loss(hidden[i], batch["ego_status"], batch["history"], batch["expert"], t[i], noise[i])
               for i, head in enumerate(model.heads))
    out = {"traj": traj, "total": traj}
    if video_loss is not None:  # hook: h9's flow-matching video term on the same conditional forward
        out["video"] = video_loss(model, state, hidden)
        out["total"] = traj + video_weight * out["video"]
    return out
