"""`awam scenes generate | fixtures | show | score`: simulated driving scenes (no torch)."""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

FIXTURES_DIR = Path(__file__).resolve().parent / "fixtures"
FIXTURE_COUNT = 24
FIXTURE_SEED = 0


def configure(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="action", required=True, metavar="ACTION")

    gen = sub.add_parser("generate", help="simulate scenes into a directory (resumable, deterministic per seed)")
    gen.add_argument("--n", type=int, required=True, help="number of scenes")
    gen.add_argument("--split", choices=("train", "val", "test"), default="train", help="splits use disjoint seeds")
    gen.add_argument("--seed", type=int, default=0, help="base seed (>= 0)")
    gen.add_argument("--out", required=True, help="output directory (created; existing valid scenes are kept)")
    gen.add_argument("--workers", type=int, default=1, help="worker processes")
    gen.add_argument("--first-index", type=int, default=0, help="index of the first scene (to extend a set)")
    _camera_args(gen)
    gen.add_argument("--summary", help="also write the generation summary as JSON to this file")

    fix = sub.add_parser("fixtures", help=f"regenerate the {FIXTURE_COUNT} committed fixture scenes")
    fix.add_argument("--out", default=str(FIXTURES_DIR), help="output directory (default: the package fixtures)")
    fix.add_argument("--workers", type=int, default=1)
    _camera_args(fix)

    show = sub.add_parser("show", help="draw the camera beside a bird's-eye view with scored trajectories")
    show.add_argument("scene", help="a scene .npz")
    show.add_argument("--out", required=True, help="PNG to write")
    show.add_argument("--trajectory", action="append", default=[], help=".npy/.json [8,3] or [N,8,3] (repeatable)")
    show.add_argument("--candidates", default="constant-velocity,hard-brake",
                      help="comma-separated built-in candidates to draw too ('' for none)")

    score = sub.add_parser("score", help="print PDM components of trajectories on a scene, or means over a directory")
    score.add_argument("scene", help="a scene .npz, or a directory of scenes (then built-in candidates only)")
    score.add_argument("--trajectory", action="append", default=[], help=".npy/.json [8,3] or [N,8,3] (repeatable)")
    score.add_argument("--candidates", default="expert,constant-velocity,hard-brake",
                       help="comma-separated built-in candidates (expert, constant-velocity, hard-brake)")
    score.add_argument("--json", action="store_true", help="print JSON instead of a table")
    score.add_argument("--metric", choices=("pdms", "epdms"), default="pdms",
                       help="NAVSIM v1.1 PDM score or v2.2 extended PDM score (scenes/README.md)")
    score.add_argument("--ep-reference", choices=("pdm", "expert"), default="pdm",
                       help="EP reference: the PDM-Closed-style planner (NAVSIM) or the logged expert")
    score.add_argument("--bench", type=int, metavar="N", default=0,
                       help="also time the evaluator on N perturbed expert candidates and print candidates/s")
    score.add_argument("--on-error", choices=("stop", "skip"), default="stop",
                       help="directory: a bad scene stops (default) or is skipped, listed in DIR.skipped.jsonl and "
                            "the summary (exit status 1 at the end if any was skipped)")


def _camera_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--camera-width", type=int, default=256, help="camera image width in pixels")
    parser.add_argument("--camera-height", type=int, default=128, help="camera image height in pixels")


def run(args: argparse.Namespace) -> int:
    from scenes.io import SceneFileError

    try:
        return {"generate": _generate, "fixtures": _fixtures, "show": _show, "score": _score}[args.action](args)
    except (SceneFileError, ValueError) as exc:
        print(f"awam scenes {args.action}: {exc}", file=sys.stderr)
        return 2


def _camera(args):
    from scenes.camera import CameraModel

    if not (16 <= args.camera_width <= 4096 and 16 <= args.camera_height <= 4096):
        raise ValueError("--camera-width/--camera-height must be within 16 ... 4096 pixels")
    return CameraModel(width=args.camera_width, height=args.camera_height)


