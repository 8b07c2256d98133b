"""Where `awam export` may write (torch-free, so the command line refuses a bad --out before loading a model)."""
from __future__ import annotations

import json
from pathlib import Path

BUNDLE_FORMAT = "adaptive-wam-bundle"  # runtime.manifest.FORMAT


class BundleWriteError(RuntimeError):
    """The output directory cannot take a bundle (message names it and says why)."""


def check_out_dir(out_dir) -> bool:
    """True when `out_dir` holds an existing bundle (to be replaced), False when it is absent or empty;
    BundleWriteError for a file, or a non-empty directory without a bundle manifest."""
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise BundleWriteError(f"{out_dir}: exists and is not a directory")
    if not out_dir.is_dir() or not any(out_dir.iterdir()):
        return False
    try:
        manifest = json.loads((out_dir / "manifest.json").read_text(encoding="utf-8"))
        is_bundle = isinstance(manifest, dict) and manifest.get("format") == BUNDLE_FORMAT
    except (OSError, ValueError):
        is_bundle = False
    if not is_bundle:
        raise BundleWriteError(f"{out_dir}: not empty and not a bundle (no manifest.json of format "
                               f"{BUNDLE_FORMAT!r}); refusing to write into it")
    return True
