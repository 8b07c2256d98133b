"""manifest.json of a bundle (schema version 2, docs/bundle.md): parse, check the schema, sign.

`check_manifest(data)` returns a list of problems ("where: what"), empty when the manifest is valid. It
checks types and required keys, the schema version, the exits against the model config, that the graph
table holds exactly the graphs the exits imply, that each graph's IO names are the contract names, and
the text-context table entry (schema 2 replaced version 1's text_encoder graph with it). It never
evaluates a string from the manifest.
"""
from __future__ import annotations

import hashlib
import json
import math
import re

SCHEMA_VERSION = 2
FORMAT = "adaptive-wam-bundle"
MAX_MANIFEST_BYTES = 16 * 1024 * 1024
ALLOWED_DTYPES = frozenset({"float32", "float16", "int64", "int32", "uint8", "bool"})
_HEX64 = re.compile(r"^[0-9a-f]{64}$")
_DIM_NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_ +\-*/()]{0,63}$")

# graph kind -> (input names, output names); docs/bundle.md "Graphs and their IO".
GRAPH_IO = {
    "image_encoder": (("image",), ("latent",)),
    "prologue": (("latent", "video_noise", "text_context"), ("hidden", "e0", "context")),
    "segment": (("hidden", "e0", "context"), ("hidden_out",)),
    "head": (("hidden", "ego_status", "history", "noise_init", "noise_steps"), ("trajectory",)),
    "scorer_image": (("image",), ("image_feature",)),
    "scorer_traj": (("image_feature", "trajectories"), ("components",)),
    # --with-video (manifest "video" block): the sampler's prologue, velocity head and frame decoder.
    "video_prologue": (("latent", "video_latent", "text_context", "timestep"), ("hidden", "e0", "context", "e")),
    "video_head": (("hidden", "e"), ("velocity",)),
    "image_decoder": (("latent",), ("image",)),
}
VIDEO_GRAPHS = ("video_prologue", "video_head", "image_decoder")
"""Graph names (= kinds) a bundle with a manifest `video` block has in addition."""


def segment_name(previous_exit: int, exit_block: int) -> str:
    return f"segment_{previous_exit}_{exit_block}"


def head_name(exit_block: int) -> str:
    return f"head_{exit_block}"


def expected_graphs(exits: list[int], video: bool = False) -> dict[str, str]:
    """Graph name -> kind for a bundle with these exits (the text path is a table, not a graph), and the
    video graphs when the manifest has a `video` block."""
    names = {name: name for name in VIDEO_GRAPHS} if video else {}
    names |= {"image_encoder": "image_encoder", "prologue": "prologue",
             "scorer_image": "scorer_image", "scorer_traj": "scorer_traj"}
    previous = 0
    for b in exits:
        names[segment_name(previous, b)] = "segment"
        names[head_name(b)] = "head"
        previous = b
    return names


def canonical_bytes(manifest: dict) -> bytes:
    """The canonical JSON (sort_keys, no spaces, ASCII) of every key except manifest_sha256: what
    manifest_sha256 hashes and what a bundle signature (runtime.signing) signs."""
    body = {k: v for k, v in manifest.items() if k != "manifest_sha256"}
    return json.dumps(body, sort_keys=True, separators=(",", ":"), ensure_ascii=True, allow_nan=False).encode("utf-8")


def canonical_sha256(manifest: dict) -> str:
    """sha256 hex of `canonical_bytes(manifest)`."""
    return hashlib.sha256(canonical_bytes(manifest)).hexdigest()


def sign(manifest: dict) -> dict:
    """Copy of `manifest` with manifest_sha256 re-computed (for tools that edit it, e.g. calibration)."""
    out = dict(manifest)
    out["manifest_sha256"] = canonical_sha256(out)
    return out


