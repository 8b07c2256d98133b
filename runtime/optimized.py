"""onnxruntime-optimized copies of a bundle's graphs, saved once so that a session is built without
re-running graph optimisation at every process start (docs/bundle.md, "Optimized graphs").

`save_optimized_graphs(bundle_dir)` builds one session per graph at `SAVE_LEVEL` (onnxruntime's
"extended" level: constant folding, redundant-node elimination and operator fusions, no hardware-specific
layout transforms) with `SessionOptions.optimized_model_filepath`, writes the result to
`graphs/optimized/<graph>.onnx` and records, in the manifest's `optimized` section, the onnxruntime version
and providers that produced the files, the level to build sessions with (`LOAD_LEVEL`: nothing left to do),
and for every graph its file, sha256, size and the sha256 of the source graph it was made from.

`session_sources(bundle, providers, policy)` decides, per process, which graphs sessions are built from:
the saved ones when they were made by this onnxruntime version for these providers, else the source graphs
at full optimisation ('auto', with a note saying why), or a BundleError ('require'). Saved graphs are
tied to one onnxruntime version because the fused operators (domain com.microsoft) and their attributes
are onnxruntime's, not ONNX's.
"""
from __future__ import annotations

import json
import os
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

from runtime import manifest as schema
from runtime.bundle import Bundle, BundleError, _sha256_file, load_bundle

OPTIMIZED_DIR = "graphs/optimized"
SAVE_LEVEL = "extended"
LOAD_LEVEL = "disable_all"
POLICIES = ("auto", "require", "off")
_LEVELS = {"disable_all": "ORT_DISABLE_ALL", "basic": "ORT_ENABLE_BASIC", "extended": "ORT_ENABLE_EXTENDED",
           "all": "ORT_ENABLE_ALL"}
_EXTERNAL_MIN_BYTES = 1024


def ort_level(name: str):
    """onnxruntime.GraphOptimizationLevel for a manifest level name ('disable_all', 'basic', ...)."""
    import onnxruntime as ort

    return getattr(ort.GraphOptimizationLevel, _LEVELS[name])


def _entry(root: Path, path: Path) -> dict:
    digest, size = _sha256_file(str(path))
    return {"file": path.relative_to(root).as_posix(), "sha256": digest, "size": size}


def _write_manifest(root: Path, manifest: dict, signing_key=None) -> str:
    """Re-hash, schema-check and replace manifest.json atomically; returns the new manifest_sha256. The old
    signature no longer matches and is removed; with `signing_key` the new manifest is signed instead."""
    from runtime import signing

    signed = schema.sign(manifest)
    problems = schema.check_manifest(signed)
    if problems:
        raise BundleError(f"manifest.json: refusing to write an invalid manifest: {'; '.join(problems[:5])}")
    tmp = root / "manifest.json.tmp"
    tmp.write_text(json.dumps(signed, indent=1, sort_keys=True, allow_nan=False) + "\n", encoding="utf-8")
    signing.remove_signature(root)  # the edit voids it (a crash here leaves the bundle unsigned, not wrong)
    os.replace(tmp, root / "manifest.json")
    if signing_key is not None:
        signing.write_signature(root, signed, signing_key)
    return signed["manifest_sha256"]


