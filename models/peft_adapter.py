"""A peft LoRA adapter directory, read without peft and merged into base weights one tensor at a time.

Layout (what `PeftModel.save_pretrained` writes, peft 0.21):
    adapter_config.json        {"peft_type": "LORA", "r": int, "lora_alpha": number, "target_modules": [...],
                                "use_rslora": bool, "use_dora": false, "bias": "none", ...}
    adapter_model.safetensors  "base_model.model.<module path>.lora_A.weight" [r, in_features] and
                               "...lora_B.weight" [out_features, r] for every targeted nn.Linear
The module path is the one of the model peft wrapped (for the DiT: the official key names, e.g.
`blocks.0.self_attn.q`). Targets follow peft's rule for a list of names (`peft.tuners.tuners_utils
.check_target_module_exists`): a module is targeted when its name equals an entry or ends with "." + entry.

Merge (peft `LoraLayer.get_delta_weight` with fan_in_fan_out False): W' = W + scale * (B @ A), scale =
lora_alpha / r (lora_alpha / sqrt(r) with use_rslora), computed in float32 and cast back to the dtype the
caller asks for; the bias is untouched (bias "none"). Anything peft could write that this merge would not
reproduce (DoRA, trained biases, rank/alpha patterns, fan_in_fan_out, modules_to_save, a regex target
string, layers_to_transform) is refused, so a merged export is exactly the unmerged adapter's function.
Every refusal is a CheckpointError naming the file and the field.
"""
from __future__ import annotations

import math
from pathlib import Path

import torch
import torch.nn as nn
from safetensors import safe_open

from models.safetensors_loader import CheckpointError, read_json_file

CONFIG_NAME = "adapter_config.json"
WEIGHTS_NAME = "adapter_model.safetensors"
KEY_PREFIX = "base_model.model."
MAX_CONFIG_BYTES = 1 << 20
_EMPTY = (None, False, [], {}, "")
_REFUSED_IF_SET = ("rank_pattern", "alpha_pattern", "layers_to_transform", "layers_pattern", "modules_to_save",
                   "fan_in_fan_out", "use_dora", "exclude_modules", "layer_replication", "trainable_token_indices",
                   "lora_bias", "target_parameters", "use_qalora", "use_bdlora", "alora_invocation_tokens",
                   "arrow_config", "kasa_config", "monteclora_config")
"""peft 0.21 config fields that change the adapted function beyond W + scale * B A (or its key layout);
init-only fields (init_lora_weights, loftq/eva/corda/lora_ga configs) are accepted."""


def targeted(name: str, targets: tuple[str, ...]) -> bool:
    """peft's list rule: name == t or name ends with '.' + t."""
    return any(name == t or name.endswith("." + t) for t in targets)


