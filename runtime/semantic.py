"""Semantic checks of a bundle at load: after the signature and the schema, before any session.

`check_semantics(manifest, graphs, memory_limit_bytes)` checks every manifest field the runtime uses
against its range and against the graphs' IO shapes (docs/bundle.md, "Semantic validation"):

- eta.value finite in [0, 100], or exactly ETA_NEVER_STOP_EARLY (101: Q <= 100, so never stops early);
- latency_profile null, or an object whose `stages_ms` (when present) maps stage names to finite ms >= 0;
- gamma: at least one weighted component, every weight finite and > 0, no component twice;
- preprocessing.backbone size == image_encoder input `image` [1, 3, H, W] == model.config.camera size;
  preprocessing.scorer size == scorer_image input `image` [1, 3, Hs, Ws];
- text.n_tokens == the prologue's `text_context` [1, n, D] (schema 2; the table's rows are checked by
  runtime.text_table), or the text graph's `token_ids` [1, n] in a schema-1 bundle;
- every noise input (video_noise, each head's noise_init / noise_steps) == the shape the runtime draws
  from model.config (`runtime.noise.noise_shapes`: DDIM step count, horizon, camera and VAE strides);
- heads: ego_status [1, 8], history [1, 12], trajectory [1, horizon, action_dim]; scorer_traj reads
  trajectories [N, horizon, action_dim] and writes components [N, 6];
- the caption parameters of model.config (three increasing speed bands, a threshold, finite, >= 0);
- the buffers the runtime allocates (every graph IO tensor, dynamic dims at 1) plus the graph and
  external-data files stay under `memory_limit_bytes` (default DEFAULT_MEMORY_LIMIT_BYTES).

Every failure raises BundleError "manifest.json: FIELD is A, but GRAPH FILE ... is B".
"""
from __future__ import annotations

import math
from typing import Mapping

import numpy as np

ETA_NEVER_STOP_EARLY = 101.0
DEFAULT_MEMORY_LIMIT_BYTES = 4 * 2**30
"""4 GiB: far above a tiny-class bundle (a few MB); pass a larger limit for the real preset."""
MAX_STAGE_MS = 1e7
N_COMPONENTS = 6


def _error(field: str, value, other: str):
    from runtime.bundle import BundleError

    return BundleError(f"manifest.json: {field} is {value!r}, {other}")


def _finite(value) -> bool:
    return not isinstance(value, bool) and isinstance(value, (int, float)) and math.isfinite(value)


def _shape(graph, side: str, name: str) -> tuple:
    specs = graph.inputs if side == "input" else graph.outputs
    return next(t.shape for t in specs if t.name == name)


def _expect(field: str, want, graph, side: str, name: str) -> None:
    got = tuple(_shape(graph, side, name))
    if tuple(want) != got:
        raise _error(field, list(want), f"but {graph.file.rel} {side} '{name}' has shape {list(got)}")


def check_scalars(manifest: Mapping) -> None:
    """eta, latency_profile, gamma and caption parameters (no graphs needed)."""
    eta = manifest["eta"]["value"]
    if not (_finite(eta) and (0.0 <= eta <= 100.0 or eta == ETA_NEVER_STOP_EARLY)):
        raise _error("eta.value", eta, f"expected a finite number in [0, 100] or {ETA_NEVER_STOP_EARLY:g} "
                     "(never stop early)")
    profile = manifest.get("latency_profile")
    if profile is not None:
        if not isinstance(profile, Mapping):
            raise _error("latency_profile", type(profile).__name__, "expected an object or null")
        stages = profile.get("stages_ms")
        if stages is not None:
            if not isinstance(stages, Mapping):
                raise _error("latency_profile.stages_ms", type(stages).__name__, "expected an object {stage: ms}")
            for name, ms in stages.items():
                if not (_finite(ms) and 0.0 <= ms <= MAX_STAGE_MS):
                    raise _error(f"latency_profile.stages_ms.{name}", ms,
                                 f"expected a finite number of ms in [0, {MAX_STAGE_MS:g}]")
    gamma = manifest["gamma"]
    weighted = list(gamma["weighted"])
    if not weighted:
        raise _error("gamma.weighted", [], "expected at least one [component, weight > 0]")
    names = list(gamma["multiplicative"]) + [pair[0] for pair in weighted]
    for name in names:
        if names.count(name) > 1:
            raise _error("gamma", name, "a component may appear only once")
    for i, (name, weight) in enumerate(weighted):
        if not (_finite(weight) and weight > 0):
            raise _error(f"gamma.weighted[{i}]", [name, weight], "every weight must be finite and > 0")
    config = manifest["model"]["config"]
    bands = config.get("caption_speed_bands_mps")
    threshold = config.get("caption_turn_threshold_m")
    if not (isinstance(bands, (list, tuple)) and len(bands) == 3 and all(_finite(b) for b in bands)
            and 0 <= bands[0] <= bands[1] <= bands[2] <= 1000):
        raise _error("model.config.caption_speed_bands_mps", bands, "expected three increasing m/s in [0, 1000]")
    if not (_finite(threshold) and 0 <= threshold <= 1000):
        raise _error("model.config.caption_turn_threshold_m", threshold, "expected a finite m value in [0, 1000]")


