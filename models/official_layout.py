"""Write a seeded random-init model in the files a real release ships (models/composed.py reads them).

`write_random_composed(cfg, seed, out)` writes, without ever holding the whole model:
    out/dit/diffusion_pytorch_model-0000k-of-0000n.safetensors + index   (the DiT, official keys, bf16 default)
    out/adapter/adapter_config.json + adapter_model.safetensors        (peft LoRA layout, q/k/v/o of every
                                                                        self- and cross-attention)
    out/planner.safetensors                                            (heads.*, scorer.*, local encoders)
    out/Wan2.2_VAE.pth                                                 (Wan2.2 VAE presets: the official
                                                                        state dict, torch.save, fp32)
    out/text_table.npz                                                 (umT5 presets: a precomputed caption
                                                                        table, export.text_table format)
The DiT is drawn one block at a time with `WanModel.init_weights`' rules (Xavier-uniform Linears, zero
biases, modulation N(0, 1/dim)); the LoRA A ~ U(+-1/sqrt(in)) and B ~ N(0, 0.02^2) (non-zero, so a merge is
visible; peft itself starts B at zero). For tests and for the real-size run on random weights.
"""
from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import torch
import torch.nn as nn
from safetensors.torch import save_file

from models.awam import build_component
from models.backbone import WanBackbone, WanBlock
from models.composed import meta_model, planner_prefixes
from models.config import AWAMConfig
from models.peft_adapter import CONFIG_NAME, KEY_PREFIX, WEIGHTS_NAME, linear_shapes, lora_adapter_config, targeted
from models.safetensors_loader import INDEX_NAME

LORA_TARGETS = ("q", "k", "v", "o")


def _block(cfg, seed: int, index: int) -> dict[str, torch.Tensor]:
    """Block `index` drawn directly (no default init first): Xavier-uniform Linear weights, zero biases,
    unit norm weights, zero norm biases, modulation N(0, 1/dim)."""
    gen = torch.Generator().manual_seed(seed * 1000 + index)
    with torch.device("meta"):
        block = WanBlock(cfg.backbone)
    linears = {f"{n}.weight" for n, m in block.named_modules() if isinstance(m, nn.Linear)}
    state = {}
    for key, value in block.state_dict().items():
        if key in linears:
            bound = math.sqrt(6.0 / (value.shape[0] + value.shape[1]))
            state[key] = (torch.rand(value.shape, generator=gen) * 2 - 1) * bound
        elif key == "modulation":
            state[key] = torch.randn(value.shape, generator=gen) / cfg.backbone.dim**0.5
        elif key.endswith(".bias"):
            state[key] = torch.zeros(value.shape)
        else:
            state[key] = torch.ones(value.shape)
    return state


def _non_block(cfg, seed: int) -> dict[str, torch.Tensor]:
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed * 1000 + 999)
        backbone = WanBackbone(dataclasses.replace(cfg.backbone, num_layers=0))
    return backbone.state_dict()


def write_dit_shards(cfg: AWAMConfig, seed: int, directory, dtype=torch.bfloat16,
                     max_shard_bytes: int = 2 * 1024**3) -> list[str]:
    """The DiT of `cfg` (random, seeded) in the official sharded layout; one block in memory at a time."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    meta = meta_model(cfg).backbone.state_dict()
    size = torch.empty((), dtype=dtype).element_size()
    groups, total = [[]], 0
    current = 0
    for key, value in meta.items():
        nbytes = value.numel() * size
        if groups[-1] and current + nbytes > max_shard_bytes:
            groups.append([])
            current = 0
        groups[-1].append(key)
        current += nbytes
        total += nbytes
    names = [f"diffusion_pytorch_model-{i + 1:05d}-of-{len(groups):05d}.safetensors" for i in range(len(groups))]
    cache: dict = {"id": None, "state": None}

    def value(key: str) -> torch.Tensor:
        part = key.split(".")
        block_id = int(part[1]) if part[0] == "blocks" else -1
        if cache["id"] != block_id:
            cache["id"] = block_id
            cache["state"] = _non_block(cfg, seed) if block_id < 0 else _block(cfg, seed, block_id)
        name = ".".join(part[2:]) if block_id >= 0 else key
        return cache["state"][name].to(dtype).contiguous()

    weight_map = {}
    for name, keys in zip(names, groups):
        save_file({k: value(k) for k in keys}, str(directory / name))
        weight_map.update({k: name for k in keys})
    (directory / INDEX_NAME).write_text(json.dumps({"metadata": {"total_size": total}, "weight_map": weight_map},
                                                   indent=2), encoding="utf-8")
    return names


def write_lora_adapter(cfg: AWAMConfig, seed: int, directory, rank: int = 16, alpha: float = 32.0,
                       targets=LORA_TARGETS) -> Path:
    """A peft-layout LoRA adapter over the DiT of `cfg` (random A and B, seeded)."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    gen = torch.Generator().manual_seed(seed * 1000 + 777)
    tensors = {}
    for name, (out_features, in_features) in linear_shapes(meta_model(cfg).backbone).items():
        if targeted(name, tuple(targets)):
            bound = in_features ** -0.5
            tensors[f"{KEY_PREFIX}{name}.lora_A.weight"] = (torch.rand(rank, in_features, generator=gen) * 2 - 1) * bound
            tensors[f"{KEY_PREFIX}{name}.lora_B.weight"] = torch.randn(out_features, rank, generator=gen) * 0.02
    save_file(tensors, str(directory / WEIGHTS_NAME), metadata={"format": "pt"})
    config = lora_adapter_config(rank, alpha, 0.0, targets)
    (directory / CONFIG_NAME).write_text(json.dumps(config, indent=2), encoding="utf-8")
    return directory


