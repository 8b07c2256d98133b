"""`awam train --stage autoencoder|video`: the world-model pre-training stages (models/autoencoder.py,
models/video_train.py) behind the existing `awam train` options.

Both stages start from the seeded base random-init:tiny:0 and write an overlay checkpoint on it
(models/checkpoint.py): autoencoder -> image_encoder.*; video (from --init, the autoencoder checkpoint)
-> image_encoder.*, backbone.*, text_encoder.*. The resume point `<--out>.state.pt` is written every
--save-every steps: running the same command again continues a killed or --stop-after run; creating
`<--out>.stop` ends a run after its current step. A run that ends early still writes its checkpoint, val
metrics and record (with "complete": false and its "steps_done"). The record
(command, scene counts and seeds, config, loss curve, val metrics, wall time, torch version) is appended
to --record (default `<--out>.json`). torch is imported inside the functions only.
"""
from __future__ import annotations

import sys
import time
from pathlib import Path
from types import SimpleNamespace

STAGE_DEFAULTS = {
    "autoencoder": {"steps": 3000, "batch": 32, "lr": 2e-3},
    "video": {"steps": 2000, "batch": 32, "lr": 5e-4},
}
DECODER_ONLY_DEFAULTS = {"steps": 2000, "lr": 5e-4}


def overlap_message(train, val) -> str | None:
    """Why `train` and `val` (scenes with scene_id) may not be used together, or None when disjoint."""
    overlap = {s.scene_id for s in train} & {s.scene_id for s in val}
    if not overlap:
        return None
    return f"{len(overlap)} scene(s) are in both --scenes and --val, e.g. {sorted(overlap)[0]}"


def apply_defaults(args) -> None:
    """Fill --steps/--batch/--lr left unset with the stage's defaults."""
    defaults = dict(STAGE_DEFAULTS[args.stage])
    if args.stage == "autoencoder" and getattr(args, "decoder_only", False):
        defaults.update(DECODER_ONLY_DEFAULTS)
    for key, value in defaults.items():
        if getattr(args, key) is None:
            setattr(args, key, value)


def _slim(scene, keep_all_frames: bool):
    """The parts of a scene the stages read (the full scene holds the road network and agents)."""
    import numpy as np

    from models.video_train import FUTURE_FRAME_INDEX, video_frames

    if keep_all_frames:  # every frame (t = 0, 0.5, ... 4 s); the 2 s and 4 s ones sit at 1 + FUTURE_FRAME_INDEX
        frames, future_index = np.concatenate([scene.camera[None], scene.future_camera]), tuple(
            1 + i for i in FUTURE_FRAME_INDEX)
    else:  # video_frames: t = 0, 2 s, 4 s
        frames, future_index = video_frames(scene), (1, 2)
    return SimpleNamespace(scene_id=scene.scene_id, seed=int(scene.seed), split=scene.split,
                           base_seed=int(scene.meta.get("base_seed", -1)), camera=scene.camera,
                           ego_history=scene.ego_history, frames=frames, future_index=future_index)


def load_slim(directory: str, limit: int | None, label: str, keep_all_frames: bool, skip: int = 0) -> list:
    from scenes.io import load_scene, scene_paths
    from scenes.progress import progress

    paths = scene_paths(directory)[skip:][:limit]
    if not paths:
        raise ValueError(f"{directory}: no scene files")
    return [_slim(load_scene(p), keep_all_frames) for p in progress(paths, len(paths), f"load {label}")]


def scene_summary(directory: str, scenes) -> dict:
    return {"dir": str(directory), "count": len(scenes), "split": sorted({s.split for s in scenes}),
            "seeds": sorted({s.base_seed for s in scenes} - {-1}),
            "first": scenes[0].scene_id, "last": scenes[-1].scene_id}


