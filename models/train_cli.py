"""`awam train`: train the heads and the scorer's trajectory part on a frozen seeded base, write an overlay
checkpoint (models.checkpoint) and a JSON training record beside it.

--stage heads (default) is that imitation stage; --stage grpo refines the heads of --init with planner-only
GRPO (models.grpo); --stage ego-mlp trains the ego-status MLP baseline (models.ego_mlp) alone; --stage eval
validates --init on --val (e.g. a held-out slice via --val-from) and writes only the record (--out's .json);
--stage scorer refits the scorer's trajectory part of --init (with --train-scorer-encoder its ViT too) on
its own heads' plans and expert perturbations of the first --head-sample-scenes training scenes
(--final-scorer-steps updates, models/scorer_fit.py; the heads and every other tensor are kept bit for
bit); --stage lora adapts the backbone of --init with LoRA jointly with its heads (models/lora_train.py).
The heads and grpo stages also train the ego-status MLP on the same scenes and report it in the same val
table.

torch is imported only inside run(), never at module level.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

EPILOG = """\
The base (backbone, image and text encoders, scorer ViT) stays frozen: random-init:tiny:0, or the checkpoint
--init (e.g. the world model of --stage video); only heads.* and scorer.traj_mlp.* / scorer.heads.* are
trained (and the scorer ViT by --stage scorer --train-scorer-encoder), and written together with the
tensors --init carried. Deterministic per --seed on one thread.

example:
  awam scenes generate --n 1500 --split train --seed 0 --out /tmp/awam_train --workers 2
  awam scenes generate --n 300 --split val --seed 0 --out /tmp/awam_val --workers 2
  awam train --scenes /tmp/awam_train --val /tmp/awam_val --out /tmp/tiny.safetensors --steps 3000
  awam train --stage grpo --init /tmp/tiny.safetensors --scenes /tmp/awam_train --val /tmp/awam_val \
      --out /tmp/tiny-rl.safetensors --steps 200

world-model pre-training (resumable: run the same command again after a kill):
  awam train --stage autoencoder --scenes /tmp/awam_train --val /tmp/awam_val --out /tmp/ae.safetensors
  awam train --stage video --init /tmp/ae.safetensors --scenes /tmp/awam_train --val /tmp/awam_val --out /tmp/w.safetensors
  awam train --stage autoencoder --init /tmp/w.safetensors --decoder-only --latent-noise 0.3 \
      --scenes /tmp/awam_train --val /tmp/awam_val --out /tmp/w-dec.safetensors --steps 1000 --lr 5e-4

LoRA adaptation (resumable), from the default model or a heads-stage checkpoint: writes /tmp/l.safetensors (merged),
/tmp/l.adapter/ (peft adapter), /tmp/l.unmerged.safetensors (its base), /tmp/l.json (docs/training.md):
  awam train --stage lora --init models/default/tiny-default.safetensors --scenes /tmp/awam_train \
      --val /tmp/awam_val --out /tmp/l.safetensors --steps 500 --batch 16
