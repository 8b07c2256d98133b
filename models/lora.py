"""LoRA on the Wan backbone with peft: adapters on q, k, v, o of every block's self- and cross-attention.

The paper's configuration (appendix, "Shared Wan-LoRA backbone-adaptation configuration"): rank 32,
alpha 64 (alpha = 2 rank), dropout 0.05 on q, k, v, o; base Wan weights frozen. The tiny preset keeps
the ratio at rank 8, alpha 16 (`lora_config_for`). peft owns the modules, the scaling alpha / r and the
merge; we wrap it in a few calls:

- `add_lora(model, rank, alpha)` injects the adapters in place into `model.backbone`
  (`peft.inject_adapter_in_model`, targets by peft's list rule: every Linear named q, k, v or o, which in
  the Wan DiT are exactly the 30 x 2 attention blocks' projections); B starts at zero, so the model
  computes exactly what the base computes until it trains;
- `adapter_state_dict` gives the adapter tensors (`backbone.blocks.N.self_attn.q.lora_A.weight`, ...);
  `save_adapter_dir` writes them as a peft adapter directory (what `PeftModel.save_pretrained` writes
  for a PeftModel around the DiT: adapter_config.json + adapter_model.safetensors with keys
  `base_model.model.blocks.N.self_attn.q.lora_A.weight`; docs/training.md, "LoRA stage"), which
  `PeftModel.from_pretrained(model.backbone, DIR)`, models/peft_adapter.py (`awam export --adapter`) and
  `load_adapter` read;
- `load_adapter(model, DIR)` validates such a directory against the model (untrusted input: config,
  keys, shapes, rank, dtypes, finite values; CheckpointError naming the file and the field) and injects
  it unmerged: the PyTorch reference of `awam verify --adapter`;
- `merge_lora(model)` folds W + (alpha / r) B A into each base Linear (peft's merge) and drops the adapter
  modules, so export and the runtime never see LoRA.

Joint training (`lora_imitation_loss`, driven by models/lora_train.py): the backbone runs with the
adapters (no cached features), the six heads' losses are summed, and a caller-supplied `video_loss`
(Wan's TI2V objective in the lora stage) is added with its weight.
"""
from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from typing import Callable

import torch

LORA_TARGETS = ("k", "o", "q", "v")
"""peft target_modules (list rule: a module whose name is or ends with '.' + an entry), applied to the backbone."""
PAPER_RANK, PAPER_ALPHA, PAPER_DROPOUT = 32, 64, 0.05


def lora_config_for(preset_name: str) -> tuple[int, int, float]:
    """(rank, alpha, dropout): the paper's 32 / 64 / 0.05 for the real preset; 8 / 16 / 0.05 (same ratio)
    for a preset on the 128-wide tiny backbone (tiny, tiny-road)."""
    from models.config import preset, tiny
    try:
        tiny_backbone = preset(preset_name).backbone == tiny().backbone
    except ValueError:  # a config of its own (awam export --model-config): the paper's adapter
        tiny_backbone = False
    if tiny_backbone:
        return 8, 16, PAPER_DROPOUT
    return PAPER_RANK, PAPER_ALPHA, PAPER_DROPOUT


def add_lora(model, rank: int, alpha: float, dropout: float = 0.0, targets=LORA_TARGETS, use_rslora: bool = False):
    """Inject LoRA adapters in place into `model.backbone` (model: an AdaptiveWAM); returns the model. Only
    the adapter parameters are left trainable in the backbone. lora_A is drawn from the global torch RNG
    (peft's kaiming init): seed it for a reproducible start."""
    from peft import LoraConfig, inject_adapter_in_model

    config = LoraConfig(r=rank, lora_alpha=alpha, lora_dropout=dropout, target_modules=sorted(targets), bias="none",
                        use_rslora=use_rslora)
    inject_adapter_in_model(config, model.backbone)
    for name, p in model.backbone.named_parameters():
        p.requires_grad_("lora_" in name)
    return model


def adapter_state_dict(model) -> dict[str, torch.Tensor]:
    """The adapter tensors in peft's key format under the model's names (`backbone.blocks.N.self_attn.q
    .lora_A.weight`, no adapter name)."""
    from peft import get_peft_model_state_dict

    return {f"backbone.{k}": v.detach().contiguous().clone()
            for k, v in get_peft_model_state_dict(model.backbone).items()}