def parse_manifest_bytes(raw: bytes) -> dict:
    """Strict JSON: UTF-8, an object at the top, no duplicate keys, no NaN/Infinity. Raises ValueError."""
    if len(raw) > MAX_MANIFEST_BYTES:
        raise ValueError(f"is {len(raw)} bytes, more than the {MAX_MANIFEST_BYTES} allowed")

    def no_duplicates(pairs):
        out = {}
        for k, v in pairs:
            if k in out:
                raise ValueError(f"duplicate key {k!r}")
            out[k] = v
        return out

    def no_constants(name):
        raise ValueError(f"non-finite number {name}")

    def finite_float(text):
        value = float(text)
        if not math.isfinite(value):
            raise ValueError(f"number {text[:40]} is out of the float range")
        return value

    try:
        data = json.loads(raw.decode("utf-8"), object_pairs_hook=no_duplicates, parse_constant=no_constants,
                          parse_float=finite_float)
    except RecursionError:
        raise ValueError("is nested too deeply to read") from None
    except UnicodeDecodeError as exc:
        raise ValueError(f"is not UTF-8 ({exc})") from None
    except json.JSONDecodeError as exc:
        raise ValueError(f"is not valid JSON ({exc})") from None
    if not isinstance(data, dict):
        raise ValueError(f"top level must be an object, got {type(data).__name__}")
    depth = nesting_depth(data)
    if depth > MAX_NESTING:
        raise ValueError(f"is nested {depth} levels deep, more than the {MAX_NESTING} allowed")
    return data


MAX_NESTING = 32
"""Deepest nesting of objects/lists a manifest may have (the schema needs 6)."""


def nesting_depth(value) -> int:
    """Depth of nested dicts/lists (a scalar is 0), computed without recursion."""
    deepest, stack = 0, [(value, 1)]
    while stack:
        item, depth = stack.pop()
        children = item.values() if isinstance(item, dict) else item if isinstance(item, list) else None
        if children is None:
            continue
        deepest = max(deepest, depth)
        stack.extend((child, depth + 1) for child in children if isinstance(child, (dict, list)))
    return deepest


class _Checker:
    def __init__(self) -> None:
        self.problems: list[str] = []

    def fail(self, where: str, what: str) -> None:
        self.problems.append(f"{where}: {what}")

    def get(self, obj: dict, key: str, kinds, where: str, *, optional: bool = False, nullable: bool = False):
        """obj[key] if present with one of `kinds` (bool never counts as a number); else record and None."""
        here = f"{where}.{key}" if where else key
        if key not in obj:
            if not optional:
                self.fail(here, "missing required key")
            return None
        value = obj[key]
        if value is None and nullable:
            return None
        if not _is(value, kinds):
            names = "/".join(k.__name__ for k in (kinds if isinstance(kinds, tuple) else (kinds,)))
            self.fail(here, f"expected {names}, got {type(value).__name__}")
            return None
        return value


def _is(value, kinds) -> bool:
    kinds = kinds if isinstance(kinds, tuple) else (kinds,)
    if isinstance(value, bool):
        return bool in kinds
    if float in kinds and isinstance(value, int):
        return True
    return isinstance(value, kinds)


def _check_number(c: _Checker, value, where: str, *, low=None, high=None) -> None:
    if not _is(value, float) or not math.isfinite(value):
        c.fail(where, f"expected a finite number, got {value!r}")
    elif (low is not None and value < low) or (high is not None and value > high):
        c.fail(where, f"{value!r} outside [{low}, {high}]")


def _check_tensor_list(c: _Checker, items, where: str) -> list[dict]:
    out = []
    if not isinstance(items, list):
        return out
    seen = set()
    for i, spec in enumerate(items):
        here = f"{where}[{i}]"
        if not isinstance(spec, dict):
            c.fail(here, "expected an object")
            continue
        name = c.get(spec, "name", str, here)
        dtype = c.get(spec, "dtype", str, here)
        shape = c.get(spec, "shape", list, here)
        if name in seen:
            c.fail(here, f"duplicate tensor name {name!r}")
        seen.add(name)
        if dtype is not None and dtype not in ALLOWED_DTYPES:
            c.fail(f"{here}.dtype", f"{dtype!r} not allowed (allowed: {', '.join(sorted(ALLOWED_DTYPES))})")
        for j, dim in enumerate(shape or []):
            if isinstance(dim, bool) or not (isinstance(dim, int) and dim >= 0
                                             or isinstance(dim, str) and _DIM_NAME.match(dim)
                                             or dim is None):
                c.fail(f"{here}.shape[{j}]", f"expected a non-negative int or a dim name, got {dim!r}")
        out.append(spec)
    return out


