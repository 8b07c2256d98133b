"""`awam verify BUNDLE [--checkpoint CKPT] [--seeds N] [--json]`.

With --checkpoint: PyTorch against onnxruntime per graph and end to end (export.verify; imports torch).
With --checkpoint CKPT --adapter DIR the PyTorch side is CKPT with the peft LoRA adapter DIR injected
unmerged (models.lora.load_adapter): a bundle exported from the merged checkpoint of `awam train --stage
lora` is compared with the model before the merge.
Without: the bundle against its own fixtures with the runtime alone (runtime.fixtures_check; torch is
never imported on this path), what a vehicle-side CI runs. Exit status: 0 pass, 1 beyond tolerances,
2 refused (bad bundle, bad model, bad arguments).
"""
from __future__ import annotations

import argparse
import json
import sys

EPILOG = """\
--checkpoint takes a .safetensors checkpoint or random-init:PRESET:SEED, the model that
`awam export --config PRESET --random-init --seed SEED` exported.

examples:
  awam verify B --checkpoint random-init:tiny:0      # PyTorch vs onnxruntime
  awam verify B --checkpoint model.safetensors --seeds 4 --json
  awam verify B --checkpoint L.unmerged.safetensors --adapter L.adapter  # merged export vs unmerged LoRA
  awam verify B                                      # fixtures only, no torch needed
  awam verify B2 --against B --scenes DIR            # a variant vs its fp32 parent on the task
"""


def configure(parser: argparse.ArgumentParser) -> None:
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.epilog = EPILOG
    parser.add_argument("bundle", metavar="BUNDLE", help="bundle directory written by awam export")
    parser.add_argument("--checkpoint", metavar="CKPT",
                        help="the model the bundle was exported from: a checkpoint or random-init:PRESET:SEED")
    parser.add_argument("--adapter", metavar="DIR",
                        help="with --checkpoint: a peft LoRA adapter directory injected unmerged into the PyTorch "
                             "model (the bundle is the merged export)")
    parser.add_argument("--seeds", type=int, default=2, metavar="N",
                        help="fresh seeded frames besides the fixtures (with --checkpoint; default: 2)")
    parser.add_argument("--trajectory-tol-m", type=float, default=0.01,
                        help="end-to-end trajectory tolerance in metres (default: 0.01)")
    parser.add_argument("--q-tol", type=float, default=0.05, help="end-to-end Q tolerance in points (default: 0.05)")
    parser.add_argument("--json", action="store_true", help="print the report as JSON")
    from runtime.trust_cli import add_trust_arguments

    add_trust_arguments(parser)
    parser.add_argument("--against", metavar="PARENT",
                        help="task-level parity of BUNDLE (a variant) against PARENT on --scenes (export.against)")
    parser.add_argument("--scenes", metavar="DIR", help="scenes for --against")
    parser.add_argument("--eta", type=float, default=None, help="eta of the routing replay (default: PARENT's)")
    parser.add_argument("--limit", type=int, default=None, help="--against on the first N scenes only")
    parser.add_argument("--threads", type=int, default=1, help="onnxruntime threads for --against (default 1)")


def _print(report: dict, as_json: bool, formatter) -> None:
    print(json.dumps(report, indent=1, allow_nan=True) if as_json else formatter(report))


def run(args) -> int:
    from runtime.bundle import BundleError
    from runtime.trust_cli import trust_kwargs

    trust = trust_kwargs(args, "awam verify")
    if args.against is not None:
        return _run_against(args, trust)
    if args.adapter is not None and args.checkpoint is None:
        print("awam verify: --adapter needs --checkpoint (the model the adapter applies to)", file=sys.stderr)
        return 2
    if args.checkpoint is None:
        from runtime.fixtures_check import check_bundle_fixtures, format_report

        try:
            report = check_bundle_fixtures(args.bundle, json=args.json, trust=trust)
        except BundleError as exc:
            print(f"awam verify: refused {args.bundle}: {exc}", file=sys.stderr)
            return 2
        _print(report, args.json, format_report)
        return 0 if report["ok"] else 1

    if args.seeds < 0:
        print(f"awam verify: --seeds must be >= 0, got {args.seeds}", file=sys.stderr)
        return 2
    if not (args.trajectory_tol_m > 0 and args.q_tol > 0):
        print("awam verify: tolerances must be > 0", file=sys.stderr)
        return 2
    from export.reference import ModelSourceError, load_model
    from export.verify import VerifyError, format_report, verify_bundle
    from models.safetensors_loader import CheckpointError

    try:
        model, source = load_model(args.checkpoint)
        if args.adapter is not None:
            from models.lora import load_adapter

            model = load_adapter(model, args.adapter)
            source = f"{source} + peft adapter {args.adapter} (unmerged)"
        report = verify_bundle(args.bundle, model, source, seeds=args.seeds, traj_tol_m=args.trajectory_tol_m,
                               q_tol=args.q_tol, progress_stream=sys.stderr, trust=trust)
    except (ModelSourceError, VerifyError, CheckpointError) as exc:
        print(f"awam verify: {exc}", file=sys.stderr)
        return 2
    except BundleError as exc:
        print(f"awam verify: refused {args.bundle}: {exc}", file=sys.stderr)
        return 2
    _print(report, args.json, format_report)
    return 0 if report["ok"] else 1


def _run_against(args, trust: dict) -> int:
    from export.against import format_against, verify_against

    if args.scenes is None or args.checkpoint is not None:
        print("awam verify: --against PARENT needs --scenes DIR and takes no --checkpoint", file=sys.stderr)
        return 2
    if args.limit is not None and args.limit < 1 or args.threads < 1:
        print("awam verify: --limit and --threads must be >= 1", file=sys.stderr)
        return 2
    try:
        report = verify_against(args.bundle, args.against, args.scenes, eta=args.eta, threads=args.threads,
                                limit=args.limit, trust=trust)
    except ValueError as exc:  # BundleError, SceneFileError
        print(f"awam verify: refused: {exc}", file=sys.stderr)
        return 2
    _print(report, args.json, format_against)
    return 0 if report["ok"] else 1
