"""Release versions and rollback refusal (docs/bundle.md, "Release version and rollback").

manifest.json carries `"release": {"version": N}` (N an int >= 0; a bundle without it is release 0).
A vehicle keeps a small state file of the last release it ran:

    {"format": "adaptive-wam-release-state", "version": 1, "release": N, "manifest_sha256": "<hex>"}

`check_release(state_path, manifest)` refuses a bundle older than the recorded release, and a bundle of
the same release whose manifest differs from the recorded one (one version, one content: the TUF rule
against rollback and mix-and-match). `record_release` raises the recorded release (never lowers it),
written atomically; Runtime calls it once its sessions are built. A missing state file means nothing has
run yet; an unreadable one is refused (deleting it is the owner's decision, not the runtime's).
"""
from __future__ import annotations

import json
import os
from pathlib import Path

STATE_FORMAT = "adaptive-wam-release-state"
STATE_VERSION = 1
MAX_RELEASE = 2**53


def release_of(manifest) -> int:
    """The manifest's release version (0 when it has no 'release' entry); ValueError when malformed."""
    entry = manifest.get("release")
    if entry is None:
        return 0
    version = entry.get("version") if isinstance(entry, dict) else None
    if isinstance(version, bool) or not isinstance(version, int) or not 0 <= version <= MAX_RELEASE:
        raise ValueError(f"release.version must be an int in [0, 2**53], got {version!r}")
    return version


def read_state(state_path) -> dict | None:
    """The state file's content, None when it does not exist; ValueError naming the file otherwise."""
    path = Path(state_path)
    if not path.exists():
        return None
    try:
        state = json.loads(path.read_bytes()[:65536].decode("utf-8"))
    except (OSError, UnicodeDecodeError, ValueError, RecursionError) as exc:
        raise ValueError(f"{path}: unreadable release state ({type(exc).__name__}: {exc})") from None
    if not (isinstance(state, dict) and state.get("format") == STATE_FORMAT
            and isinstance(state.get("release"), int) and not isinstance(state.get("release"), bool)
            and isinstance(state.get("manifest_sha256"), str)):
        raise ValueError(f"{path}: not an {STATE_FORMAT} file (format, release int, manifest_sha256)")
    return state


def check_release(state_path, release: int, manifest_sha256: str) -> None:
    """Raise ValueError when `release` would roll back the state file's, naming both versions."""
    state = read_state(state_path)
    if state is None:
        return
    if release < state["release"]:
        raise ValueError(f"release {release} is older than release {state['release']}, the last this vehicle "
                         f"ran ({state_path}); rollback refused")
    if release == state["release"] and manifest_sha256 != state["manifest_sha256"]:
        raise ValueError(f"release {release} was already run with manifest {state['manifest_sha256'][:16]}..., "
                         f"this bundle's is {manifest_sha256[:16]}... ({state_path}); a new bundle needs a new "
                         "release version")


def record_release(state_path, release: int, manifest_sha256: str) -> None:
    """Record `release` as the last run (only ever raised), atomically."""
    state = read_state(state_path)
    if state is not None and (release < state["release"]
                              or (release == state["release"] and manifest_sha256 == state["manifest_sha256"])):
        return
    path = Path(state_path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps({"format": STATE_FORMAT, "version": STATE_VERSION, "release": int(release),
                               "manifest_sha256": manifest_sha256}) + "\n", encoding="utf-8")
    os.replace(tmp, path)
