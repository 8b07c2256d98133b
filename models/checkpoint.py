"""One file per Adaptive-WAM: a `.safetensors` file with the config JSON in its metadata.

Full checkpoint. Metadata: {"format": "adaptive-wam-checkpoint", "version": "1", "config":
AWAMConfig.to_json()}. Tensors: the model's state dict (prefixes backbone., image_encoder., text_encoder.,
heads.N., scorer.).

Overlay checkpoint (the trained tensors only, on a seeded random-init base). Metadata as above plus
"base": "random-init:PRESET:SEED" (the weights AdaptiveWAM(preset) gets right after
torch.manual_seed(SEED), `random_init_model`) and "base_sha256": `state_dict_sha256` of the base tensors
the overlay does NOT replace (the frozen part it was trained on). Tensors: a subset of the state dict.
Loading rebuilds the base, refuses when its frozen part hashes differently (another torch build can draw
other random weights), checks the overlay keys, shapes and dtypes, and loads them on top.

Loading never unpickles: the header is JSON, the tensors raw bytes. A checkpoint is untrusted input;
every refusal raises CheckpointError naming the file and the problem.
"""
from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import torch

from models.awam import AdaptiveWAM
from models.config import AWAMConfig, preset

FORMAT = "adaptive-wam-checkpoint"
VERSION = "1"
MAX_LISTED = 5
RANDOM_INIT_PREFIX = "random-init:"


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


def parse_random_init(spec: str) -> tuple[str, int]:
    """'random-init:PRESET:SEED' -> (preset name, seed); ValueError naming the spec otherwise."""
    parts = spec[len(RANDOM_INIT_PREFIX):].split(":") if spec.startswith(RANDOM_INIT_PREFIX) else []
    if len(parts) != 2 or not parts[1].isdigit():
        raise ValueError(f"{spec!r}: expected random-init:PRESET:SEED, e.g. random-init:tiny:0")
    preset(parts[0])  # raises ValueError for an unknown preset
    return parts[0], int(parts[1])


def random_init_model(preset_name: str, seed: int) -> AdaptiveWAM:
    """AdaptiveWAM(preset) built right after torch.manual_seed(seed), in eval mode; the caller's RNG state
    is left untouched. The same weights as `awam export --config PRESET --random-init --seed SEED`
    (reproducible with the same torch build only)."""
    cfg = preset(preset_name)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(int(seed))
        model = AdaptiveWAM(cfg)
    return model.eval()


def state_dict_sha256(state: dict[str, torch.Tensor], keys=None) -> str:
    """sha256 over the tensors of `keys` (default all) in sorted key order: per tensor the key, its dtype,
    its shape and its raw little-endian bytes (CPU, contiguous)."""
    digest = hashlib.sha256()
    for key in sorted(state if keys is None else keys):
        tensor = state[key].detach().to("cpu").contiguous()
        digest.update(f"{key}\0{tensor.dtype}\0{list(tensor.shape)}\0".encode())
        digest.update(tensor.reshape(-1).view(torch.uint8).numpy().tobytes())
    return digest.hexdigest()


def save_overlay_checkpoint(model: AdaptiveWAM, base: str, keys, path: str | os.PathLike) -> Path:
    """Write only the tensors `keys` of `model` on top of the base `random-init:PRESET:SEED`.

    Refuses (ValueError) a base whose config differs from the model's, unknown keys, and a model whose
    other tensors differ from the rebuilt base (the overlay would not reproduce the model).
    """
    from safetensors.torch import save_file
    preset_name, seed = parse_random_init(base)
    state = model.state_dict()
    keys = sorted(set(keys))
    unknown = sorted(set(keys) - set(state))
    if unknown:
        raise ValueError(f"overlay keys not in the model: {_listing(unknown)}")
    base_model = random_init_model(preset_name, seed)
    if base_model.cfg != model.cfg:
        raise ValueError(f"base {base} has another config than the model ('{model.cfg.name}')")
    base_state = base_model.state_dict()
    frozen = sorted(set(base_state) - set(keys))
    changed = [k for k in frozen if not torch.equal(base_state[k], state[k])]
    if changed:
        raise ValueError(f"{len(changed)} tensor(s) outside the overlay differ from the base {base}: "
                         f"{_listing(changed)}")
    path = Path(path)
    tensors = {k: state[k].detach().to("cpu").contiguous().clone() for k in keys}
    metadata = {"format": FORMAT, "version": VERSION, "config": model.cfg.to_json(), "base": base,
                "base_sha256": state_dict_sha256(base_state, frozen)}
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
    cfg, table, _ = read_header_metadata(path)
    return cfg, table


