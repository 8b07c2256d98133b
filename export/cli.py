"""`awam export`: a checkpoint (or a seeded random-init preset) -> an ONNX bundle directory.

torch is imported only inside run(), never at module level.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

EPILOG = """\
model source:
  --checkpoint CKPT                     a .safetensors checkpoint (models.checkpoint)
  --config tiny --random-init --seed N  the preset with the weights AdaptiveWAM gets right after
                                        torch.manual_seed(N); nothing extra is written. The manifest
                                        records model.source = 'random-init:tiny:N', and the same model
                                        is named on the verify side by that string:
                                        awam verify B --checkpoint random-init:tiny:N

  --dit DIR --planner FILE [--adapter DIR] [--vae FILE] [--text-table FILE | --t5 FILE --tokenizer DIR]
      (--preset NAME | --model-config JSON)
                                        a composed checkpoint as it ships (models/composed.py): the DiT in
                                        the official shard layout, a peft LoRA adapter merged at export,
                                        the heads + scorer file; exported streaming, one segment in memory
                                        at a time, in --dtype fp32 or fp16

variant (--variant fp16|int8-dynamic|int8-qdq): the fp32 export, then the same build as
  `awam optimize PARENT --out B --variant NAME` (export.optimize_cli.build); --out holds the variant,
  the fp32 parent goes to --parent-out DIR (kept, for `awam verify B --against DIR`) or to a temporary
  directory removed afterwards. --key signs the variant as written last (and a kept parent).

example:
  awam export --config tiny --random-init --seed 0 --out B
  awam export --checkpoint CKPT --variant int8-dynamic --parent-out B --out B-int8 --key demo.key
  awam verify B --checkpoint random-init:tiny:0 && awam verify B
  awam export --preset wan2.2-ti2v-5b --dit DIT --adapter LORA --planner planner.safetensors \
      --vae Wan2.2_VAE.pth --t5 models_t5_umt5-xxl-enc-bf16.pth --tokenizer umt5-xxl --dtype fp16 --out B
