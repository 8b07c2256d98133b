"""`awam trace BUNDLE --scenes DIR --out TRACES`: run every exit on each scene and record a trace.

`awam trace --merge OUT PART...` joins shard files. The format is docs/traces.md.
"""
from __future__ import annotations

import argparse
import datetime as _dt
import math
import platform
import sys
import time
from dataclasses import dataclass

from runtime.trust_cli import trust_kwargs
from calibration.traces import (COMMON_STAGES, EXIT_STAGES, TraceError, TraceWriter, make_header, make_record,
                                merge_traces, parse_shard, shard_of)
from runtime.noise import scene_seed


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("bundle", nargs="?", help="bundle directory (not with --merge)")
    parser.add_argument("--scenes", help="directory of scene .npz files")
    parser.add_argument("--out", help="trace file to write or resume (JSON Lines)")
    parser.add_argument("--shard", default="0/1", help="i/n: trace only the scenes whose id hashes to shard i of n")
    parser.add_argument("--threads", type=int, help="onnxruntime intra-op threads (recorded in the header)")
    parser.add_argument("--seed", type=int, default=0, help="base seed; each scene's plan seed derives from it and its id")
    parser.add_argument("--limit", type=int, help="trace at most this many new scenes")
    parser.add_argument("--no-evaluate", action="store_true", help="do not score the trajectories with scenes.evaluator")
    parser.add_argument("--on-error", choices=("stop", "skip"), default="stop",
                        help="a bad scene stops the run (default), or is skipped and listed in OUT.skipped.jsonl "
                             "and the summary (exit status 1 at the end if any was skipped)")
    from runtime.trust_cli import add_trust_arguments

    add_trust_arguments(parser)
    parser.add_argument("--merge", nargs="+", metavar=("OUT", "PART"), help="merge shard traces PART... into OUT")


class Progress:
    """The trace's progress bar on stderr (awam.progress: in place on a terminal, plain lines otherwise)."""

    def __init__(self, total: int, label: str):
        from awam.progress import bar

        self._bar = bar(max(total, 0), label)

    def step(self, note: str = "") -> None:
        self._bar.set_postfix_str(note, refresh=False)
        self._bar.update(1)
        if self._bar.n >= self._bar.total:
            self._bar.close()


@dataclass
class TraceRunReport:
    out: str
    shard: tuple[int, int]
    in_shard: int
    already_done: int
    traced: int
    evaluated: bool
    seconds: float
    skips: object = None
    """scenes.skip_log.SkipLog of the run: `items` are the (file, reason) skipped with on_error='skip'."""


def _evaluator():
    try:
        from scenes import evaluator
    except ImportError:  # not built yet (scenes/ without evaluator.py)
        return None
    return evaluator


def run_trace(bundle_dir, scenes_dir, out, *, shard: tuple[int, int] = (0, 1), threads: int | None = None,
              base_seed: int = 0, evaluate: bool = True, limit: int | None = None,
              progress: bool = True, on_error: str = "stop", trust=None) -> TraceRunReport:
    """Trace every scene of `scenes_dir` in `shard` into `out` (resuming it), with true scores from
    scenes.evaluator when `evaluate`. Returns what was done.

    A scene that cannot be read, planned or scored raises TraceError naming its file (on_error='stop'),
    or, with on_error='skip', is listed (file, reason) in `<out>.skipped.jsonl` and the report and the
    run goes on. `trust`: keyword arguments for load_bundle (trusted_keys, allow_unsigned, ...)."""
    from scenes.skip_log import SkipLog
    from calibration.calibrate import bundle_identity
    from runtime.bundle import load_bundle
    from runtime.planner import Runtime
    from scenes.io import load_scene, scene_paths

    t0 = time.monotonic()
    bundle = load_bundle(bundle_dir, **(trust or {}))
    manifest = bundle.manifest_dict() if hasattr(bundle, "manifest_dict") else dict(bundle.manifest)
    exits = list(bundle.exits)
    header = make_header(bundle_manifest_sha256=bundle.manifest_sha256, exits=exits, stages=COMMON_STAGES,
                         bundle_identity=bundle_identity(manifest), bundle_source=manifest["model"]["source"],
                         threads=threads, host=platform.node(), machine=platform.machine(),
                         created=_dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
                         seed_rule=f"runtime.noise.scene_seed(scene_id, {base_seed})", base_seed=base_seed,
                         shard=f"{shard[0]}/{shard[1]}", runtime="onnxruntime CPUExecutionProvider")
    evaluator = _evaluator() if evaluate else None
    if evaluate and evaluator is None:
        print("awam trace: scenes.evaluator is not available; traces carry no true scores (use --navsim-csv "
              "or --scores in awam calibrate)", file=sys.stderr)
    header["evaluator"] = "scenes.evaluator" if evaluator is not None else None
    if evaluator is not None:  # what true_score / true_score_epdms hold (docs/traces.md, scenes/README.md)
        header["evaluator_metrics"] = {"true_score": "pdms", "true_score_epdms": "epdms", "ep_reference": "pdm"}
    paths = scene_paths(scenes_dir)
    writer = TraceWriter(out, header)
    skips = SkipLog(f"{out}.skipped.jsonl", on_error)
    try:
        runtime = Runtime(bundle, intra_op_threads=threads)
        todo, in_shard = [], 0
        for path in paths:
            with skips.guard(path):
                scene = load_scene(path)
            if skips.last_failed:
                continue
            if shard_of(scene.scene_id, shard[1]) != shard[0]:
                continue
            in_shard += 1
            if scene.scene_id not in writer.done:
                todo.append(path)
        already = in_shard - len(todo)
        if limit is not None:
            todo = todo[:limit]
        bar = Progress(len(todo), f"trace shard {shard[0]}/{shard[1]}") if progress else None
        traced = 0
        for path in todo:
            with skips.guard(path):
                scene = load_scene(path)
                seed = scene_seed(scene.scene_id, base_seed)
                result = runtime.plan(scene.camera, scene.ego_history, scene.command, seed=seed, mode="trace")
                record = record_from_result(scene.scene_id, seed, exits, result, evaluator, scene)
            if not skips.last_failed:
                writer.append(record)
                traced += 1
            if bar:
                bar.step(path.stem)
    finally:
        writer.close()
        skips.close()
    return TraceRunReport(str(out), shard, in_shard, already, traced, evaluator is not None, time.monotonic() - t0,
                          skips=skips)


