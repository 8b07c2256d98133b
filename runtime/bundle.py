"""Load and validate a bundle directory (docs/bundle.md) before any onnxruntime session exists.

`load_bundle(path)` checks, in order: manifest.json (strict JSON, schema, exits vs config, graph table,
contract IO names), manifest_sha256, then for every graph: its path and every external-data path stay in
the bundle (relative, no '..', no symlink, link count 1), size and sha256 of the .onnx and of each listed
external-data file, the ONNX file parsed from the hashed bytes without loading external data, every
EXTERNAL tensor's location (any depth) listed for that graph and within its file, standard operator
domains only, the opset, and the graph's IO signature (names, dtypes, shapes incl. symbolic dims, compared
as strings, never evaluated) equal to the manifest's; then the text-context table (runtime.text_table:
path, size, sha256, header, shape, finite values, captions = every caption the builder produces, rows
within the prologue's text_context). Any failure raises `BundleError` naming the file.
Trust comes first: right after manifest.json parses, its signature (runtime.signing) is checked against
the caller's trusted keys; then the release version against the caller's state file (runtime.release);
after the graphs, the manifest's fields against their IO shapes and a memory bound (runtime.semantic).
"""
from __future__ import annotations

import copy
import hashlib
import json
import os
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Mapping

from runtime import manifest as manifest_schema
from runtime.onnx_inspect import default_opset, external_refs, io_signature, non_standard_domains, parse_model
from runtime.paths import PathEscape, resolve_inside

MANIFEST = "manifest.json"


class BundleError(ValueError):
    """A bundle that must not be run; the message names the file and the problem."""


@dataclass(frozen=True)
class TensorSpec:
    """One graph input or output: name, numpy dtype name, shape (int, dim-name str, or None)."""

    name: str
    dtype: str
    shape: tuple

    @property
    def is_static(self) -> bool:
        return all(isinstance(d, int) for d in self.shape)


@dataclass(frozen=True)
class FileSpec:
    """A verified file: `rel` as written in the bundle, `path` absolute, its sha256 and size in bytes."""

    rel: str
    path: str
    sha256: str
    size: int


@dataclass(frozen=True)
class GraphSpec:
    name: str
    kind: str  # a key of runtime.manifest.GRAPH_IO
    file: FileSpec
    external_data: tuple[FileSpec, ...]
    inputs: tuple[TensorSpec, ...]
    outputs: tuple[TensorSpec, ...]
    atol: float | None
    rtol: float | None
    model_bytes: bytes | None = field(default=None, repr=False, compare=False)
    """The verified bytes of a graph without external data: sessions are built from these, not re-read
    from disk, so a file swapped after validation is never run."""

    def session_source(self) -> str | bytes:
        """What to hand to onnxruntime.InferenceSession: the verified bytes, or the path when the graph has
        external data (onnxruntime resolves it beside the file; those files were hashed at load)."""
        return self.model_bytes if self.model_bytes is not None else self.file.path

    def input(self, name: str) -> TensorSpec:
        return next(t for t in self.inputs if t.name == name)

    def output(self, name: str) -> TensorSpec:
        return next(t for t in self.outputs if t.name == name)


@dataclass(frozen=True)
class Bundle:
    """A validated bundle. `manifest` is read-only; `config()` returns a fresh dict of the model config."""

    root: str
    manifest: Mapping
    manifest_sha256: str
    exits: tuple[int, ...]
    eta: float
    graphs: Mapping[str, GraphSpec]
    trust: object = None
    """runtime.signing.Trust: how the signature check accepted the bundle (None: not from load_bundle)."""
    release: int = 0
    """manifest release.version (runtime.release)."""
    release_state: str | None = None
    """The release state file load_bundle checked against; Runtime records this release in it."""
    optimized: Mapping[str, GraphSpec] | None = None
    """onnxruntime-optimized copies of `graphs` (runtime.optimized), validated like them; None when absent."""
    text: "TextContexts | None" = None
    """The validated caption -> text-context table (runtime.text_table.TextContexts)."""

    def config(self) -> dict:
        return json.loads(json.dumps(_thaw(self.manifest["model"]["config"])))

    def manifest_dict(self) -> dict:
        return _thaw(self.manifest)

    def segment(self, index: int) -> GraphSpec:
        """Segment ending at exits[index]."""
        previous = self.exits[index - 1] if index else 0
        return self.graphs[manifest_schema.segment_name(previous, self.exits[index])]

    def head(self, index: int) -> GraphSpec:
        return self.graphs[manifest_schema.head_name(self.exits[index])]


