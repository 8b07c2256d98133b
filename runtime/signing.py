"""Detached Ed25519 signatures over a bundle's canonical manifest (docs/bundle.md, "Signature").

The canonical manifest (`runtime.manifest.canonical_bytes`) binds every file of the bundle by size and
sha256, so one signature over it covers the whole bundle. `signature.json` beside `manifest.json`:

    {"format": "adaptive-wam-signature", "version": 1, "algorithm": "ed25519",
     "key_id": "<sha256 hex of the 32-byte raw public key>", "manifest_sha256": "<hex>",
     "signature": "<base64 of Ed25519(SIGNING_CONTEXT + canonical manifest bytes)>"}

Keys are PEM files: private PKCS#8 (unencrypted, written 0600), public SubjectPublicKeyInfo. The one
library used is `cryptography` (Ed25519, RFC 8032); why not OpenSSF model-signing or python-tuf is in
docs/bundle.md. `verify_signature` is what load_bundle calls after the manifest parses and before
anything else is trusted; every refusal is a BundleError naming signature.json or the key.
"""
from __future__ import annotations

import base64
import hashlib
import json
import os
from dataclasses import dataclass
from pathlib import Path

from runtime.manifest import canonical_bytes, canonical_sha256

SIGNATURE = "signature.json"
SIGNATURE_FORMAT = "adaptive-wam-signature"
SIGNATURE_VERSION = 1
SIGNING_CONTEXT = b"adaptive-wam-bundle-signature-v1\x00"
"""Prefix of every signed message, so a signature over a manifest is never valid for anything else."""
MAX_SIGNATURE_BYTES = 64 * 1024
MAX_KEY_BYTES = 64 * 1024


class SigningError(ValueError):
    """A key file that cannot be read or used; the message names the file."""


@dataclass(frozen=True)
class Trust:
    """How load_bundle accepted a bundle: 'signed' (key_id verified against a trusted key) or 'unsigned'
    (the caller passed allow_unsigned=True; key_id is that of an unverified signature file, if any)."""

    status: str
    key_id: str | None

    @property
    def verified(self) -> bool:
        return self.status == "signed"

    def describe(self) -> str:
        if self.verified:
            return f"signed by trusted key {self.key_id[:16]}"
        return "UNSIGNED/UNVERIFIED (allow_unsigned)"


def _ed25519():
    from cryptography.hazmat.primitives.asymmetric import ed25519

    return ed25519


def key_id(public_key) -> str:
    """sha256 hex of the 32-byte raw Ed25519 public key."""
    from cryptography.hazmat.primitives import serialization

    raw = public_key.public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw)
    return hashlib.sha256(raw).hexdigest()


def generate_key_pair(private_path: str | os.PathLike, public_path: str | os.PathLike) -> str:
    """Write a new Ed25519 key pair (private 0600, refusing to overwrite either file); returns the key id."""
    from cryptography.hazmat.primitives import serialization

    private_path, public_path = Path(private_path), Path(public_path)
    for path in (private_path, public_path):
        if path.exists():
            raise SigningError(f"{path}: exists; refusing to overwrite a key")
    key = _ed25519().Ed25519PrivateKey.generate()
    private_pem = key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                    serialization.NoEncryption())
    public_pem = key.public_key().public_bytes(serialization.Encoding.PEM,
                                               serialization.PublicFormat.SubjectPublicKeyInfo)
    private_path.parent.mkdir(parents=True, exist_ok=True)
    public_path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(private_path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "wb") as handle:
        handle.write(private_pem)
    public_path.write_bytes(public_pem)
    return key_id(key.public_key())


def _read_key_bytes(source) -> tuple[bytes, str]:
    if isinstance(source, bytes):
        return source, "<key bytes>"
    path = Path(source)
    try:
        with open(path, "rb") as handle:
            raw = handle.read(MAX_KEY_BYTES + 1)
    except OSError as exc:
        raise SigningError(f"{path}: cannot read the key file ({exc.strerror or exc})") from None
    if len(raw) > MAX_KEY_BYTES:
        raise SigningError(f"{path}: {len(raw)}+ bytes is not a key file")
    return raw, str(path)


def load_private_key(source):
    """Ed25519 private key from a PEM file path (or PEM bytes)."""
    from cryptography.hazmat.primitives import serialization

    raw, where = _read_key_bytes(source)
    try:
        key = serialization.load_pem_private_key(raw, password=None)
    except (ValueError, TypeError) as exc:
        raise SigningError(f"{where}: not an unencrypted PEM private key ({exc})") from None
    if not isinstance(key, _ed25519().Ed25519PrivateKey):
        raise SigningError(f"{where}: a {type(key).__name__}, expected an Ed25519 private key")
    return key


def load_public_key(source):
    """Ed25519 public key from a PEM file path, PEM bytes, or an Ed25519PublicKey (returned as is)."""
    from cryptography.hazmat.primitives import serialization

    ed25519 = _ed25519()
    if isinstance(source, ed25519.Ed25519PublicKey):
        return source
    raw, where = _read_key_bytes(source)
    try:
        key = serialization.load_pem_public_key(raw)
    except (ValueError, TypeError) as exc:
        raise SigningError(f"{where}: not a PEM public key ({exc})") from None
    if not isinstance(key, ed25519.Ed25519PublicKey):
        raise SigningError(f"{where}: a {type(key).__name__}, expected an Ed25519 public key")
    return key


def trusted_key_table(sources) -> dict:
    """key id -> Ed25519PublicKey for every trusted key (paths, PEM bytes or key objects)."""
    if isinstance(sources, (str, bytes, os.PathLike)) or hasattr(sources, "public_bytes"):
        sources = [sources]  # one key given where a list was meant
    return {key_id(k): k for k in (load_public_key(s) for s in (sources or ()))}