def _check_file_entry(c: _Checker, entry, where: str) -> None:
    if not isinstance(entry, dict):
        c.fail(where, "expected an object")
        return
    c.get(entry, "file", str, where)
    digest = c.get(entry, "sha256", str, where)
    size = c.get(entry, "size", int, where)
    if digest is not None and not _HEX64.match(digest):
        c.fail(f"{where}.sha256", "expected 64 lowercase hex digits")
    if size is not None and size < 0:
        c.fail(f"{where}.size", "must be >= 0")


TEXT_CONTEXTS_FORMAT = "adaptive-wam-text-contexts"
TEXT_CONTEXTS_VERSION = 1
MAX_CAPTIONS = 100_000


def _check_text_contexts(c: _Checker, spec, n_tokens) -> None:
    """text.contexts: the table file entry (file, sha256, size), format/version, dtype, shape [N, R, D]
    with 1 <= R <= n_tokens, and N unique caption strings (docs/bundle.md, "Text contexts")."""
    if spec is None:
        return
    where = "text.contexts"
    _check_file_entry(c, spec, where)
    fmt = c.get(spec, "format", str, where)
    if fmt is not None and fmt != TEXT_CONTEXTS_FORMAT:
        c.fail(f"{where}.format", f"expected {TEXT_CONTEXTS_FORMAT!r}, got {fmt!r}")
    version = c.get(spec, "version", int, where)
    if version is not None and version != TEXT_CONTEXTS_VERSION:
        c.fail(f"{where}.version", f"unsupported version {version} (this runtime reads {TEXT_CONTEXTS_VERSION})")
    dtype = c.get(spec, "dtype", str, where)
    if dtype is not None and dtype != "float32":
        c.fail(f"{where}.dtype", f"expected 'float32', got {dtype!r}")
    shape = c.get(spec, "shape", list, where)
    shape_ok = shape is not None and len(shape) == 3 and all(_is(d, int) and d >= 1 for d in shape)
    if shape is not None and not shape_ok:
        c.fail(f"{where}.shape", f"expected [N, R, text_dim] of positive ints, got {shape!r}")
    elif shape_ok and n_tokens is not None and shape[1] > n_tokens:
        c.fail(f"{where}.shape", f"{shape[1]} rows per caption > text.n_tokens {n_tokens}")
    captions = c.get(spec, "captions", list, where)
    if captions is not None:
        if not all(isinstance(x, str) for x in captions) or len(set(captions)) != len(captions):
            c.fail(f"{where}.captions", "expected unique strings")
        elif len(captions) > MAX_CAPTIONS:
            c.fail(f"{where}.captions", f"{len(captions)} captions, more than {MAX_CAPTIONS}")
        elif shape_ok and len(captions) != shape[0]:
            c.fail(f"{where}.captions", f"{len(captions)} captions != shape[0] {shape[0]}")
VARIANT_NAMES = ("fp32", "fp16", "int8-dynamic", "int8-qdq")


