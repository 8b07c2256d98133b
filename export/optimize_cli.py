"""`awam optimize B --out B2 --variant fp16|int8-dynamic|int8-qdq`: a reduced-precision variant of a bundle.

Built with onnxruntime's own tools (export.variants); the variant's fixtures are its parent's PyTorch
outputs, replayed at the end (the self-verify line). Then check it on the task and recalibrate:

  awam verify B2 --against B --scenes DIR     # trajectories, Q, routing, true scores vs the fp32 parent
  awam trace B2 --scenes DIR --out T2 && awam calibrate B2 --traces T2 ...   # its own eta

`awam export ... --variant NAME` runs the same build (`build` below) right after the fp32 export.
"""
from __future__ import annotations

import argparse
import sys


def configure(parser: argparse.ArgumentParser) -> None:
    from export.variants import VARIANTS

    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.epilog = __doc__.split("\n\n", 1)[1]
    parser.add_argument("bundle", help="the fp32 parent bundle")
    parser.add_argument("--out", required=True, metavar="DIR", help="variant bundle directory (replaced if a bundle)")
    parser.add_argument("--variant", required=True, choices=VARIANTS)
    add_build_arguments(parser)
    parser.add_argument("--eta", type=float, default=90.0,
                        help="the variant's default eta (provenance 'default'; the parent's is never carried)")
    parser.add_argument("--threads", type=int, default=1, help="onnxruntime threads while building (default 1)")
    parser.add_argument("--key", metavar="PRIVATE", help="sign the variant with this Ed25519 key")
    from runtime.trust_cli import add_trust_arguments

    add_trust_arguments(parser)


def add_build_arguments(parser: argparse.ArgumentParser) -> None:
    """The variant-building options `awam optimize` and `awam export --variant` share."""
    from export.variants import CHOICES

    parser.add_argument("--graph", action="append", default=[], metavar="NAME=CHOICE",
                        help=f"per-graph override, CHOICE one of {', '.join(CHOICES)} (repeatable)")
    parser.add_argument("--calibration-scenes", metavar="DIR",
                        help="scenes whose frames feed the int8-qdq calibration reader (not the scenes you verify on)")
    parser.add_argument("--calibration-frames", type=int, default=16, metavar="N",
                        help="scenes planned for int8-qdq calibration (default 16)")


def _overrides(items: list[str]) -> dict[str, str]:
    out = {}
    for item in items:
        name, sep, choice = item.partition("=")
        if not sep or not name or not choice:
            raise ValueError(f"--graph takes NAME=CHOICE, got {item!r}")
        out[name] = choice
    return out


def check_build_arguments(args, variant: str) -> None:
    """Refuse bad variant-building options before any work (ValueError naming the option)."""
    if args.calibration_frames < 1:
        raise ValueError(f"--calibration-frames must be >= 1, got {args.calibration_frames}")
    _overrides(args.graph)
    if variant == "int8-qdq" and args.calibration_scenes is None:
        raise ValueError("--variant int8-qdq needs --calibration-scenes DIR (scene frames for the calibration reader)")


def build(parent, out, variant: str, args, *, trust: dict, signing_key, threads: int | None, prog: str) -> int:
    """export.variants.build_variant from the parsed build options, its table and summary printed; the exit
    status (0 pass, 1 the self-verify failed, 2 refused). `awam optimize` and `awam export --variant` both
    end here."""
    from export.out_dir import BundleWriteError
    from export.variants import build_variant

    try:
        check_build_arguments(args, variant)
        summary = build_variant(parent, out, variant, overrides=_overrides(args.graph),
                                calibration_scenes=args.calibration_scenes,
                                calibration_frames=args.calibration_frames, eta=args.eta, threads=threads,
                                trust=trust, signing_key=signing_key)
    except (ValueError, BundleWriteError) as exc:  # VariantError, BundleError, SceneFileError are ValueErrors
        print(f"{prog}: {exc}", file=sys.stderr)
        return 2
    print(summary.table())
    print(f"\nvariant {summary.variant} at {summary.out_dir}: manifest_sha256 {summary.manifest_sha256[:16]}..., "
          f"{summary.seconds:.0f} s; self-verify on the parent's fixtures: "
          f"{'PASS' if summary.self_verify_ok else 'FAIL (awam verify ' + str(summary.out_dir) + ' shows where)'}"
          + (f"; signed with {signing_key}" if signing_key is not None else "; UNSIGNED (no --key)"))
    print("eta is the default: recalibrate on this variant's own traces (awam trace + awam calibrate)")
    return 0 if summary.self_verify_ok else 1


def run(args) -> int:
    from runtime.trust_cli import trust_kwargs

    try:
        trust = trust_kwargs(args, "awam optimize")
    except ValueError as exc:
        print(f"awam optimize: {exc}", file=sys.stderr)
        return 2
    return build(args.bundle, args.out, args.variant, args, trust=trust, signing_key=args.key,
                 threads=args.threads, prog="awam optimize")
