"""Edit a bundle's manifest.json in place and re-sign it (docs/bundle.md).

Signing and the schema check are the runtime's (`runtime.manifest.canonical_sha256`, `check_manifest`),
so what calibration writes is exactly what `runtime.bundle.load_bundle` accepts. The existing signature
is checked before any edit, so calibration never blesses a manifest someone else altered, and the
edited manifest is schema-checked before the file is replaced (atomically).
"""
from __future__ import annotations

import json
import os
from pathlib import Path

from runtime import manifest as schema


class ManifestError(ValueError):
    pass


def load_manifest(bundle_dir) -> dict:
    path = Path(bundle_dir) / "manifest.json"
    try:
        manifest = schema.parse_manifest_bytes(path.read_bytes())
    except (OSError, ValueError) as exc:
        raise ManifestError(f"{path}: cannot read the bundle manifest ({exc})") from None
    problems = schema.check_manifest(manifest)
    if problems:
        raise ManifestError(f"{path}: invalid manifest: " + "; ".join(problems[:5]))
    if manifest["manifest_sha256"] != schema.canonical_sha256(manifest):
        raise ManifestError(f"{path}: manifest_sha256 does not match its content (edited by hand?); "
                            "re-export the bundle")
    return manifest


def save_manifest(bundle_dir, manifest: dict, signing_key=None) -> str:
    """Re-hash, schema-check and write atomically; returns the new manifest_sha256.

    The old signature.json no longer matches and is removed; with `signing_key` (an Ed25519 private key
    or a PEM path) the new manifest is signed instead (runtime.signing)."""
    path = Path(bundle_dir) / "manifest.json"
    signed = schema.sign(manifest)
    problems = schema.check_manifest(signed)
    if problems:
        raise ManifestError(f"{path}: refusing to write an invalid manifest: " + "; ".join(problems[:5]))
    tmp = path.with_name("manifest.json.tmp")
    tmp.write_text(json.dumps(signed, indent=2, sort_keys=True, allow_nan=False) + "\n", encoding="utf-8")
    from runtime import signing

    key = None if signing_key is None else (
        signing_key if hasattr(signing_key, "sign") else signing.load_private_key(signing_key))
    signing.remove_signature(bundle_dir)  # the edit voids it (a crash here leaves the bundle unsigned, not wrong)
    os.replace(tmp, path)
    if key is not None:
        signing.write_signature(bundle_dir, signed, key)
    return signed["manifest_sha256"]


def update_manifest(bundle_dir, *, signing_key=None, trusted_keys=None, allow_unsigned: bool = False,
                    **fields) -> str:
    """Set top-level manifest keys (e.g. eta=..., latency_profile=...), re-hash, write.

    Signatures (docs/bundle.md, "Calibration and signatures"): a signed bundle is edited only with a
    `signing_key`, after its current signature verifies against `trusted_keys` plus that key's own
    public key, and is re-signed with it; with allow_unsigned=True and no key its signature is dropped
    instead. An unsigned bundle stays unsigned unless a key is given."""
    from runtime import signing
    from runtime.bundle import BundleError

    manifest = load_manifest(bundle_dir)
    signed = (Path(bundle_dir) / signing.SIGNATURE).exists()
    key = None if signing_key is None else signing.load_private_key(signing_key)
    if signed and key is None and not allow_unsigned:
        raise ManifestError(f"{bundle_dir}: the bundle is signed and this edit would void the signature; pass "
                            "--key PRIVATE to re-sign it (or --allow-unsigned to leave it unsigned)")
    if signed and key is not None:
        try:
            signing.verify_signature(str(bundle_dir), manifest, list(trusted_keys or []) + [key.public_key()])
        except BundleError as exc:
            raise ManifestError(f"{bundle_dir}: refusing to re-sign: {exc}") from None
    manifest.update(fields)
    return save_manifest(bundle_dir, manifest, signing_key=key)
