"""Where the committed default model lives (an overlay checkpoint on random-init:tiny-road-ep-blend:0,
models/default/)."""
from __future__ import annotations

from pathlib import Path

DEFAULT_CHECKPOINT_NAME = "tiny-default.safetensors"
DEFAULT_RECORD_NAME = "training.json"


def default_checkpoint_path() -> Path:
    """models/default/tiny-default.safetensors (installed as package data); load with
    models.checkpoint.load_checkpoint. Its training record is `default_record_path()`."""
    return Path(__file__).resolve().parent / "default" / DEFAULT_CHECKPOINT_NAME


def default_record_path() -> Path:
    """models/default/training.json: command, data, steps, val metrics and date of the heads stage of the
    default checkpoint (preset tiny-road, on the world model of world-model.json). The stages after it keep
    their own records beside it: the two RL runs grpo.json and grpo-2.json (400 steps each, the second from
    the first's output), the scorer refit with its ViT trained, scorer-vit.json, a ratio-form refit of that
    checkpoint, scorer-ratio.json, and the composition of the two scorers (`awam blend`), blend.json."""
    return Path(__file__).resolve().parent / "default" / DEFAULT_RECORD_NAME
