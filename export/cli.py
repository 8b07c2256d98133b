"""`awam export`: a checkpoint (or a seeded random-init preset) -> an ONNX bundle directory.

torch is imported only inside run(), never at module level.
"""
from __future__ import annotations

import argparse
import sys

EPILOG = """\
model source:
  --checkpoint CKPT                     a .safetensors checkpoint (models.checkpoint)
  --config tiny --random-init --seed N  the preset with the weights AdaptiveWAM gets right after
                                        torch.manual_seed(N); nothing extra is written. The manifest
                                        records model.source = 'random-init:tiny:N', and the same model
                                        is named on the verify side by that string:
                                        awam verify B --checkpoint random-init:tiny:N

example:
  awam export --config tiny --random-init --seed 0 --out B
  awam verify B --checkpoint random-init:tiny:0 && awam verify B
"""


def configure(parser: argparse.ArgumentParser) -> None:
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.epilog = EPILOG
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--checkpoint", metavar="CKPT",
                        help="checkpoint .safetensors file, or random-init:PRESET:SEED")
    source.add_argument("--config", metavar="PRESET", help="model preset (with --random-init), e.g. tiny")
    parser.add_argument("--random-init", action="store_true", help="random weights (needs --config, --seed)")
    parser.add_argument("--seed", type=int, help="torch seed of --random-init")
    parser.add_argument("--out", required=True, metavar="DIR",
                        help="bundle directory (created; an existing bundle is replaced, any other "
                             "non-empty directory is refused)")
    parser.add_argument("--eta", type=float, default=90.0,
                        help="default Q threshold in points, provenance 'default' (default: 90)")
    parser.add_argument("--fixtures", type=int, default=2, metavar="K",
                        help="seeded frames for end-to-end fixtures, every mode each (default: 2)")
    parser.add_argument("--with-video", action="store_true",
                        help="also export the video-generation graphs (video prologue, video head, image decoder)")
    parser.add_argument("--external-data", choices=("auto", "always", "never"), default="auto",
                        help="ONNX external data: above --external-threshold-mb (auto), for every graph, "
                             "or never (default: auto)")
    parser.add_argument("--external-threshold-mb", type=float, default=None,
                        help="weights size above which a graph gets external data in auto mode "
                             "(default: 1984 MiB, under the 2 GiB protobuf limit)")


def _model_source(args) -> str:
    if args.checkpoint is not None:
        if args.random_init or args.seed is not None:
            raise ValueError("--checkpoint takes no --random-init/--seed (use random-init:PRESET:SEED)")
        return args.checkpoint
    if not args.random_init or args.seed is None:
        raise ValueError("--config needs --random-init and --seed N (or pass --checkpoint CKPT)")
    if args.seed < 0:
        raise ValueError(f"--seed must be >= 0, got {args.seed}")
    return f"random-init:{args.config}:{args.seed}"


def run(args) -> int:
    from export.out_dir import BundleWriteError, check_out_dir

    try:
        spec = _model_source(args)
        if args.fixtures < 0:
            raise ValueError(f"--fixtures must be >= 0, got {args.fixtures}")
        if args.external_threshold_mb is not None and not args.external_threshold_mb > 0:
            raise ValueError(f"--external-threshold-mb must be > 0, got {args.external_threshold_mb}")
        check_out_dir(args.out)
    except (ValueError, BundleWriteError) as exc:
        print(f"awam export: {exc}", file=sys.stderr)
        return 2
    from export.bundle_writer import bundle_size, write_bundle
    from export.onnx_export import DEFAULT_EXTERNAL_THRESHOLD_BYTES
    from export.reference import ModelSourceError, load_model

    try:
        model, source = load_model(spec)
    except ModelSourceError as exc:
        print(f"awam export: {exc}", file=sys.stderr)
        return 2
    threshold = DEFAULT_EXTERNAL_THRESHOLD_BYTES if args.external_threshold_mb is None \
        else int(args.external_threshold_mb * 2**20)
    try:
        summary = write_bundle(model, args.out, source=source, eta=args.eta, fixture_frames=args.fixtures,
                               external=args.external_data, external_threshold_bytes=threshold,
                               with_video=args.with_video)
    except (BundleWriteError, ValueError) as exc:
        print(f"awam export: {exc}", file=sys.stderr)
        return 2
    print(summary.table())
    print(f"\nbundle {summary.out_dir}: {len(summary.graphs)} graphs, {summary.fixture_plans} end-to-end fixtures, "
          f"{bundle_size(summary.out_dir) / 2**20:.2f} MiB on disk, {summary.seconds:.0f} s; "
          f"model {source}; manifest_sha256 {summary.manifest_sha256[:16]}...")
    return 0