def save_optimized_graphs(bundle_dir, providers=("CPUExecutionProvider",), progress=None, *, signing_key=None,
                          trusted_keys=None, allow_unsigned: bool = False) -> dict:
    """Write graphs/optimized/ for a valid bundle and record it in the manifest.

    Replaces earlier optimized graphs. The bundle is validated first (load_bundle with `trusted_keys` /
    `allow_unsigned`), so only verified bytes are optimised. The manifest edit voids a signature: a signed
    bundle is re-signed with `signing_key` (an Ed25519 private key or PEM path); without one it is refused
    unless allow_unsigned=True (then it is left unsigned). `progress(name)` is called before each graph.
    Returns the manifest's new `optimized` section.
    """
    import onnxruntime as ort

    from runtime import signing
    from runtime.session import session_options

    key = None if signing_key is None else (
        signing_key if hasattr(signing_key, "sign") else signing.load_private_key(signing_key))
    trusted = list(trusted_keys or []) + ([key.public_key()] if key is not None else [])
    signed = (Path(bundle_dir) / signing.SIGNATURE).exists()
    if signed and key is None and not allow_unsigned:
        raise BundleError(f"{bundle_dir}: the bundle is signed and saving optimized graphs would void the "
                          "signature; pass --key PRIVATE to re-sign it (or --allow-unsigned to leave it unsigned)")
    # stale optimized graphs are what we replace; an unsigned bundle stays unsigned (the runtime decides)
    bundle = load_bundle(bundle_dir, with_optimized=False, trusted_keys=trusted if signed else None,
                         allow_unsigned=allow_unsigned or not signed)
    root = Path(bundle.root)
    out_dir = root / OPTIMIZED_DIR
    staging = Path(tempfile.mkdtemp(prefix=".optimized-", dir=root / "graphs"))
    try:
        entries = {}
        for name, spec in bundle.graphs.items():
            if progress is not None:
                progress(name)
            options = session_options(1, 1, True)
            options.graph_optimization_level = ort_level(SAVE_LEVEL)
            target = staging / f"{name}.onnx"
            options.optimized_model_filepath = str(target)
            if spec.external_data:
                options.add_session_config_entry("session.optimized_model_external_initializers_file_name",
                                                 f"{name}.onnx.data")
                options.add_session_config_entry("session.optimized_model_external_initializers_min_size_in_bytes",
                                                 str(_EXTERNAL_MIN_BYTES))
            ort.InferenceSession(spec.session_source(), options, providers=list(providers))
            entries[name] = {"target": target, "source_sha256": spec.file.sha256}
        shutil.rmtree(out_dir, ignore_errors=True)
        os.replace(staging, out_dir)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    graphs = {}
    for name, info in entries.items():
        path = out_dir / info["target"].name
        data = path.with_name(path.name + ".data")
        graphs[name] = {**_entry(root, path), "external_data": [_entry(root, data)] if data.exists() else [],
                        "source_sha256": info["source_sha256"]}
    section = {"onnxruntime": ort.__version__, "providers": [p if isinstance(p, str) else p[0] for p in providers],
               "save_level": SAVE_LEVEL, "load_level": LOAD_LEVEL, "graphs": graphs}
    manifest = bundle.manifest_dict()
    manifest["optimized"] = section
    _write_manifest(root, manifest, key)
    load_bundle(root, trusted_keys=trusted, allow_unsigned=key is None)  # what was written must load
    return section


@dataclass(frozen=True)
class SessionSources:
    """What the sessions of one Runtime are built from: graph name -> bytes or path, and the level."""

    sources: dict
    level: str
    optimized: bool
    note: str
    """Why the source graphs are used, '' when the saved optimized graphs are."""


def session_sources(bundle: Bundle, providers: tuple, policy: str = "auto") -> SessionSources:
    """Saved optimized graphs when usable here, else the source graphs at full optimisation.

    policy 'auto': fall back with a note; 'require': BundleError when they are missing or stale; 'off':
    always the source graphs.
    """
    import onnxruntime as ort

    if policy not in POLICIES:
        raise ValueError(f"optimized policy must be one of {POLICIES}, got {policy!r}")
    source = SessionSources({n: g.session_source() for n, g in bundle.graphs.items()}, "all", False, "")
    if policy == "off":
        return SessionSources(source.sources, "all", False, "optimized graphs not requested")
    info = bundle.manifest.get("optimized")
    names = [p if isinstance(p, str) else p[0] for p in providers]
    if not info:
        note = "the bundle has no optimized graphs (graphs/optimized/)"
    elif info["onnxruntime"] != ort.__version__:
        note = (f"its optimized graphs were made by onnxruntime {info['onnxruntime']}, this is "
                f"onnxruntime {ort.__version__}")
    elif list(info["providers"]) != names:
        note = f"its optimized graphs were made for providers {list(info['providers'])}, these are {names}"
    else:
        return SessionSources({n: g.session_source() for n, g in bundle.optimized.items()}, info["load_level"],
                              True, "")
    if policy == "require":
        raise BundleError(f"{bundle.root}/manifest.json optimized: {note}; rebuild them with "
                          f"'awam preoptimize {bundle.root}'")
    return SessionSources(source.sources, "all", False,
                          note + f"; building sessions from the source graphs (slower start; "
                                 f"'awam preoptimize {bundle.root}' rebuilds them)")
