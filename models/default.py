"""Where the committed default model lives (an overlay checkpoint on random-init:tiny:0, models/default/)."""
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
    default checkpoint. The stages after it keep their own records beside it: the decoder fine-tune the
    last entry of world-model.json, the scorer refit scorer-refit.json, the RL stage grpo.json, and the
    scorer refit with its ViT trained scorer-vit.json."""
    return Path(__file__).resolve().parent / "default" / DEFAULT_RECORD_NAME
