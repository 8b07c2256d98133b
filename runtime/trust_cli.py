"""The trust options every bundle-reading subcommand shares (plan, verify, trace, bench, calibrate, demo).

`add_trust_arguments(parser)` adds --trusted-key PUB (repeatable), --allow-unsigned and --release-state
FILE and --memory-limit-mb; `trust_kwargs(args, prog)` turns them into load_bundle keyword arguments and says loudly on stderr
when the signature check is switched off.
"""
from __future__ import annotations

import argparse
import sys

UNSIGNED_WARNING = ("WARNING: --allow-unsigned: this bundle's signature is NOT checked; anyone who can write "
                    "the bundle decides what runs. For tests and development only.")


def add_trust_arguments(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("trust (docs/bundle.md, Signature)")
    group.add_argument("--trusted-key", action="append", default=[], metavar="PUB",
                       help="Ed25519 public key (PEM) the bundle must be signed with; repeatable")
    group.add_argument("--allow-unsigned", action="store_true",
                       help="load an unsigned bundle (tests and development only; printed loudly)")
    group.add_argument("--release-state", metavar="FILE",
                       help="last-run release file: refuse an older release, then record this one")
    group.add_argument("--memory-limit-mb", type=float, default=None, metavar="MB",
                       help="refuse a bundle whose buffers and weights exceed this (default 4096; raise it for "
                            "the real preset)")


def trust_kwargs(args: argparse.Namespace, prog: str) -> dict:
    """load_bundle keyword arguments from the parsed trust options (a warning on stderr when unsigned)."""
    if args.allow_unsigned:
        print(f"{prog}: {UNSIGNED_WARNING}", file=sys.stderr)
    limit = None
    if args.memory_limit_mb is not None:
        if not args.memory_limit_mb > 0:
            raise ValueError(f"--memory-limit-mb must be > 0, got {args.memory_limit_mb}")
        limit = int(args.memory_limit_mb * 2**20)
    return {"trusted_keys": list(args.trusted_key), "allow_unsigned": bool(args.allow_unsigned),
            "release_state": args.release_state, "memory_limit_bytes": limit}