"""

STAGES = ("heads", "grpo", "ego-mlp", "eval", "scorer", "probe", "autoencoder", "video", "lora")
WORLD_MODEL_STAGES = ("autoencoder", "video")  # models/stage_cli.py


def configure(parser: argparse.ArgumentParser) -> None:
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.epilog = EPILOG
    parser.add_argument("--stage", choices=STAGES, default="heads",
                        help="heads: imitation (default); grpo: planner-only RL from --init; ego-mlp: the baseline; "
                             "eval: validate --init, write the record only; scorer: refit the scorer's trajectory "
                             "part of --init on its own heads' plans (after a head or plan-fit change); probe: do "
                             "--init's exit features tell the ego-status MLP more than the ego state (val ADE per "
                             "exit, models/feature_probe.py; writes the record only); autoencoder / video: world-model "
                             "pre-training (models/stage_cli.py); lora: LoRA on the backbone with the heads and the "
                             "video loss from --init (models/lora_train.py)")
    parser.add_argument("--init", metavar="CKPT", default=None,
                        help="heads: the base to train on (e.g. the video stage's world model; default "
                             "random-init:tiny:0); grpo/eval/lora: the imitation checkpoint; video: the autoencoder "
                             "stage's checkpoint")
    parser.add_argument("--preset", metavar="NAME", default=None,
                        help="--stage heads: carry --init onto the random-init base of this preset before training "
                             "its heads, e.g. tiny-road (the road-prior heads) for a tiny world model; the preset "
                             "may differ from --init's config in its head only; --init's heads are not carried. "
                             "--stage scorer: carry --init (a blend's ratio branch excepted) onto a preset that "
                             "reads the scorer's EP in another form (scorer.ep_form, e.g. tiny-road-ep-ratio) and "
                             "refit the scorer in it; the EP head's output layer restarts at zero when its output "
                             "changes meaning (to or from the ratio form)")
    parser.add_argument("--feature-cache", metavar="DIR", default=None,
                        help="keep the frozen per-scene features here (reused when the scenes match)")
    parser.add_argument("--plan-seed", type=int, default=0, metavar="S",
                        help="eval: draw each scene's plan noise from runtime.noise.scene_seed(scene_id, S), the draw "
                             "`awam trace --seed S` plans with (default 0; training stages always use 0)")
    parser.add_argument("--val-from", type=int, default=0, metavar="I",
                        help="skip the first I validation scenes (a held-out slice after model selection)")
    parser.add_argument("--scenes", required=True, metavar="DIR", help="training scene directory")
    parser.add_argument("--val", required=True, metavar="DIR", help="validation scene directory")
    parser.add_argument("--out", required=True, metavar="CKPT", help="overlay checkpoint to write (.safetensors)")
    parser.add_argument("--steps", type=int, default=None,
                        help="updates (default: heads 3000, grpo 200, autoencoder 3000, video 2000)")
    parser.add_argument("--batch", type=int, default=None, help="batch (default: heads 64, autoencoder 32, video 32; grpo: scenes per update, 4, each one group)")
    parser.add_argument("--lr", type=float, default=None,
                        help="peak learning rate (default: the stage's config, TrainConfig.lr / GRPOConfig.lr)")
    parser.add_argument("--seed", type=int, default=0, help="training seed (default: 0)")
    parser.add_argument("--max-scenes", type=int, default=None, metavar="N", help="use the first N training scenes")
    parser.add_argument("--max-val", type=int, default=None, metavar="N", help="use the first N validation scenes")
    parser.add_argument("--head-sample-points", type=int, default=4, metavar="K",
                        help="times during training that head samples join the scorer pool (default: 4)")
    parser.add_argument("--head-sample-scenes", type=int, default=400, metavar="N",
                        help="training scenes sampled at each of those times (default: 400); lora: the first N "
                             "training scenes of the scorer refit")
    parser.add_argument("--final-scorer-steps", type=int, default=300, 
                        help="scorer-only steps at the end (lora: the scorer refit; 0: not refit)")
    parser.add_argument("--train-scorer-encoder", action="store_true",
                        help="scorer: train the scorer's DINOv2-style ViT too (scorer.encoder.*), on the scenes' scorer "
                             "images; without it only the trajectory MLP and component heads move")
    parser.add_argument("--encoder-lr", type=float, default=3e-4, metavar="LR",
                        help="scorer with --train-scorer-encoder: the ViT's peak learning rate (default: 3e-4)")
    parser.add_argument("--encoder-warmup", type=int, default=100, metavar="N",
                        help="scorer with --train-scorer-encoder: steps of the ViT's linear lr warm-up (default: 100)")
    parser.add_argument("--scorer-component-weight", action="append", default=None, metavar="NAME=W",
                        help="--stage scorer: weigh component NAME (nc, dac, ddc, ttc, ep, comf) by W in the refit's "
                             "BCE; repeatable; the weights are scaled to mean 1 (default: all 1)")
    parser.add_argument("--feature-noise", type=float, default=None, metavar="F",
                        help="heads: Gaussian noise on the frozen exit features, F x each exit's feature std "
                             "(default: TrainConfig.feature_noise); --stage probe: std of the noise on the standardised "
                             "pooled features (default 1.0)")
    parser.add_argument("--ema-decay", type=float, default=None, metavar="D",
                        help="heads: keep an exponential moving average of the head weights with decay D per step "
                             "and write it (default: TrainConfig.ema_decay; 0: the last weights)")
    parser.add_argument("--ego-mlp-steps", type=int, default=3000, metavar="N",
                        help="updates of the ego-status MLP baseline (default: 3000)")
    parser.add_argument("--road-prior-steps", type=int, default=None, metavar="N",
                        help="heads of target road-mlp-residual: steps of each road-readout fit (default 2000)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (bitwise determinism: 1)")
    parser.add_argument("--record", metavar="JSON", default=None,
                        help="training record (default: the checkpoint path with .json)")
    parser.add_argument("--save-every", type=int, default=50, metavar="N",
                        help="heads / grpo / scorer / autoencoder / video / lora: write the resume point <out>.state.pt every N "
                             "steps (default: 50)")
    parser.add_argument("--stop-after", type=int, default=None, metavar="N",
                        help="heads / grpo / scorer / autoencoder / video / lora: stop after N total steps (resume later with the "
                             "same command)")
    parser.add_argument("--layout-weight", type=float, default=None, metavar="W",
                        help="--stage lora: weight of an auxiliary road-layout loss on every exit's tokens (not the "
                             "paper's; default 0: off; docs/training.md)")
    parser.add_argument("--video-weight", type=float, default=None, metavar="W",
                        help="--stage lora: weight of the video TI2V loss (default: LoraStageConfig.video_weight, 0.1)")
    parser.add_argument("--decoder-only", action="store_true",
                        help="--stage autoencoder: fine-tune only the decoder of --init (encoder, latent statistics, "
                             "DiT and heads kept)")
    parser.add_argument("--latent-noise", type=float, default=0.0, metavar="F",
                        help="--decoder-only: Gaussian noise of std F on the normalised latents before decoding "
                             "(default: 0)")
    parser.add_argument("--guidance", type=float, default=None, metavar="G",
                        help="video / decoder-only: CFG scale of the imagine metrics at the end (default: the "
                             "model's noise.guidance)")
    parser.add_argument("--imagine-val", type=int, default=50, metavar="N",
                        help="--stage video: val scenes imagined for the PSNR at the end (default: 50)")


def _check(args) -> None:
    for name in ("steps", "batch", "threads", "head_sample_points", "head_sample_scenes", "ego_mlp_steps",
                 "road_prior_steps"):
        if getattr(args, name) is not None and getattr(args, name) < 1:
            raise ValueError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    if args.save_every < 1 or (args.stop_after is not None and args.stop_after < 1) or args.imagine_val < 1:
        raise ValueError("--save-every, --stop-after and --imagine-val must be >= 1")
    if args.stage in ("grpo", "eval", "scorer", "lora") and not args.init:
        raise ValueError(f"--stage {args.stage} needs --init CKPT")
    if args.preset is not None and (args.stage not in ("heads", "scorer") or not args.init):
        raise ValueError("--preset belongs to --stage heads or scorer with --init CKPT (it carries --init onto "
                         "that preset)")
    if args.latent_noise < 0 or (args.guidance is not None and not args.guidance >= 0):
        raise ValueError("--latent-noise and --guidance must be >= 0")
    if args.val_from < 0:
        raise ValueError(f"--val-from must be >= 0, got {args.val_from}")
    if args.plan_seed != 0 and args.stage != "eval":
        raise ValueError("--plan-seed belongs to --stage eval (every training stage plans with seed 0)")
    if args.plan_seed < 0:
        raise ValueError(f"--plan-seed must be >= 0, got {args.plan_seed}")
    if args.final_scorer_steps < 0 or args.seed < 0 or (args.lr is not None and not args.lr > 0):
        raise ValueError("--final-scorer-steps and --seed must be >= 0 and --lr > 0")
    if not args.encoder_lr > 0:
        raise ValueError(f"--encoder-lr must be > 0, got {args.encoder_lr}")
    if args.encoder_warmup < 0:
        raise ValueError(f"--encoder-warmup must be >= 0, got {args.encoder_warmup}")
    if args.train_scorer_encoder and args.stage != "scorer":
        raise ValueError("--train-scorer-encoder belongs to --stage scorer")
    if args.scorer_component_weight and args.stage != "scorer":
        raise ValueError("--scorer-component-weight belongs to --stage scorer")
    component_weights(args)  # refused here, before any scene is read
    if args.video_weight is not None and not args.video_weight >= 0:
        raise ValueError(f"--video-weight must be >= 0, got {args.video_weight}")
    if args.layout_weight is not None and not args.layout_weight >= 0:
        raise ValueError(f"--layout-weight must be >= 0, got {args.layout_weight}")
    if args.feature_noise is not None and not args.feature_noise >= 0:
        raise ValueError(f"--feature-noise must be >= 0, got {args.feature_noise}")
    if args.ema_decay is not None and not 0 <= args.ema_decay < 1:
        raise ValueError(f"--ema-decay must be in [0, 1), got {args.ema_decay}")
    for name in ("max_scenes", "max_val"):
        if getattr(args, name) is not None and getattr(args, name) < 1:
            raise ValueError(f"--{name.replace('_', '-')} must be >= 1")
    if not args.out.endswith(".safetensors"):
        raise ValueError(f"--out {args.out}: expected a .safetensors file name")
    if Path(args.out).is_dir():
        raise ValueError(f"--out {args.out}: is a directory")


def _load(directory: str, limit: int | None, label: str, skip: int = 0):
    from models.train import slim
    from scenes.io import load_scene, scene_paths
    from scenes.progress import progress

    paths = scene_paths(directory)[skip:][:limit]
    if not paths:
        raise ValueError(f"{directory}: no scene files")
    return [slim(load_scene(p)) for p in progress(paths, len(paths), f"load {label}")]


def run(args) -> int:
    from models.stage_cli import apply_defaults, overlap_message, run_stage

    if args.stage in WORLD_MODEL_STAGES:
        apply_defaults(args)  # the other stages leave --steps/--batch/--lr unset to their config's defaults
    try:
        _check(args)
    except ValueError as exc:
        print(f"awam train: {exc}", file=sys.stderr)
        return 2
    if args.stage in WORLD_MODEL_STAGES:
        return run_stage(args)
    if args.stage == "lora":
        from models.lora_train import run_lora_stage
        return run_lora_stage(args)
    import dataclasses
    import datetime
    import time

    import torch

    from models.checkpoint import (CheckpointError, check_rebase, load_checkpoint, overlay_base, parse_random_init,
                                   random_init_model, read_header_metadata, rebase_checkpoint,
                                   save_overlay_checkpoint, state_dict_sha256)
    from models.train import (DEFAULT_BASE, StepLog, TrainConfig, cached_scene_features, format_metrics, train,
                              trainable_keys, validate)
    from scenes.io import SceneFileError
    from scenes.progress import progress

    torch.set_num_threads(args.threads)
    start = time.perf_counter()
    n_ranks = int(os.environ.get("WORLD_SIZE", "1"))  # set by torchrun
    if n_ranks > 1:
        if args.stage != "heads":
            print(f"awam train: --stage {args.stage} runs in one process (WORLD_SIZE is {n_ranks})", file=sys.stderr)
            return 2
        import torch.distributed as dist
        dist.init_process_group("nccl" if torch.cuda.is_available() else "gloo")
    if args.preset:  # refuse a preset that cannot carry --init before loading scenes
        try:
            check_rebase(args.init, args.preset, _rebase_part(args))
        except (CheckpointError, OSError) as exc:
            print(f"awam train: {exc}", file=sys.stderr)
            return 2
    if args.stage == "scorer":  # refuse before loading scenes
        try:
            heads = any(k.startswith("heads.") for k in read_header_metadata(args.init)[1])
        except (CheckpointError, OSError) as exc:
            print(f"awam train: {exc}", file=sys.stderr)
            return 2
        if not heads:
            print(f"awam train: --init {args.init} holds no trained heads (heads.*) to refit the scorer for",
                  file=sys.stderr)
            return 2
    try:
        train_scenes = _load(args.scenes, args.max_scenes, "train")
        val_scenes = _load(args.val, args.max_val, "val", args.val_from)
    except (SceneFileError, ValueError) as exc:
        print(f"awam train: {exc}", file=sys.stderr)
        return 2
    overlap = overlap_message(train_scenes, val_scenes)
    if overlap:
        print(f"awam train: {overlap}", file=sys.stderr)
        return 2
    from models.ego_mlp import EgoMLPConfig, ego_inputs, predict, train_ego_mlp

    ego_cfg = EgoMLPConfig(seed=args.seed, steps=args.ego_mlp_steps)
    ego_mlp = train_ego_mlp(*ego_inputs(train_scenes), ego_cfg)
    baselines = {"ego_status_mlp": predict(ego_mlp, val_scenes)}
    if args.stage == "ego-mlp":
        return _run_ego_mlp(args, ego_mlp, ego_cfg, train_scenes, val_scenes, baselines, start)
    init_keys: list[str] = []  # tensors of --init that the written overlay must carry on
    base = DEFAULT_BASE  # the random-init base the written overlay sits on
    if args.init:
        try:
            if args.preset:
                model, base, init_keys = rebase_checkpoint(args.init, args.preset, _rebase_part(args))
                what = (f"scorer EP form {model.cfg.scorer.ep_form!r}" if args.stage == "scorer"
                        else "heads from its random init")
                print(f"--preset {args.preset}: {len(init_keys)} tensors of {args.init} carried onto {base}; {what}",
                      flush=True)
            else:
                model = load_checkpoint(args.init)
                init_keys = sorted(read_header_metadata(args.init)[1])
                base = overlay_base(args.init, DEFAULT_BASE)
        except CheckpointError as exc:
            print(f"awam train: {exc}", file=sys.stderr)
            return 2
        state = model.state_dict()  # the features depend on the frozen tensors only, not on heads or scorer heads
        feature_base = f"{base}+{state_dict_sha256(state, set(state) - set(trainable_keys(model)))}"
    else:
        model = random_init_model(*parse_random_init(DEFAULT_BASE))
        feature_base = DEFAULT_BASE
    cache = (lambda name: str(Path(args.feature_cache) / f"{name}.safetensors")) if args.feature_cache else (lambda name: None)
    if args.stage == "scorer":
        return _run_scorer(args, model, base, init_keys, train_scenes, val_scenes, baselines,
                           cached_scene_features(model, val_scenes, cache(f"val-from{args.val_from}"), progress,
                                                 feature_base), start)
    if args.stage == "eval":
        val_feats = cached_scene_features(model, val_scenes, cache(f"val-from{args.val_from}"), progress, feature_base,
                                          base_seed=args.plan_seed)
        metrics = validate(model, val_feats, val_scenes, baselines)
        record = {"stage": "eval", "command": "awam train " + " ".join(sys.argv[2:]), "init": args.init,
                  "plan_seed": f"runtime.noise.scene_seed(scene_id, {args.plan_seed})",
                  "val_scenes": {"dir": str(args.val), "count": len(val_scenes), "from": args.val_from},
                  "ego_mlp_train_scenes": len(train_scenes), "val_metrics": metrics,
                  "seconds": round(time.perf_counter() - start, 1)}
        record_path = Path(args.record) if args.record else Path(args.out).with_suffix(".json")
        record_path.write_text(json.dumps(record, indent=2) + "\n", encoding="utf-8")
        print(format_metrics(metrics))
        print(f"wrote {record_path}")
        return 0
    if args.stage == "heads":
        from models.ego_mlp import install_prior
        if install_prior(model, ego_mlp):  # target "ego-mlp-residual": the baseline above is the heads' prior
            print("ego prior: the ego-status MLP baseline trained above, frozen, in every head", flush=True)
    train_feats = cached_scene_features(model, train_scenes, cache("train"), progress, feature_base)
    val_feats = cached_scene_features(model, val_scenes, cache(f"val-from{args.val_from}"), progress, feature_base)
    road_prior = {}
    if args.stage == "heads":
        road_prior = _install_road_priors(args, model, train_feats, train_scenes, val_feats, val_scenes, ego_cfg)
    if args.stage == "probe":
        return _run_probe(args, model, train_feats, val_feats, train_scenes, val_scenes, ego_cfg, start)
    from models.stage_cli import stop_file_path
    from models.train import TrainingPaused
    from models.train_state import TrainStateError, state_path

    resume = {"state_file": state_path(args.out), "save_every": args.save_every, "stop_after": args.stop_after,
              "stop_file": stop_file_path(args.out), "on_phase": lambda m: print(m, flush=True),
              "resume_key": f"{feature_base}|{start_identity(model, train_scenes)}"}
    try:
        if args.stage == "grpo":
            from models.grpo import GRPOConfig, train_grpo
            before = validate(model, val_feats, val_scenes, baselines)
            print("before GRPO:\n" + format_metrics(before) + "\n", flush=True)
            tc = GRPOConfig(seed=args.seed, **({"lr": args.lr} if args.lr else {}),
                            **({"scenes_per_step": args.batch} if args.batch else {}),
                            **({"steps": args.steps} if args.steps else {}))
            glog = train_grpo(model, train_feats, train_scenes, tc, progress=progress, **resume)
            log = [StepLog(e["step"], e["loss"], e["reward"], None) for e in glog]
        else:
            before = None
            tc = TrainConfig(seed=args.seed, **({"lr": args.lr} if args.lr else {}),
                             **({"batch": args.batch} if args.batch else {}),
                             **({"steps": args.steps} if args.steps else {}),
                             **({"feature_noise": args.feature_noise} if args.feature_noise is not None else {}),
                             **({"ema_decay": args.ema_decay} if args.ema_decay is not None else {}),
                             head_sample_points=args.head_sample_points, head_sample_scenes=args.head_sample_scenes,
                             final_scorer_steps=args.final_scorer_steps)
            log = train(model, train_feats, train_scenes, tc, progress=progress, **resume)
    except TrainStateError as exc:
        print(f"awam train: {exc}", file=sys.stderr)
        return 2
    except TrainingPaused as paused:
        print(f"{paused}: run the same command again (without --stop-after, or with a larger one; remove "
              f"{stop_file_path(args.out)} if present) to continue; no checkpoint written yet")
        return 0
    if n_ranks > 1:
        import torch.distributed as dist
        rank = dist.get_rank()
        dist.destroy_process_group()
        if rank != 0:  # every rank holds the same weights; rank 0 validates and writes
            return 0
    metrics = validate(model, val_feats, val_scenes, baselines)
    out = save_overlay_checkpoint(model, base, sorted(set(trainable_keys(model)) | set(init_keys)), args.out)
    record = {
        "command": "awam train " + " ".join(sys.argv[2:]) if sys.argv[1:2] == ["train"] else " ".join(sys.argv),
        "base": base,
        **({"preset": args.preset} if args.preset else {}),
        "train_scenes": {"dir": str(args.scenes), "count": len(train_scenes),
                         "seeds": sorted({int(s.meta.get("base_seed", -1)) for s in train_scenes} - {-1}),
                         "split": sorted({s.split for s in train_scenes})},
        "val_scenes": {"dir": str(args.val), "count": len(val_scenes), "from": args.val_from,
                       "split": sorted({s.split for s in val_scenes})},
        "stage": args.stage,
        "init": args.init,
        "train_config": dataclasses.asdict(tc),
        "ego_mlp_config": dataclasses.asdict(ego_cfg),
        "threads": args.threads,
        "world_size": n_ranks,
        "torch": torch.__version__,
        "loss_log": [{"step": e.step, "actor": round(e.actor_loss, 5), "exits": [round(v, 5) for v in e.exit_losses],
                      "scorer": None if e.scorer_loss is None else round(e.scorer_loss, 5)} for e in log],
        "val_metrics": metrics,
        **({"val_metrics_before_grpo": before} if before is not None else {}),
        **({"road_prior": road_prior} if road_prior else {}),
        "seconds": round(time.perf_counter() - start, 1),
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "checkpoint_bytes": out.stat().st_size,
    }
    record_path = Path(args.record) if args.record else out.with_suffix(".json")
    record_path.write_text(json.dumps(record, indent=2) + "\n", encoding="utf-8")
    print(format_metrics(metrics))
    first, last = log[0], log[-1]
    if args.stage == "grpo":
        print(f"\nGRPO loss {first.actor_loss:.4f} -> {last.actor_loss:.4f}; {record['seconds']:.0f} s")
    else:
        print(f"\nactor loss {first.actor_loss:.4f} -> {last.actor_loss:.4f} (sum of {len(last.exit_losses)} exits), "
              f"scorer BCE {first.scorer_loss:.4f} -> {last.scorer_loss:.4f}; {record['seconds']:.0f} s")
    print(f"wrote {out} ({out.stat().st_size / 1e6:.2f} MB) and {record_path}")
    return 0


def start_identity(model, scenes) -> str:
    """What a resume point belongs to: the sha256 of every starting tensor and of the ordered scene ids."""
    import hashlib

    from models.checkpoint import state_dict_sha256

    state = model.state_dict()
    ids = hashlib.sha256("\n".join(s.scene_id for s in scenes).encode()).hexdigest()
    return f"start {state_dict_sha256(state, set(state))}|scenes {ids}"


def component_weights(args) -> dict[str, float] | None:
    """--scorer-component-weight NAME=W ... as {NAME: W} (None when not given); checked by
    models.train.component_weight_table (known names, finite W > 0); a name given twice is refused."""
    from models.train import component_weight_table

    if not args.scorer_component_weight:
        return None
    weights = {}
    for item in args.scorer_component_weight:
        name, sep, value = item.partition("=")
        try:
            number = float(value)
        except ValueError:
            number = None
        if not sep or number is None:
            raise ValueError(f"--scorer-component-weight wants NAME=W (e.g. ep=5), got {item!r}")
        if name in weights:
            raise ValueError(f"--scorer-component-weight: {name!r} given twice")
        weights[name] = number
    component_weight_table(weights)
    return weights


def _rebase_part(args) -> str:
    """What --preset may change in --init's config: the heads (--stage heads), the scorer's EP form (scorer)."""
    return "scorer.ep_form" if args.stage == "scorer" else "head"


def _run_scorer(args, model, base, init_keys, train_scenes, val_scenes, baselines, val_feats, start) -> int:
    """--stage scorer: models.scorer_fit.refit_scorer on the first --head-sample-scenes training scenes, then
    the val table (with the val scenes' image features recomputed when the ViT trained); writes an overlay
    with every tensor --init carried plus the ones the refit moved (scorer.traj_mlp.* / scorer.heads.*, and
    scorer.encoder.* with --train-scorer-encoder) and the record."""
    import dataclasses
    import time

    from models.checkpoint import save_overlay_checkpoint
    from models.scorer_fit import image_features, refit_scorer, scorer_images
    from models.stage_cli import run_resumable, stop_file_path
    from models.train_state import state_path
    from models.train import format_metrics, validate
    from scenes.progress import progress

    if args.final_scorer_steps < 1:
        print("awam train: --stage scorer needs --final-scorer-steps >= 1", file=sys.stderr)
        return 2
    scenes = train_scenes[:args.head_sample_scenes]
    refit, code = run_resumable(
        state_path(args.out), refit_scorer, model, scenes, args.final_scorer_steps, args.seed, progress,
        train_encoder=args.train_scorer_encoder, encoder_lr=args.encoder_lr, warmup=args.encoder_warmup,
        state_file=state_path(args.out),
        save_every=args.save_every, stop_after=args.stop_after, stop_file=stop_file_path(args.out),
        resume_key=start_identity(model, scenes), component_weights=component_weights(args))
    if code is not None:
        return code
    if refit["steps_done"] < args.final_scorer_steps:
        print(f"stopped after step {refit['steps_done']}; resume point {state_path(args.out)}: run the same command "
              f"again (without --stop-after, or with a larger one; remove {stop_file_path(args.out)} if present) "
              "to continue; no checkpoint written yet")
        return 0
    keys = set(init_keys) | {k for k in model.state_dict() if k.startswith(("scorer.traj_mlp.", "scorer.heads."))}
    if args.train_scorer_encoder:
        val_feats = dataclasses.replace(val_feats, scorer_feature=image_features(model.scorer, scorer_images(model, val_scenes)))
        keys |= {k for k in model.state_dict() if k.startswith("scorer.encoder.")}
    metrics = validate(model, val_feats, val_scenes, baselines)
    out = save_overlay_checkpoint(model, base, sorted(keys), args.out)
    record = {"stage": "scorer", "command": "awam train " + " ".join(sys.argv[2:]), "init": args.init,
              "scorer": refit, "train_scenes": {"dir": str(args.scenes), "count": len(train_scenes)},
              "val_scenes": {"dir": str(args.val), "count": len(val_scenes), "from": args.val_from},
              "val_metrics": metrics, "seconds": round(time.perf_counter() - start, 1),
              "checkpoint_bytes": out.stat().st_size, **({"preset": args.preset} if args.preset else {})}
    record_path = Path(args.record) if args.record else out.with_suffix(".json")
    record_path.write_text(json.dumps(record, indent=2) + "\n", encoding="utf-8")
    print(format_metrics(metrics))
    print(f"\nscorer pool BCE {refit['pool_bce_before']} -> {refit['pool_bce_after']} ({refit['candidates']} candidates, "
          f"{refit['steps']} steps); {record['seconds']:.0f} s")
    print(f"wrote {out} ({out.stat().st_size / 1e6:.2f} MB) and {record_path}")
    return 0


def _install_road_priors(args, model, train_feats, train_scenes, val_feats, val_scenes, ego_cfg) -> dict:
    """Heads of target "road-mlp-residual": train their frozen priors (models.road_prior) before the heads,
    unless a resume point of this --out exists (it holds them: they are head parameters). Returns the
    per-exit readout R^2 record ({} when restored or for other targets)."""
    from models.road_prior import RoadPriorConfig, install_road_priors
    from models.train_state import state_path
    from scenes.progress import progress

    if not any(h.cfg.target == "road-mlp-residual" for h in model.heads):
        return {}
    if state_path(args.out).exists():
        print("road prior: restored with the heads from the resume point", flush=True)
        return {}
    cfg = RoadPriorConfig(seed=args.seed, **({"steps": args.road_prior_steps} if args.road_prior_steps else {}))
    table = install_road_priors(model, train_feats, train_scenes, ego_cfg, cfg, val=(val_feats, val_scenes),
                                progress=progress)
    for name, row in table.items():
        print(f"road prior {name}: readout R^2 out of fold on train {row['oof_r2']:.2f}, val {row['val_r2']:.2f}",
              flush=True)
    return table


def _run_probe(args, model, train_feats, val_feats, train_scenes, val_scenes, ego_cfg, start) -> int:
    """--stage probe: models.feature_probe.probe_exits and probe_road_layout with --feature-noise (default
    1.0); writes the record."""
    import dataclasses
    import time

    import numpy as np
    import torch

    from models.feature_probe import CAMERA_READOUT_WH, camera_tokens, probe_exits, probe_road_layout, scene_layouts
    from scenes.progress import progress

    noise = 1.0 if args.feature_noise is None else args.feature_noise
    table = probe_exits(train_feats, val_feats, model.cfg.exits, ego_cfg, noise, progress)
    layouts = [scene_layouts(scenes) for scenes in (train_scenes, val_scenes)]
    camera = [torch.from_numpy(np.stack([camera_tokens(s) for s in scenes])) for scenes in (train_scenes, val_scenes)]
    layout = probe_road_layout(train_feats, val_feats, *layouts, model.cfg.exits, ego_cfg, noise, progress, camera)
    record = {"stage": "probe", "command": "awam train " + " ".join(sys.argv[2:]), "init": args.init,
              "ego_mlp_config": dataclasses.asdict(ego_cfg), "feature_noise": noise,
              "train_scenes": {"dir": str(args.scenes), "count": len(train_feats)},
              "val_scenes": {"dir": str(args.val), "count": len(val_feats), "from": args.val_from},
              "ade_m": table, "road_layout_oracle_ade_m": layout["oracle"],
              "road_layout_readout": layout["readout"], "seconds": round(time.perf_counter() - start, 1)}
    record_path = Path(args.record) if args.record else Path(args.out).with_suffix(".json")
    record_path.write_text(json.dumps(record, indent=2) + "\n", encoding="utf-8")
    base = table["ego_only"]["val_ade_m"]
    print(f"{'inputs':<28}{'train ADE m':>12}{'val ADE m':>11}{'vs ego only':>13}")
    for name, row in table.items():
        label = "ego state alone" if name == "ego_only" else f"ego state + {name} tokens"
        print(f"{label:<28}{row['train_ade_m']:>12.3f}{row['val_ade_m']:>11.3f}{row['val_ade_m'] - base:>+13.3f}")
    row = layout["oracle"]
    print(f"{'ego state + true road layout':<28}{row['train_ade_m']:>12.3f}{row['val_ade_m']:>11.3f}"
          f"{row['val_ade_m'] - base:>+13.3f}   (privileged: the bound a perfect road perception gives)")
    print(f"\n{'road layout read out of':<28}{'train R^2':>12}{'val R^2':>11}   (linear, models.feature_probe.readout_r2)")
    for name, r in layout["readout"].items():
        label = ("the camera image ({} x {})".format(*CAMERA_READOUT_WH) if name == "camera pixels"
                 else f"{name} tokens")
        print(f"{label:<28}{r['train_r2']:>12.2f}{r['val_r2']:>11.2f}")
    print(f"wrote {record_path}")
    return 0


def _run_ego_mlp(args, ego_mlp, ego_cfg, train_scenes, val_scenes, baselines, start) -> int:
    """--stage ego-mlp: write the baseline (safetensors) and its val table next to the expert, constant
    velocity and hard brake, all scored by the evaluator on the same scenes."""
    import dataclasses
    import time

    import numpy as np

    from models.ego_mlp import save_ego_mlp
    from models.train import evaluate_components
    from scenes.candidates import constant_velocity, hard_brake

    names = ["ego_status_mlp", "expert", "constant_velocity", "hard_brake"]
    scores = np.zeros((len(val_scenes), len(names)))
    for i, scene in enumerate(val_scenes):
        cand = np.stack([baselines["ego_status_mlp"][i], scene.expert_trajectory.astype(np.float32),
                         constant_velocity(scene), hard_brake(scene)])
        scores[i] = evaluate_components(scene, cand)[1]
    table = {name: 100 * float(scores[:, j].mean()) for j, name in enumerate(names)}
    out = save_ego_mlp(ego_mlp, args.out)
    record = {"stage": "ego-mlp", "command": "awam train " + " ".join(sys.argv[2:]), "config": dataclasses.asdict(ego_cfg),
              "train_scenes": {"dir": str(args.scenes), "count": len(train_scenes)},
              "val_scenes": {"dir": str(args.val), "count": len(val_scenes), "from": args.val_from},
              "val_pdm": table, "seconds": round(time.perf_counter() - start, 1)}
    record_path = Path(args.record) if args.record else out.with_suffix(".json")
    record_path.write_text(json.dumps(record, indent=2) + "\n", encoding="utf-8")
    for name, value in table.items():
        print(f"{name.replace('_', ' '):<22}{value:>8.2f}")
    print(f"wrote {out} and {record_path}")
    return 0