def check_graph_shapes(manifest: Mapping, graphs: Mapping, exits: tuple[int, ...]) -> None:
    """Manifest fields against the graphs' IO shapes (the runtime writes frames at these shapes)."""
    from runtime.bundle import BundleError
    from runtime.manifest import head_name
    from runtime.noise import head_noise_init_key, head_noise_steps_key, noise_shapes, video_noise_key

    pre = manifest["preprocessing"]
    config = manifest["model"]["config"]
    back, scorer = pre["backbone"], pre["scorer"]
    _expect("preprocessing.backbone (height, width)", (1, 3, back["height"], back["width"]),
            graphs["image_encoder"], "input", "image")
    camera = config.get("camera") if isinstance(config.get("camera"), Mapping) else {}
    if (camera.get("height"), camera.get("width")) != (back["height"], back["width"]):
        raise _error("model.config.camera (height, width)", [camera.get("height"), camera.get("width")],
                     f"but preprocessing.backbone is {[back['height'], back['width']]}")
    _expect("preprocessing.scorer (height, width)", (1, 3, scorer["height"], scorer["width"]),
            graphs["scorer_image"], "input", "image")

    text_graph = manifest["text"].get("graph")
    if text_graph is None:  # schema 2: the text-context table feeds the prologue's text_context [1, n, D]
        context = tuple(_shape(graphs["prologue"], "input", "text_context"))
        n_tokens = manifest["text"]["n_tokens"]
        if len(context) != 3 or context[1] != n_tokens:
            raise _error("text.n_tokens", n_tokens, f"but {graphs['prologue'].file.rel} input 'text_context' has "
                         f"shape {list(context)}")
    else:
        _expect("text.n_tokens", (1, manifest["text"]["n_tokens"]), graphs[text_graph], "input", "token_ids")
        context = _shape(graphs[text_graph], "output", "text_context")
        _expect(f"graphs.{text_graph} output text_context", context, graphs["prologue"], "input", "text_context")

    try:
        shapes = noise_shapes(config)
    except ValueError as exc:
        raise BundleError(f"manifest.json: model.config: {exc}") from None
    head_cfg = config["head"]
    traj = (head_cfg["horizon"], head_cfg["action_dim"])
    _expect("model.config (video noise: image_encoder.z_dim, camera, vae_stride)", shapes[video_noise_key()],
            graphs["prologue"], "input", "video_noise")
    for b in exits:
        head = graphs[head_name(b)]
        _expect("model.config.head (horizon, action_dim)", (1, *shapes[head_noise_init_key(b)]), head,
                "input", "noise_init")
        _expect("model.config.head.ddim_timesteps (DDIM steps, horizon, action_dim)",
                (1, *shapes[head_noise_steps_key(b)]), head, "input", "noise_steps")
        _expect("ego_status (command 4 + velocity 2 + acceleration 2)", (1, 8), head, "input", "ego_status")
        _expect("history (4 poses x (x, y, heading))", (1, 12), head, "input", "history")
        _expect("model.config.head (horizon, action_dim)", (1, *traj), head, "output", "trajectory")
    scorer_traj = graphs["scorer_traj"]
    got = tuple(_shape(scorer_traj, "input", "trajectories"))
    if len(got) != 3 or got[1:] != tuple(traj):
        raise _error("model.config.head (horizon, action_dim)", list(traj),
                     f"but {scorer_traj.file.rel} input 'trajectories' has shape {list(got)}")
    got = tuple(_shape(scorer_traj, "output", "components"))
    if len(got) != 2 or got[1] != N_COMPONENTS:
        raise _error("gamma components", N_COMPONENTS, f"but {scorer_traj.file.rel} output 'components' has "
                     f"shape {list(got)}")


def buffer_bytes(graphs: Mapping) -> int:
    """Bytes the runtime would allocate for IO buffers (dynamic dims at 1) plus every graph file's bytes."""
    total = 0
    for graph in graphs.values():
        total += graph.file.size + sum(e.size for e in graph.external_data)
        for spec in graph.inputs + graph.outputs:
            count = 1
            for dim in spec.shape:
                count *= dim if isinstance(dim, int) else 1
            total += count * np.dtype(spec.dtype).itemsize
    return total


def check_memory(graphs: Mapping, memory_limit_bytes: int) -> None:
    from runtime.bundle import BundleError

    need = buffer_bytes(graphs)
    if need > memory_limit_bytes:
        largest = max(((spec, graph) for graph in graphs.values() for spec in graph.inputs + graph.outputs),
                      key=lambda sg: math.prod(d if isinstance(d, int) else 1 for d in sg[0].shape))
        raise BundleError(f"manifest.json: the graphs need {need / 2**20:.1f} MiB of buffers and weights, more "
                          f"than the memory limit {memory_limit_bytes / 2**20:.1f} MiB (largest tensor: "
                          f"{largest[1].file.rel} '{largest[0].name}' {list(largest[0].shape)}); pass a larger "
                          "memory_limit_bytes for a bigger preset")


def check_semantics(manifest: Mapping, graphs: Mapping, exits: tuple[int, ...],
                    memory_limit_bytes: int = DEFAULT_MEMORY_LIMIT_BYTES) -> None:
    """All the checks of the module docstring; raises BundleError on the first failure."""
    check_scalars(manifest)
    check_graph_shapes(manifest, graphs, exits)
    check_memory(graphs, memory_limit_bytes)