def _freeze(value):
    if isinstance(value, dict):
        return MappingProxyType({k: _freeze(v) for k, v in value.items()})
    if isinstance(value, list):
        return tuple(_freeze(v) for v in value)
    return value


def _thaw(value):
    if isinstance(value, Mapping):
        return {k: _thaw(v) for k, v in value.items()}
    if isinstance(value, tuple):
        return [_thaw(v) for v in value]
    return value


def _sha256_file(path: str) -> tuple[str, int]:
    digest = hashlib.sha256()
    size = 0
    with open(path, "rb") as handle:
        for chunk in iter(lambda: handle.read(1 << 20), b""):
            digest.update(chunk)
            size += len(chunk)
    return digest.hexdigest(), size


def _verified_file(root: str, rel: str, sha256: str, size: int, where: str, *, keep_bytes: bool = False):
    """FileSpec (and the bytes, when asked) of a manifest-listed file after path, size and hash checks."""
    try:
        path = resolve_inside(root, rel)
    except PathEscape as exc:
        raise BundleError(f"{rel}: {exc} (listed in manifest.json {where})") from None
    actual_size = os.path.getsize(path)
    if actual_size != size:
        raise BundleError(f"{rel}: size {actual_size} bytes != {size} in manifest.json {where}")
    if keep_bytes:
        with open(path, "rb") as handle:
            raw = handle.read()
        digest = hashlib.sha256(raw).hexdigest()
    else:
        raw = None
        digest, _ = _sha256_file(path)
    if digest != sha256:
        raise BundleError(f"{rel}: sha256 {digest} != {sha256} in manifest.json {where} (file changed)")
    return FileSpec(rel, path, sha256, size), raw


def _tensor_specs(items: list[dict]) -> tuple[TensorSpec, ...]:
    return tuple(TensorSpec(t["name"], t["dtype"], tuple(t["shape"])) for t in items)


def _compare_io(rel: str, side: str, declared: list[dict], actual: list[dict]) -> None:
    want = {t["name"]: t for t in declared}
    have = {t["name"]: t for t in actual}
    if set(want) != set(have):
        raise BundleError(f"{rel}: graph {side} {sorted(have)} != manifest {sorted(want)}")
    for name, spec in want.items():
        got = have[name]
        if got["dtype"] != spec["dtype"]:
            raise BundleError(f"{rel}: {side[:-1]} '{name}' dtype {got['dtype']} != manifest {spec['dtype']}")
        if got["shape"] is None or list(got["shape"]) != list(spec["shape"]):
            raise BundleError(f"{rel}: {side[:-1]} '{name}' shape {got['shape']} != manifest {spec['shape']}")