def _check_variant(c: _Checker, data: dict, graphs: dict) -> None:
    """Optional `variant` (export.variants, docs/bundle.md): absent means an fp32 export."""
    variant = c.get(data, "variant", dict, "", optional=True)
    if variant is None:
        return
    name = c.get(variant, "name", str, "variant")
    if name is not None and name not in VARIANT_NAMES:
        c.fail("variant.name", f"{name!r} is not one of {', '.join(VARIANT_NAMES)}")
    for graph, entry in (c.get(variant, "graphs", dict, "variant", optional=True) or {}).items():
        if graph not in graphs:
            c.fail(f"variant.graphs.{graph}", "names a graph the manifest's graph table does not list")
        elif not isinstance(entry, dict) or entry.get("choice") not in VARIANT_NAMES:
            c.fail(f"variant.graphs.{graph}.choice", f"expected one of {', '.join(VARIANT_NAMES)}")
    for key, value in (c.get(variant, "tolerances", dict, "variant", optional=True) or {}).items():
        _check_number(c, value, f"variant.tolerances.{key}", low=0)


def check_manifest(data: dict) -> list[str]:
    """Problems with a parsed manifest, each 'key.path: what is wrong'; [] when valid."""
    c = _Checker()
    version = c.get(data, "schema_version", int, "")
    if version is not None and version != SCHEMA_VERSION:
        c.fail("schema_version", f"unsupported version {version} (this runtime reads {SCHEMA_VERSION})")
    fmt = c.get(data, "format", str, "")
    if fmt is not None and fmt != FORMAT:
        c.fail("format", f"expected {FORMAT!r}, got {fmt!r}")
    digest = c.get(data, "manifest_sha256", str, "")
    if digest is not None and not _HEX64.match(digest):
        c.fail("manifest_sha256", "expected 64 lowercase hex digits")

    model = c.get(data, "model", dict, "") or {}
    config = c.get(model, "config", dict, "model") or {}
    c.get(model, "source", str, "model")
    backbone = c.get(config, "backbone", dict, "model.config") or {}
    num_layers = c.get(backbone, "num_layers", int, "model.config.backbone")
    config_exits = c.get(config, "exits", list, "model.config")

    exits = c.get(data, "exits", list, "")
    exits_ok = False
    if exits is not None:
        if not exits or not all(_is(e, int) for e in exits):
            c.fail("exits", f"expected a non-empty list of ints, got {exits!r}")
        elif exits != sorted(set(exits)) or exits[0] < 1:
            c.fail("exits", f"must be strictly increasing 1-based block counts, got {exits}")
        elif num_layers is not None and exits[-1] != num_layers:
            c.fail("exits", f"last exit {exits[-1]} != model.config.backbone.num_layers {num_layers}")
        elif config_exits is not None and list(config_exits) != exits:
            c.fail("exits", f"{exits} differ from model.config.exits {config_exits}")
        else:
            exits_ok = True

    video = c.get(data, "video_noise", dict, "") or {}
    for key in ("s_star", "index_base", "sampling_steps"):
        c.get(video, key, int, "video_noise")
    for key in ("timestep", "sigma"):
        if c.get(video, key, float, "video_noise") is not None:
            _check_number(c, video[key], f"video_noise.{key}")

    eta = c.get(data, "eta", dict, "") or {}
    if c.get(eta, "value", float, "eta") is not None:
        _check_number(c, eta["value"], "eta.value")
    provenance = c.get(eta, "provenance", dict, "eta") or {}
    c.get(provenance, "source", str, "eta.provenance")

    gamma = c.get(data, "gamma", dict, "") or {}
    components = ("nc", "dac", "ddc", "ttc", "ep", "comf")
    mult = c.get(gamma, "multiplicative", list, "gamma") or []
    for i, name in enumerate(mult):
        if name not in components:
            c.fail(f"gamma.multiplicative[{i}]", f"unknown component {name!r}")
    weighted = c.get(gamma, "weighted", list, "gamma") or []
    total = 0.0
    for i, pair in enumerate(weighted):
        if not (isinstance(pair, list) and len(pair) == 2 and pair[0] in components and _is(pair[1], float)
                and math.isfinite(pair[1]) and pair[1] >= 0):
            c.fail(f"gamma.weighted[{i}]", f"expected [component, weight >= 0], got {pair!r}")
        else:
            total += pair[1]
    if weighted and total <= 0:
        c.fail("gamma.weighted", "weights sum to zero")

    pre = c.get(data, "preprocessing", dict, "") or {}
    for part in ("backbone", "scorer"):
        spec = c.get(pre, part, dict, "preprocessing") or {}
        here = f"preprocessing.{part}"
        for key in ("width", "height"):
            v = c.get(spec, key, int, here)
            if v is not None and not 1 <= v <= 16384:
                c.fail(f"{here}.{key}", f"{v} outside [1, 16384]")
        color = c.get(spec, "color", str, here)
        if color is not None and color not in ("RGB", "BGR"):
            c.fail(f"{here}.color", f"expected 'RGB' or 'BGR', got {color!r}")
        interp = c.get(spec, "interpolation", str, here)
        if interp is not None and interp != "area":
            c.fail(f"{here}.interpolation", f"only 'area' is supported, got {interp!r}")
        if part == "backbone":
            scale = c.get(spec, "scale", str, here)
            if scale is not None and scale != "x/127.5-1":
                c.fail(f"{here}.scale", f"only 'x/127.5-1' is supported, got {scale!r}")
        else:
            for key in ("mean", "std"):
                v = c.get(spec, key, list, here)
                if v is not None and not (len(v) == 3 and all(_is(x, float) and math.isfinite(x) for x in v)):
                    c.fail(f"{here}.{key}", f"expected 3 finite numbers, got {v!r}")
                elif v is not None and key == "std" and min(v) <= 0:
                    c.fail(f"{here}.std", "must be > 0")

    text = c.get(data, "text", dict, "") or {}
    if "graph" in text:
        c.fail("text.graph", "text-encoder graphs were replaced by the text-context table (text.contexts) "
                             "in schema 2; re-export the bundle")
    n_tokens = c.get(text, "n_tokens", int, "text")
    if n_tokens is not None and not 1 <= n_tokens <= 4096:
        c.fail("text.n_tokens", f"{n_tokens} outside [1, 4096]")
    c.get(text, "tokenizer", str, "text")
    c.get(text, "encoder", str, "text")
    caption = c.get(text, "caption", dict, "text") or {}
    bands = c.get(caption, "speed_bands_mps", list, "text.caption")
    if bands is not None and not (len(bands) == 3 and all(_is(b, float) and math.isfinite(b) for b in bands)):
        c.fail("text.caption.speed_bands_mps", f"expected 3 finite numbers, got {bands!r}")
    for key in ("turn_threshold_m", "max_speed_mps"):
        if c.get(caption, key, float, "text.caption") is not None:
            _check_number(c, caption[key], f"text.caption.{key}", low=0)
    _check_text_contexts(c, c.get(text, "contexts", dict, "text"), n_tokens)

    opset = c.get(data, "opset", int, "")
    if opset is not None and opset < 17:
        c.fail("opset", f"{opset} < 17")
    c.get(data, "producer", dict, "")
    c.get(data, "noise_policy", dict, "")
    c.get(data, "latency_profile", dict, "", nullable=True)

    video_block = c.get(data, "video", dict, "", optional=True)
    if video_block is not None:
        _check_video(c, video_block)
    graphs = c.get(data, "graphs", dict, "") or {}
    _check_variant(c, data, graphs)
    if exits_ok and "graphs" in data:
        expected = expected_graphs(exits, video="video" in data)
        for name in sorted(set(expected) - set(graphs)):
            c.fail(f"graphs.{name}", "missing (implied by the exits)")
        for name in sorted(set(graphs) - set(expected)):
            c.fail(f"graphs.{name}", "not a graph this bundle layout has")
        for name, kind in expected.items():
            if name not in graphs:
                continue
            spec = graphs[name]
            here = f"graphs.{name}"
            if not isinstance(spec, dict):
                c.fail(here, "expected an object")
                continue
            _check_file_entry(c, spec, here)
            for i, entry in enumerate(c.get(spec, "external_data", list, here, optional=True) or []):
                _check_file_entry(c, entry, f"{here}.external_data[{i}]")
            want_in, want_out = GRAPH_IO[kind]
            for side, want in (("inputs", want_in), ("outputs", want_out)):
                items = _check_tensor_list(c, c.get(spec, side, list, here), f"{here}.{side}")
                names = tuple(t.get("name") for t in items)
                if items and sorted(n for n in names if isinstance(n, str)) != sorted(want):
                    c.fail(f"{here}.{side}", f"names {list(names)} != contract {list(want)}")
            tol = c.get(spec, "tolerance", dict, here, optional=True)
            if tol is not None:
                for key in ("atol", "rtol"):
                    if c.get(tol, key, float, f"{here}.tolerance") is not None:
                        _check_number(c, tol[key], f"{here}.tolerance.{key}", low=0)
    _check_optimized(c, data, graphs)
    return c.problems


