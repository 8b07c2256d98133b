"""`awam sign BUNDLE --key PRIVATE [--release N]`: validate a bundle completely, then sign it.

Writes BUNDLE/signature.json, a detached Ed25519 signature over the canonical manifest (which binds every
file by sha256), with the key id (runtime.signing, docs/bundle.md). With --release N the manifest's
release version is set first (and manifest_sha256 recomputed). The bundle is loaded with the runtime's
own checks (graphs, hashes, semantics) before anything is signed, so a broken bundle is never blessed.
Lives in calibration/ beside the other manifest editors (the runtime package never imports calibration).
"""
from __future__ import annotations

import argparse
import sys


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("bundle", help="bundle directory")
    parser.add_argument("--key", required=True, metavar="PRIVATE", help="Ed25519 private key (PEM) from awam keygen")
    parser.add_argument("--release", type=int, default=None, metavar="N",
                        help="set manifest release.version to N (>= 0) before signing")


def sign_bundle(bundle_dir, key_path, release: int | None = None) -> dict:
    """Validate, optionally set the release, sign; returns the signature record. Raises ValueError."""
    from calibration.manifest_edit import load_manifest, save_manifest
    from runtime.bundle import load_bundle
    from runtime.signing import load_private_key, write_signature

    key = load_private_key(key_path)
    if release is not None:
        if isinstance(release, bool) or not isinstance(release, int) or release < 0:
            raise ValueError(f"--release must be an int >= 0, got {release!r}")
        manifest = load_manifest(bundle_dir)
        manifest["release"] = {"version": int(release)}
        save_manifest(bundle_dir, manifest)
    load_bundle(bundle_dir, allow_unsigned=True)  # every check but the signature, before signing
    return write_signature(bundle_dir, load_manifest(bundle_dir), key)


def run(args) -> int:
    try:
        record = sign_bundle(args.bundle, args.key, args.release)
    except ValueError as exc:  # BundleError, SigningError, ManifestError
        print(f"awam sign: {exc}", file=sys.stderr)
        return 2
    print(f"signed {args.bundle}: manifest_sha256 {record['manifest_sha256'][:16]}... with key {record['key_id'][:16]}")
    return 0
