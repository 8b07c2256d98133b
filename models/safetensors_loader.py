"""Read (and write, for tests and training) the official sharded safetensors layout of a Wan2.2 DiT.

Layout: a directory with `diffusion_pytorch_model.safetensors.index.json`
    {"metadata": {"total_size": <bytes>}, "weight_map": {"<key>": "<shard file name>", ...}}
and the shard files beside it (or a single `diffusion_pytorch_model.safetensors` without an index).
Everything read is untrusted: the index schema, shard paths (must stay inside the directory), the key sets
(every listed key in its shard, no key in two shards, no unlisted key) and the dtypes are checked, and
every error names the file and the problem. Nothing is unpickled.
"""
from __future__ import annotations

import json
from pathlib import Path, PurePosixPath

import torch
import torch.nn as nn
from safetensors import safe_open
from safetensors.torch import save_file

INDEX_NAME = "diffusion_pytorch_model.safetensors.index.json"
SINGLE_NAME = "diffusion_pytorch_model.safetensors"
ALLOWED_DTYPES = (torch.float32, torch.float16, torch.bfloat16)
MAX_INDEX_BYTES = 64 * 1024 * 1024


class CheckpointError(ValueError):
    """A checkpoint file or directory that cannot be used as it is; the message names file and problem."""


def _shard_path(directory: Path, name, index_path: Path) -> Path:
    if not isinstance(name, str) or not name or "\\" in name or "\x00" in name:
        raise CheckpointError(f"{index_path}: shard name {name!r} is not a plain file name")
    pure = PurePosixPath(name)
    if pure.is_absolute() or ".." in pure.parts or Path(name).is_absolute():
        raise CheckpointError(f"{index_path}: shard path {name!r} leaves the checkpoint directory")
    path = (directory / pure).resolve()
    if not path.is_relative_to(directory.resolve()):
        raise CheckpointError(f"{index_path}: shard path {name!r} resolves outside {directory}")
    if not path.is_file():
        raise CheckpointError(f"{index_path}: shard {name!r} does not exist in {directory}")
    return path


def read_json_file(path: Path, max_bytes: int, what: str = "file"):
    """The parsed JSON of a small untrusted file; CheckpointError naming it when too large or not JSON."""
    if path.stat().st_size > max_bytes:
        raise CheckpointError(f"{path}: {what} larger than {max_bytes} bytes")
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as error:
        raise CheckpointError(f"{path}: not valid JSON ({error})") from None


def read_index(directory: Path) -> tuple[dict[str, str], int | None]:
    """weight_map {key: shard name} and metadata.total_size (None if absent) of a validated index."""
    index_path = directory / INDEX_NAME
    index = read_json_file(index_path, MAX_INDEX_BYTES, "index")
    if not isinstance(index, dict) or not isinstance(index.get("weight_map"), dict):
        raise CheckpointError(f"{index_path}: expected an object with a 'weight_map' object")
    unknown = sorted(set(index) - {"metadata", "weight_map"})
    if unknown:
        raise CheckpointError(f"{index_path}: unknown top-level field(s) {unknown}")
    weight_map = index["weight_map"]
    if not weight_map:
        raise CheckpointError(f"{index_path}: weight_map is empty")
    for key, shard in weight_map.items():
        if not isinstance(shard, str):
            raise CheckpointError(f"{index_path}: weight_map['{key}'] is not a file name")
    metadata = index.get("metadata", {})
    if not isinstance(metadata, dict):
        raise CheckpointError(f"{index_path}: 'metadata' must be an object")
    total = metadata.get("total_size")
    if total is not None and (isinstance(total, bool) or not isinstance(total, int) or total < 0):
        raise CheckpointError(f"{index_path}: metadata.total_size must be a non-negative integer")
    return weight_map, total


def _read_shard(path: Path, expected: set[str] | None) -> dict[str, torch.Tensor]:
    try:
        with safe_open(str(path), framework="pt") as shard:
            keys = set(shard.keys())
            if expected is not None:
                missing, extra = sorted(expected - keys), sorted(keys - expected)
                if missing:
                    raise CheckpointError(f"{path}: lacks {len(missing)} key(s) the index assigns to it, "
                                          f"e.g. {missing[:5]}")
                if extra:
                    raise CheckpointError(f"{path}: holds {len(extra)} key(s) the index does not assign to it, "
                                          f"e.g. {extra[:5]}")
            tensors = {key: shard.get_tensor(key) for key in sorted(keys)}
    except CheckpointError:
        raise
    except Exception as error:  # safetensors raises its own error types for corrupt headers/offsets
        raise CheckpointError(f"{path}: not a readable safetensors file ({error})") from None
    for key, tensor in tensors.items():
        if tensor.dtype not in ALLOWED_DTYPES:
            raise CheckpointError(f"{path}: tensor '{key}' has dtype {tensor.dtype}, expected one of "
                                  f"{[str(d) for d in ALLOWED_DTYPES]}")
    return tensors