def write_planner_file(cfg: AWAMConfig, seed: int, path) -> Path:
    """heads.*, scorer.* (and local encoders) of a seeded random init, as one .safetensors file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tensors = {}
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed * 1000 + 555)
        for prefix in planner_prefixes(cfg):
            component = build_component(cfg, prefix[:-1])
            tensors.update({prefix + k: v.contiguous() for k, v in component.state_dict().items()})
    save_file(tensors, str(path))
    return path


def write_vae_pth(cfg: AWAMConfig, seed: int, path) -> Path:
    """A seeded random Wan2.2 VAE state dict (official keys) saved with torch.save, as Wan2.2_VAE.pth is:
    conv weights U(+-1/sqrt(fan_in)) (PyTorch's default bound), biases zero, RMS gammas one."""
    from models.wan_vae import Wan22VAE

    gen = torch.Generator().manual_seed(seed * 1000 + 333)
    with torch.device("meta"):
        vae = Wan22VAE(cfg.image_encoder)
    state = {}
    for key, value in vae.state_dict().items():
        if key.endswith(".weight") and value.dim() > 1:
            bound = (value[0].numel()) ** -0.5
            state[key] = (torch.rand(value.shape, generator=gen) * 2 - 1) * bound
        elif key.endswith(".bias"):
            state[key] = torch.zeros(value.shape)
        else:
            state[key] = torch.ones(value.shape)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save(state, path)
    return path


def write_text_table(cfg: AWAMConfig, seed: int, path, rows: int = 24) -> Path:
    """A seeded random precomputed caption table for every caption of `cfg` (contexts N(0, 0.1^2), each
    caption's rows past a seeded length zero), in export.text_table's file format."""
    import numpy as np

    from export.text_table import CaptionTable, save_table_file
    from runtime.text import all_captions

    captions = tuple(all_captions(cfg.to_dict()))
    rows = min(rows, cfg.text.n_tokens)
    rng = np.random.default_rng([seed, 444])
    contexts = (rng.standard_normal((len(captions), rows, cfg.backbone.text_dim)) * 0.1).astype(np.float32)
    lengths = rng.integers(rows // 2, rows + 1, len(captions))
    contexts[np.arange(rows)[None, :] >= lengths[:, None]] = 0.0
    return save_table_file(path, CaptionTable(captions, contexts, "random", f"random seed {seed}"))


def write_random_composed(cfg: AWAMConfig, seed: int, out, *, dit_dtype=torch.bfloat16, lora_rank: int = 16,
                          max_shard_bytes: int = 2 * 1024**3) -> dict[str, Path]:
    """All pieces of a random-init composed checkpoint under `out`; returns {'dit', 'adapter', 'planner'}
    plus 'vae' (Wan2.2 VAE presets) and 'text_table' (umT5 presets)."""
    out = Path(out)
    write_dit_shards(cfg, seed, out / "dit", dit_dtype, max_shard_bytes)
    write_lora_adapter(cfg, seed, out / "adapter", rank=lora_rank)
    write_planner_file(cfg, seed, out / "planner.safetensors")
    paths = {"dit": out / "dit", "adapter": out / "adapter", "planner": out / "planner.safetensors"}
    if cfg.image_encoder.kind == "wan2.2-vae":
        paths["vae"] = write_vae_pth(cfg, seed, out / "Wan2.2_VAE.pth")
    if cfg.text.kind == "umt5-xxl":
        paths["text_table"] = write_text_table(cfg, seed, out / "text_table.npz")
    return paths