def save_adapter_dir(model, directory: str | os.PathLike, rank: int, alpha: float, dropout: float) -> Path:
    """Write the adapter as a peft adapter directory (replaced atomically when it exists)."""
    from safetensors.torch import save_file

    from models.peft_adapter import CONFIG_NAME, KEY_PREFIX, WEIGHTS_NAME, lora_adapter_config

    directory = Path(directory)
    tmp = directory.with_name(directory.name + ".partial")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    tensors = {KEY_PREFIX + k[len("backbone."):]: v for k, v in adapter_state_dict(model).items()}
    save_file(tensors, str(tmp / WEIGHTS_NAME), metadata={"format": "pt"})
    config = lora_adapter_config(rank, alpha, dropout, LORA_TARGETS)
    (tmp / CONFIG_NAME).write_text(json.dumps(config, indent=2) + "\n", encoding="utf-8")
    if directory.exists():
        shutil.rmtree(directory)
    os.replace(tmp, directory)
    return directory


def load_adapter(model, directory: str | os.PathLike):
    """Validate the peft adapter directory against `model` and inject it unmerged (in place; returns the
    model). CheckpointError (models.safetensors_loader) names the file and the problem: an unreadable or
    unsupported config, a key the backbone lacks or misses, a shape that does not match the Linear or the
    config's rank, a non-float dtype, non-finite values."""
    from peft import set_peft_model_state_dict

    from models.peft_adapter import LoraAdapter, linear_shapes
    from models.safetensors_loader import CheckpointError

    adapter = LoraAdapter(directory)
    modules = adapter.check(linear_shapes(model.backbone))
    tensors = adapter.tensors()
    bad = sorted(k for k, v in tensors.items() if not bool(torch.isfinite(v).all()))
    if bad:
        raise CheckpointError(f"{adapter.weights_path}: non-finite values in '{bad[0]}' ({len(bad)} tensor(s))")
    add_lora(model, adapter.r, adapter.alpha, 0.0, targets=sorted(modules), use_rslora=adapter.use_rslora)
    result = set_peft_model_state_dict(model.backbone, tensors)
    missing = [k for k in result.missing_keys if "lora_" in k]
    if missing or result.unexpected_keys:  # check() already matched the table; this guards peft's mapping
        raise CheckpointError(f"{adapter.weights_path}: peft did not load every tensor "
                              f"(missing {missing[:1]}, unexpected {result.unexpected_keys[:1]})")
    for p in model.parameters():
        p.requires_grad_(False)
    return model.eval()


def merge_lora(model):
    """Fold every adapter into its base Linear (W + alpha / r * B A, peft's merge) and replace the LoRA
    wrapper by the plain Linear, in place; returns the model (its state dict has the base keys again)."""
    from peft.tuners.lora import LoraLayer

    targets = [(name, module) for name, module in model.named_modules() if isinstance(module, LoraLayer)]
    for name, module in targets:
        module.merge()
        parent_name, _, child = name.rpartition(".")
        setattr(model.get_submodule(parent_name), child, module.get_base_layer())
    for attr in ("peft_config", "_hf_peft_config_loaded"):  # left by inject_adapter_in_model
        if hasattr(model.backbone, attr):
            delattr(model.backbone, attr)
    return model


def lora_imitation_loss(model, batch: dict, gen: torch.Generator, video_loss: Callable | None = None,
                        video_weight: float = 1.0, feature_noise: torch.Tensor | None = None,
                        layout_loss: Callable | None = None, layout_weight: float = 0.0) -> dict[str, torch.Tensor]:
    """The joint actor loss of one batch with the backbone in the graph (LoRA trains through it):
    sum over exits of the heads' training_loss, plus video_weight * video_loss(model, state, hidden) when
    given.

    batch: 'state' (a PrologueState whose tokens [B, L, D] and context [B, n, D] hold the batch), 'ego_status'
    [B, 8], 'history' [B, 12], 'expert' [B, 8, 3]. feature_noise [E] (optional): the std of Gaussian noise
    added to each exit's hidden state before its head (models.train.TrainConfig.feature_noise times each
    exit's feature std). Draw order from gen: models.train.draw_actor_noise, then the feature noise exit by
    exit; a head's prior reads the clean hidden state. Returns {'traj', 'exits' [E] (detached), 'video' (with
    a video_loss), 'total'}.
    """
    from models.train import draw_actor_noise, exit_hidden_states

    state = batch["state"]
    hidden = exit_hidden_states(model, state)
    t, noise = draw_actor_noise(model, state.tokens.shape[0], gen)
    inputs = hidden
    if feature_noise is not None:
        inputs = [h + float(feature_noise[i]) * torch.randn(h.shape, generator=gen) for i, h in enumerate(hidden)]
    exits = torch.stack([head.training_loss(inputs[i], batch["ego_status"], batch["history"], batch["expert"], t[i],
                                            noise[i], hidden[i]) for i, head in enumerate(model.heads)])
    traj = exits.sum()
    out = {"traj": traj, "exits": exits.detach(), "total": traj}
    if video_loss is not None:
        out["video"] = video_loss(model, state, hidden)
        out["total"] = out["total"] + video_weight * out["video"]
    if layout_loss is not None:
        out["layout"] = layout_loss(hidden)
        out["total"] = out["total"] + layout_weight * out["layout"]
    return out