def imagine_metrics(model, val, seed: int = 0, guidance: float | None = None) -> dict:
    """Imagined vs real future frames at 2 s and 4 s on the val scenes (PSNR dB, mean over scenes), beside
    the copy-the-current-frame baseline and the autoencoder's own ceiling (decode(encode(truth)))."""
    import numpy as np
    import torch

    from models.autoencoder import to_model_input, to_uint8
    from models.imagine import guidance_of, imagine_scenes
    from runtime.video import FUTURE_FRAME_TIMES_S, psnr

    guidance = guidance_of(model, guidance)
    imagined = imagine_scenes(model, val, seed=seed, guidance=guidance)
    out = {"scenes": len(val), "guidance": guidance, "noise_seed": seed}
    for k, t_s in enumerate(FUTURE_FRAME_TIMES_S):
        truth = np.stack([s.frames[s.future_index[k]] for s in val])
        with torch.no_grad():
            ceiling = to_uint8(model.image_encoder.decode(model.image_encoder.encode(to_model_input(truth)))[:, :, 0])
        out[f"{t_s:g}s"] = {
            "imagined_psnr_db": round(float(np.mean([psnr(a, b) for a, b in zip(imagined[:, k], truth)])), 3),
            "copy_current_psnr_db": round(float(np.mean([psnr(s.camera, t) for s, t in zip(val, truth)])), 3),
            "autoencoder_psnr_db": round(float(np.mean([psnr(a, b) for a, b in zip(ceiling, truth)])), 3)}
    return out


def run_stage(args) -> int:
    import datetime

    import torch

    from models.checkpoint import (CheckpointError, load_checkpoint, parse_random_init, random_init_model,
                                   save_overlay_checkpoint)
    from models.train_state import append_record, command_line, state_path
    from scenes.io import SceneFileError

    torch.set_num_threads(args.threads)
    start = time.perf_counter()
    base = "random-init:tiny:0"
    video = args.stage == "video"
    try:
        if args.stage == "autoencoder" and (args.decoder_only or args.init):
            if not (args.decoder_only and args.init):
                raise ValueError("--stage autoencoder trains from the seeded base; --init CKPT goes with "
                                 "--decoder-only (fine-tune the decoder of CKPT), and --decoder-only needs --init")
            model = _load_trained_encoder(args.init)
        elif video:
            if not args.init:
                raise ValueError("--stage video needs --init CKPT (the autoencoder stage's checkpoint)")
            model = _load_trained_encoder(args.init)
        else:
            model = random_init_model(*parse_random_init(base))
        train = load_slim(args.scenes, args.max_scenes, "train", keep_all_frames=not video)
        val = load_slim(args.val, args.max_val, "val", keep_all_frames=not video, skip=args.val_from)
    except (SceneFileError, ValueError, CheckpointError) as exc:
        print(f"awam train: {exc}", file=sys.stderr)
        return 2
    overlap = overlap_message(train, val)
    if overlap:
        print(f"awam train: {overlap}", file=sys.stderr)
        return 2
    out = Path(args.out)
    state_file = state_path(out)
    result, code = run_resumable(state_file, _video if video else _autoencoder, args, model, train, val, state_file)
    if code is not None:
        return code
    train_cfg, log, metrics, keys, done = result
    base = _overlay_base(args.init) if args.init else base
    path = save_overlay_checkpoint(model, base, keys, out)
    record = {
        "stage": args.stage, "command": command_line(), "base": base, "init": args.init,
        "steps_done": done, "complete": done == train_cfg["steps"],
        "train_scenes": scene_summary(args.scenes, train), "val_scenes": scene_summary(args.val, val),
        "train_config": train_cfg, "threads": args.threads, "torch": torch.__version__,
        "loss_log": log, "val_metrics": metrics,
        "seconds_this_invocation": round(time.perf_counter() - start, 1),
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "checkpoint_bytes": path.stat().st_size,
    }
    record_path = Path(args.record) if args.record else out.with_suffix(".json")
    append_record(record_path, record)
    print(f"{args.stage}: loss {log[0]['loss']:.4f} -> {log[-1]['loss']:.4f}; val {metrics}")
    print(f"wrote {path} ({path.stat().st_size / 1e6:.2f} MB), record appended to {record_path}")
    if done < train_cfg["steps"]:
        print(f"stopped after step {done} of {train_cfg['steps']} (the checkpoint holds that state); resume point "
              f"{state_file}: remove {stop_file_path(out)} if present and run the same command without "
              f"--stop-after (or with a larger one) to continue")
    return 0


def run_resumable(resume_point, fn, /, *args, **kwargs):
    """(fn(*args, **kwargs), None), or (None, exit code) when the run was refused
    (models.train_state.TrainStateError: 2, the reason on stderr) or interrupted by Ctrl-C (130; the message
    names `resume_point`, the file to continue from). Every resumable stage of `awam train` runs its loop
    through this."""
    from models.train_state import TrainStateError

    try:
        return fn(*args, **kwargs), None
    except TrainStateError as exc:
        print(f"awam train: {exc}", file=sys.stderr)
        return None, 2
    except KeyboardInterrupt:
        print(f"\ninterrupted; resume point {resume_point}: run the same command to continue", file=sys.stderr)
        return None, 130