def signature_record(manifest: dict, private_key) -> dict:
    """The signature.json object for a parsed manifest (whose manifest_sha256 must match its content)."""
    digest = canonical_sha256(manifest)
    if manifest.get("manifest_sha256") != digest:
        raise SigningError(f"manifest.json: manifest_sha256 {manifest.get('manifest_sha256')} does not match "
                           f"its content ({digest}); refusing to sign an edited manifest")
    signature = private_key.sign(SIGNING_CONTEXT + canonical_bytes(manifest))
    return {"format": SIGNATURE_FORMAT, "version": SIGNATURE_VERSION, "algorithm": "ed25519",
            "key_id": key_id(private_key.public_key()), "manifest_sha256": digest,
            "signature": base64.b64encode(signature).decode("ascii")}


def write_signature(root: str | os.PathLike, manifest: dict, private_key) -> dict:
    """Sign `manifest` (the bundle's parsed manifest.json) and write root/signature.json atomically."""
    record = signature_record(manifest, private_key)
    path = Path(root) / SIGNATURE
    tmp = path.with_name(SIGNATURE + ".tmp")
    tmp.write_text(json.dumps(record, indent=1, sort_keys=True) + "\n", encoding="utf-8")
    os.replace(tmp, path)
    return record


def remove_signature(root: str | os.PathLike) -> bool:
    path = Path(root) / SIGNATURE
    if path.exists() or path.is_symlink():
        path.unlink()
        return True
    return False


def _read_signature(root: str) -> dict | None:
    """signature.json parsed and shape-checked, or None when the bundle has none."""
    from runtime.bundle import BundleError
    from runtime.paths import PathEscape, resolve_inside

    if not os.path.lexists(os.path.join(root, SIGNATURE)):
        return None
    try:
        path = resolve_inside(root, SIGNATURE)
    except PathEscape as exc:
        raise BundleError(f"{SIGNATURE}: {exc}") from None
    with open(path, "rb") as handle:
        raw = handle.read(MAX_SIGNATURE_BYTES + 1)
    if len(raw) > MAX_SIGNATURE_BYTES:
        raise BundleError(f"{SIGNATURE}: more than {MAX_SIGNATURE_BYTES} bytes")
    try:
        record = json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, ValueError, RecursionError) as exc:
        raise BundleError(f"{SIGNATURE}: not valid JSON ({type(exc).__name__})") from None
    if not isinstance(record, dict):
        raise BundleError(f"{SIGNATURE}: expected an object, got {type(record).__name__}")
    want = {"format": SIGNATURE_FORMAT, "version": SIGNATURE_VERSION, "algorithm": "ed25519"}
    for key, value in want.items():
        if record.get(key) != value:
            raise BundleError(f"{SIGNATURE}: field '{key}' is {record.get(key)!r}, expected {value!r}")
    for key in ("key_id", "manifest_sha256", "signature"):
        if not isinstance(record.get(key), str) or not record[key]:
            raise BundleError(f"{SIGNATURE}: field '{key}' must be a non-empty string, got {record.get(key)!r}")
    return record


def verify_signature(root: str, manifest: dict, trusted_keys=None, allow_unsigned: bool = False) -> Trust:
    """Check root/signature.json against the parsed manifest and the trusted keys.

    - trusted keys given: the bundle must carry a signature by one of them over exactly this manifest
      (unknown key, bad signature, or a signature for another manifest: refused even with
      allow_unsigned); an unsigned bundle is refused unless allow_unsigned.
    - no trusted keys: refused unless allow_unsigned (then loaded as 'unsigned', any signature unchecked).
    """
    from runtime.bundle import BundleError

    try:
        table = trusted_key_table(trusted_keys)
    except SigningError as exc:
        raise BundleError(f"trusted key: {exc}") from None
    record = _read_signature(root)
    if not table:
        if allow_unsigned:
            return Trust("unsigned", record["key_id"] if record else None)
        raise BundleError(f"{SIGNATURE}: no trusted key given, so the bundle cannot be verified; pass "
                          "trusted_keys=[PUBLIC_KEY] (CLI --trusted-key PUB), or allow_unsigned=True "
                          "(--allow-unsigned) for tests and development")
    if record is None:
        if allow_unsigned:
            return Trust("unsigned", None)
        raise BundleError(f"{SIGNATURE}: missing: the bundle is unsigned (sign it with 'awam sign B --key "
                          "PRIVATE', or pass allow_unsigned=True / --allow-unsigned for development)")
    key = table.get(record["key_id"])
    if key is None:
        known = ", ".join(k[:16] for k in sorted(table))
        raise BundleError(f"{SIGNATURE}: signed by unknown key {record['key_id'][:16]}, trusted keys: {known}")
    digest = canonical_sha256(manifest)
    if record["manifest_sha256"] != digest:
        raise BundleError(f"{SIGNATURE}: signs manifest_sha256 {record['manifest_sha256'][:16]}..., "
                          f"manifest.json is {digest[:16]}... (the manifest changed after signing)")
    try:
        signature = base64.b64decode(record["signature"], validate=True)
    except ValueError:
        raise BundleError(f"{SIGNATURE}: field 'signature' is not base64") from None
    from cryptography.exceptions import InvalidSignature

    try:
        key.verify(signature, SIGNING_CONTEXT + canonical_bytes(manifest))
    except InvalidSignature:
        raise BundleError(f"{SIGNATURE}: bad signature: key {record['key_id'][:16]} did not sign this "
                          "manifest.json") from None
    return Trust("signed", record["key_id"])
