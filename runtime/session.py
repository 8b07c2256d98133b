"""onnxruntime sessions for a validated bundle, driven by a declarative stage table.

Like onnxruntime-genai's decoder pipeline: every stage names its graph, which store entries feed its
inputs and which receive its outputs. The store holds one preallocated OrtValue per entry on the
provider's device; each stage's IOBinding is bound once at construction and reused for every frame, so
the hidden state never leaves the device between segments. Host data enters only through
`ValueStore.write` (an in-place copy into the bound buffer) or `ValueStore.host` + `commit` (filled in
place: on the CPU the bound buffer itself, so the frame's images and noise are never copied), and leaves
only through `ValueStore.read`.

Store keys: frame inputs `text_context` (the caption's row of the bundle's text table, zero-padded),
`backbone_image`, `scorer_image`, `video_noise`, `ego_status`, `history`, `noise_init@<exit>`,
`noise_steps@<exit>`; intermediates `latent`, `e0`,
`context`, `image_feature`; the hidden state ping-pongs between `hidden#0` and `hidden#1` (the prologue
writes #0, segment k reads #(k % 2) and writes #((k + 1) % 2), head k reads what segment k wrote);
results `trajectory@<exit>` [1, 8, 3] and `components@<exit>` [1, 6] (the scorer is bound with N = 1,
reading the head's trajectory buffer directly). Bundles with video graphs add `video_latent`, `timestep`,
`e`, `velocity` (the video head reads the hidden state the last segment wrote), `decoder_latent` and
`decoded_image` (runtime/video.py).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import onnxruntime as ort

from runtime.bundle import Bundle
from runtime.optimized import ort_level, session_sources

PROVIDER_DEVICES = {
    "CPUExecutionProvider": "cpu",
    "CUDAExecutionProvider": "cuda",
    "TensorrtExecutionProvider": "cuda",
    "ROCMExecutionProvider": "cuda",
    "DmlExecutionProvider": "dml",
}


def device_for(providers: tuple) -> str:
    """Device name for the buffers of the first (highest priority) provider."""
    first = providers[0] if isinstance(providers[0], str) else providers[0][0]
    if first not in PROVIDER_DEVICES:
        raise ValueError(f"provider {first!r} has no known buffer device (known: {', '.join(PROVIDER_DEVICES)})")
    return PROVIDER_DEVICES[first]


@dataclass(frozen=True)
class Stage:
    """One graph call: `key` is its name in timings (e.g. 'prologue', 'segment@5')."""

    key: str
    graph: str
    inputs: tuple[tuple[str, str], ...]   # (graph input name, store key)
    outputs: tuple[tuple[str, str], ...]  # (graph output name, store key)


def hidden_key(index: int) -> str:
    return f"hidden#{index % 2}"


def stage_table(bundle: Bundle) -> dict[str, Stage]:
    """Every stage of a frame, in the order a full trace runs them."""
    stages = [
        Stage("image_encoder", "image_encoder", (("image", "backbone_image"),), (("latent", "latent"),)),
        Stage("prologue", "prologue",
              (("latent", "latent"), ("video_noise", "video_noise"), ("text_context", "text_context")),
              (("hidden", hidden_key(0)), ("e0", "e0"), ("context", "context"))),
        Stage("scorer_image", "scorer_image", (("image", "scorer_image"),), (("image_feature", "image_feature"),)),
    ]
    for k, b in enumerate(bundle.exits):
        stages += [
            Stage(f"segment@{b}", bundle.segment(k).name,
                  (("hidden", hidden_key(k)), ("e0", "e0"), ("context", "context")),
                  (("hidden_out", hidden_key(k + 1)),)),
            Stage(f"head@{b}", bundle.head(k).name,
                  (("hidden", hidden_key(k + 1)), ("ego_status", "ego_status"), ("history", "history"),
                   ("noise_init", f"noise_init@{b}"), ("noise_steps", f"noise_steps@{b}")),
                  (("trajectory", f"trajectory@{b}"),)),
            Stage(f"scorer_traj@{b}", "scorer_traj",
                  (("image_feature", "image_feature"), ("trajectories", f"trajectory@{b}")),
                  (("components", f"components@{b}"),)),
        ]
    if "video_prologue" in bundle.graphs:  # --with-video: the sampler reuses hidden#*, e0 and context
        stages += [
            Stage("video_prologue", "video_prologue",
                  (("latent", "latent"), ("video_latent", "video_latent"), ("text_context", "text_context"),
                   ("timestep", "timestep")),
                  (("hidden", hidden_key(0)), ("e0", "e0"), ("context", "context"), ("e", "e"))),
            Stage("video_head", "video_head", (("hidden", hidden_key(len(bundle.exits))), ("e", "e")),
                  (("velocity", "velocity"),)),
            Stage("image_decoder", "image_decoder", (("latent", "decoder_latent"),), (("image", "decoded_image"),)),
        ]
    return {s.key: s for s in stages}


class ValueStore:
    """Name-keyed OrtValues, preallocated on one device with static shapes (dynamic dims bound to 1)."""

    def __init__(self, device: str, device_id: int = 0) -> None:
        self.device, self.device_id = device, device_id
        self._values: dict[str, ort.OrtValue] = {}
        self._specs: dict[str, tuple[tuple[int, ...], np.dtype]] = {}
        self._host: dict[str, np.ndarray] = {}

    def declare(self, key: str, shape: tuple, dtype: str, where: str) -> None:
        concrete = tuple(d if isinstance(d, int) else 1 for d in shape)
        spec = (concrete, np.dtype(dtype))
        if key in self._specs:
            if self._specs[key] != spec:
                raise ValueError(f"{where}: store entry '{key}' is {spec}, already declared as {self._specs[key]}")
            return
        self._specs[key] = spec
        self._values[key] = ort.OrtValue.ortvalue_from_shape_and_type(list(concrete), spec[1], self.device,
                                                                      self.device_id)
        # CPU: a numpy view of the bound buffer itself (OrtValue.numpy() shares its memory); else a staging copy
        self._host[key] = self._values[key].numpy() if self.device == "cpu" else np.empty(concrete, spec[1])

    def value(self, key: str) -> ort.OrtValue:
        return self._values[key]

    def shape(self, key: str) -> tuple[int, ...]:
        return self._specs[key][0]

    def write(self, key: str, array: np.ndarray) -> None:
        """Copy host `array` into the bound buffer (shape and dtype must match exactly)."""
        shape, dtype = self._specs[key]
        array = np.ascontiguousarray(array, dtype=dtype).reshape(shape)
        self._values[key].update_inplace(array)

    def host(self, key: str) -> np.ndarray:
        """A C-contiguous host array of the entry's shape and dtype to fill in place, then `commit(key)`: on
        the CPU it is the bound buffer itself (no copy at all), on a device a host staging array."""
        return self._host[key]

    def commit(self, key: str) -> None:
        """Make what was written into `host(key)` the bound value (a host-to-device copy off the CPU)."""
        if self.device != "cpu":
            self._values[key].update_inplace(self._host[key])

    def read(self, key: str) -> np.ndarray:
        """A host copy (the buffer is overwritten by the next frame)."""
        return np.array(self._values[key].numpy(), copy=True)


def session_options(intra_op_threads: int | None, inter_op_threads: int | None,
                    deterministic: bool, allow_spinning: bool = False) -> ort.SessionOptions:
    """Options shared by every session of a bundle.

    Spinning is off by default: a bundle has ~20 sessions, each with its own intra-op pool, and their
    spinning workers starved opencv and each other on a 2-core machine (measured: preprocess 166 ms
    -> 21 ms median per frame with spinning off).
    """
    so = ort.SessionOptions()
    so.add_session_config_entry("session.intra_op.allow_spinning", "1" if allow_spinning else "0")
    so.add_session_config_entry("session.inter_op.allow_spinning", "1" if allow_spinning else "0")
    if intra_op_threads is not None:
        so.intra_op_num_threads = int(intra_op_threads)
    if inter_op_threads is not None:
        so.inter_op_num_threads = int(inter_op_threads)
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.use_deterministic_compute = bool(deterministic)
    so.log_severity_level = 3
    return so


def _session(rel: str, source, options: ort.SessionOptions, providers: tuple) -> ort.InferenceSession:
    """onnxruntime session of one validated graph (`source`: its verified bytes or path; `rel`: its file in
    the bundle); a graph onnxruntime refuses is a BundleError naming it."""
    from runtime.bundle import BundleError

    try:
        return ort.InferenceSession(source, options, providers=list(providers))
    except (KeyboardInterrupt, SystemExit):
        raise
    except BaseException as exc:  # noqa: BLE001 - Fail, InvalidGraph, MemoryError (bad_alloc), ...
        text = " ".join(str(exc).split())[:300]
        raise BundleError(f"{rel}: onnxruntime cannot build a session ({type(exc).__name__}: {text})") \
            from None


class StageRunner:
    """Sessions for every graph of a bundle, the store, and one IOBinding per stage bound once."""

    def __init__(self, bundle: Bundle, providers=("CPUExecutionProvider",), intra_op_threads: int | None = None,
                 inter_op_threads: int | None = None, deterministic: bool = True,
                 allow_spinning: bool = False, optimized: str = "auto") -> None:
        """optimized: build sessions from the bundle's saved optimized graphs when this onnxruntime made
        them ('auto', else the source graphs; `self.sources.note` says why), 'require' them (BundleError
        otherwise) or never use them ('off'); see runtime.optimized."""
        self.providers = tuple(providers)
        if not self.providers:
            raise ValueError("providers must name at least one execution provider")
        available = set(ort.get_available_providers())
        for p in self.providers:
            name = p if isinstance(p, str) else p[0]
            if name not in available:
                raise ValueError(f"execution provider {name!r} is not available "
                                 f"(this onnxruntime has: {', '.join(sorted(available))})")
        self.device = device_for(self.providers)
        self.stages = stage_table(bundle)
        options = session_options(intra_op_threads, inter_op_threads, deterministic, allow_spinning)
        self.sources = session_sources(bundle, self.providers, optimized)
        options.graph_optimization_level = ort_level(self.sources.level)
        specs = bundle.optimized if self.sources.optimized else bundle.graphs  # for the file names in errors
        self.sessions = {name: _session(specs[name].file.rel, source, options, self.providers)
                         for name, source in self.sources.sources.items()}
        self.store = ValueStore(self.device)
        for stage in self.stages.values():
            graph = bundle.graphs[stage.graph]
            for graph_name, key in stage.inputs:
                spec = graph.input(graph_name)
                self.store.declare(key, spec.shape, spec.dtype, f"{graph.file.rel} input '{graph_name}'")
            for graph_name, key in stage.outputs:
                spec = graph.output(graph_name)
                self.store.declare(key, spec.shape, spec.dtype, f"{graph.file.rel} output '{graph_name}'")
        self._bindings = {}
        for stage in self.stages.values():
            binding = self.sessions[stage.graph].io_binding()
            for graph_name, key in stage.inputs:
                binding.bind_ortvalue_input(graph_name, self.store.value(key))
            for graph_name, key in stage.outputs:
                binding.bind_ortvalue_output(graph_name, self.store.value(key))
            self._bindings[stage.key] = binding

    def run(self, stage_key: str) -> None:
        """Run one stage on the bound buffers (inputs must have been written or produced earlier)."""
        self.sessions[self.stages[stage_key].graph].run_with_iobinding(self._bindings[stage_key])
