"""`awam imagine SOURCE --scene S --out PNG`: imagine a scene's future camera frames at 2 s and 4 s.

SOURCE is a bundle directory exported with `--with-video` (runs in onnxruntime, runtime/video.py, no
torch) or a checkpoint file (runs in PyTorch, models/imagine.py). Both run the same 40-step TI2V sampler
with classifier-free guidance (two forward passes per step) from the start noise
draw_plan_noise(config, --seed)["video_noise"], decode the two future latent frames, write a PNG strip
(real frames above, imagined below) and print the PSNR of every imagined frame against the real one beside
the copy-the-current-frame baseline. Exit 2 with one line for an unusable source or scene.
"""
from __future__ import annotations

import json
import os
import sys


def configure(parser) -> None:
    parser.add_argument("source", metavar="BUNDLE_OR_CKPT",
                        help="bundle directory with video graphs (onnxruntime) or a checkpoint file (PyTorch)")
    parser.add_argument("--scene", required=True, metavar="NPZ", help="scene file (scenes/README.md)")
    parser.add_argument("--out", required=True, metavar="PNG", help="strip to write")
    parser.add_argument("--seed", type=int, default=0, help="start-noise seed (default: 0)")
    parser.add_argument("--guidance", type=float, default=None,
                        help="CFG scale (default: the bundle's, or the checkpoint config's noise.guidance)")
    parser.add_argument("--threads", type=int, default=1, help="intra-op threads (default: 1)")
    parser.add_argument("--json", action="store_true", help="print the metrics as JSON")
    from runtime.trust_cli import add_trust_arguments

    add_trust_arguments(parser)  # for a bundle source (a checkpoint is not a bundle and is not signed)


def _imagine_bundle(args, scene):
    from runtime.bundle import load_bundle
    from runtime.planner import Runtime
    from runtime.video import VideoGenerator

    from runtime.trust_cli import trust_kwargs

    runtime = Runtime(load_bundle(args.source, **trust_kwargs(args, "awam imagine")), intra_op_threads=args.threads)
    generator = VideoGenerator(runtime)
    if args.guidance is not None:
        generator.guidance = float(args.guidance)
    result = generator.generate(scene.camera, scene.ego_history, seed=args.seed)
    return result.frames, {"backend": "onnxruntime", "guidance": generator.guidance, "caption": result.caption,
                           "seconds": round(result.total_ms / 1e3, 3),
                           "timings_ms": {k: round(v, 1) for k, v in result.timings_ms.items()}}


def _imagine_checkpoint(args, scene):
    import time

    import numpy as np
    import torch

    from models.autoencoder import to_model_input
    from models.checkpoint import load_checkpoint
    from models.imagine import decode_frames, guidance_of, imagine_latents
    from models.video_train import caption_tokens
    from runtime.noise import draw_plan_noise

    torch.set_num_threads(args.threads)
    model = load_checkpoint(args.source)
    guidance = guidance_of(model, args.guidance)
    start = time.perf_counter()
    z0 = model.image_encoder.encode(to_model_input(scene.camera[None]))
    tokens = torch.from_numpy(caption_tokens(model, scene)[None])
    noise = torch.from_numpy(draw_plan_noise(model.cfg.to_dict(), args.seed)["video_noise"][None])
    frames = decode_frames(model, imagine_latents(model, z0, tokens, noise, guidance))[0]
    return np.asarray(frames), {"backend": "pytorch", "guidance": guidance,
                                "seconds": round(time.perf_counter() - start, 3)}


def run(args) -> int:
    import numpy as np

    from runtime.video import FUTURE_FRAME_INDEX, frame_metrics, strip_image, write_png
    from scenes.io import SceneFileError, load_scene

    if args.threads < 1 or args.seed < 0:
        print("awam imagine: --threads must be >= 1 and --seed >= 0", file=sys.stderr)
        return 2
    try:
        scene = load_scene(args.scene)
    except (SceneFileError, OSError) as exc:
        print(f"awam imagine: {exc}", file=sys.stderr)
        return 2
    try:
        if os.path.isdir(args.source):
            frames, info = _imagine_bundle(args, scene)
        elif os.path.isfile(args.source):
            frames, info = _imagine_checkpoint(args, scene)
        else:
            raise ValueError(f"{args.source}: neither a bundle directory nor a checkpoint file")
    except ValueError as exc:  # BundleError, CheckpointError and bad arguments are ValueErrors
        print(f"awam imagine: {exc}", file=sys.stderr)
        return 2
    truth = np.stack([scene.future_camera[i] for i in FUTURE_FRAME_INDEX])
    metrics = frame_metrics(scene.camera, frames, truth)
    title = f"{scene.scene_id}  {info['backend']}  cfg {info['guidance']:g}  seed {args.seed}"
    write_png(args.out, strip_image(scene.camera, frames, truth, metrics, title))
    report = {"scene": scene.scene_id, "out": args.out, "frames": metrics, **info}
    if args.json:
        print(json.dumps(report, indent=1))
    else:
        print(f"{scene.scene_id}: imagined with {info['backend']} in {info['seconds']:.2f} s (cfg {info['guidance']:g})")
        print(f"  {'t':>5} {'imagined PSNR':>14} {'copy-current PSNR':>18}")
        for m in metrics:
            print(f"  {m['t_s']:>4g}s {m['imagined_psnr_db']:>11.2f} dB {m['copy_current_psnr_db']:>15.2f} dB")
        print(f"wrote {args.out}")
    return 0
