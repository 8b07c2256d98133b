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


def _missing_reason(cfg, name: str) -> str:
    if name == "image_encoder":
        from models.awam import _build_image_encoder
        import torch
        with torch.device("meta"):
            return _build_image_encoder(cfg)[1] or ""
    return f"the text encoder '{cfg.text.kind}' is external to the model"


def run(args: argparse.Namespace) -> int:
    from models.config import PRESETS, preset

    target = args.target
    is_preset = target in PRESETS
    if not is_preset and not (target.endswith(".safetensors") or "/" in target or "\\" in target):
        print(f"awam inspect: '{target}' is neither a preset ({', '.join(PRESETS)}) nor a .safetensors "
              "checkpoint path", file=sys.stderr)
        return 2
    import torch

    from models.awam import AdaptiveWAM, build_component
    from models.checkpoint import CheckpointError, check_table, read_header

    try:
        if is_preset:
            cfg, source = preset(target), f"preset {target}"
            model = None
        else:
            cfg, table = read_header(target)
            with torch.device("meta"):
                model = AdaptiveWAM(cfg)
            check_table(target, model.state_dict(), table)
            source = f"checkpoint {target} (preset {cfg.name})"
    except (ValueError, CheckpointError) as exc:
        print(f"awam inspect: {exc}", file=sys.stderr)
        return 2

    if args.state_dict:
        if model is None:
            with torch.device("meta"):
                module = build_component(cfg, args.state_dict)
        else:
            module = getattr(model, args.state_dict)
        if module is None:
            print(f"awam inspect: {cfg.name} has no {args.state_dict}: {_missing_reason(cfg, args.state_dict)}",
                  file=sys.stderr)
            return 1
        out = sys.stdout
        for key, tensor in module.state_dict().items():
            out.write(f"{key}\t{_shape(tensor.shape)}\n")
        return 0

    if model is None:
        with torch.device("meta"):
            model = AdaptiveWAM(cfg)

    def count(module) -> int:
        return sum(p.numel() for p in module.parameters())

    print(f"{source}")
    total = 0
    for name in COMPONENTS:
        module = getattr(model, name)
        if module is None:
            print(f"  {name:<14} not built: {_missing_reason(cfg, name)}")
            continue
        n = count(module)
        total += n
        print(f"  {name:<14} {n:>15,} parameters in {len(module.state_dict())} tensors")
        if name == "heads":
            for exit_block, head in zip(cfg.exits, module):
                print(f"    exit {exit_block:<3} {count(head):>15,}")
    print(f"  {'total':<14} {total:>15,} parameters")
    return 0
