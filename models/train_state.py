"""Resume points and training records of the pre-training stages (`awam train --stage autoencoder|video`).

Resume point (`<checkpoint>.state.pt`, format "adaptive-wam-train-state" version 1, docs/training.md): a
torch.save'd dict of plain types and tensors only, read back with `torch.load(weights_only=True)` (never
unpickles code): stage, the stage config as a dict, step, the trainable tensors, the optimizer state, the
torch generator state (noise, caption dropout), the numpy bit-generator state (batch order) and the loss
log so far. A run started again with the same command and config continues from it; another config is
refused (TrainStateError) rather than mixed.

Training record (`--record`, default `<checkpoint>.json`): a JSON list, one object per finished run,
appended (an existing file is read and kept).
"""
from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import numpy as np
import torch

STATE_FORMAT = "adaptive-wam-train-state"
STATE_VERSION = 1


class TrainStateError(ValueError):
    """A resume point or record that cannot be used (names the file and the field)."""


def state_path(checkpoint: str | os.PathLike) -> Path:
    return Path(str(checkpoint) + ".state.pt")


def save_state(path: Path, *, stage: str, config: dict, step: int, model_state: dict, optimizer,
               generator: torch.Generator, rng: np.random.Generator | None, log: list) -> None:
    """Write the resume point atomically (a kill during the write leaves the previous one). rng None: the
    stage draws nothing with numpy after its start (its `numpy_rng` is stored as null)."""
    payload = {"format": STATE_FORMAT, "version": STATE_VERSION, "stage": stage, "config": json.dumps(config),
               "step": int(step), "model": {k: v.detach().cpu().clone() for k, v in model_state.items()},
               "optimizer": optimizer.state_dict(), "torch_rng": generator.get_state(),
               "numpy_rng": json.dumps(rng.bit_generator.state if rng is not None else None), "log": json.dumps(log)}
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".partial")
    torch.save(payload, tmp)
    os.replace(tmp, path)


class OptimizerGroup:
    """Several optimizers saved and restored as one (a resume point holds one optimizer state)."""

    def __init__(self, **optimizers):
        self.optimizers = optimizers

    def state_dict(self) -> dict:
        return {name: opt.state_dict() for name, opt in self.optimizers.items()}

    def load_state_dict(self, state: dict) -> None:
        for name, opt in self.optimizers.items():
            opt.load_state_dict(state[name])


def restore(resume: dict, state_file, params: dict, optimizer, generator: torch.Generator) -> tuple[int, list]:
    """Put a `load_state` result back: the tensors `params` ({name: Parameter}), the optimizer state and the
    generator state. Returns (steps done, log). A resume point lacking one of params is refused."""
    missing = sorted(set(params) - set(resume["model"]))
    if missing:
        raise TrainStateError(f"{state_file}: resume point lacks {len(missing)} tensor(s), e.g. {missing[0]}")
    with torch.no_grad():
        for name, p in params.items():
            p.copy_(resume["model"][name])
    optimizer.load_state_dict(resume["optimizer"])
    generator.set_state(resume["torch_rng"])
    return resume["step"], resume["log"]


def load_state(path: Path, *, stage: str, config: dict) -> dict | None:
    """The resume point at `path` for this stage and config, or None when there is none.

    Returns {"step", "model", "optimizer", "torch_rng", "numpy_rng" (dict), "log" (list)}."""
    if not path.is_file():
        return None
    try:
        payload = torch.load(path, weights_only=True, map_location="cpu")
    except Exception as exc:  # noqa: BLE001 - unreadable or not a weights-only file
        raise TrainStateError(f"{path}: not a readable resume point ({exc})") from None
    if not isinstance(payload, dict) or payload.get("format") != STATE_FORMAT:
        raise TrainStateError(f"{path}: format is {payload.get('format') if isinstance(payload, dict) else None!r}, "
                              f"expected {STATE_FORMAT!r}")
    if payload.get("version") != STATE_VERSION:
        raise TrainStateError(f"{path}: version {payload.get('version')!r}, this code reads {STATE_VERSION}")
    if payload.get("stage") != stage:
        raise TrainStateError(f"{path}: stage is {payload.get('stage')!r}, this run is {stage!r}")
    saved = json.loads(payload["config"])
    if saved != json.loads(json.dumps(config)):
        diff = sorted(k for k in set(saved) | set(config) if saved.get(k) != config.get(k))
        raise TrainStateError(f"{path}: saved with another config (field(s) {diff}: "
                              f"{[saved.get(k) for k in diff]} != {[config.get(k) for k in diff]}); "
                              f"delete it to start over")
    return {"step": int(payload["step"]), "model": payload["model"], "optimizer": payload["optimizer"],
            "torch_rng": payload["torch_rng"], "numpy_rng": json.loads(payload["numpy_rng"]),
            "log": json.loads(payload["log"])}