def stop_file_path(out) -> Path:
    """`touch` this file to end a running stage after its current step, as --stop-after would."""
    return Path(str(out) + ".stop")


def _overlay_keys(path) -> set:
    from models.checkpoint import read_header
    return set(read_header(path)[1])


def _load_trained_encoder(path):
    """The checkpoint at `path`, refused (ValueError) unless it carries a trained image encoder."""
    from models.checkpoint import load_checkpoint

    if "image_encoder.latent_std" not in _overlay_keys(path):
        raise ValueError(f"--init {path}: holds no trained image encoder (image_encoder.latent_std)")
    return load_checkpoint(path)


def _overlay_base(path) -> str:
    """The `random-init:PRESET:SEED` base an overlay checkpoint was written on."""
    from models.checkpoint import read_header_metadata
    return read_header_metadata(path)[2]["base"]


def _autoencoder(args, model, train, val, state_file):
    import dataclasses

    import numpy as np

    from models.autoencoder import AutoencoderConfig, evaluate, train_autoencoder

    frames = np.concatenate([s.frames for s in train])
    cfg = AutoencoderConfig(steps=args.steps, batch=args.batch, lr=args.lr, seed=args.seed,
                            decoder_only=args.decoder_only, latent_noise=args.latent_noise)
    log, done = train_autoencoder(model, frames, cfg, state_file=state_file, save_every=args.save_every,
                                  stop_after=args.stop_after, stop_file=stop_file_path(args.out))
    val_frames = np.concatenate([s.frames for s in val])
    metrics = {"val": evaluate(model.image_encoder, val_frames),
               "train_sample": evaluate(model.image_encoder, frames[:: max(1, len(frames) // 2000)]),
               "latent_mean": [round(float(v), 5) for v in model.image_encoder.latent_mean],
               "latent_std": [round(float(v), 5) for v in model.image_encoder.latent_std]}
    keys = [k for k in model.state_dict() if k.startswith("image_encoder.")]
    if args.init:  # decoder-only: the overlay keeps everything --init carried (world model, heads)
        carried = _overlay_keys(args.init)
        keys = [k for k in model.state_dict() if k in carried or k.startswith("image_encoder.")]
        if "backbone.blocks.0.self_attn.q.weight" in carried:
            metrics["imagine"] = imagine_metrics(model, val[:args.imagine_val], guidance=args.guidance)
    return dataclasses.asdict(cfg), log, metrics, keys, done


def _video(args, model, train, val, state_file):
    import dataclasses

    import numpy as np

    from models.video_train import VideoConfig, caption_tokens, encode_scenes, train_video, validation_loss

    def data(scenes):
        return encode_scenes(model, np.stack([s.frames for s in scenes]),
                             np.stack([caption_tokens(model, s) for s in scenes]))

    train_data, val_data = data(train), data(val)
    cfg = VideoConfig(steps=args.steps, batch=args.batch, lr=args.lr, seed=args.seed)
    log, done = train_video(model, train_data, cfg, state_file=state_file, save_every=args.save_every,
                            stop_after=args.stop_after, stop_file=stop_file_path(args.out))
    metrics = validation_loss(model, val_data, model.cfg.noise, sigma_indices=(5, 17, 30))
    metrics["imagine"] = imagine_metrics(model, val[:args.imagine_val], guidance=args.guidance)
    # the overlay keeps everything --init carried (a trained planner's heads and scorer too: they were trained
    # on the features before this run, and say so in the message below)
    world = ("image_encoder.", "backbone.", "text_encoder.")
    carried = _overlay_keys(args.init)
    keys = [k for k in model.state_dict() if k in carried or k.startswith(world)]
    stale = sorted({k.split(".")[0] for k in carried if not k.startswith(world)})
    if stale:
        print(f"note: {', '.join(stale)} of --init carried on unchanged; they were trained on the world model before "
              "this run (retrain them on the new one: --stage heads / scorer)", flush=True)
    return dataclasses.asdict(cfg), log, metrics, keys, done
