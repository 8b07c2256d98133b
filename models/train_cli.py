"""`awam train`: train the heads and the scorer's trajectory part on a frozen seeded base, write an overlay
checkpoint (models.checkpoint) and a JSON training record beside it.

torch is imported only inside run(), never at module level.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

EPILOG = """\
The base (backbone, image and text encoders, scorer ViT) stays at random-init:tiny:0; only heads.* and
scorer.traj_mlp.* / scorer.heads.* are trained and written. Deterministic per --seed on one thread.

example:
  awam scenes generate --n 1500 --split train --seed 0 --out /tmp/awam_train --workers 2
  awam scenes generate --n 300 --split val --seed 0 --out /tmp/awam_val --workers 2
  awam train --scenes /tmp/awam_train --val /tmp/awam_val --out /tmp/tiny.safetensors --steps 3000

world-model pre-training (resumable: run the same command again after a kill):
  awam train --stage autoencoder --scenes /tmp/awam_train --val /tmp/awam_val --out /tmp/ae.safetensors
  awam train --stage video --init /tmp/ae.safetensors --scenes /tmp/awam_train --val /tmp/awam_val --out /tmp/w.safetensors
"""


def configure(parser: argparse.ArgumentParser) -> None:
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.epilog = EPILOG
    parser.add_argument("--scenes", required=True, metavar="DIR", help="training scene directory")
    parser.add_argument("--val", required=True, metavar="DIR", help="validation scene directory")
    parser.add_argument("--out", required=True, metavar="CKPT", help="overlay checkpoint to write (.safetensors)")
    parser.add_argument("--stage", choices=("heads", "autoencoder", "video"), default="heads",
                        help="heads: the head/scorer recipe on the frozen base (default); autoencoder / video: "
                             "world-model pre-training (models/stage_cli.py)")
    parser.add_argument("--steps", type=int, default=None,
                        help="updates (default: heads 3000, autoencoder 3000, video 2000)")
    parser.add_argument("--batch", type=int, default=None, help="batch (default: heads 64, autoencoder 32, video 32)")
    parser.add_argument("--lr", type=float, default=None,
                        help="peak learning rate (default: heads 5e-4, autoencoder 2e-3, video 5e-4)")
    parser.add_argument("--seed", type=int, default=0, help="training seed (default: 0)")
    parser.add_argument("--max-scenes", type=int, default=None, metavar="N", help="use the first N training scenes")
    parser.add_argument("--max-val", type=int, default=None, metavar="N", help="use the first N validation scenes")
    parser.add_argument("--head-sample-points", type=int, default=4, metavar="K",
                        help="times during training that head samples join the scorer pool (default: 4)")
    parser.add_argument("--head-sample-scenes", type=int, default=400, metavar="N",
                        help="training scenes sampled at each of those times (default: 400)")
    parser.add_argument("--final-scorer-steps", type=int, default=300, help="scorer-only steps at the end")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (bitwise determinism: 1)")
    parser.add_argument("--record", metavar="JSON", default=None,
                        help="training record (default: the checkpoint path with .json)")
    parser.add_argument("--init", metavar="CKPT", default=None,
                        help="--stage video: the autoencoder stage's checkpoint to start from")
    parser.add_argument("--save-every", type=int, default=50, metavar="N",
                        help="autoencoder / video: write the resume point <out>.state.pt every N steps (default: 50)")
    parser.add_argument("--stop-after", type=int, default=None, metavar="N",
                        help="autoencoder / video: stop after N total steps (resume later with the same command)")
    parser.add_argument("--imagine-val", type=int, default=50, metavar="N",
                        help="--stage video: val scenes imagined for the PSNR at the end (default: 50)")


def _check(args) -> None:
    for name in ("steps", "batch", "threads", "head_sample_points", "head_sample_scenes"):
        if getattr(args, name) < 1:
            raise ValueError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    if args.final_scorer_steps < 0 or args.seed < 0 or not args.lr > 0:
        raise ValueError("--final-scorer-steps and --seed must be >= 0 and --lr > 0")
    for name in ("max_scenes", "max_val"):
        if getattr(args, name) is not None and getattr(args, name) < 1:
            raise ValueError(f"--{name.replace('_', '-')} must be >= 1")
    if not args.out.endswith(".safetensors"):
        raise ValueError(f"--out {args.out}: expected a .safetensors file name")
    if Path(args.out).is_dir():
        raise ValueError(f"--out {args.out}: is a directory")


def _load(directory: str, limit: int | None, label: str):
    from models.train import slim
    from scenes.io import load_scene, scene_paths
    from scenes.progress import progress

    paths = scene_paths(directory)[:limit]
    if not paths:
        raise ValueError(f"{directory}: no scene files")
    return [slim(load_scene(p)) for p in progress(paths, len(paths), f"load {label}")]


def run(args) -> int:
    from models.stage_cli import apply_defaults, run_stage

    apply_defaults(args)
    try:
        _check(args)
        if args.save_every < 1 or (args.stop_after is not None and args.stop_after < 1) or args.imagine_val < 1:
            raise ValueError("--save-every, --stop-after and --imagine-val must be >= 1")
    except ValueError as exc:
        print(f"awam train: {exc}", file=sys.stderr)
        return 2
    if args.stage != "heads":
        return run_stage(args)
    try:
        _check(args)
    except ValueError as exc:
        print(f"awam train: {exc}", file=sys.stderr)
        return 2
    import datetime
    import time

    import torch

    from models.checkpoint import parse_random_init, random_init_model, save_overlay_checkpoint
    from models.train import DEFAULT_BASE, TrainConfig, format_metrics, scene_features, train, trainable_keys, validate
    from scenes.io import SceneFileError
    from scenes.progress import progress

    torch.set_num_threads(args.threads)
    start = time.perf_counter()
    try:
        train_scenes = _load(args.scenes, args.max_scenes, "train")
        val_scenes = _load(args.val, args.max_val, "val")
    except (SceneFileError, ValueError) as exc:
        print(f"awam train: {exc}", file=sys.stderr)
        return 2
    overlap = {s.scene_id for s in train_scenes} & {s.scene_id for s in val_scenes}
    if overlap:
        print(f"awam train: {len(overlap)} scene(s) are in both --scenes and --val, e.g. {sorted(overlap)[0]}",
              file=sys.stderr)
        return 2
    model = random_init_model(*parse_random_init(DEFAULT_BASE))
    train_feats = scene_features(model, train_scenes, progress)
    val_feats = scene_features(model, val_scenes, progress)
    tc = TrainConfig(steps=args.steps, batch=args.batch, lr=args.lr, seed=args.seed,
                     head_sample_points=args.head_sample_points, head_sample_scenes=args.head_sample_scenes,
                     final_scorer_steps=args.final_scorer_steps)
    log = train(model, train_feats, train_scenes, tc, progress=progress)
    metrics = validate(model, val_feats, val_scenes)
    out = save_overlay_checkpoint(model, DEFAULT_BASE, trainable_keys(model), args.out)
    record = {
        "command": "awam train " + " ".join(sys.argv[2:]) if sys.argv[1:2] == ["train"] else " ".join(sys.argv),
        "base": DEFAULT_BASE,
        "train_scenes": {"dir": str(args.scenes), "count": len(train_scenes),
                         "seeds": sorted({int(s.meta.get("base_seed", -1)) for s in train_scenes} - {-1}),
                         "split": sorted({s.split for s in train_scenes})},
        "val_scenes": {"dir": str(args.val), "count": len(val_scenes), "split": sorted({s.split for s in val_scenes})},
        "train_config": tc.__dict__,
        "threads": args.threads,
        "torch": torch.__version__,
        "loss_log": [{"step": e.step, "actor": round(e.actor_loss, 5), "exits": [round(v, 5) for v in e.exit_losses],
                      "scorer": None if e.scorer_loss is None else round(e.scorer_loss, 5)} for e in log],
        "val_metrics": metrics,
        "seconds": round(time.perf_counter() - start, 1),
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "checkpoint_bytes": out.stat().st_size,
    }
    record_path = Path(args.record) if args.record else out.with_suffix(".json")
    record_path.write_text(json.dumps(record, indent=2) + "\n", encoding="utf-8")
    print(format_metrics(metrics))
    first, last = log[0], log[-1]
    print(f"\nactor loss {first.actor_loss:.4f} -> {last.actor_loss:.4f} (sum of {len(last.exit_losses)} exits), "
          f"scorer BCE {first.scorer_loss:.4f} -> {last.scorer_loss:.4f}; {record['seconds']:.0f} s")
    print(f"wrote {out} ({out.stat().st_size / 1e6:.2f} MB) and {record_path}")
    return 0
