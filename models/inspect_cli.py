"""`awam inspect PRESET_OR_CHECKPOINT [--state-dict COMPONENT]`: parameter counts and state-dict tables.

A preset is built on the meta device (no weight memory); a checkpoint is read from its header only and
checked against the model its config describes. With --state-dict, one `key<TAB>shape` line per tensor
of that component in state-dict order (keys without the component prefix, shapes like 3072x48x1x2x2),
the format of the reference tables in shared/reference/.
"""
from __future__ import annotations

import argparse
import sys

COMPONENTS = ("backbone", "image_encoder", "text_encoder", "heads", "scorer")


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("target", metavar="PRESET_OR_CHECKPOINT",
                        help="a preset name (tiny, wan2.2-ti2v-5b) or an Adaptive-WAM .safetensors checkpoint")
    parser.add_argument("--state-dict", choices=COMPONENTS, metavar="COMPONENT",
                        help=f"print one key<TAB>shape line per tensor of one of: {', '.join(COMPONENTS)}")


def _shape(shape) -> str:
    return "x".join(str(int(n)) for n in shape)


def _build(target: str):
    """-> (config, meta-device model, source description)."""
    import torch

    from models.awam import AdaptiveWAM
    from models.checkpoint import check_table, read_header
    from models.config import PRESETS, preset

    if target in PRESETS:
        cfg, source = preset(target), f"preset {target}"
        with torch.device("meta"):
            model = AdaptiveWAM(cfg)
        return cfg, model, source
    if target.endswith(".safetensors") or "/" in target or "\\" in target:
        cfg, table = read_header(target)
        with torch.device("meta"):
            model = AdaptiveWAM(cfg)
        check_table(target, model.state_dict(), table)
        return cfg, model, f"checkpoint {target} (preset {cfg.name})"
    raise ValueError(f"'{target}' is neither a preset ({', '.join(PRESETS)}) nor a .safetensors checkpoint path")


def run(args: argparse.Namespace) -> int:
    from models.checkpoint import CheckpointError
    try:
        cfg, model, source = _build(args.target)
    except (ValueError, CheckpointError) as exc:
        print(f"awam inspect: {exc}", file=sys.stderr)
        return 2

    if args.state_dict:
        module = getattr(model, args.state_dict)
        if module is None:
            why = model.image_encoder_missing if args.state_dict == "image_encoder" else \
                f"the text encoder '{cfg.text.kind}' is external to the model"
            print(f"awam inspect: {cfg.name} has no {args.state_dict}: {why}", file=sys.stderr)
            return 1
        out = sys.stdout
        for key, tensor in module.state_dict().items():
            out.write(f"{key}\t{_shape(tensor.shape)}\n")
        return 0

    def count(module) -> int:
        return sum(p.numel() for p in module.parameters())

    print(f"{source}")
    total = 0
    for name in COMPONENTS:
        module = getattr(model, name)
        if module is None:
            why = model.image_encoder_missing if name == "image_encoder" else f"external ({cfg.text.kind})"
            print(f"  {name:<14} not built: {why}")
            continue
        n = count(module)
        total += n
        print(f"  {name:<14} {n:>15,} parameters in {len(module.state_dict())} tensors")
        if name == "heads":
            for exit_block, head in zip(cfg.exits, module):
                print(f"    exit {exit_block:<3} {count(head):>15,}")
    print(f"  {'total':<14} {total:>15,} parameters")
    return 0