def load_sharded_state_dict(directory) -> dict[str, torch.Tensor]:
    """All tensors of a checkpoint directory (index + shards, or one single file), validated; CPU tensors."""
    directory = Path(directory)
    if not directory.is_dir():
        raise CheckpointError(f"{directory}: not a directory")
    if not (directory / INDEX_NAME).is_file():
        single = directory / SINGLE_NAME
        if single.is_file():
            if not single.resolve().is_relative_to(directory.resolve()):
                raise CheckpointError(f"{single}: resolves outside {directory}")
            return _read_shard(single, None)
        raise CheckpointError(f"{directory}: neither {INDEX_NAME} nor {SINGLE_NAME} found")
    index_path = directory / INDEX_NAME
    weight_map, total_size = read_index(directory)
    by_shard: dict[str, set[str]] = {}
    for key, shard in weight_map.items():
        by_shard.setdefault(shard, set()).add(key)
    paths = {shard: _shard_path(directory, shard, index_path) for shard in by_shard}
    if len(set(paths.values())) != len(paths):
        raise CheckpointError(f"{index_path}: two shard names refer to the same file")
    state: dict[str, torch.Tensor] = {}
    for shard in sorted(by_shard):
        tensors = _read_shard(paths[shard], by_shard[shard])
        duplicate = sorted(set(tensors) & set(state))
        if duplicate:  # cannot happen with a consistent weight_map; kept as a guard
            raise CheckpointError(f"{paths[shard]}: key(s) {duplicate[:5]} also stored in another shard")
        state.update(tensors)
    if total_size is not None:
        actual = sum(t.numel() * t.element_size() for t in state.values())
        if actual != total_size:
            raise CheckpointError(f"{index_path}: metadata.total_size {total_size} != {actual} bytes of tensors")
    return state


