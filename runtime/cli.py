"""`awam plan BUNDLE (--scene S.npz | --image IMG (--speed V | --history H) --command C)`: plan one frame
with a bundle (onnxruntime only).

The frame comes from a scene file (its camera image, ego history and command; the plan is then also
scored by the scenes evaluator against the scene's ground truth), or from an image plus either a speed V
(a straight-line history at constant V m/s along x, 2 Hz, current pose at the origin) or a history file
of the 4 past poses (runtime.history_file). Prints the caption the runtime builds from the history
(runtime.text), the trajectory, the exit taken, Q per attempted exit and the per-stage timings, or one
JSON object with --json; `--out PNG` draws the plan on the camera image and a bird's-eye view.
Exit status 0 on success, 2 on bad input (image, scene, history, bundle, options).

scenes/ (evaluator, scene files, the picture) and matplotlib are imported only for --scene and --out,
so the plain image path needs nothing beyond the runtime's own dependencies.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time

MODES = ("adaptive", "fixed", "full", "trace")
COMMANDS = ("left", "straight", "right", "unknown")


def straight_history(speed_mps: float) -> "np.ndarray":
    """[4, 7] ego history at constant speed along x: rows at t = -1.5, -1.0, -0.5, 0 s."""
    import numpy as np

    history = np.zeros((4, 7), dtype=np.float32)
    history[:, 0] = [-1.5 * speed_mps, -1.0 * speed_mps, -0.5 * speed_mps, 0.0]
    history[:, 3] = speed_mps
    return history


def read_rgb(path: str) -> "np.ndarray":
    """uint8 H x W x 3 RGB from an image file (opencv reads BGR); ValueError naming the file."""
    import cv2

    if not os.path.isfile(path):
        raise ValueError(f"{path}: image file does not exist")
    try:
        image = cv2.imread(path, cv2.IMREAD_COLOR)
    except cv2.error as exc:  # e.g. a header claiming more pixels than opencv's limit
        raise ValueError(f"{path}: not a readable image ({' '.join(str(exc).split())[-200:]})") from None
    if image is None:
        raise ValueError(f"{path}: not a readable image (opencv could not decode it)")
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("bundle", help="bundle directory written by 'awam export'")
    frame = parser.add_mutually_exclusive_group(required=True)
    frame.add_argument("--scene", help="scene file (.npz, scenes/README.md): image, history, command and the "
                                       "ground truth the plan is scored against")
    frame.add_argument("--image", help="camera image (PNG/JPEG), any size; read as RGB")
    ego = parser.add_mutually_exclusive_group()
    ego.add_argument("--speed", type=float, help="ego speed V in m/s (straight-line history), with --image")
    ego.add_argument("--history", help="JSON or CSV file of the 4 past poses (runtime/history_file.py), with --image")
    parser.add_argument("--command", choices=COMMANDS, help="driving command (needed with --image; "
                                                            "default with --scene: the scene's)")
    parser.add_argument("--mode", default="adaptive", choices=MODES, help="routing mode (default adaptive)")
    parser.add_argument("--eta", type=float, default=None, help="threshold override (default: the manifest's)")
    parser.add_argument("--exit", type=int, default=None, help="exit block for --mode fixed")
    parser.add_argument("--seed", type=int, default=0, help="noise seed (default 0)")
    parser.add_argument("--deadline-ms", type=float, default=None, help="per-frame deadline in ms")
    parser.add_argument("--threads", type=int, default=None, help="onnxruntime intra-op threads")
    parser.add_argument("--warm-up", type=int, default=1, metavar="N",
                        help="blank frames planned first so the printed timings are a warm runtime's (default 1; "
                             "0 returns the first result soonest)")
    parser.add_argument("--optimized", default="auto", choices=("auto", "require", "off"),
                        help="sessions from the bundle's saved optimized graphs: when this onnxruntime made them "
                             "(auto), or refuse otherwise (require), or never (off)")
    parser.add_argument("--out", help="write a PNG: the plan on the camera image and a bird's-eye view")
    parser.add_argument("--json", action="store_true", help="print one JSON object instead of tables")
    from runtime.trust_cli import add_trust_arguments

    add_trust_arguments(parser)


def _result_dict(result, bundle_dir: str) -> dict:
    return {
        "bundle": bundle_dir,
        "caption": result.caption,
        "trajectory": result.trajectory.tolist(),
        "exit_block": result.exit_block,
        "selected_exit": result.selected_exit,
        "q": result.q,
        "deadline_hit": result.deadline_hit,
        "attempts": [{"exit": a.exit, "q": a.q, "components": a.components.tolist(),
                      "trajectory": a.trajectory.tolist()} for a in result.attempts],
        "timings_ms": result.timings_ms,
        "total_ms": result.total_ms,
    }


def _print_tables(result, args, truth: dict | None, startup: dict) -> None:
    print(f"caption: {result.caption}")
    print(f"mode {args.mode}: stopped at exit {result.exit_block}, returned exit {result.selected_exit} "
          f"(Q {result.q:.2f})" + ("  [deadline hit]" if result.deadline_hit else ""))
    if truth is not None:
        print(f"true PDM score of the plan (scenes evaluator, {truth['scene']}): {100 * truth['score']:.1f}"
              f"   expert {100 * truth['expert']:.1f}")
    print("\n  t_s     x_m     y_m  heading_rad")
    for i, (x, y, h) in enumerate(result.trajectory):
        print(f"  {0.5 * (i + 1):3.1f} {x:7.2f} {y:7.2f} {h:12.4f}")
    print("\n  exit       Q     nc    dac    ddc    ttc     ep   comf" + ("   PDMS" if truth else ""))
    for k, a in enumerate(result.attempts):
        mark = " *" if a.exit == result.selected_exit else ""
        pdms = f" {100 * truth['attempts'][k]:6.1f}" if truth else ""
        print(f"  {a.exit:4d} {a.q:7.2f} " + " ".join(f"{c:6.3f}" for c in a.components) + pdms + mark)
    print("  (* the returned exit; Q = the scorer's predicted quality, 100 * Gamma of the six components"
          + ("; PDMS = the evaluator's true score" if truth else "") + ")")
    print("\n  stage                 ms")
    for stage, ms in result.timings_ms.items():
        print(f"  {stage:<16} {ms:8.3f}")
    print(f"  {'total':<16} {result.total_ms:8.3f}")
    print(f"\nstart-up: bundle checked {startup['load_bundle_ms']:.0f} ms, sessions {startup['sessions_ms']:.0f} ms "
          f"({startup['sessions_from']}), warm-up {startup['warm_up_ms']:.0f} ms")


def _frame(args):
    """(image, ego_history, command one-hot, scene or None) from --scene or --image/--speed/--history."""
    from runtime.planner import command_one_hot

    if args.scene is not None:
        if args.speed is not None or args.history is not None:
            raise ValueError("--speed and --history are for --image (a scene has its own history)")
        from scenes.io import load_scene

        scene = load_scene(args.scene)  # SceneFileError is a ValueError naming the file and field
        command = command_one_hot(args.command) if args.command else scene.command
        return scene.camera, scene.ego_history, command, scene
    if args.command is None:
        raise ValueError("--image needs --command (left, straight, right, unknown)")
    if args.history is not None:
        from runtime.history_file import read_history

        history = read_history(args.history)
    elif args.speed is not None:
        if not math.isfinite(args.speed) or args.speed < 0:
            raise ValueError(f"--speed must be a finite speed >= 0 m/s, got {args.speed}")
        history = straight_history(args.speed)
    else:
        raise ValueError("--image needs --speed V or --history FILE")
    return read_rgb(args.image), history, command_one_hot(args.command), None


def _truth(scene, result) -> dict:
    import numpy as np

    from scenes.evaluator import evaluate

    trajectories = np.stack([a.trajectory for a in result.attempts] + [scene.expert_trajectory])
    scores = evaluate(scene, trajectories)["score"]
    selected = [a.exit for a in result.attempts].index(result.selected_exit)
    return {"scene": scene.scene_id, "score": float(scores[selected]), "attempts": [float(s) for s in scores[:-1]],
            "expert": float(scores[-1])}


def _picture(path: str, image, history, result, scene, truth) -> None:
    import numpy as np

    from scenes.plan_picture import PlanRow, plan_picture

    trajectories = np.stack([a.trajectory for a in result.attempts])
    values = np.asarray(truth["attempts"]) if truth else np.array([a.q / 100.0 for a in result.attempts])
    name = "PDMS" if truth else "Q"
    labels = [f"exit {a.exit} {name}={100 * v:.1f}" + (" *" if a.exit == result.selected_exit else "")
              for a, v in zip(result.attempts, values)]
    title = f"{result.caption}\nreturned exit {result.selected_exit} (Q {result.q:.1f})"
    if truth:
        title += f", true PDMS {100 * truth['score']:.1f} (expert {100 * truth['expert']:.1f})"
    selected = [a.exit for a in result.attempts].index(result.selected_exit)
    row = PlanRow(image=image, ego_history=np.asarray(history), trajectories=trajectories, values=values,
                  labels=labels, selected=selected, title=title,
                  intrinsics=None if scene is None else scene.camera_intrinsics,
                  camera_to_ego=None if scene is None else scene.camera_to_ego, scene=scene)
    plan_picture(path, [row], "true PDM score (scenes evaluator)" if truth else "Q / 100 (scorer)")


def run(args: argparse.Namespace) -> int:
    if args.threads is not None and args.threads < 1:
        print(f"awam plan: --threads must be >= 1, got {args.threads}", file=sys.stderr)
        return 2
    if args.warm_up < 0:
        print(f"awam plan: --warm-up must be >= 0, got {args.warm_up}", file=sys.stderr)
        return 2
    from runtime.bundle import BundleError, load_bundle
    from runtime.planner import Runtime
    from runtime.trust_cli import trust_kwargs

    try:
        image, history, command, scene = _frame(args)
    except ValueError as exc:
        print(f"awam plan: {exc}", file=sys.stderr)
        return 2
    clock = time.perf_counter
    t = clock()
    try:
        bundle = load_bundle(args.bundle, **trust_kwargs(args, "awam plan"))
    except BundleError as exc:
        print(f"awam plan: bad bundle {args.bundle}: {exc}", file=sys.stderr)
        return 2
    startup = {"load_bundle_ms": (clock() - t) * 1e3}
    exits = ", ".join(str(e) for e in bundle.exits)
    if args.mode == "fixed" and args.exit not in bundle.exits:
        given = "no --exit given" if args.exit is None else f"--exit {args.exit} is not one of them"
        print(f"awam plan: --mode fixed needs --exit, one of the bundle's exits {exits} ({given})", file=sys.stderr)
        return 2
    if args.mode != "fixed" and args.exit is not None:
        print(f"awam plan: --exit is only for --mode fixed (this bundle's exits: {exits})", file=sys.stderr)
        return 2
    t = clock()
    try:
        runtime = Runtime(bundle, intra_op_threads=args.threads, optimized=args.optimized)
    except BundleError as exc:
        print(f"awam plan: bad bundle {args.bundle}: {exc}", file=sys.stderr)
        return 2
    startup["sessions_ms"] = (clock() - t) * 1e3
    sources = runtime.runner.sources
    startup["sessions_from"] = "saved optimized graphs" if sources.optimized else "source graphs"
    if sources.note and args.optimized == "auto":
        print(f"awam plan: note: {sources.note}", file=sys.stderr)
    t = clock()
    if args.warm_up:
        runtime.warm_up(args.warm_up)  # the printed timings are then those of a warm runtime, as on a vehicle
    startup["warm_up_ms"] = (clock() - t) * 1e3
    try:
        result = runtime.plan(image, history, command, seed=args.seed, mode=args.mode, eta=args.eta, exit=args.exit,
                              deadline_ms=args.deadline_ms)
    except ValueError as exc:
        print(f"awam plan: {exc}", file=sys.stderr)
        return 2
    truth = _truth(scene, result) if scene is not None else None
    if args.json:
        out = _result_dict(result, bundle.root) | {"startup_ms": startup}
        if truth is not None:
            out["truth"] = truth
        print(json.dumps(out), flush=True)
    else:
        _print_tables(result, args, truth, startup)
    if args.out:
        _picture(args.out, image, history, result, scene, truth)
        if not args.json:
            print(f"wrote {args.out}")
    return 0