def append_record(path: Path, record: dict) -> None:
    """Append `record` to the JSON list at `path` (created when missing; a single object is kept as item 0)."""
    runs = []
    if path.is_file():
        try:
            existing = json.loads(path.read_text(encoding="utf-8"))
        except json.JSONDecodeError as exc:
            raise TrainStateError(f"{path}: existing record is not valid JSON ({exc})") from None
        runs = existing if isinstance(existing, list) else [existing]
    runs.append(record)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".partial")
    tmp.write_text(json.dumps(runs, indent=1) + "\n", encoding="utf-8")
    os.replace(tmp, path)


def command_line() -> str:
    argv = sys.argv[1:] if sys.argv[1:2] == ["train"] else sys.argv
    return "awam " + " ".join(argv) if argv and argv[0] == "train" else " ".join(sys.argv)


def progress_bar(total: int, initial: int, label: str):
    """tqdm on stderr with the loss in the postfix (the caller calls .update / .set_postfix)."""
    from tqdm import tqdm

    return tqdm(total=total, initial=initial, desc=label, unit="step", dynamic_ncols=True, mininterval=2.0,
                file=sys.stderr)


def run_loop(*, stage: str, config: dict, steps: int, params: dict, optimizer, lr_fn, loss_fn, seed: int,
             state_file: Path | None, save_every: int = 100, grad_clip: float | None = 1.0, log_every: int = 10,
             stop_after: int | None = None, stop_file: Path | None = None,
             show_progress: bool = True) -> tuple[list, int]:
    """The one training loop of the pre-training stages, resumable at any multiple of save_every.

    params: {name: Parameter} of the trainable tensors (saved in the resume point); lr_fn(step) -> lr (times
    a param group's "lr_scale" where it has one), or a list of one lr per param group;
    loss_fn(step, rng, generator) -> (loss tensor, info dict) draws its batch with the numpy `rng` and its
    noise with the torch `generator` only, so (seed, resume point) fixes every draw. A resume point at
    `state_file` with this stage and config is continued; stop_after ends this call after that many total
    steps, and so does the appearance of `stop_file` (checked before every step; the resume point is
    written where the call ends). Returns (loss log [{"step", "loss", ...}], steps done).
    """
    generator = torch.Generator().manual_seed(int(seed))
    rng = np.random.default_rng(int(seed))
    start, log = 0, []
    resume = load_state(state_file, stage=stage, config=config) if state_file is not None else None
    if resume is not None:
        start, log = restore(resume, state_file, params, optimizer, generator)
        rng.bit_generator.state = resume["numpy_rng"]
    end = steps if stop_after is None else min(steps, int(stop_after))

    def save(step: int) -> None:
        if state_file is not None:
            save_state(state_file, stage=stage, config=config, step=step, model_state=params,
                       optimizer=optimizer, generator=generator, rng=rng, log=log)

    bar = progress_bar(steps, start, f"train {stage}") if show_progress else None
    window, infos = [], []
    done = start
    try:
        for step in range(start, end):
            if stop_file is not None and Path(stop_file).exists():
                end = step
                break
            lr = lr_fn(step)
            if isinstance(lr, (list, tuple)):  # one lr per group
                for group, group_lr in zip(optimizer.param_groups, lr, strict=True):
                    group["lr"] = group_lr
                lr = lr[0]
            else:
                for group in optimizer.param_groups:  # a group's optional "lr_scale" scales its lr
                    group["lr"] = lr * group.get("lr_scale", 1.0)
            optimizer.zero_grad(set_to_none=True)
            loss, info = loss_fn(step, rng, generator)
            loss.backward()
            if grad_clip:
                torch.nn.utils.clip_grad_norm_(list(params.values()), grad_clip)
            optimizer.step()
            done = step + 1
            window.append(float(loss.detach()))
            infos.append(info)
            if (step + 1) % log_every == 0 or step + 1 == end:
                entry = {"step": step + 1, "loss": round(float(np.mean(window)), 6), "lr": round(lr, 8)}
                for key in infos[0]:
                    entry[key] = round(float(np.mean([i[key] for i in infos])), 6)
                log.append(entry)
                window, infos = [], []
            if bar is not None:
                bar.update(1)
                bar.set_postfix(loss=f"{float(loss.detach()):.4f}", refresh=False)
            if (step + 1) % save_every == 0:
                save(step + 1)
        save(end)
    except KeyboardInterrupt:
        save(done)  # the steps whose optimizer.step() completed
        raise
    finally:
        if bar is not None:
            bar.close()
    return log, end