def _generate(args) -> int:
    from scenes.dataset import generate

    if args.n < 1 or args.workers < 1 or args.seed < 0 or args.first_index < 0:
        raise ValueError("--n and --workers must be >= 1, --seed and --first-index >= 0")
    summary = generate(args.out, args.n, args.split, args.seed, workers=args.workers, camera=_camera(args),
                       first_index=args.first_index)
    return _report_generation(summary, args.out, getattr(args, "summary", None))


def _fixtures(args) -> int:
    from scenes.dataset import generate

    summary = generate(args.out, FIXTURE_COUNT, "fixtures", FIXTURE_SEED, workers=args.workers, camera=_camera(args),
                       cycle_scenarios=True)
    return _report_generation(summary, args.out, None)


def _report_generation(summary, out, summary_path) -> int:
    info = summary.to_dict()
    print(f"wrote {info['written']} scenes to {out} ({info['skipped_existing']} already there) in {info['wall_s']:.1f} s; "
          f"dropped {info['dropped']} expert crashes ({100 * info['dropped_share']:.1f} % of attempts)")
    print("scenarios: " + ", ".join(f"{k} {v}" for k, v in info["scenarios"].items()))
    print("commands: " + ", ".join(f"{k} {v}" for k, v in info["commands"].items()))
    if summary_path:
        Path(summary_path).write_text(json.dumps(info, indent=2) + "\n")
    if info["failed_indices"]:
        print(f"failed after every attempt: indices {info['failed_indices']}", file=sys.stderr)
        return 1
    return 0


def load_trajectories(path: str) -> np.ndarray:
    """A trajectory file -> float32 [N, 8, 3]. Accepts .npy (no pickle) or .json nested lists."""
    file = Path(path)
    if not file.is_file():
        raise ValueError(f"{path}: no such trajectory file")
    if file.suffix == ".npy":
        try:
            array = np.load(file, allow_pickle=False)
        except (ValueError, OSError) as exc:
            raise ValueError(f"{path}: not a readable .npy array ({exc})") from None
    elif file.suffix == ".json":
        try:
            array = np.asarray(json.loads(file.read_text()), dtype=np.float64)
        except (json.JSONDecodeError, ValueError, TypeError) as exc:
            raise ValueError(f"{path}: not a JSON array of numbers ({exc})") from None
    else:
        raise ValueError(f"{path}: trajectory files are .npy or .json")
    if array.dtype.kind not in "fiu":
        raise ValueError(f"{path}: numeric array expected, got dtype {array.dtype}")
    if array.shape == (8, 3):
        array = array[None]
    if array.ndim != 3 or array.shape[1:] != (8, 3):
        raise ValueError(f"{path}: shape {list(array.shape)}, expected [8, 3] or [N, 8, 3] (x_m, y_m, heading_rad)")
    if not np.all(np.isfinite(array)):
        raise ValueError(f"{path}: non-finite values")
    return array.astype(np.float32)


def _candidates(scene, args) -> tuple[np.ndarray, list[str]]:
    from scenes.candidates import NAMED

    names = [n.strip() for n in args.candidates.split(",") if n.strip()]
    for name in names:
        if name not in NAMED:
            raise ValueError(f"unknown candidate '{name}' (choose from {', '.join(NAMED)})")
    trajectories, labels = [], []
    for name in names:
        trajectories.append(NAMED[name](scene)[None])
        labels.append(name)
    for path in args.trajectory:
        loaded = load_trajectories(path)
        trajectories.append(loaded)
        labels.extend(f"{Path(path).name}[{k}]" if len(loaded) > 1 else Path(path).name for k in range(len(loaded)))
    if not trajectories:
        raise ValueError("nothing to score: give --trajectory or --candidates")
    return np.concatenate(trajectories).astype(np.float32), labels


