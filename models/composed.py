"""A composed checkpoint: the Adaptive-WAM weights as they ship, in several files, read lazily.

Pieces (docs/contracts.md, "Composed checkpoints"):
- `dit`: the Wan2.2 DiT in the official diffusers-style layout (models/safetensors_loader.py: shards
  `diffusion_pytorch_model-0000k-of-0000n.safetensors` + `diffusion_pytorch_model.safetensors.index.json`),
  official key names (no prefix), any of fp32 / fp16 / bf16 (the release ships bf16);
- `adapter` (optional): a peft LoRA adapter over the DiT (models/peft_adapter.py), merged into the weights as they
  are read;
- `vae` (presets whose image encoder is the Wan2.2 VAE): the official `Wan2.2_VAE.pth`, a plain state
  dict read with `torch.load(weights_only=True, mmap=True)` (never a full unpickle), keys as in
  `tests/data/wan22_vae_full_state_dict.tsv` (models/wan_vae.py);
- `planner`: one .safetensors file with the exit heads (`heads.N.*`, N = exit index in cfg.exits) and the
  scorer (`scorer.*`); for presets whose image or text encoder is a local stand-in (kind `tiny-conv`,
  `tiny-transformer`) also their `image_encoder.*` / `text_encoder.*` tensors.

Opening a ComposedSource checks every piece against the key table of the model built from the config on
the meta device, before any weight is read: the first missing or unexpected key, a shape mismatch, and a
dtype outside fp32/fp16/bf16 raise CheckpointError naming the file. `tensor(key)` then reads one tensor of
the AdaptiveWAM state dict (prefixes `backbone.`, `heads.`, ...) from its memory-mapped file, merges the
LoRA delta in float32 when the key is a targeted weight, and casts to the dtype asked for.
"""
from __future__ import annotations

from pathlib import Path

import torch
from safetensors import safe_open

from models.awam import AdaptiveWAM
from models.config import AWAMConfig
from models.peft_adapter import LoraAdapter, linear_shapes
from models.safetensors_loader import CheckpointError, ShardedReader

BACKBONE_PREFIX = "backbone."
VAE_PREFIX = "image_encoder."
FLOAT_DTYPES = ("F32", "F16", "BF16")
LOCAL_IMAGE_ENCODERS = ("tiny-conv",)
LOCAL_TEXT_ENCODERS = ("tiny-transformer",)


def meta_model(cfg: AWAMConfig) -> AdaptiveWAM:
    """AdaptiveWAM(cfg) on the meta device: every shape, no storage (for key tables and streaming)."""
    with torch.device("meta"):
        return AdaptiveWAM(cfg)


def planner_prefixes(cfg: AWAMConfig) -> tuple[str, ...]:
    """State-dict prefixes the planner file must hold for this config."""
    prefixes = ["heads.", "scorer."]
    if cfg.image_encoder.kind in LOCAL_IMAGE_ENCODERS:
        prefixes.append("image_encoder.")
    if cfg.text.kind in LOCAL_TEXT_ENCODERS:
        prefixes.append("text_encoder.")
    return tuple(prefixes)


def _first_difference(path, expected: dict[str, tuple[int, ...]], keys) -> None:
    keys = set(keys)
    missing = [k for k in expected if k not in keys]
    unexpected = sorted(keys - set(expected))
    if missing:
        raise CheckpointError(f"{path}: missing key '{missing[0]}' ({len(missing)} missing in all)")
    if unexpected:
        raise CheckpointError(f"{path}: unexpected key '{unexpected[0]}' ({len(unexpected)} unexpected in all)")