def _load_graph(root: str, name: str, kind: str, spec: dict, opset: int, where: str | None = None,
                allowed_domains: frozenset = frozenset()) -> GraphSpec:
    where = where or f"graphs.{name}"
    graph_file, raw = _verified_file(root, spec["file"], spec["sha256"], spec["size"], where, keep_bytes=True)
    rel = graph_file.rel
    if not rel.endswith(".onnx"):
        raise BundleError(f"{rel}: graph file must end in .onnx (manifest.json {where}.file)")
    externals = []
    by_location: dict[str, FileSpec] = {}
    for i, entry in enumerate(spec.get("external_data") or []):
        ext, _ = _verified_file(root, entry["file"], entry["sha256"], entry["size"], f"{where}.external_data[{i}]")
        externals.append(ext)
        by_location[ext.path] = ext
    try:
        model = parse_model(raw)
    except Exception as exc:  # noqa: BLE001 - protobuf raises DecodeError and others
        raise BundleError(f"{rel}: not a valid ONNX model ({type(exc).__name__}: {exc})") from None
    if not model.HasField("graph") or not model.opset_import:
        raise BundleError(f"{rel}: not an ONNX model ({len(raw)} bytes, no graph or no opset_import)")
    graph_dir = os.path.dirname(graph_file.path)
    for ref in external_refs(model):
        if ref.problem:
            raise BundleError(f"{rel}: external data of tensor '{ref.tensor}': {ref.problem}")
        try:
            path = resolve_inside(graph_dir, ref.location)  # graph_dir is itself inside the bundle
        except PathEscape as exc:
            raise BundleError(f"{rel}: external data location of tensor '{ref.tensor}': {exc}") from None
        ext = by_location.get(path)
        if ext is None:
            raise BundleError(f"{rel}: tensor '{ref.tensor}' uses external file {ref.location!r}, which "
                              f"manifest.json {where}.external_data does not list")
        end = ref.offset + (ref.length or 0)
        if end > ext.size or (ref.length is None and ref.offset > ext.size):
            raise BundleError(f"{rel}: tensor '{ref.tensor}' reads bytes {ref.offset}..{end} of {ext.rel}, "
                              f"which has {ext.size}")
    domains = [d for d in non_standard_domains(model) if d not in allowed_domains]
    if domains:
        raise BundleError(f"{rel}: non-standard operator domains {domains} (custom ops are not allowed)")
    model_opset = default_opset(model)
    if model_opset != opset:
        raise BundleError(f"{rel}: opset {model_opset} != manifest.json opset {opset}")
    inputs, outputs = io_signature(model)
    _compare_io(rel, "inputs", spec["inputs"], inputs)
    _compare_io(rel, "outputs", spec["outputs"], outputs)
    tol = spec.get("tolerance") or {}
    return GraphSpec(name, kind, graph_file, tuple(externals), _tensor_specs(spec["inputs"]),
                     _tensor_specs(spec["outputs"]), tol.get("atol"), tol.get("rtol"),
                     model_bytes=None if externals else raw)


def _check_shapes(graphs: dict[str, GraphSpec], exits: tuple[int, ...]) -> None:
    """The hidden state has one static shape on every boundary (the runtime preallocates it)."""
    hidden = graphs["prologue"].output("hidden")
    if not hidden.is_static:
        raise BundleError(f"{graphs['prologue'].file.rel}: output 'hidden' must have a static shape, "
                          f"got {list(hidden.shape)}")
    for graph in graphs.values():
        for spec in [t for t in graph.inputs + graph.outputs if t.name in ("hidden", "hidden_out")]:
            if spec.shape != hidden.shape or spec.dtype != hidden.dtype:
                raise BundleError(f"{graph.file.rel}: '{spec.name}' is {spec.dtype}{list(spec.shape)}, the "
                                  f"prologue's hidden is {hidden.dtype}{list(hidden.shape)}")