def record_from_result(scene_id: str, seed: int, exits: list[int], result, evaluator=None, scene=None) -> dict:
    """A trace line from a trace-mode PlanResult (every exit attempted), plus evaluator true scores."""
    import numpy as np

    by_exit = {a.exit: a for a in result.attempts}
    if sorted(by_exit) != exits:
        raise TraceError(f"scene {scene_id}: trace mode attempted exits {sorted(by_exit)}, expected {exits}")
    trajs = np.stack([by_exit[e].trajectory for e in exits])
    missing = [k for k in COMMON_STAGES if k not in result.timings_ms]
    missing += [f"{s}@{e}" for e in exits for s in EXIT_STAGES if f"{s}@{e}" not in result.timings_ms]
    if missing:
        raise TraceError(f"scene {scene_id}: the runtime reported no time for stage(s) {missing}")
    true = true_epdms = None
    if evaluator is not None:
        scored = evaluator.evaluate_all(scene, trajs)
        true, true_epdms = ([v if math.isfinite(v) else None
                             for v in np.asarray(scored[m]["score"], dtype=np.float64).reshape(len(exits)).tolist()]
                            for m in ("pdms", "epdms"))
    return make_record(
        scene_id=scene_id, seed=seed, exits=exits, trajectories=trajs,
        components=np.stack([by_exit[e].components for e in exits]), q=[by_exit[e].q for e in exits],
        exit_ms={e: {s: result.timings_ms[f"{s}@{e}"] for s in EXIT_STAGES} for e in exits},
        common_ms={k: result.timings_ms[k] for k in COMMON_STAGES}, true_scores=true, true_scores_epdms=true_epdms,
        extra={"total_ms": float(result.total_ms), "selected_exit": int(result.selected_exit)})


def run(args) -> int:
    try:
        if args.merge:
            if args.bundle or args.scenes or args.out:
                raise ValueError("--merge OUT PART... takes no bundle, --scenes or --out")
            if len(args.merge) < 2:
                raise ValueError("--merge needs OUT and at least one PART")
            rep = merge_traces(args.merge[0], args.merge[1:])
            print(f"merged {rep.scenes} scenes from {len(rep.parts)} part(s) ({', '.join(map(str, rep.per_part))}) "
                  f"into {rep.out}")
            return 0
        if not args.bundle or not args.scenes or not args.out:
            raise ValueError("usage: awam trace BUNDLE --scenes DIR --out TRACES [--shard i/n] | --merge OUT PART...")
        if args.threads is not None and args.threads < 1:
            raise ValueError("--threads must be >= 1")
        shard = parse_shard(args.shard)
        rep = run_trace(args.bundle, args.scenes, args.out, shard=shard, threads=args.threads, base_seed=args.seed,
                        evaluate=not args.no_evaluate, limit=args.limit, on_error=args.on_error,
                        trust=trust_kwargs(args, "awam trace"))
    except (ValueError, OSError) as exc:  # TraceError, BundleError, SceneFileError are ValueErrors
        print(f"awam trace: {exc}", file=sys.stderr)
        return 2
    print(f"traced {rep.traced} scene(s) into {rep.out} (shard {rep.shard[0]}/{rep.shard[1]}: {rep.in_shard} scenes, "
          f"{rep.already_done} already present) in {rep.seconds:.1f}s"
          + ("" if rep.evaluated else "; no true scores (no evaluator)"))
    return rep.skips.report("awam trace")
