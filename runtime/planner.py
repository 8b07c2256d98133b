"""`Runtime.plan`: Algorithm 1 (docs/contracts.md) on one frame with onnxruntime only.

Per frame: preprocess (opencv), caption -> text context (a row of the bundle's text table), image encoder,
prologue, scorer image feature (once), then per exit in order only the segment not yet run, that exit's
head and the scorer; the tie rule and the stop rule are those of models.planner.select_adaptive.
Randomness is explicit: `runtime.noise.draw_plan_noise(config, seed)` unless the caller passes `noise`.
Timings (ms) use the stage names of the contract: 'preprocess', 'text', 'image_encoder', 'prologue',
'scorer_image', per attempted exit 'segment@L', 'head@L', 'scorer_traj@L'.
"""
from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass, field
from typing import Mapping

import numpy as np
import numpy.random  # noqa: F401 - lazily imported by numpy otherwise, on the first frame's clock

from runtime.bundle import Bundle, BundleError
from runtime.gamma import Gamma
from runtime.noise import draw_plan_noise, head_noise_init_key, head_noise_steps_key, video_noise_key
from runtime.preprocess import preprocess
from runtime.release import record_release
from runtime.session import StageRunner
from runtime.text import build_caption

MODES = ("adaptive", "fixed", "full", "trace")
COMMANDS = ("left", "straight", "right", "unknown")


@dataclass(frozen=True)
class ExitAttempt:
    exit: int
    trajectory: np.ndarray
    """[8, 3] float32 (x_m, y_m, heading_rad), current rear-axle frame."""
    components: np.ndarray
    """[6] float32, order nc, dac, ddc, ttc, ep, comf."""
    q: float
    """100 * Gamma(components), points."""


@dataclass
class PlanResult:
    trajectory: np.ndarray
    """[8, 3] float32 of the selected exit."""
    exit_block: int
    """The exit where computation stopped (the last attempted)."""
    selected_exit: int
    """The exit whose trajectory is returned."""
    attempts: list[ExitAttempt]
    timings_ms: dict[str, float] = field(default_factory=dict)
    total_ms: float = 0.0
    deadline_hit: bool = False
    """True when a deadline stopped the planner before it would have stopped by eta."""
    caption: str = ""

    @property
    def q(self) -> float:
        return next(a.q for a in self.attempts if a.exit == self.selected_exit)