def load_bundle(path: str | os.PathLike, *, trusted_keys=None, allow_unsigned: bool = False,
                release_state: str | os.PathLike | None = None, memory_limit_bytes: int | None = None,
                with_optimized: bool = True) -> Bundle:
    """Validate the bundle at `path` completely and describe it; raises BundleError on any problem.

    trusted_keys: Ed25519 public keys (PEM paths, PEM bytes or key objects); the bundle's signature.json
    must verify with one of them (runtime.signing). allow_unsigned=True loads an unsigned bundle (tests,
    development). release_state: the vehicle's last-run release file (runtime.release); an older release
    is refused. memory_limit_bytes: bound on buffers + weights (runtime.semantic, default 4 GiB).
    with_optimized=False skips the optimized graphs' files (Bundle.optimized is None), for the tool that
    rebuilds them.
    """
    from runtime import release as release_rules
    from runtime.semantic import DEFAULT_MEMORY_LIMIT_BYTES, check_semantics
    from runtime.signing import verify_signature

    root = os.path.realpath(os.fspath(path))
    if not os.path.isdir(root):
        raise BundleError(f"{path}: not a bundle directory (does not exist or is not a directory)")
    try:
        manifest_path = resolve_inside(root, MANIFEST)
    except PathEscape as exc:
        raise BundleError(f"{MANIFEST}: {exc}") from None
    with open(manifest_path, "rb") as handle:
        raw = handle.read(manifest_schema.MAX_MANIFEST_BYTES + 1)
    try:
        data = manifest_schema.parse_manifest_bytes(raw)
    except ValueError as exc:
        raise BundleError(f"{MANIFEST}: {exc}") from None
    trust = verify_signature(root, data, trusted_keys, allow_unsigned)  # before anything else is believed
    problems = manifest_schema.check_manifest(data)
    if problems:
        shown = "; ".join(problems[:8]) + (f"; and {len(problems) - 8} more" if len(problems) > 8 else "")
        raise BundleError(f"{MANIFEST}: invalid manifest: {shown}")
    digest = manifest_schema.canonical_sha256(data)
    if digest != data["manifest_sha256"]:
        raise BundleError(f"{MANIFEST}: manifest_sha256 {data['manifest_sha256']} does not match its content "
                          f"({digest}); the manifest was edited without re-signing")
    try:
        release = release_rules.release_of(data)
        if release_state is not None:
            release_rules.check_release(release_state, release, digest)
    except ValueError as exc:
        raise BundleError(f"{MANIFEST}: {exc}") from None
    exits = tuple(data["exits"])
    kinds = manifest_schema.expected_graphs(list(exits), video="video" in data)
    graphs = {name: _load_graph(root, name, kinds[name], data["graphs"][name], data["opset"]) for name in kinds}
    _check_shapes(graphs, exits)
    check_semantics(data, graphs, exits, DEFAULT_MEMORY_LIMIT_BYTES if memory_limit_bytes is None
                    else memory_limit_bytes)
    text = _load_text(root, data, graphs)
    optimized = _load_optimized(root, data, kinds) if with_optimized and data.get("optimized") else None
    return Bundle(root=root, manifest=_freeze(copy.deepcopy(data)), manifest_sha256=digest, exits=exits,
                  eta=float(data["eta"]["value"]), graphs=MappingProxyType(graphs), trust=trust, release=release,
                  release_state=None if release_state is None else os.fspath(release_state),
                  optimized=None if optimized is None else MappingProxyType(optimized), text=text)


# Operator domains of onnxruntime's own fused kernels, which its optimizer writes into saved graphs; they
# are built into onnxruntime (no custom-op library is loaded), so only optimized graphs may use them.
ORT_DOMAINS = frozenset({"com.microsoft", "com.microsoft.nchwc"})


def _load_optimized(root: str, data: dict, kinds: dict[str, str]) -> dict[str, GraphSpec]:
    """The manifest's `optimized` graphs, each checked like a source graph (path, size, hash, external
    data, opset, IO equal to the source graph's) and bound to the source graph's sha256."""
    out = {}
    for name, entry in data["optimized"]["graphs"].items():
        source = data["graphs"][name]
        where = f"optimized.graphs.{name}"
        if entry["source_sha256"] != source["sha256"]:
            raise BundleError(f"{entry['file']}: made from a graph with sha256 {entry['source_sha256']}, but "
                              f"graphs.{name}.sha256 is {source['sha256']} (stale optimized graph; rebuild it)")
        spec = {**entry, "inputs": source["inputs"], "outputs": source["outputs"]}
        out[name] = _load_graph(root, name, kinds[name], spec, data["opset"], where, ORT_DOMAINS)
    return out


def _load_text(root: str, data: dict, graphs: dict[str, GraphSpec]):
    """The text-context table of manifest text.contexts, verified like a graph file, rows within the
    prologue's text_context input."""
    from runtime.text_table import load_text_contexts

    spec = data["text"]["contexts"]
    table_file, raw = _verified_file(root, spec["file"], spec["sha256"], spec["size"], "text.contexts",
                                     keep_bytes=True)
    table = load_text_contexts(raw, table_file.rel, spec, data["model"]["config"])
    context = graphs["prologue"].input("text_context")
    if context.dtype != "float32" or len(context.shape) != 3 or context.shape[2] != table.contexts.shape[2] \
            or not isinstance(context.shape[1], int) or context.shape[1] < table.rows:
        raise BundleError(f"{table_file.rel}: rows [{table.rows}, {table.contexts.shape[2]}] do not fit the "
                          f"prologue's text_context {context.dtype}{list(context.shape)}")
    return table