def save_sharded_state_dict(state_dict: dict[str, torch.Tensor], directory, max_shard_bytes: int) -> list[str]:
    """Write state_dict in the official layout, keys in order, a new shard when one would pass
    max_shard_bytes; returns the shard file names. Used for tests and for exporting trained weights."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    groups: list[list[str]] = [[]]
    size = 0
    for key, tensor in state_dict.items():
        nbytes = tensor.numel() * tensor.element_size()
        if groups[-1] and size + nbytes > max_shard_bytes:
            groups.append([])
            size = 0
        groups[-1].append(key)
        size += nbytes
    names = [f"diffusion_pytorch_model-{i + 1:05d}-of-{len(groups):05d}.safetensors" for i in range(len(groups))]
    weight_map = {}
    for name, keys in zip(names, groups):
        save_file({k: state_dict[k].detach().contiguous().cpu() for k in keys}, str(directory / name))
        weight_map.update({k: name for k in keys})
    total = sum(t.numel() * t.element_size() for t in state_dict.values())
    (directory / INDEX_NAME).write_text(json.dumps({"metadata": {"total_size": total}, "weight_map": weight_map},
                                                   indent=2), encoding="utf-8")
    return names


def check_state_dict(module: nn.Module, state_dict: dict[str, torch.Tensor], source: str = "checkpoint") -> None:
    """Raise CheckpointError listing missing keys, unexpected keys and shape mismatches (if any)."""
    expected = module.state_dict()
    missing = [k for k in expected if k not in state_dict]
    unexpected = [k for k in state_dict if k not in expected]
    mismatched = [f"{k}: {tuple(state_dict[k].shape)} in {source}, {tuple(v.shape)} in model"
                  for k, v in expected.items() if k in state_dict and tuple(state_dict[k].shape) != tuple(v.shape)]
    problems = []
    for label, items in (("missing", missing), ("unexpected", unexpected), ("shape mismatch", mismatched)):
        if items:
            shown = "\n    ".join(items[:10]) + (f"\n    ... and {len(items) - 10} more" if len(items) > 10 else "")
            problems.append(f"  {len(items)} {label}:\n    {shown}")
    if problems:
        raise CheckpointError(f"{source} does not fit {type(module).__name__}:\n" + "\n".join(problems))


def load_official_pth(path, expected: dict[str, torch.Tensor], *, mmap: bool = False) -> dict[str, torch.Tensor]:
    """An official `.pth` state dict (Wan2.2_VAE.pth, the umT5 encoder) read with weights_only=True, its
    keys and shapes strictly equal to `expected` (a module's state_dict, meta tensors are fine). Raises
    CheckpointError naming the file and the first missing / unexpected key or the mismatched shape."""
    state = torch.load(path, map_location="cpu", weights_only=True, mmap=mmap)
    if not isinstance(state, dict):
        raise CheckpointError(f"{path}: expected a state dict, got {type(state).__name__}")
    missing = [k for k in expected if k not in state]
    unexpected = [k for k in state if k not in expected]
    if missing or unexpected:
        raise CheckpointError(f"{path}: first missing key {missing[:1]}, first unexpected key {unexpected[:1]} "
                              f"({len(missing)} missing, {len(unexpected)} unexpected)")
    for key, tensor in state.items():
        if tuple(tensor.shape) != tuple(expected[key].shape):
            raise CheckpointError(f"{path}: {key} has shape {tuple(tensor.shape)}, "
                                  f"expected {tuple(expected[key].shape)}")
    return state


def load_into(module: nn.Module, state_dict: dict[str, torch.Tensor], source: str = "checkpoint",
              assign: bool = False) -> nn.Module:
    """Strictly load state_dict into module after `check_state_dict`; assign=True for meta-built modules."""
    check_state_dict(module, state_dict, source)
    module.load_state_dict(state_dict, strict=True, assign=assign)
    return module


class ShardedReader:
    """Memory-mapped, lazy view of a checkpoint directory (index + shards, or one single file).

    Opening validates what `load_sharded_state_dict` validates except the tensor bytes: the index schema,
    the shard paths, that every shard holds exactly the keys the index assigns to it, the dtypes, and
    metadata.total_size against the shard headers. No tensor is read until `get(key)`, which maps its
    shard, reads that one tensor and unmaps it again (a handle kept open for the whole export left every
    page read so far resident as file-backed RSS: 4.7 GiB by the middle of the real-size export).
    """

    def __init__(self, directory):
        self.directory = Path(directory)
        if not self.directory.is_dir():
            raise CheckpointError(f"{self.directory}: not a directory")
        self._where: dict[str, Path] = {}
        self._meta: dict[str, tuple[tuple[int, ...], torch.dtype]] = {}
        index_path = self.directory / INDEX_NAME
        if index_path.is_file():
            weight_map, total_size = read_index(self.directory)
            by_shard: dict[str, set[str]] = {}
            for key, shard in weight_map.items():
                by_shard.setdefault(shard, set()).add(key)
            paths = {shard: _shard_path(self.directory, shard, index_path) for shard in by_shard}
            if len(set(paths.values())) != len(paths):
                raise CheckpointError(f"{index_path}: two shard names refer to the same file")
            for shard in sorted(by_shard):
                self._open(paths[shard], by_shard[shard])
            self.index_path = index_path
        else:
            single = self.directory / SINGLE_NAME
            if not single.is_file():
                raise CheckpointError(f"{self.directory}: neither {INDEX_NAME} nor {SINGLE_NAME} found")
            if not single.resolve().is_relative_to(self.directory.resolve()):
                raise CheckpointError(f"{single}: resolves outside {self.directory}")
            self._open(single, None)
            total_size, self.index_path = None, single
        if total_size is not None:
            actual = sum(self.nbytes(k) for k in self._where)
            if actual != total_size:
                raise CheckpointError(f"{index_path}: metadata.total_size {total_size} != {actual} bytes of tensors")

    def _open(self, path: Path, expected: set[str] | None) -> None:
        try:
            handle = safe_open(str(path), framework="pt")
            keys = set(handle.keys())
        except Exception as error:  # safetensors raises its own error types for corrupt headers
            raise CheckpointError(f"{path}: not a readable safetensors file ({error})") from None
        if expected is not None:
            missing, extra = sorted(expected - keys), sorted(keys - expected)
            if missing:
                raise CheckpointError(f"{path}: lacks {len(missing)} key(s) the index assigns to it, e.g. {missing[:5]}")
            if extra:
                raise CheckpointError(f"{path}: holds {len(extra)} key(s) the index does not assign to it, "
                                      f"e.g. {extra[:5]}")
        for key in keys:
            piece = handle.get_slice(key)
            dtype = _SAFETENSORS_DTYPES.get(piece.get_dtype())
            if dtype not in ALLOWED_DTYPES:
                raise CheckpointError(f"{path}: tensor '{key}' has dtype {piece.get_dtype()}, "
                                      f"expected one of {[str(d) for d in ALLOWED_DTYPES]}")
            self._where[key] = path
            self._meta[key] = (tuple(int(n) for n in piece.get_shape()), dtype)
        del handle

    def __enter__(self) -> "ShardedReader":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        """Nothing stays open between reads; kept for the context-manager protocol."""

    def keys(self) -> list[str]:
        return list(self._where)

    def file_of(self, key: str) -> Path:
        return self._where[key]

    def shape(self, key: str) -> tuple[int, ...]:
        return self._meta[key][0]

    def dtype(self, key: str) -> torch.dtype:
        return self._meta[key][1]

    def nbytes(self, key: str) -> int:
        count = 1
        for n in self.shape(key):
            count *= n
        return count * torch.empty((), dtype=self.dtype(key)).element_size()

    def get(self, key: str) -> torch.Tensor:
        """One tensor, read from its shard (a CPU tensor of the stored dtype that owns its memory)."""
        path = self._where[key]
        try:
            with safe_open(str(path), framework="pt") as shard:
                return shard.get_tensor(key).clone()
        except Exception as error:
            raise CheckpointError(f"{self._where[key]}: cannot read tensor '{key}' ({error})") from None


_SAFETENSORS_DTYPES = {"F32": torch.float32, "F16": torch.float16, "BF16": torch.bfloat16, "F64": torch.float64,
                       "I64": torch.int64, "I32": torch.int32, "I16": torch.int16, "I8": torch.int8,
                       "U8": torch.uint8, "BOOL": torch.bool}
