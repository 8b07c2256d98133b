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


def save_manifest(bundle_dir, manifest: dict) -> str:
    """Re-sign, schema-check and write atomically; returns the new manifest_sha256."""
    path = Path(bundle_dir) / "manifest.json"
    signed = schema.sign(manifest)
    problems = schema.check_manifest(signed)
    if problems:
        raise ManifestError(f"{path}: refusing to write an invalid manifest: " + "; ".join(problems[:5]))
    tmp = path.with_name("manifest.json.tmp")
    tmp.write_text(json.dumps(signed, indent=2, sort_keys=True, allow_nan=False) + "\n", encoding="utf-8")
    os.replace(tmp, path)
    return signed["manifest_sha256"]


def update_manifest(bundle_dir, **fields) -> str:
    """Set top-level manifest keys (e.g. eta=..., latency_profile=...), re-sign, write."""
    manifest = load_manifest(bundle_dir)
    manifest.update(fields)
    return save_manifest(bundle_dir, manifest)