"""


def configure(parser: argparse.ArgumentParser) -> None:
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.epilog = EPILOG
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--checkpoint", metavar="CKPT",
                        help="checkpoint .safetensors file, or random-init:PRESET:SEED")
    source.add_argument("--config", metavar="PRESET", help="model preset (with --random-init), e.g. tiny")
    source.add_argument("--dit", metavar="DIR", help="composed checkpoint: DiT shard directory (official layout)")
    composed = parser.add_argument_group("composed checkpoint (with --dit)")
    composed.add_argument("--planner", metavar="FILE", help="heads + scorer .safetensors (and local encoders)")
    composed.add_argument("--adapter", metavar="DIR", help="peft LoRA adapter directory, merged at export")
    composed.add_argument("--preset", metavar="NAME", help="model preset of the pieces, e.g. wan2.2-ti2v-5b")
    composed.add_argument("--model-config", metavar="JSON", help="model config file (AWAMConfig.to_json) instead "
                                                                 "of --preset")
    composed.add_argument("--dtype", choices=("fp32", "fp16"), default="fp32",
                          help="weights and matmuls of the DiT blocks and text MLP (default fp32)")
    composed.add_argument("--fixture-graphs", metavar="A,B", default=None,
                          help="write per-graph fixtures only for these graphs (default: all)")
    composed.add_argument("--vae", metavar="FILE", help="Wan2.2_VAE.pth (presets with the wan2.2-vae encoder)")
    composed.add_argument("--t5", metavar="FILE", help="models_t5_umt5-xxl-enc-bf16.pth: encode the caption table "
                                                       "at export (with --tokenizer; or give --text-table)")
    composed.add_argument("--tokenizer", metavar="DIR", help="local google/umt5-xxl tokenizer directory")
    parser.add_argument("--random-init", action="store_true", help="random weights (needs --config, --seed)")
    parser.add_argument("--seed", type=int, help="torch seed of --random-init")
    parser.add_argument("--out", required=True, metavar="DIR",
                        help="bundle directory (created; an existing bundle is replaced, any other "
                             "non-empty directory is refused)")
    parser.add_argument("--eta", type=float, default=90.0,
                        help="default Q threshold in points, provenance 'default' (default: 90)")
    parser.add_argument("--fixtures", type=int, default=2, metavar="K",
                        help="seeded frames for end-to-end fixtures, every mode each (default: 2)")
    parser.add_argument("--text-table", metavar="FILE.npz",
                        help="precomputed caption -> text-context table (awam text-table); required for a "
                             "preset whose text encoder is external (umT5-XXL), else the model's own encoder "
                             "encodes every caption")
    parser.add_argument("--with-video", action="store_true",
                        help="also export the video-generation graphs (video prologue, video head, image decoder)")
    parser.add_argument("--external-data", choices=("auto", "always", "never"), default="auto",
                        help="ONNX external data: above --external-threshold-mb (auto), for every graph, "
                             "or never (default: auto)")
    parser.add_argument("--key", metavar="PRIVATE", default=None,
                        help="sign the bundle with this Ed25519 private key (awam keygen); default: unsigned")
    parser.add_argument("--release", type=int, default=1, metavar="N",
                        help="release version written to the manifest (default: 1; see awam sign --release)")
    parser.add_argument("--external-threshold-mb", type=float, default=None,
                        help="weights size above which a graph gets external data in auto mode "
                             "(default: 1984 MiB, under the 2 GiB protobuf limit)")
    from export.optimize_cli import add_build_arguments
    from export.variants import VARIANTS

    variant = parser.add_argument_group("variant (awam optimize after the export)")
    variant.add_argument("--variant", choices=("fp32", *VARIANTS), default="fp32",
                         help="precision variant the command writes to --out (default: fp32, the export itself)")
    variant.add_argument("--parent-out", metavar="DIR",
                         help="keep the fp32 parent of a --variant here (default: a temporary directory)")
    add_build_arguments(variant)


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
    if args.variant == "fp32":
        if args.parent_out or args.graph or args.calibration_scenes:
            print("awam export: --parent-out, --graph and --calibration-scenes need --variant "
                  "fp16|int8-dynamic|int8-qdq", file=sys.stderr)
            return 2
        return _run_export(args)
    return run_variant(args)


def run_variant(args) -> int:
    """`awam export ... --variant NAME`: the fp32 export into the parent directory, then
    export.optimize_cli.build (the code of `awam optimize`) into --out, signed with --key last."""
    import argparse as argparse_module
    import shutil
    import tempfile

    from export.optimize_cli import build, check_build_arguments
    from export.out_dir import BundleWriteError, check_out_dir

    try:
        check_build_arguments(args, args.variant)
        if args.calibration_scenes is not None and not Path(args.calibration_scenes).is_dir():
            raise ValueError(f"--calibration-scenes {args.calibration_scenes}: not a directory")
        check_out_dir(args.out)
        if args.parent_out is not None:
            check_out_dir(args.parent_out)
            if Path(args.parent_out).resolve() == Path(args.out).resolve():
                raise ValueError(f"--parent-out and --out are the same directory ({args.out})")
        key = None
        if args.key is not None:
            from runtime.signing import load_private_key

            key = load_private_key(args.key)  # refuse a bad key before minutes of export
    except (ValueError, BundleWriteError) as exc:
        print(f"awam export: {exc}", file=sys.stderr)
        return 2
    out = Path(args.out)
    if args.parent_out is not None:
        parent, temporary = Path(args.parent_out), False
    else:
        out.parent.mkdir(parents=True, exist_ok=True)
        parent, temporary = Path(tempfile.mkdtemp(prefix=f".{out.name}.fp32-parent-", dir=out.parent)), True
    try:
        parent_args = argparse_module.Namespace(**vars(args))
        parent_args.out = str(parent)
        parent_args.key = args.key if not temporary else None  # a temporary parent is read once, here
        print(f"awam export: fp32 parent -> {parent}" + (" (temporary)" if temporary else ""), flush=True)
        rc = _run_export(parent_args)
        if rc:
            return rc
        trust = {"trusted_keys": [key.public_key()]} if parent_args.key else {"allow_unsigned": True}
        print(f"\nawam export: {args.variant} variant -> {out}", flush=True)
        return build(parent, out, args.variant, args, trust=trust, signing_key=args.key, threads=1,
                     prog="awam export")
    finally:
        if temporary:
            shutil.rmtree(parent, ignore_errors=True)


def _run_export(args) -> int:
    if args.dit is not None:
        return run_composed(args)
    from export.out_dir import BundleWriteError, check_out_dir

    try:
        spec = _model_source(args)
        if args.fixtures < 0:
            raise ValueError(f"--fixtures must be >= 0, got {args.fixtures}")
        if args.release < 0:
            raise ValueError(f"--release must be >= 0, got {args.release}")
        if args.key is not None:
            from runtime.signing import load_private_key

            load_private_key(args.key)  # refuse a bad key before minutes of export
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
        from export.text_table import load_table_file

        table = load_table_file(args.text_table) if args.text_table else None
        summary = write_bundle(model, args.out, source=source, eta=args.eta, fixture_frames=args.fixtures,
                               external=args.external_data, external_threshold_bytes=threshold,
                               release=args.release, signing_key=args.key, text_table=table, with_video=args.with_video)
    except (BundleWriteError, ValueError) as exc:
        print(f"awam export: {exc}", file=sys.stderr)
        return 2
    print(summary.table())
    print(f"\nbundle {summary.out_dir}: {len(summary.graphs)} graphs, {summary.fixture_plans} end-to-end fixtures, "
          f"{bundle_size(summary.out_dir) / 2**20:.2f} MiB on disk, {summary.seconds:.0f} s; "
          f"model {source}; manifest_sha256 {summary.manifest_sha256[:16]}..."
          + (f"; signed with {args.key}" if args.key else "; UNSIGNED (no --key: the runtime loads it only with "
             "--allow-unsigned; sign it with 'awam sign B --key PRIVATE')"))
    return 0


def _composed_config(args):
    from models.config import AWAMConfig, preset

    if (args.preset is None) == (args.model_config is None):
        raise ValueError("--dit needs exactly one of --preset NAME or --model-config JSON")
    if args.preset is not None:
        return preset(args.preset)
    import json
    from pathlib import Path

    try:
        return AWAMConfig.from_dict(json.loads(Path(args.model_config).read_text(encoding="utf-8")))
    except (OSError, json.JSONDecodeError, TypeError) as exc:
        raise ValueError(f"{args.model_config}: not a readable model config ({exc})") from None


def run_composed(args) -> int:
    """`awam export --dit ...`: validate every piece against the key table, then export streaming."""
    from export.out_dir import BundleWriteError, check_out_dir

    try:
        if args.checkpoint or args.random_init or args.seed is not None:
            raise ValueError("--dit takes no --checkpoint/--random-init/--seed")
        if args.planner is None:
            raise ValueError("--dit needs --planner FILE (heads + scorer)")
        if (args.t5 is None) != (args.tokenizer is None):
            raise ValueError("--t5 and --tokenizer go together")
        if args.t5 is not None and args.text_table is not None:
            raise ValueError("give --text-table or --t5/--tokenizer, not both")
        cfg = _composed_config(args)
        fixture_graphs = None if args.fixture_graphs is None else \
            [g for g in args.fixture_graphs.split(",") if g]
        check_out_dir(args.out)
    except (ValueError, BundleWriteError) as exc:
        print(f"awam export: {exc}", file=sys.stderr)
        return 2
    from export.streaming import (STREAMING_EXTERNAL_THRESHOLD_BYTES, composed_source_string, peak_rss_bytes,
                                  write_streaming_bundle)
    from models.composed import ComposedSource
    from models.safetensors_loader import CheckpointError

    from export.text_table import load_table_file

    try:
        source = ComposedSource(cfg, dit=args.dit, planner=args.planner, adapter=args.adapter, vae=args.vae)
        table = load_table_file(args.text_table) if args.text_table else None
        if args.t5 is not None:
            from export.umt5_table import umt5_caption_table
            from models.umt5 import UMT5Tokenizer, load_official_t5

            table = umt5_caption_table(cfg, load_official_t5(args.t5), UMT5Tokenizer(args.tokenizer))
        pieces = {"dit": args.dit, "planner": args.planner}
        for name in ("adapter", "vae", "text_table", "t5"):
            if getattr(args, name) is not None:
                pieces[name] = getattr(args, name)
        threshold = STREAMING_EXTERNAL_THRESHOLD_BYTES if args.external_threshold_mb is None \
            else int(args.external_threshold_mb * 2**20)
        summary = write_streaming_bundle(source, args.out, source_string=composed_source_string(pieces),
                                         dtype=args.dtype, text_table=table, eta=args.eta, plan_fixtures=args.fixtures > 0,
                                         fixture_graphs=fixture_graphs, external=args.external_data,
                                         external_threshold_bytes=threshold)
        if args.key is not None:  # sign what was written (the manifest binds every file by sha256)
            import json as json_module

            from runtime.signing import load_private_key, write_signature

            written = json_module.loads((Path(args.out) / "manifest.json").read_text(encoding="utf-8"))
            write_signature(args.out, written, load_private_key(args.key))
    except (CheckpointError, BundleWriteError, ValueError, OSError) as exc:
        print(f"awam export: {exc}", file=sys.stderr)
        return 2
    print(summary.table())
    print("peak RSS after each graph (GiB): " + ", ".join(f"{name} {rss / 2**30:.2f}"
                                                          for name, rss in summary.peak_rss.items()))
    print(f"\nbundle {summary.out_dir}: {len(summary.graphs)} graphs ({args.dtype}), {summary.fixture_plans} "
          f"end-to-end fixtures, {summary.total_size / 2**20:.2f} MiB of graphs, {summary.seconds:.0f} s, "
          f"peak RSS {peak_rss_bytes() / 2**30:.2f} GiB; manifest_sha256 {summary.manifest_sha256[:16]}...")
    return 0