class ComposedSource:
    """The validated pieces of one model; `tensor(key, dtype)` reads one state-dict tensor on demand."""

    def __init__(self, cfg: AWAMConfig, *, dit, planner, adapter=None, vae=None):
        self.cfg = cfg
        meta = meta_model(cfg)
        expected = {k: tuple(v.shape) for k, v in meta.state_dict().items()}
        self.expected = expected

        self.dit = ShardedReader(dit)
        dit_expected = {k[len(BACKBONE_PREFIX):]: s for k, s in expected.items() if k.startswith(BACKBONE_PREFIX)}
        _first_difference(self.dit.index_path, dit_expected, self.dit.keys())
        for key, shape in dit_expected.items():
            if self.dit.shape(key) != shape:
                raise CheckpointError(f"{self.dit.file_of(key)}: tensor '{key}' has shape "
                                      f"{list(self.dit.shape(key))}, expected {list(shape)}")

        self.planner_path = Path(planner)
        prefixes = planner_prefixes(cfg)
        planner_expected = {k: s for k, s in expected.items() if k.startswith(prefixes)}
        try:
            self._planner = safe_open(str(self.planner_path), framework="pt")
            planner_keys = list(self._planner.keys())
        except Exception as error:  # safetensors raises its own error types for corrupt headers
            raise CheckpointError(f"{self.planner_path}: not a readable safetensors file ({error})") from None
        _first_difference(self.planner_path, planner_expected, planner_keys)
        for key, shape in planner_expected.items():
            piece = self._planner.get_slice(key)
            got = tuple(int(n) for n in piece.get_shape())
            if got != shape:
                raise CheckpointError(f"{self.planner_path}: tensor '{key}' has shape {list(got)}, "
                                      f"expected {list(shape)}")
            if piece.get_dtype() not in FLOAT_DTYPES:
                raise CheckpointError(f"{self.planner_path}: tensor '{key}' has dtype {piece.get_dtype()}, "
                                      f"expected one of {list(FLOAT_DTYPES)}")

        self.vae_path, self._vae = None, {}
        vae_expected = {k[len(VAE_PREFIX):]: s for k, s in expected.items() if k.startswith(VAE_PREFIX)} \
            if cfg.image_encoder.kind not in LOCAL_IMAGE_ENCODERS else {}
        if vae is not None and not vae_expected:
            raise CheckpointError(f"{vae}: the config's image encoder '{cfg.image_encoder.kind}' takes no VAE file")
        if vae is not None:
            self.vae_path = Path(vae)
            try:
                state = torch.load(str(self.vae_path), map_location="cpu", weights_only=True, mmap=True)
            except Exception as error:  # unreadable zip, or an object weights_only refuses to build
                raise CheckpointError(f"{self.vae_path}: not a weights-only torch state dict ({error})") from None
            if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
                raise CheckpointError(f"{self.vae_path}: expected a flat state dict of tensors")
            _first_difference(self.vae_path, vae_expected, state)
            for key, shape in vae_expected.items():
                if tuple(state[key].shape) != shape:
                    raise CheckpointError(f"{self.vae_path}: tensor '{key}' has shape {list(state[key].shape)}, "
                                          f"expected {list(shape)}")
                if state[key].dtype not in (torch.float32, torch.float16, torch.bfloat16):
                    raise CheckpointError(f"{self.vae_path}: tensor '{key}' has dtype {state[key].dtype}")
            self._vae = state

        self.adapter = None
        self.lora_modules: set[str] = set()
        if adapter is not None:
            self.adapter = LoraAdapter(adapter)
            self.lora_modules = self.adapter.check(linear_shapes(meta.backbone))

        covered = set(planner_expected) | {BACKBONE_PREFIX + k for k in dit_expected} | \
            {VAE_PREFIX + k for k in vae_expected if self._vae}
        self.external = sorted({k.split(".")[0] for k in set(expected) - covered})
        """Top-level components no piece provides (e.g. the VAE when --vae is not given)."""

    def release_vae(self) -> None:
        """Drop the VAE state dict (memory-mapped) once its graph is exported."""
        self._vae = {}

    def close(self) -> None:
        self.dit.close()
        self._planner, self._vae = None, {}

    def tensor(self, key: str, dtype: torch.dtype = torch.float32) -> torch.Tensor:
        """One AdaptiveWAM state-dict tensor (LoRA merged in fp32 where targeted), cast to `dtype`."""
        if key.startswith(BACKBONE_PREFIX):
            name = key[len(BACKBONE_PREFIX):]
            value = self.dit.get(name)
            module_path = name[: -len(".weight")] if name.endswith(".weight") else None
            if module_path in self.lora_modules:
                return self.adapter.merge(module_path, value, dtype)
            return value.to(dtype)
        if key.startswith(VAE_PREFIX) and self._vae:
            return self._vae[key[len(VAE_PREFIX):]].to(dtype)
        if key in self.expected and key.startswith(planner_prefixes(self.cfg)):
            return self._planner.get_tensor(key).to(dtype)
        raise CheckpointError(f"no piece of this composed checkpoint holds '{key}'")

    def load_module(self, module: torch.nn.Module, prefix: str) -> torch.nn.Module:
        """Fill `module` (meta or real) with the tensors under `prefix`, each in its parameter's dtype
        (assign=True, strict; non-persistent buffers keep their values)."""
        state = {name: self.tensor(prefix + name, value.dtype) for name, value in module.state_dict().items()}
        module.load_state_dict(state, strict=True, assign=True)
        return module
