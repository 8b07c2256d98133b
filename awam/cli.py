"""`awam SUBCOMMAND ...`: dispatch to the package that owns the subcommand.

Each subcommand module exposes `configure(parser)` and `run(args) -> int`. Modules are imported only
when their subcommand runs, and none imports torch at module level, so the runtime-side commands
(plan, verify without a checkpoint, trace, calibrate) work on a machine without torch.

Errors: a subcommand reports the refusals it knows (bad bundle, bad scene, bad option) itself, one line on
stderr and exit code 2. Anything else that escapes is caught here once: one line naming the subcommand
and the exception, exit code 2; `awam --debug SUBCOMMAND ...` (or AWAM_DEBUG=1) shows the traceback.
"""
from __future__ import annotations

import argparse
import importlib
import os
import sys

# name -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "export": ("export.cli", "write an ONNX bundle from a checkpoint or a random-init preset"),
    "optimize": ("export.optimize_cli", "write an fp16 or int8 variant of a bundle with onnxruntime's tools"),
    "verify": ("export.verify_cli", "check a bundle against PyTorch, or against its own fixtures"),
    "plan": ("runtime.cli", "plan one frame with a bundle (onnxruntime only)"),
    "preoptimize": ("runtime.preoptimize_cli", "save onnxruntime-optimized graphs in a bundle (fast cold start)"),
    "trace": ("calibration.trace_cli", "run every exit on a scene set and record traces"),
    "calibrate": ("calibration.cli", "select eta for a latency budget from traces"),
    "bench": ("bench.cli", "measure latency and cost side by side"),
    "scenes": ("scenes.cli", "generate, show and score simulated driving scenes"),
    "train": ("models.train_cli", "train the default model on generated scenes"),
    "demo": ("calibration.demo", "the main job: export, verify, trace, calibrate, plan the fixture scenes"),
    "blend": ("models.blend_cli", "one checkpoint whose scorer blends a logit-form and a ratio-form EP reading"),
    "inspect": ("models.inspect_cli", "parameter counts and state-dict tables of a preset or checkpoint"),
    "keygen": ("runtime.keygen_cli", "write a new Ed25519 key pair for signing bundles"),
    "sign": ("calibration.sign_cli", "validate a bundle and write its detached signature"),
    "text-table": ("export.text_table_cli", "encode every caption with umT5-XXL once into a text-context table"),
    "imagine": ("models.imagine_cli", "imagine a scene's future frames (bundle --with-video or checkpoint)"),
}


def _top_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="awam",
        description="Adaptive-WAM edge runtime: export, verify, plan, calibrate.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="subcommands:\n" + "\n".join(f"  {name:<10} {text}" for name, (_, text) in COMMANDS.items())
        + "\n\nRun 'awam SUBCOMMAND --help' for the options of one subcommand.",
    )
    parser.add_argument("command", choices=list(COMMANDS), metavar="SUBCOMMAND", help="one of the subcommands below")
    return parser


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split()) or "(no message)"
    return f"{type(exc).__name__}: {text[:400]}" + ("..." if len(text) > 400 else "")


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = os.environ.get("AWAM_DEBUG", "") not in ("", "0")
    if argv and argv[0] == "--debug":
        debug, argv = True, argv[1:]
    try:
        return _dispatch(argv)
    except (KeyboardInterrupt, SystemExit):
        raise
    except BaseException as exc:  # noqa: BLE001 - the one top-level handler: one line, exit 2
        if debug:
            raise
        name = argv[0] if argv else ""
        print(f"awam {name}: error: {_one_line(exc)} (run 'awam --debug {name} ...' for the traceback)",
              file=sys.stderr)
        return 2


def _dispatch(argv: list[str]) -> int:
    top = _top_parser()
    if not argv or argv[0] in ("-h", "--help"):
        top.print_help()
        return 0 if argv else 2
    name = argv[0]
    if name not in COMMANDS:
        top.error(f"unknown subcommand '{name}' (choose from {', '.join(COMMANDS)})")
    module_name, text = COMMANDS[name]
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as exc:
        if exc.name == module_name:
            print(f"awam {name}: not implemented yet", file=sys.stderr)
            return 3
        raise
    parser = argparse.ArgumentParser(prog=f"awam {name}", description=text)
    module.configure(parser)
    args = parser.parse_args(argv[1:])
    try:
        return int(module.run(args) or 0)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
