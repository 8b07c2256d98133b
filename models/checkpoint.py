"""One file per Adaptive-WAM: a `.safetensors` file with the config JSON in its metadata.

Metadata: {"format": "adaptive-wam-checkpoint", "version": "1", "config": AWAMConfig.to_json()}.
Tensors: the model's state dict (prefixes backbone., image_encoder., text_encoder., heads.N., scorer.).
Loading never unpickles: the header is JSON, the tensors raw bytes. A checkpoint is untrusted input;
every refusal raises CheckpointError naming the file and the problem.
"""
from __future__ import annotations

import json
import os
from pathlib import Path

import torch

from models.awam import AdaptiveWAM
from models.config import AWAMConfig

FORMAT = "adaptive-wam-checkpoint"
VERSION = "1"
MAX_LISTED = 5


class CheckpointError(ValueError):
    """A checkpoint file that cannot be loaded, with the file and the reason in the message."""


def save_checkpoint(model: AdaptiveWAM, path: str | os.PathLike) -> Path:
    """Write config + all weights (float tensors as they are; contiguous copies, no shared storage)."""
    from safetensors.torch import save_file
    path = Path(path)
    tensors = {k: v.detach().to("cpu").contiguous().clone() for k, v in model.state_dict().items()}
    metadata = {"format": FORMAT, "version": VERSION, "config": model.cfg.to_json()}
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".partial")
    save_file(tensors, str(tmp), metadata=metadata)
    os.replace(tmp, path)
    return path


def _listing(names) -> str:
    names = sorted(names)
    more = f" and {len(names) - MAX_LISTED} more" if len(names) > MAX_LISTED else ""
    return ", ".join(names[:MAX_LISTED]) + more


def read_header(path: str | os.PathLike) -> tuple[AWAMConfig, dict[str, tuple[tuple[int, ...], str]]]:
    """Validate the metadata and return (config, {key: (shape, dtype name)}) without reading weights."""
    from safetensors import safe_open
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint file")
    try:
        with safe_open(str(path), framework="pt") as f:
            metadata = f.metadata() or {}
            table = {}
            for key in f.keys():
                sl = f.get_slice(key)
                table[key] = (tuple(int(n) for n in sl.get_shape()), str(sl.get_dtype()))
    except Exception as exc:  # safetensors raises its own error types for broken headers
        raise CheckpointError(f"{path}: not a readable safetensors file ({exc})") from None
    if metadata.get("format") != FORMAT:
        raise CheckpointError(f"{path}: metadata format is {metadata.get('format')!r}, expected {FORMAT!r}")
    if metadata.get("version") != VERSION:
        raise CheckpointError(f"{path}: checkpoint version {metadata.get('version')!r} is not supported "
                              f"(this code reads version {VERSION!r})")
    try:
        cfg = AWAMConfig.from_dict(json.loads(metadata.get("config", "")))
    except (ValueError, TypeError) as exc:
        raise CheckpointError(f"{path}: invalid config in metadata: {exc}") from None
    return cfg, table


_DTYPE_NAMES = {torch.float32: "F32", torch.float16: "F16", torch.bfloat16: "BF16", torch.float64: "F64",
                torch.int64: "I64", torch.int32: "I32", torch.uint8: "U8", torch.bool: "BOOL"}


def check_table(path, expected: dict[str, torch.Tensor], table: dict[str, tuple[tuple[int, ...], str]]) -> None:
    """Refuse missing / unexpected keys and shape or dtype mismatches against the model built from the config."""
    missing = set(expected) - set(table)
    unexpected = set(table) - set(expected)
    if missing:
        raise CheckpointError(f"{path}: {len(missing)} missing tensor(s): {_listing(missing)}")
    if unexpected:
        raise CheckpointError(f"{path}: {len(unexpected)} unexpected tensor(s): {_listing(unexpected)}")
    for key, ref in expected.items():
        shape, dtype = table[key]
        if shape != tuple(ref.shape):
            raise CheckpointError(f"{path}: tensor '{key}' has shape {list(shape)}, expected {list(ref.shape)}")
        want = _DTYPE_NAMES.get(ref.dtype, str(ref.dtype))
        if dtype != want:
            raise CheckpointError(f"{path}: tensor '{key}' has dtype {dtype}, expected {want}")


def load_checkpoint(path: str | os.PathLike, device: str | torch.device = "cpu") -> AdaptiveWAM:
    """Build the model from the file's config and load every weight (strict), in eval mode."""
    from safetensors.torch import load_file
    path = Path(path)
    cfg, table = read_header(path)
    model = AdaptiveWAM(cfg)
    check_table(path, model.state_dict(), table)
    try:
        tensors = load_file(str(path), device=str(device))
    except Exception as exc:
        raise CheckpointError(f"{path}: cannot read tensor data ({exc})") from None
    bad = [k for k, v in tensors.items() if v.is_floating_point() and not bool(torch.isfinite(v).all())]
    if bad:
        raise CheckpointError(f"{path}: non-finite values in {len(bad)} tensor(s): {_listing(bad)}")
    model.load_state_dict(tensors, strict=True)
    return model.to(device).eval()