def head_inputs(ego_history: np.ndarray, command: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(ego_status [8] = command, velocity, acceleration of the current row; history [12] = (x, y, heading)
    of the 4 rows, oldest first), float32 (docs/contracts.md)."""
    ego_status = np.concatenate([command, ego_history[-1, 3:5], ego_history[-1, 5:7]]).astype(np.float32)
    return ego_status, ego_history[:, :3].reshape(12).astype(np.float32)


class PlanError(ValueError):
    """A frame the planner refuses, or a stage that produced a non-finite output (the message names it)."""


ORIGIN_TOLERANCE = 1e-3
"""|x|, |y| (m) and |heading| (rad) of the current ego pose allowed around the origin: the history is in
the current rear-axle frame, so its last row is (0, 0, 0) up to float noise."""


def _check_frame(ego_history, command) -> tuple[np.ndarray, np.ndarray]:
    try:
        ego_history = np.asarray(ego_history, dtype=np.float32)
        command = np.asarray(command, dtype=np.float32)
    except (TypeError, ValueError) as exc:
        raise PlanError(f"ego_history and command must be numeric arrays ({exc})") from None
    if ego_history.shape != (4, 7):
        raise PlanError(f"ego_history must be [4, 7] (x, y, heading, vx, vy, ax, ay), got {ego_history.shape}")
    if command.shape != (4,):
        raise PlanError(f"command must be one-hot [4] (left, straight, right, unknown), got {command.shape}")
    if not (np.all(np.isfinite(ego_history)) and np.all(np.isfinite(command))):
        raise PlanError("ego_history and command must be finite")
    if np.count_nonzero(command == 1.0) != 1 or np.count_nonzero(command) != 1:
        raise PlanError(f"command must be one-hot (one 1, three 0), got {command.tolist()}")
    pose = ego_history[-1, :3]
    if np.max(np.abs(pose)) > ORIGIN_TOLERANCE:
        raise PlanError(f"ego_history's current row must be at the origin (x, y, heading within "
                        f"{ORIGIN_TOLERANCE}), got {pose.tolist()}")
    return ego_history, command


def _is_number(value) -> bool:
    """A real number (Python or numpy), not a bool."""
    return not isinstance(value, bool) and isinstance(value, (int, float, np.integer, np.floating))


def _check_finite(array: np.ndarray, stage: str, name: str) -> None:
    if not np.all(np.isfinite(array)):
        raise PlanError(f"stage '{stage}' produced a non-finite {name} ({int(np.sum(~np.isfinite(array)))} of "
                        f"{array.size} values NaN/inf); no plan is returned")


def command_one_hot(name: str) -> np.ndarray:
    if name not in COMMANDS:
        raise ValueError(f"command must be one of {COMMANDS}, got {name!r}")
    out = np.zeros(4, dtype=np.float32)
    out[COMMANDS.index(name)] = 1.0
    return out


class LatencyProfile:
    """Predicted cost (ms) of each stage for the deadline rule.

    From manifest['latency_profile']['stages_ms'] ({stage key: ms}, keys as in PlanResult.timings_ms)
    when present; stages it lacks fall back to the last time this runtime measured them, else 0.
    """

    def __init__(self, manifest_profile: Mapping | None) -> None:
        stages = (manifest_profile or {}).get("stages_ms") or {}
        self._fixed = {str(k): float(v) for k, v in stages.items() if isinstance(v, (int, float))}
        self._observed: dict[str, float] = {}

    def observe(self, timings_ms: Mapping[str, float]) -> None:
        self._observed.update(timings_ms)

    def cost_ms(self, stage: str) -> float:
        return self._fixed.get(stage, self._observed.get(stage, 0.0))


class Runtime:
    """A bundle's sessions, ready to plan frames.

    Thread use: `plan` (and `warm_up`) serialise on one lock, because every stage reads and writes the
    same bound buffers; a second thread waits for the first frame to finish (it never sees another
    frame's buffers). For parallel planning build one Runtime per thread.
    """

    def __init__(self, bundle: Bundle, providers=("CPUExecutionProvider",), intra_op_threads: int | None = None,
                 inter_op_threads: int | None = None, deterministic: bool = True,
                 allow_spinning: bool = False, optimized: str = "auto") -> None:
        if not isinstance(bundle, Bundle) or bundle.trust is None:
            raise BundleError("Runtime needs a Bundle returned by runtime.bundle.load_bundle(path, "
                              "trusted_keys=[...]) (or allow_unsigned=True), which checks its signature; got "
                              f"{type(bundle).__name__} without a trust decision")
        self.bundle = bundle
        self._lock = threading.RLock()
        self.config = bundle.config()
        self.runner = StageRunner(bundle, providers, intra_op_threads, inter_op_threads, deterministic, allow_spinning,
                                  optimized)
        if bundle.release_state is not None:  # the sessions exist: this release is the one the vehicle runs
            record_release(bundle.release_state, bundle.release, bundle.manifest_sha256)
        self.gamma = Gamma.from_manifest(bundle.manifest["gamma"])
        self.preprocessing = bundle.manifest["preprocessing"]
        self.latency = LatencyProfile(bundle.manifest["latency_profile"])
        store = self.runner.store
        self._noise_shapes = {video_noise_key(): store.shape("video_noise")}
        for b in bundle.exits:
            self._noise_shapes[head_noise_init_key(b)] = store.shape(f"noise_init@{b}")[1:]
            self._noise_shapes[head_noise_steps_key(b)] = store.shape(f"noise_steps@{b}")[1:]
        # Frame inputs are filled in place (ValueStore.host: on the CPU the bound buffers themselves):
        # noise key -> (store key, host array of the noise's shape), the two images, the text context.
        self._noise_buffers = {video_noise_key(): ("video_noise", store.host("video_noise"))}
        for b in bundle.exits:
            self._noise_buffers[head_noise_init_key(b)] = (f"noise_init@{b}", store.host(f"noise_init@{b}")[0])
            self._noise_buffers[head_noise_steps_key(b)] = (f"noise_steps@{b}", store.host(f"noise_steps@{b}")[0])
        self._noise_out = {key: array for key, (_, array) in self._noise_buffers.items()}
        self._images = (store.host("backbone_image"), store.host("scorer_image"))

    @classmethod
    def from_path(cls, path, *, trusted_keys=None, allow_unsigned: bool = False, release_state=None,
                  memory_limit_bytes: int | None = None, **kwargs) -> "Runtime":
        """load_bundle(path, trusted_keys=..., ...) then Runtime(bundle, **kwargs): refuses an unsigned
        bundle, a bad signature or an unknown key before any session exists."""
        from runtime.bundle import load_bundle

        return cls(load_bundle(path, trusted_keys=trusted_keys, allow_unsigned=allow_unsigned,
                               release_state=release_state, memory_limit_bytes=memory_limit_bytes), **kwargs)

    def warm_up(self, frames: int = 1) -> None:
        """Plan `frames` blank frames through every exit so that one-time costs (first-call allocations,
        opencv and onnxruntime thread pools) stay out of the first real frame's timings."""
        pre = self.preprocessing["backbone"]
        image = np.zeros((int(pre["height"]), int(pre["width"]), 3), dtype=np.uint8)
        history = np.zeros((4, 7), dtype=np.float32)
        with self._lock:
            for _ in range(frames):
                self.plan(image, history, np.array([0, 0, 0, 1], dtype=np.float32), seed=0, mode="trace")

    # -- per-frame pieces ------------------------------------------------------------------------------

    def _text(self, caption: str) -> None:
        """Write the caption's text context (zero-padded to the prologue's rows); a caption the bundle's
        table lacks raises runtime.text_table.UnknownCaption (a BundleError)."""
        rows = self.bundle.text.lookup(caption)
        buffer = self.runner.store.host("text_context")
        buffer[0, :rows.shape[0]] = rows
        buffer[0, rows.shape[0]:] = 0.0
        self.runner.store.commit("text_context")

    def _check_noise(self, seed: int | None, noise: Mapping | None) -> None:
        if noise is None:
            if seed is None:
                raise ValueError("plan needs a seed or an explicit noise dict")
            return
        if not isinstance(noise, Mapping):
            raise PlanError(f"noise must be a mapping of arrays, got {type(noise).__name__}")
        for key, shape in self._noise_shapes.items():
            if key not in noise:
                raise PlanError(f"noise has no '{key}' (keys: {', '.join(sorted(map(str, noise)))})")
            value = np.asarray(noise[key])
            if value.shape != tuple(shape) or value.dtype != np.float32:
                raise PlanError(f"noise '{key}' is {value.dtype} {value.shape}, expected float32 {tuple(shape)}")
            if not np.all(np.isfinite(value)):
                raise PlanError(f"noise '{key}' contains NaN or infinite values")

    def _write_noise(self, seed: int | None, noise: Mapping | None) -> None:
        """Every draw of the frame into its bound buffer: drawn there from the seed, or the caller's arrays
        (checked by _check_noise) copied in."""
        if noise is None:
            draw_plan_noise(self.config, seed, out=self._noise_out)
        else:
            for key, array in self._noise_out.items():
                array[...] = noise[key]
        for store_key, _ in self._noise_buffers.values():
            self.runner.store.commit(store_key)

    def _exits_to_decode(self, mode: str, exit: int | None) -> list[int]:
        exits = self.bundle.exits
        if not isinstance(mode, str) or mode not in MODES:
            raise PlanError(f"mode must be one of {MODES}, got {mode!r}")
        if mode == "fixed":
            if isinstance(exit, bool) or not isinstance(exit, (int, np.integer)) or int(exit) not in exits:
                raise PlanError(f"fixed mode needs exit in {list(exits)} (an int), got {exit!r}")
            return [int(exit)]
        if exit is not None:
            raise PlanError(f"exit is only for mode 'fixed' (mode is {mode!r})")
        return [exits[-1]] if mode == "full" else list(exits)

    def _first_non_finite(self, exit_block: int) -> tuple[str, str]:
        """(stage, store key) of the earliest stage output that is non-finite, for an exit whose trajectory
        is. Only on that failure path: the stages up to the exit are run again on the same bound inputs
        (deterministic) and each output is checked as it is produced."""
        store, run, exits = self.runner.store, self.runner.run, self.bundle.exits
        if not np.all(np.isfinite(store.read("text_context"))):
            return "text", "text_context"
        steps = [("image_encoder", ("latent",)), ("prologue", ("hidden#0", "e0", "context"))]
        steps += [(f"segment@{e}", (f"hidden#{(j + 1) % 2}",)) for j, e in enumerate(exits[:exits.index(exit_block) + 1])]
        for stage, keys in steps:
            run(stage)
            for key in keys:
                if not np.all(np.isfinite(store.read(key))):
                    return stage, key
        return f"head@{exit_block}", f"trajectory@{exit_block}"

    def _exit_cost_ms(self, segments_run: int, exit_block: int) -> float:
        """Predicted ms to decode and score `exit_block` when `segments_run` segments have run."""
        exits = self.bundle.exits
        cost = sum(self.latency.cost_ms(f"segment@{exits[k]}") for k in range(segments_run, exits.index(exit_block) + 1))
        return cost + self.latency.cost_ms(f"head@{exit_block}") + self.latency.cost_ms(f"scorer_traj@{exit_block}")

    # -- the frame ---------------------------------------------------------------------------------------

    def plan(self, image_uint8_rgb: np.ndarray, ego_history, command, seed: int | None = 0,
             noise: Mapping | None = None, mode: str = "adaptive", eta: float | None = None,
             exit: int | None = None, deadline_ms: float | None = None) -> PlanResult:
        """Plan one frame.

        image_uint8_rgb: uint8 H x W x 3 RGB, any size. ego_history: [4, 7] (rows oldest -> current, x_m,
        y_m, heading_rad, vx_mps, vy_mps, ax_mps2, ay_mps2, current rear-axle frame). command: one-hot [4]
        (left, straight, right, unknown). seed / noise: see runtime.noise (noise wins when given).
        mode: 'adaptive' (eta, default the manifest's), 'fixed' (exit), 'full', 'trace'.
        deadline_ms: before each exit, if the elapsed time plus the exit's predicted cost (LatencyProfile)
        would pass the deadline, stop and return the best so far with deadline_hit (the first exit decoded
        always runs, flagged when predicted to overrun).
        """
        with self._lock:  # one frame at a time: the stages share bound buffers (see the class docstring)
            return self._plan(image_uint8_rgb, ego_history, command, seed, noise, mode, eta, exit, deadline_ms)

    def _plan(self, image_uint8_rgb, ego_history, command, seed, noise, mode, eta, exit, deadline_ms) -> PlanResult:
        clock = time.perf_counter
        start = clock()
        to_decode = self._exits_to_decode(mode, exit)
        if eta is None:
            eta = self.bundle.eta
        if not _is_number(eta):
            raise PlanError(f"eta must be a number, got {eta!r}")
        eta = float(eta)
        if math.isnan(eta):
            raise PlanError("eta is NaN")
        stop_eta = eta if mode == "adaptive" else math.inf
        if deadline_ms is not None and not (_is_number(deadline_ms) and deadline_ms > 0
                                            and math.isfinite(deadline_ms)):
            raise PlanError(f"deadline_ms must be a positive finite number, got {deadline_ms!r}")
        ego_history, command = _check_frame(ego_history, command)
        self._check_noise(seed, noise)
        run, store = self.runner.run, self.runner.store
        timings: dict[str, float] = {}

        t = clock()
        preprocess(image_uint8_rgb, self.preprocessing, out=self._images)  # into the bound image buffers
        store.commit("backbone_image")
        store.commit("scorer_image")
        ego_status, history = head_inputs(ego_history, command)
        store.write("ego_status", ego_status[None])
        store.write("history", history[None])
        self._write_noise(seed, noise)  # every exit's draws, before any stage runs
        timings["preprocess"] = (clock() - t) * 1e3

        t = clock()
        caption = build_caption(ego_history, self.config)
        self._text(caption)
        timings["text"] = (clock() - t) * 1e3
        for stage in ("image_encoder", "prologue", "scorer_image"):
            t = clock()
            run(stage)
            timings[stage] = (clock() - t) * 1e3

        attempts: list[ExitAttempt] = []
        best: ExitAttempt | None = None
        deadline_hit = False
        segments_run = 0
        exits = self.bundle.exits
        for b in to_decode:
            target = exits.index(b)
            if deadline_ms is not None and (clock() - start) * 1e3 + self._exit_cost_ms(segments_run, b) > deadline_ms:
                deadline_hit = True
                if attempts:  # return the best so far; with none yet, the first exit runs regardless
                    break
            while segments_run <= target:  # only the blocks not yet run
                key = f"segment@{exits[segments_run]}"
                t = clock()
                run(key)
                timings[key] = (clock() - t) * 1e3
                segments_run += 1
            for key in (f"head@{b}", f"scorer_traj@{b}"):
                t = clock()
                run(key)
                timings[key] = (clock() - t) * 1e3
            trajectory = store.read(f"trajectory@{b}")[0]
            if not np.all(np.isfinite(trajectory)):
                stage, key = self._first_non_finite(b)
                raise PlanError(f"stage '{stage}' produced a non-finite '{key}' (the trajectory of exit {b} is "
                                "NaN/inf); no plan is returned")
            components = store.read(f"components@{b}")[0]
            if not np.all(np.isfinite(components)):
                feature_ok = np.all(np.isfinite(store.read("image_feature")))
                _check_finite(components, f"scorer_traj@{b}" if feature_ok else "scorer_image",
                              "components" if feature_ok else "image_feature")
            attempt = ExitAttempt(b, trajectory, components, self.gamma.q(components))
            if not math.isfinite(attempt.q):
                raise PlanError(f"Q of exit {b} is {attempt.q} (Gamma of the scorer_traj@{b} components)")
            attempts.append(attempt)
            if best is None or attempt.q > best.q:  # strictly greater: ties keep the earlier exit
                best = attempt
            if best.q >= stop_eta:
                break
        self.latency.observe(timings)
        total_ms = (clock() - start) * 1e3
        return PlanResult(trajectory=best.trajectory, exit_block=attempts[-1].exit, selected_exit=best.exit,
                          attempts=attempts, timings_ms=timings, total_ms=total_ms, deadline_hit=deadline_hit,
                          caption=caption)