OPTIMIZATION_LEVELS = ("disable_all", "basic", "extended", "all")


def _check_optimized(c: _Checker, data: dict, graphs: dict) -> None:
    """The optional `optimized` section (runtime.optimized): saved onnxruntime-optimized graphs."""
    opt = c.get(data, "optimized", dict, "", optional=True, nullable=True)
    if opt is None:
        return
    c.get(opt, "onnxruntime", str, "optimized")
    providers = c.get(opt, "providers", list, "optimized")
    if providers is not None and not (providers and all(isinstance(p, str) for p in providers)):
        c.fail("optimized.providers", f"expected a non-empty list of provider names, got {providers!r}")
    for key in ("save_level", "load_level"):
        level = c.get(opt, key, str, "optimized")
        if level is not None and level not in OPTIMIZATION_LEVELS:
            c.fail(f"optimized.{key}", f"{level!r} is not one of {', '.join(OPTIMIZATION_LEVELS)}")
    table = c.get(opt, "graphs", dict, "optimized") or {}
    if isinstance(graphs, dict) and set(table) != set(graphs):
        c.fail("optimized.graphs", f"graphs {sorted(table)} != the graph table's {sorted(graphs)}")
    for name, entry in table.items():
        here = f"optimized.graphs.{name}"
        _check_file_entry(c, entry, here)
        if not isinstance(entry, dict):
            continue
        for i, ext in enumerate(c.get(entry, "external_data", list, here, optional=True) or []):
            _check_file_entry(c, ext, f"{here}.external_data[{i}]")
        digest = c.get(entry, "source_sha256", str, here)
        if digest is not None and not _HEX64.match(digest):
            c.fail(f"{here}.source_sha256", "expected 64 lowercase hex digits")


