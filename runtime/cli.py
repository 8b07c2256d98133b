"""`awam plan BUNDLE --image IMG --speed V --command C`: plan one frame with a bundle (onnxruntime only).

The ego history is a straight line at constant speed V (m/s) along x, 2 Hz, current pose at the origin.
Prints the trajectory, the exit taken, Q per attempted exit and the per-stage timings, or one JSON
object with --json. Exit status 0 on success, 2 on bad input (image, bundle, options).
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys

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
    parser.add_argument("--image", required=True, help="camera image (PNG/JPEG), any size; read as RGB")
    parser.add_argument("--speed", type=float, required=True, help="ego speed V in m/s (straight-line history)")
    parser.add_argument("--command", required=True, choices=COMMANDS, help="driving command")
    parser.add_argument("--mode", default="adaptive", choices=MODES, help="routing mode (default adaptive)")
    parser.add_argument("--eta", type=float, default=None, help="threshold override (default: the manifest's)")
    parser.add_argument("--exit", type=int, default=None, help="exit block for --mode fixed")
    parser.add_argument("--seed", type=int, default=0, help="noise seed (default 0)")
    parser.add_argument("--deadline-ms", type=float, default=None, help="per-frame deadline in ms")
    parser.add_argument("--threads", type=int, default=None, help="onnxruntime intra-op threads")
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


def _print_tables(result, args) -> None:
    print(f"caption: {result.caption}")
    print(f"mode {args.mode}: stopped at exit {result.exit_block}, returned exit {result.selected_exit} "
          f"(Q {result.q:.2f})" + ("  [deadline hit]" if result.deadline_hit else ""))
    print("\n  t_s     x_m     y_m  heading_rad")
    for i, (x, y, h) in enumerate(result.trajectory):
        print(f"  {0.5 * (i + 1):3.1f} {x:7.2f} {y:7.2f} {h:12.4f}")
    print("\n  exit       Q     nc    dac    ddc    ttc     ep   comf")
    for a in result.attempts:
        mark = " *" if a.exit == result.selected_exit else ""
        print(f"  {a.exit:4d} {a.q:7.2f} " + " ".join(f"{c:6.3f}" for c in a.components) + mark)
    print("\n  stage                 ms")
    for stage, ms in result.timings_ms.items():
        print(f"  {stage:<16} {ms:8.3f}")
    print(f"  {'total':<16} {result.total_ms:8.3f}")


def run(args: argparse.Namespace) -> int:
    if not math.isfinite(args.speed) or args.speed < 0:
        print(f"awam plan: --speed must be a finite speed >= 0 m/s, got {args.speed}", file=sys.stderr)
        return 2
    if args.threads is not None and args.threads < 1:
        print(f"awam plan: --threads must be >= 1, got {args.threads}", file=sys.stderr)
        return 2
    from runtime.bundle import BundleError, load_bundle
    from runtime.planner import Runtime, command_one_hot
    from runtime.trust_cli import trust_kwargs

    try:
        image = read_rgb(args.image)
    except ValueError as exc:
        print(f"awam plan: {exc}", file=sys.stderr)
        return 2
    try:
        bundle = load_bundle(args.bundle, **trust_kwargs(args, "awam plan"))
        runtime = Runtime(bundle, intra_op_threads=args.threads)
    except BundleError as exc:
        print(f"awam plan: bad bundle {args.bundle}: {exc}", file=sys.stderr)
        return 2
    runtime.warm_up()  # the printed timings are those of a warm runtime, as on a vehicle
    try:
        result = runtime.plan(image, straight_history(args.speed), command_one_hot(args.command), seed=args.seed,
                              mode=args.mode, eta=args.eta, exit=args.exit, deadline_ms=args.deadline_ms)
    except ValueError as exc:
        print(f"awam plan: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(_result_dict(result, bundle.root)))
    else:
        _print_tables(result, args)
    return 0