class LoraAdapter:
    """A validated peft LoRA adapter (config read, tensor table checked lazily against a model)."""

    def __init__(self, directory):
        self.directory = Path(directory)
        config_path = self.directory / CONFIG_NAME
        self.weights_path = self.directory / WEIGHTS_NAME
        for path in (config_path, self.weights_path):
            if not path.is_file() or path.is_symlink():
                raise CheckpointError(f"{path}: missing (a peft adapter directory holds {CONFIG_NAME} and "
                                      f"{WEIGHTS_NAME})")
        config = read_json_file(config_path, MAX_CONFIG_BYTES, "adapter config")
        if not isinstance(config, dict):
            raise CheckpointError(f"{config_path}: expected an object")
        self.config_path = config_path
        if config.get("peft_type") != "LORA":
            raise CheckpointError(f"{config_path}: peft_type is {config.get('peft_type')!r}, expected 'LORA'")
        r, alpha = config.get("r"), config.get("lora_alpha")
        if isinstance(r, bool) or not isinstance(r, int) or r < 1:
            raise CheckpointError(f"{config_path}: r must be a positive integer, got {r!r}")
        if isinstance(alpha, bool) or not isinstance(alpha, (int, float)) or not math.isfinite(alpha):
            raise CheckpointError(f"{config_path}: lora_alpha must be a finite number, got {alpha!r}")
        targets = config.get("target_modules")
        if not isinstance(targets, list) or not targets or not all(isinstance(t, str) and t for t in targets):
            raise CheckpointError(f"{config_path}: target_modules must be a non-empty list of module names, got "
                                  f"{targets!r} (a regex string is not supported)")
        for name in _REFUSED_IF_SET:
            if config.get(name) not in _EMPTY:
                raise CheckpointError(f"{config_path}: {name} = {config.get(name)!r} is not supported by the "
                                      f"merge (expected unset)")
        if config.get("bias", "none") != "none":
            raise CheckpointError(f"{config_path}: bias = {config.get('bias')!r}, expected 'none'")
        use_rslora = config.get("use_rslora", False)
        if not isinstance(use_rslora, bool):
            raise CheckpointError(f"{config_path}: use_rslora must be true or false, got {use_rslora!r}")
        self.r, self.alpha, self.targets = r, float(alpha), tuple(sorted(set(targets)))
        self.use_rslora = use_rslora
        self.scale = self.alpha / (math.sqrt(r) if use_rslora else r)
        try:
            self._handle = safe_open(str(self.weights_path), framework="pt")
            self._keys = set(self._handle.keys())
        except Exception as error:  # safetensors raises its own error types for corrupt headers
            raise CheckpointError(f"{self.weights_path}: not a readable safetensors file ({error})") from None

    def expected_table(self, linears: dict[str, tuple[int, int]]) -> dict[str, tuple[int, ...]]:
        """{adapter key: shape} for the targeted Linears {module path: (out_features, in_features)}."""
        table = {}
        for name, (out_features, in_features) in linears.items():
            if targeted(name, self.targets):
                table[f"{KEY_PREFIX}{name}.lora_A.weight"] = (self.r, in_features)
                table[f"{KEY_PREFIX}{name}.lora_B.weight"] = (out_features, self.r)
        return table

    def check(self, linears: dict[str, tuple[int, int]]) -> set[str]:
        """Check the tensor table against a model's Linears; returns the targeted module paths.

        Refuses a target that matches no Linear, the first missing or unexpected key, a shape mismatch and
        a non-float dtype."""
        for target in self.targets:
            if not any(targeted(name, (target,)) for name in linears):
                raise CheckpointError(f"{self.config_path}: target_modules entry {target!r} matches no Linear "
                                      f"of the model")
        table = self.expected_table(linears)
        missing = sorted(set(table) - self._keys)
        unexpected = sorted(self._keys - set(table))
        if missing:
            raise CheckpointError(f"{self.weights_path}: missing key '{missing[0]}' "
                                  f"({len(missing)} missing in all)")
        if unexpected:
            raise CheckpointError(f"{self.weights_path}: unexpected key '{unexpected[0]}' "
                                  f"({len(unexpected)} unexpected in all)")
        for key, shape in table.items():
            piece = self._handle.get_slice(key)
            got = tuple(int(n) for n in piece.get_shape())
            if got != shape:
                raise CheckpointError(f"{self.weights_path}: tensor '{key}' has shape {list(got)}, expected "
                                      f"{list(shape)} (the Linear's features and r = {self.r} of {CONFIG_NAME})")
            if piece.get_dtype() not in ("F32", "F16", "BF16"):
                raise CheckpointError(f"{self.weights_path}: tensor '{key}' has dtype {piece.get_dtype()}, "
                                      f"expected F32, F16 or BF16")
        return {key[len(KEY_PREFIX):-len(".lora_A.weight")] for key in table if key.endswith(".lora_A.weight")}

    def tensors(self) -> dict[str, torch.Tensor]:
        """Every adapter tensor as float32 under its peft key without the prefix
        (`blocks.0.self_attn.q.lora_A.weight`); call after `check`."""
        return {key[len(KEY_PREFIX):]: self._handle.get_tensor(key).float() for key in sorted(self._keys)}

    def delta(self, module_path: str) -> torch.Tensor:
        """scale * (B @ A) float32 [out, in] for one targeted Linear (its weight's key minus '.weight')."""
        a = self._handle.get_tensor(f"{KEY_PREFIX}{module_path}.lora_A.weight").float()
        b = self._handle.get_tensor(f"{KEY_PREFIX}{module_path}.lora_B.weight").float()
        return (b @ a) * self.scale

    def merge(self, module_path: str, weight: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
        """W + scale * B @ A, in float32, cast to `dtype`."""
        return (weight.float() + self.delta(module_path)).to(dtype)


def lora_adapter_config(rank: int, alpha: float, dropout: float, targets) -> dict:
    """adapter_config.json of a plain LoRA adapter as peft 0.21 writes it (the fields `LoraAdapter` reads)."""
    return {"peft_type": "LORA", "task_type": None, "r": int(rank), "lora_alpha": alpha, "lora_dropout": dropout,
            "target_modules": sorted(targets), "bias": "none", "use_rslora": False, "use_dora": False,
            "fan_in_fan_out": False, "init_lora_weights": True, "modules_to_save": None, "rank_pattern": {},
            "alpha_pattern": {}, "base_model_name_or_path": None, "inference_mode": True}


def linear_shapes(module: nn.Module, prefix: str = "") -> dict[str, tuple[int, int]]:
    """{module path: (out_features, in_features)} of every nn.Linear in `module` (meta modules work)."""
    return {prefix + name: (m.out_features, m.in_features) for name, m in module.named_modules()
            if isinstance(m, nn.Linear)}
