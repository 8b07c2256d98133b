"""`awam blend --logit CKPT --ratio CKPT --out CKPT`: one checkpoint whose scorer reads EP as the mean of two
scorers' readings (scorer.ep_form "blend"; models/scorer_blend.py says what comes from where). No training:
seconds. The output is an overlay on the random-init base of --preset and loads, exports and plans like any
checkpoint; beside it, OUT.json records the command, the preset and both sources with their sha256.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def configure(parser: argparse.ArgumentParser) -> None:
    from models.scorer_blend import DEFAULT_BLEND_PRESET

    parser.add_argument("--logit", metavar="CKPT", required=True,
                        help="the planner, with a logit-form scorer (e.g. models/default/tiny-default.safetensors)")
    parser.add_argument("--ratio", metavar="CKPT", required=True,
                        help="a ratio-form scorer refit of the same planner (awam train --stage scorer --preset "
                             "tiny-road-ep-ratio --init LOGIT)")
    parser.add_argument("--out", metavar="CKPT", required=True, help="the blend checkpoint to write (.safetensors)")
    parser.add_argument("--preset", metavar="NAME", default=DEFAULT_BLEND_PRESET,
                        help=f"the blend-form preset whose random-init base the output sits on (default "
                             f"{DEFAULT_BLEND_PRESET})")


def _source(path: str) -> dict:
    """A checkpoint the blend was made from: its path and the sha256 of the file."""
    from export.onnx_export import file_sha256

    return {"path": str(path), "sha256": file_sha256(Path(path))}


def run(args: argparse.Namespace) -> int:
    out = Path(args.out)
    if out.suffix != ".safetensors":
        print(f"awam blend: --out {out} must end in .safetensors", file=sys.stderr)
        return 2
    for name in ("logit", "ratio"):
        src = Path(getattr(args, name))
        if not src.is_file():
            print(f"awam blend: --{name} {src} is not a file", file=sys.stderr)
            return 2
        if src.resolve() == out.resolve():
            print(f"awam blend: --out {out} would overwrite --{name}", file=sys.stderr)
            return 2
    from models.checkpoint import CheckpointError, save_overlay_checkpoint
    from models.scorer import BLEND_RATIO_WEIGHT, count_params
    from models.scorer_blend import blend_checkpoints

    try:
        model, base, keys = blend_checkpoints(args.logit, args.ratio, args.preset)
    except (CheckpointError, ValueError) as exc:
        print(f"awam blend: {exc}", file=sys.stderr)
        return 2
    save_overlay_checkpoint(model, base, keys, out)
    branch = count_params(model.scorer.ratio_branch)
    record = {"stage": "blend", "command": "awam blend " + " ".join(sys.argv[2:]), "preset": args.preset, "base": base,
              "blend_ratio_weight": BLEND_RATIO_WEIGHT, "logit": _source(args.logit), "ratio": _source(args.ratio),
              "branch_parameters": branch, "checkpoint_bytes": out.stat().st_size}
    out.with_suffix(".json").write_text(json.dumps(record, indent=2) + "\n", encoding="utf-8")
    print(f"wrote {out} ({out.stat().st_size / 2**20:.1f} MiB, base {base}): EP = "
          f"{1 - BLEND_RATIO_WEIGHT:g} x the logit reading of {args.logit} + {BLEND_RATIO_WEIGHT:g} x the ratio "
          f"reading of {args.ratio} (its branch: {branch:,} parameters)")
    return 0