def read_header_metadata(path: str | os.PathLike):
    """`read_header` plus the raw metadata dict (str -> str): (config, table, metadata)."""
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
    return cfg, table, metadata


_DTYPE_NAMES = {torch.float32: "F32", torch.float16: "F16", torch.bfloat16: "BF16", torch.float64: "F64",
                torch.int64: "I64", torch.int32: "I32", torch.uint8: "U8", torch.bool: "BOOL"}


def check_table(path, expected: dict[str, torch.Tensor], table: dict[str, tuple[tuple[int, ...], str]],
                subset: bool = False) -> None:
    """Refuse missing / unexpected keys and shape or dtype mismatches against the model built from the config.

    subset=True (overlays): the table may hold any non-empty subset of the expected keys."""
    missing = set() if subset else set(expected) - set(table)
    unexpected = set(table) - set(expected)
    if subset and not table:
        raise CheckpointError(f"{path}: overlay checkpoint holds no tensors")
    if missing:
        raise CheckpointError(f"{path}: {len(missing)} missing tensor(s): {_listing(missing)}")
    if unexpected:
        raise CheckpointError(f"{path}: {len(unexpected)} unexpected tensor(s): {_listing(unexpected)}")
    for key, ref in expected.items():
        if key not in table:
            continue
        shape, dtype = table[key]
        if shape != tuple(ref.shape):
            raise CheckpointError(f"{path}: tensor '{key}' has shape {list(shape)}, expected {list(ref.shape)}")
        want = _DTYPE_NAMES.get(ref.dtype, str(ref.dtype))
        if dtype != want:
            raise CheckpointError(f"{path}: tensor '{key}' has dtype {dtype}, expected {want}")


def _overlay_base(path: Path, cfg: AWAMConfig, table, metadata: dict) -> AdaptiveWAM:
    """The rebuilt base of an overlay checkpoint, after every header check."""
    base = metadata["base"]
    try:
        preset_name, seed = parse_random_init(base)
    except ValueError as exc:
        raise CheckpointError(f"{path}: metadata base: {exc}") from None
    model = random_init_model(preset_name, seed)
    if model.cfg != cfg:
        raise CheckpointError(f"{path}: the config in the metadata is not the config of its base {base}")
    state = model.state_dict()
    check_table(path, state, table, subset=True)
    want = metadata.get("base_sha256")
    if not isinstance(want, str) or len(want) != 64:
        raise CheckpointError(f"{path}: overlay metadata lacks a valid base_sha256")
    got = state_dict_sha256(state, set(state) - set(table))
    if got != want:
        raise CheckpointError(f"{path}: the rebuilt base {base} has sha256 {got[:16]}..., the overlay was trained "
                              f"on {want[:16]}... (another torch build draws other random weights; "
                              f"torch {torch.__version__} here)")
    return model


def load_checkpoint(path: str | os.PathLike, device: str | torch.device = "cpu") -> AdaptiveWAM:
    """Build the model from the file's config and load every weight (strict), in eval mode.

    An overlay checkpoint (metadata "base") loads its tensors onto the rebuilt, hash-checked base."""
    from safetensors.torch import load_file
    path = Path(path)
    cfg, table, metadata = read_header_metadata(path)
    if "base" in metadata:
        model = _overlay_base(path, cfg, table, metadata)
    else:
        model = AdaptiveWAM(cfg)
        check_table(path, model.state_dict(), table)
    try:
        tensors = load_file(str(path), device=str(device))
    except Exception as exc:
        raise CheckpointError(f"{path}: cannot read tensor data ({exc})") from None
    bad = [k for k, v in tensors.items() if v.is_floating_point() and not bool(torch.isfinite(v).all())]
    if bad:
        raise CheckpointError(f"{path}: non-finite values in {len(bad)} tensor(s): {_listing(bad)}")
    if "base" in metadata:
        model.load_state_dict(tensors, strict=False)
    else:
        model.load_state_dict(tensors, strict=True)
    return model.to(device).eval()


