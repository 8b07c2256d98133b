"""`awam preoptimize BUNDLE`: save onnxruntime-optimized graphs into the bundle (runtime.optimized).

Run on the target after installing or upgrading onnxruntime (the saved graphs are tied to the version
that made them; `awam export` already saves them for the exporting machine's version). Re-signs the
manifest. onnxruntime only, no torch. Exit status 0, or 2 on a bad bundle.
"""
from __future__ import annotations

import argparse
import sys
import time


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("bundle", help="bundle directory written by 'awam export'")
    parser.add_argument("--key", metavar="PRIVATE", help="re-sign the edited manifest with this Ed25519 key")
    from runtime.trust_cli import add_trust_arguments

    add_trust_arguments(parser)


def run(args: argparse.Namespace) -> int:
    from runtime.bundle import BundleError
    from runtime.optimized import OPTIMIZED_DIR, save_optimized_graphs

    start = time.monotonic()
    try:
        if args.allow_unsigned:
            from runtime.trust_cli import UNSIGNED_WARNING
            print(f"awam preoptimize: {UNSIGNED_WARNING}", file=sys.stderr)
        section = save_optimized_graphs(args.bundle, signing_key=args.key, trusted_keys=args.trusted_key,
                                        allow_unsigned=args.allow_unsigned)
    except (BundleError, OSError) as exc:
        print(f"awam preoptimize: {exc}", file=sys.stderr)
        return 2
    size = sum(g["size"] + sum(e["size"] for e in g["external_data"]) for g in section["graphs"].values())
    print(f"wrote {len(section['graphs'])} optimized graphs ({size / 2**20:.2f} MiB) into {args.bundle}/{OPTIMIZED_DIR} "
          f"with onnxruntime {section['onnxruntime']} ({section['save_level']} level; sessions load them at "
          f"{section['load_level']}) in {time.monotonic() - start:.1f} s")
    return 0
