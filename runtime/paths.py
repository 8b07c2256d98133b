"""Paths inside an untrusted bundle directory.

Every file the runtime opens is named by a relative path from the bundle (manifest entries) or from a
graph's folder (ONNX external-data locations). `resolve_inside` turns such a path into an absolute one or
raises `PathEscape` with the reason; it never follows a path that could leave the directory.
"""
from __future__ import annotations

import os
import stat


class PathEscape(ValueError):
    """A relative path that is malformed, escapes its directory, or names a link or a non-regular file."""


def resolve_inside(root: str, rel: object, *, must_exist: bool = True) -> str:
    """Absolute path of `rel` under directory `root`.

    Rules: `rel` is a non-empty str, relative (no leading '/', no drive), no '..' or '.' component, no
    backslash or NUL; no component of the path is a symlink (realpath equals the plain join) and the result
    stays inside realpath(root); when `must_exist`, it is a regular file with link count 1 (a hard link
    could alias a file outside the bundle).
    """
    if not isinstance(rel, str) or not rel:
        raise PathEscape(f"path must be a non-empty string, got {rel!r}")
    if "\x00" in rel or "\\" in rel:
        raise PathEscape(f"path {rel!r} contains a NUL or backslash")
    if os.path.isabs(rel) or rel.startswith("/") or (len(rel) > 1 and rel[1] == ":"):
        raise PathEscape(f"path {rel!r} is absolute")
    parts = rel.split("/")
    if any(p in ("", ".", "..") for p in parts):
        raise PathEscape(f"path {rel!r} has an empty, '.' or '..' component")
    root_real = os.path.realpath(root)
    joined = os.path.join(root_real, *parts)
    real = os.path.realpath(joined)
    inside = os.path.commonpath([root_real, real]) == root_real
    if real != joined:
        where = "inside" if inside else "outside"
        raise PathEscape(f"path {rel!r} goes through a symbolic link (to {real}, {where} {root_real})")
    if not inside:
        raise PathEscape(f"path {rel!r} resolves outside {root_real}")
    if not must_exist:
        return joined
    try:
        st = os.lstat(joined)
    except FileNotFoundError:
        raise PathEscape(f"file {rel!r} does not exist") from None
    if stat.S_ISLNK(st.st_mode):
        raise PathEscape(f"path {rel!r} is a symbolic link")
    if not stat.S_ISREG(st.st_mode):
        raise PathEscape(f"path {rel!r} is not a regular file")
    if st.st_nlink != 1:
        raise PathEscape(f"file {rel!r} has {st.st_nlink} hard links (must be 1)")
    return joined