def _show(args) -> int:
    from scenes.bev import draw_scene
    from scenes.evaluator import evaluate
    from scenes.io import load_scene

    scene = load_scene(args.scene)
    if not args.out.lower().endswith(".png"):
        raise ValueError(f"--out {args.out}: a .png path expected")
    trajectories, labels = (None, None)
    scores = None
    if args.trajectory or args.candidates.strip():
        trajectories, labels = _candidates(scene, args)
        scores = evaluate(scene, trajectories)["score"]
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    draw_scene(scene, args.out, trajectories, scores, labels)
    print(f"wrote {args.out}")
    return 0


def _score(args) -> int:
    from scenes.evaluator import COLUMNS, EPDMS_COLUMNS, evaluate
    from scenes.io import load_scene, scene_paths

    columns = EPDMS_COLUMNS if args.metric == "epdms" else COLUMNS

    target = Path(args.scene)
    if target.is_dir():
        if args.trajectory:
            raise ValueError("--trajectory needs a single scene file, not a directory")
        from scenes.progress import progress
        from scenes.summary import summarize

        from scenes.skip_log import SkipLog

        names = [n.strip() for n in args.candidates.split(",") if n.strip()]
        paths = scene_paths(target)
        skips = SkipLog(f"{str(target).rstrip('/')}.skipped.jsonl", args.on_error)

        def scenes():
            for path in paths:
                with skips.guard(path):
                    scene = load_scene(path)
                if not skips.last_failed:
                    yield scene

        try:
            result = summarize(progress(scenes(), len(paths), "scoring"), names, args.metric, args.ep_reference)
        finally:
            skips.close()
        result["skipped"] = [{"file": f, "reason": r} for f, r in skips.items]
        if args.json:
            print(json.dumps(result, indent=2))
        else:
            print(f"{result['scenes']} scenes; scenarios: " + ", ".join(f"{k} {v}" for k, v in result["scenarios"].items()))
            print("commands: " + ", ".join(f"{k} {v}" for k, v in result["commands"].items()))
            _print_table(list(result["candidates"]), [result["candidates"][n] for n in result["candidates"]], columns)
        return skips.report("awam scenes score")
    scene = load_scene(target)
    trajectories, labels = _candidates(scene, args)
    result = evaluate(scene, trajectories, metric=args.metric, ep_reference=args.ep_reference)
    rows = [{column: float(result[column][k]) for column in columns} for k in range(len(labels))]
    if args.json:
        print(json.dumps({"scene_id": scene.scene_id, "candidates": dict(zip(labels, rows))}, indent=2))
    else:
        print(f"{scene.scene_id} ({scene.scenario}, command {scene.command_name})")
        _print_table(labels, rows, columns)
    if args.bench:
        print(f"evaluator: {_bench(scene, args.bench):.0f} candidates/s ({args.bench} candidates per call)")
    return 0


def _bench(scene, count: int) -> float:
    from scenes.evaluator import evaluate

    rng = np.random.default_rng(0)
    candidates = (scene.expert_trajectory[None] + rng.normal(0.0, 1.0, (count, 8, 3)) * [1.0, 1.0, 0.05]).astype(np.float32)
    evaluate(scene, candidates[:2])  # build the rasters and the PDM-Closed reference once, as training does
    best = float("inf")
    for _ in range(3):
        start = time.perf_counter()
        evaluate(scene, candidates)
        best = min(best, time.perf_counter() - start)
    return count / best


def _print_table(labels, rows, columns) -> None:
    short = {"no_at_fault_collisions": "NC", "drivable_area_compliance": "DAC", "ego_progress": "EP",
             "time_to_collision_within_bound": "TTC", "comfort": "C", "driving_direction_compliance": "DDC",
             "score": "score"}
    width = max(12, max(len(label) for label in labels) + 2)
    short.update({"traffic_light_compliance": "TLC", "lane_keeping": "LK", "history_comfort": "HC",
                  "two_frame_extended_comfort": "EC"})
    print(f"{'candidate':<{width}}" + "".join(f"{short[c]:>7}" for c in columns))
    for label, row in zip(labels, rows):
        print(f"{label:<{width}}" + "".join(f"{row[c]:7.3f}" for c in columns))