def _check_video(c: _Checker, video: dict) -> None:
    """The `video` block: solver 'euler', S integer timesteps (non-increasing, in [0, 1000]), S + 1 sigmas
    (non-increasing, in [0, 1], the last 0), a finite guidance scale."""
    solver = c.get(video, "solver", str, "video")
    if solver is not None and solver != "euler":
        c.fail("video.solver", f"only 'euler' is supported, got {solver!r}")
    timesteps = c.get(video, "timesteps", list, "video") or []
    sigmas = c.get(video, "sigmas", list, "video") or []
    if c.get(video, "guidance", float, "video") is not None:
        _check_number(c, video["guidance"], "video.guidance", low=0)
    if not timesteps or not all(_is(t, int) and 0 <= t <= 1000 for t in timesteps) \
            or any(a < b for a, b in zip(timesteps, timesteps[1:])):
        c.fail("video.timesteps", "expected a non-empty non-increasing list of integers in [0, 1000]")
    if len(sigmas) != len(timesteps) + 1 or not all(_is(v, float) and 0 <= v <= 1 for v in sigmas) \
            or any(a < b for a, b in zip(sigmas, sigmas[1:])) or (sigmas and sigmas[-1] != 0):
        c.fail("video.sigmas", f"expected {len(timesteps) + 1} non-increasing numbers in [0, 1] ending in 0")
