"""`awam text-table`: encode every caption of a preset with umT5-XXL once and write a table file that
`awam export --text-table FILE` takes (export.text_table.save_table_file format).

torch is imported only inside run().
"""
from __future__ import annotations

import argparse
import sys


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--preset", default="wan2.2-ti2v-5b", help="model preset whose captions to encode")
    parser.add_argument("--t5", required=True, metavar="FILE", help="models_t5_umt5-xxl-enc-bf16.pth")
    parser.add_argument("--tokenizer", required=True, metavar="DIR",
                        help="local google/umt5-xxl tokenizer directory (with spiece.model)")
    parser.add_argument("--dtype", choices=("bf16", "fp32"), default="bf16",
                        help="encoder weights (bf16 as the file and Wan's run; fp32 needs 4x the memory)")
    parser.add_argument("--out", required=True, metavar="FILE.npz", help="table file to write")


def run(args) -> int:
    from models.config import preset

    try:
        cfg = preset(args.preset)
    except ValueError as exc:
        print(f"awam text-table: {exc}", file=sys.stderr)
        return 2
    import torch

    from export.text_table import save_table_file
    from export.umt5_table import umt5_caption_table
    from models.umt5 import UMT5Tokenizer, load_official_t5

    try:
        tokenizer = UMT5Tokenizer(args.tokenizer)
        encoder = load_official_t5(args.t5, dtype=torch.float32 if args.dtype == "fp32" else None)
        table = umt5_caption_table(cfg, encoder, tokenizer)
    except (OSError, ValueError, RuntimeError) as exc:
        print(f"awam text-table: {exc}", file=sys.stderr)
        return 2
    path = save_table_file(args.out, table)
    print(f"{path}: {len(table.captions)} captions, contexts {list(table.contexts.shape)} float32 "
          f"({table.tokenizer})")
    return 0