def overlay_base(path: str | os.PathLike, default: str | None) -> str | None:
    """The base spec of the overlay checkpoint at `path` ("random-init:PRESET:SEED"), or `default` for a full
    checkpoint: the base a stage continuing from `path` writes its overlay on."""
    base = read_header_metadata(path)[2].get("base")
    return base if isinstance(base, str) else default


def check_rebase(path: str | os.PathLike, preset_name: str, part: str = "head") -> str:
    """Refuse (CheckpointError), from the header and the configs alone, a rebase of the checkpoint at `path`
    onto `preset_name` that `rebase_checkpoint` would refuse; return the new base spec (the seed of the
    checkpoint's own base, 0 for a full checkpoint). `part` is what the preset may change: "head" (the
    heads' config) or "scorer.ep_form" (how the scorer reads EP; the modules are the same)."""
    import dataclasses

    if part not in REBASE_PARTS:
        raise ValueError(f"rebase part must be one of {REBASE_PARTS}, got {part!r}")
    path = Path(path)
    try:
        target = preset(preset_name)
    except ValueError as exc:  # an unknown preset, named with the known ones
        raise CheckpointError(str(exc)) from None
    if part == "scorer.ep_form" and target.scorer.ep_form == "blend":
        raise CheckpointError(f"preset '{preset_name}' reads EP as a blend of two scorers: compose it with "
                              "`awam blend --logit CKPT --ratio CKPT`, it is not refit")
    old_cfg = read_header(path)[0]
    old_base = overlay_base(path, None)
    seed = parse_random_init(old_base)[1] if old_base else 0
    if part == "head":
        same = dataclasses.replace(target, head=old_cfg.head, name=old_cfg.name)
    else:
        same = dataclasses.replace(target, name=old_cfg.name,
                                   scorer=dataclasses.replace(target.scorer, ep_form=old_cfg.scorer.ep_form))
    refuse_other_config(path, preset_name, old_cfg, same, part)
    return f"{RANDOM_INIT_PREFIX}{preset_name}:{seed}"


def refuse_other_config(path, preset_name: str, cfg: AWAMConfig, same: AWAMConfig, part: str) -> None:
    """Raise CheckpointError naming the fields where `same` (the preset's config with `part` and the name
    taken from the checkpoint's `cfg`) differs from `cfg`: the preset cannot carry the checkpoint's tensors."""
    import dataclasses

    if same != cfg:
        fields = [f.name for f in dataclasses.fields(cfg) if getattr(same, f.name) != getattr(cfg, f.name)]
        raise CheckpointError(f"{path}: preset '{preset_name}' differs from the checkpoint's config "
                              f"('{cfg.name}') in {', '.join(fields)}, not only in {part}; it cannot carry "
                              "the checkpoint's tensors")


REBASE_PARTS = ("head", "scorer.ep_form")


def rebase_checkpoint(path: str | os.PathLike, preset_name: str,
                      part: str = "head") -> tuple[AdaptiveWAM, str, list[str]]:
    """Carry the checkpoint at `path` onto the random-init base of another preset whose config differs from
    the checkpoint's in `part` (and name) only. Returns (model in eval mode, the new base spec, the carried
    keys). Refuses (CheckpointError, `check_rebase`) a preset that differs elsewhere, naming the fields,
    before anything is built.

    part "head", e.g. a tiny world model onto "tiny-road" before its heads are trained: every tensor outside
    `heads.*` is copied (the world model, a trained scorer); the heads are the new base's random init.
    part "scorer.ep_form" (`awam train --stage scorer --preset`): every tensor is copied but a blend's ratio
    branch (scorer.ratio_branch.*: the blend's logit reading is what carries on), and when the EP head's output
    changes meaning (to or from the ratio form) its output layer restarts at zero
    (`TrajectoryScorer.restart_ep_head`). A blend-form preset is refused: a blend is composed (`awam blend`)."""
    base = check_rebase(path, preset_name, part)
    old_cfg, table = read_header(path)
    dropped = "heads." if part == "head" else "scorer.ratio_branch."
    carried = sorted(k for k in table if not k.startswith(dropped))
    model = random_init_model(*parse_random_init(base))  # built only once the configs agree (a 5B preset is 20 GB)
    state = load_checkpoint(path).state_dict()
    model.load_state_dict({k: state[k] for k in carried}, strict=False)
    if (old_cfg.scorer.ep_form == "ratio") != (model.cfg.scorer.ep_form == "ratio"):
        model.scorer.restart_ep_head()
    return model.eval(), base, carried
