"""`awam keygen --out KEYS/NAME`: a new Ed25519 key pair, NAME.key (private, 0600) and NAME.pub.

Sign bundles with the private key (`awam sign B --key NAME.key`, `awam export --key NAME.key`); give the
public key to the vehicle (`--trusted-key NAME.pub`, `load_bundle(..., trusted_keys=[...])`).
"""
from __future__ import annotations

import argparse
import sys


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", required=True, metavar="PREFIX",
                        help="writes PREFIX.key (private, mode 0600) and PREFIX.pub; refuses to overwrite")


def run(args) -> int:
    from runtime.signing import SigningError, generate_key_pair

    try:
        kid = generate_key_pair(f"{args.out}.key", f"{args.out}.pub")
    except SigningError as exc:
        print(f"awam keygen: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {args.out}.key (private: keep it off the vehicle) and {args.out}.pub; key id {kid}")
    return 0
