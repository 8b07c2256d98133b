"""`awam demo`: the main job, end to end on the embedded default model and the committed fixture scenes.

export -> verify (PyTorch vs onnxruntime, then fixtures with the runtime alone) -> trace every exit on the
calibration scenes and on the demo scenes -> calibrate eta for a latency budget on the calibration scenes
-> plan every demo scene with the chosen eta, checking each plan against the offline replay. The
calibration scenes (default 300) are generated here (`awam scenes generate --split val --seed 1`, kept in
OUT/calibration_scenes for a rerun): seeds no training or model-selection run used, so eta is not chosen
on the 24 scenes it is then judged on. Writes into OUT: the bundle, calibration_traces.jsonl,
traces.jsonl, calibration.json, frontier.png, exit_histogram.png and plans.png (camera + bird's-eye view
with every attempted exit's trajectory, coloured by its true score). The default budget is the mean
latency of the fixed-B15 policy on the calibration scenes measured in this run, so the demo asks the same
question on any machine.

Each step runs the same code as its own subcommand (`awam export`, `verify`, `trace`, `calibrate`), in
this process. Signatures: the demo makes a throwaway key pair OUT/keys/demo.key, demo.pub (kept for a
rerun), exports a signed bundle, trusts only demo.pub in every later step and re-signs the calibrated
manifest with demo.key, as a vehicle owner would with a real key.

`--variant NAME` (off by default) then builds that variant of the calibrated bundle into OUT/bundle-NAME
(`awam optimize`), checks it against its parent on the demo scenes (`awam verify B2 --against B`), traces
it on the same scene sets, calibrates it on its own calibration traces for the same budget (a variant
carries no eta from its parent), plans the demo scenes with its eta and prints parent and variant side by
side (`side_by_side`): chosen eta, mean true score, latency mean and p95.
"""
from __future__ import annotations

import argparse
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
FIXTURE_SCENES = REPO / "scenes" / "fixtures"
RANDOM_INIT_MODEL = "random-init:tiny:0"
PICTURE_SCENES = 4
CALIBRATION_SPLIT, CALIBRATION_SEED = "val", 1
"""Seeds of the demo's calibration scenes: the val split at base seed 1 (training used train/0, model
selection and the model card val/0)."""


def default_model() -> tuple[str, bool]:
    """(checkpoint argument, trained?) — the committed default checkpoint when this checkout has one."""
    try:
        from models.default import default_checkpoint_path
    except ImportError:
        return RANDOM_INIT_MODEL, False
    path = default_checkpoint_path()
    return (str(path), True) if path.is_file() else (RANDOM_INIT_MODEL, False)


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", default="awam_demo", help="output directory (default: ./awam_demo)")
    parser.add_argument("--model", default=None,
                        help="checkpoint or random-init:PRESET:SEED (default: the committed default model)")
    parser.add_argument("--scenes", default=str(FIXTURE_SCENES), help="scene directory (default: the fixtures)")
    parser.add_argument("--budget-ms", type=float, default=None,
                        help="latency budget (default: the fixed-B15 policy's mean latency measured here)")
    parser.add_argument("--stat", default="mean", choices=("mean", "p50", "p90", "p95", "p99"),
                        help="latency statistic the budget bounds (default: mean)")
    parser.add_argument("--calibration-scenes", type=int, default=300, metavar="N",
                        help="generate N scenes (val split, seed 1) to calibrate eta on; 0 calibrates on --scenes "
                             "themselves (default: 300)")
    parser.add_argument("--threads", type=int, default=2, help="onnxruntime intra-op threads (default: 2)")
    parser.add_argument("--verify-seeds", type=int, default=1, help="fresh frames for PyTorch verify (default: 1)")
    from export.variants import VARIANTS

    parser.add_argument("--variant", choices=VARIANTS, default=None,
                        help="after the fp32 steps, also build this variant of the bundle (awam optimize), verify it "
                             "against its parent on the scenes, trace and calibrate it on its own traces, and print "
                             "parent and variant side by side (default: off)")


def demo_keys(out: Path) -> tuple[Path, Path]:
    """(private, public) key paths of the demo's throwaway key pair under OUT/keys, made on first use."""
    from runtime.signing import generate_key_pair

    private, public = out / "keys" / "demo.key", out / "keys" / "demo.pub"
    if not (private.is_file() and public.is_file()):
        for path in (private, public):
            path.unlink(missing_ok=True)
        generate_key_pair(private, public)
    return private, public


def _banner(step: str) -> None:
    print(f"\n=== {step} " + "=" * max(0, 74 - len(step)), flush=True)


def _subcommand(module_name: str, argv: list[str]) -> int:
    import importlib

    module = importlib.import_module(module_name)
    parser = argparse.ArgumentParser(prog=f"awam {module_name}")
    module.configure(parser)
    return int(module.run(parser.parse_args(argv)) or 0)


def _fixed_b15_mean_ms(traces: Path) -> float:
    from calibration.calibrate import build_table, load_scored_trace

    table = build_table(load_scored_trace(traces))
    policy = next(p for p in table.fixed if p.exit == table.by_block)
    return policy.stat_ms("mean")


def _plan_scenes(bundle: Path, scenes_dir: Path, traces: Path, threads: int, trusted_key: Path, verbose: bool = True):
    """Plan every scene with the bundle's (calibrated) eta; compare with the offline replay, scene by scene."""
    import numpy as np

    from calibration.calibrate import load_scored_trace
    from calibration.replay import replay_indices
    from runtime.bundle import load_bundle
    from runtime.planner import Runtime
    from scenes.evaluator import evaluate
    from scenes.io import load_scene, scene_paths

    bundle_obj = load_bundle(bundle, trusted_keys=[trusted_key])
    runtime = Runtime(bundle_obj, intra_op_threads=threads)
    runtime.warm_up()
    eta = float(bundle_obj.eta)
    scored = load_scored_trace(traces)
    index = {sid: i for i, sid in enumerate(scored.trace.scene_ids)}
    stop, selected = replay_indices(scored.trace.q, eta)
    rows, mismatches = [], 0
    for path in scene_paths(scenes_dir):
        scene = load_scene(path)
        i = index[scene.scene_id]  # every scene was traced in step 3
        result = runtime.plan(scene.camera, scene.ego_history, scene.command, seed=int(scored.trace.seeds[i]),
                              mode="adaptive", eta=eta)
        score = float(evaluate(scene, result.trajectory[None])["score"][0])
        agrees = scored.trace.exits[stop[i]] == result.exit_block \
            and scored.trace.exits[selected[i]] == result.selected_exit \
            and np.array_equal(scored.trace.trajectories[i, selected[i]], result.trajectory)
        mismatches += not agrees
        rows.append((scene, result, score, agrees))
    print(f"eta = {eta:g}   ({len(rows)} scenes, {threads} threads)")
    if verbose:
        print(f"  {'scene':<22} {'scenario':<14} {'stop':>4} {'sel':>4} {'Q':>7} {'PDMS':>6} {'ms':>7}  replay")
    for scene, r, score, agrees in rows if verbose else ():
        print(f"  {scene.scene_id:<22} {scene.scenario:<14} {r.exit_block:>4} {r.selected_exit:>4} {r.q:>7.2f} "
              f"{100 * score:>6.1f} {r.total_ms:>7.1f}  {'same' if agrees else 'DIFFERENT'}")
    total = np.array([r.total_ms for _, r, _, _ in rows])
    print(f"mean PDMS {100 * np.mean([s for _, _, s, _ in rows]):.2f}, latency mean {total.mean():.1f} ms / "
          f"p95 {np.percentile(total, 95):.1f} ms; runtime equals the offline replay on "
          f"{len(rows) - mismatches}/{len(rows)} scenes")
    return rows, mismatches


def _plans_picture(rows, out_png: Path) -> None:
    """The first scenes, one row each (scenes.plan_picture): camera with every attempted exit's trajectory,
    bird's-eye view zoomed to the trajectories with the expert on top, one colour bar of the true score."""
    import numpy as np

    from scenes.evaluator import evaluate
    from scenes.plan_picture import PlanRow, plan_picture

    pictures = []
    for scene, result, _, _ in rows[:PICTURE_SCENES]:
        trajs = np.stack([a.trajectory for a in result.attempts])
        scores = evaluate(scene, trajs)["score"]
        selected = [a.exit for a in result.attempts].index(result.selected_exit)
        labels = [f"exit {a.exit} Q={a.q:.0f} PDMS={100 * s:.0f}" + (" *" if k == selected else "")
                  for k, (a, s) in enumerate(zip(result.attempts, scores))]
        title = (f"{scene.scene_id} ({scene.scenario}, {scene.command_name}): returned exit {result.selected_exit}, "
                 f"true PDMS {100 * scores[selected]:.0f}\n{result.caption}")
        pictures.append(PlanRow(scene.camera, scene.ego_history, trajs, scores, labels, selected, title,
                                scene.camera_intrinsics, scene.camera_to_ego, scene))
    if pictures:
        plan_picture(out_png, pictures, "true PDM score (scenes evaluator); * = returned, dashed = expert")


REFERENCES = (("expert", "expert"), ("constant velocity", "constant-velocity"), ("hard brake 3 m/s2", "hard-brake"))


def conclusion(chosen, fixed, budget_ms: float, stat: str, references: dict[str, float],
               cross_validated: float | None = None) -> str:
    """One sentence from the numbers: the chosen adaptive policy against the best fixed exit within the
    budget (with the paired bootstrap interval of the difference over the same scenes: "beats" only when
    it excludes 0, else "scores above" and a clause saying the scenes do not separate them), and against
    the constant-velocity baseline. Scores 0-1 in the policies, x100 in `references`."""
    from calibration.selection import paired_difference

    a = 100 * chosen.mean_score
    eta = "inf" if math.isinf(chosen.eta) else f"{chosen.eta:.4g}"
    within = [p for p in fixed if p.stat_ms(stat) <= budget_ms]
    cv = "" if cross_validated is None else f"; the chosen eta cross-validated: {cross_validated:.2f}"
    if not within:
        text = (f"no fixed exit fits the {budget_ms:.1f} ms budget ({stat}); adaptive eta={eta} scores {a:.2f} "
                f"at {chosen.stat_ms(stat):.1f} ms" + (f" ({cv[2:]})" if cv else ""))
    else:
        best = max(within, key=lambda p: (p.mean_score, -p.stat_ms(stat)))
        b = 100 * best.mean_score
        lo, hi = paired_difference(100 * chosen.score, 100 * best.score)["ci"]
        ci = f", paired 95% CI [{lo:+.2f}, {hi:+.2f}]"
        separated = lo > 0 or hi < 0  # else the scenes do not tell the two policies apart
        beats = "beats" if separated else "scores above"
        if a > b + 1e-9:
            text = (f"adaptive eta={eta} {beats} every fixed exit within the {budget_ms:.1f} ms budget ({stat}): "
                    f"{a:.2f} vs {best.name} {b:.2f} (+{a - b:.2f}{ci}{cv})")
        elif a >= b - 1e-9:
            text = f"adaptive eta={eta} ties the best fixed exit within the {budget_ms:.1f} ms budget, {best.name} ({b:.2f})"
        else:
            text = (f"{best.name} {beats} the chosen eta={eta} within this {budget_ms:.1f} ms budget ({stat}): "
                    f"{b:.2f} vs {a:.2f} ({a - b:+.2f}{ci}{cv})")
        if not separated and abs(a - b) > 1e-9:
            text += f"; the interval includes 0: these {len(chosen.score)} scenes do not tell the two apart"
    const = references.get("constant velocity")
    if const is not None:
        top = max([a] + [100 * p.mean_score for p in within])
        text += f"; {'above' if top > const else 'not above'} the constant-velocity baseline ({const:.2f})"
    return text


def _summary(out: Path, traces: Path, rows, bundle: Path, trusted_key: Path) -> None:
    """The paper-style table with the reference trajectories on the same scenes, a legend line per column
    and a conclusion computed from the numbers."""
    import json

    import numpy as np

    from calibration.calibrate import build_table, load_scored_trace
    from calibration.replay import policy_row, replay_adaptive
    from runtime.bundle import load_bundle
    from scenes.candidates import NAMED
    from scenes.evaluator import evaluate

    scored = load_scored_trace(traces)
    table = build_table(scored, [])
    loaded = load_bundle(bundle, trusted_keys=[trusted_key])
    provenance = loaded.manifest["eta"]["provenance"]
    eta = float(loaded.eta)
    chosen = replay_adaptive(scored.trace, scored.scores, math.inf if eta > 100 else eta)
    budget = provenance.get("budget_ms")
    stat = provenance.get("statistic") or "mean"
    kept = set(scored.trace.scene_ids)
    scenes = [scene for scene, _, _, _ in rows if scene.scene_id in kept]
    references = {label: 100 * float(np.mean([evaluate(sc, NAMED[name](sc)[None])["score"][0] for sc in scenes]))
                  for label, name in REFERENCES}
    exits, by = table.exits, table.by_block
    hist_head = " ".join(f"{'B' + str(e):>5}" for e in exits)
    head = f"  {'policy or reference':<24} {'score':>7} {'by B' + str(by):>7} | {hist_head} | {'mean':>7} {'p95':>7} {'E[C]':>7}"
    print(f"{len(scenes)} scenes, the same for every row")
    print(head + "\n  " + "-" * (len(head) - 2))
    blank = " ".join(f"{'-':>5}" for _ in exits)
    for label, score in references.items():
        print(f"  {label:<24} {score:7.2f} {'-':>7} | {blank} | {'-':>7} {'-':>7} {'-':>7}")
    for policy, mark in [(p, "") for p in table.fixed] + [(chosen, " *")]:
        r = policy_row(policy, exits, by)
        hist = " ".join(f"{100 * r['exit_histogram'][str(e)]:5.1f}" for e in exits)
        print(f"  {r['policy'] + mark:<24} {r['mean_score']:7.2f} {100 * r[f'exit_by_b{by}']:6.1f}% | {hist} | "
              f"{r['latency_mean_ms']:7.1f} {r['latency_p95_ms']:7.1f} {r['expected_cost_ms']:7.1f}")
    budget_text = f"{budget:.1f} ms ({stat})" if budget is not None else "none recorded"
    print("  legend:")
    print("    score      mean true PDM score x100 (scenes evaluator) of the trajectory the row returns")
    print("    expert     the scene's recorded expert trajectory; constant velocity / hard brake: simple references "
          "built from the current state (scenes/candidates.py); not planners, so no latency")
    print(f"    by B{by:<6} share of scenes where planning stopped at or before exit {by}")
    print(f"    {f'B{exits[0]}..B{exits[-1]}':<10} share of scenes (%) stopping at each exit")
    print("    mean, p95  per-frame latency (ms) replayed from the stage times measured in step 3")
    print("    E[C]       the paper's expected cost (ms): sum over exits of P(stop there) x mean cost of getting there")
    print(f"    *          the eta calibrated in step 4 for the budget {budget_text}, written into the bundle")
    cv = None
    calibration_json = out / "calibration.json"
    if calibration_json.is_file():
        cv = (json.loads(calibration_json.read_text()).get("cross_validated") or {}).get("mean_score")
    if budget is not None:
        print("conclusion: " + conclusion(chosen, table.fixed, float(budget), stat, references, cv))


@dataclass(frozen=True)
class PlannedFigures:
    """One bundle's planning on the demo scenes: its eta (and where it came from), the mean true score
    (PDMS x100) and the per-frame latency (ms) of the plans `_plan_scenes` made."""
    name: str
    eta: float
    eta_source: str
    score_mean: float
    latency_mean_ms: float
    latency_p95_ms: float
    scenes: int


def planned_figures(name: str, eta: float, eta_source: str, rows) -> PlannedFigures:
    """PlannedFigures from `_plan_scenes` rows (scene, PlanResult, score 0-1, agrees)."""
    import numpy as np

    total = np.array([r.total_ms for _, r, _, _ in rows], dtype=float)
    return PlannedFigures(name, float(eta), eta_source, 100 * float(np.mean([s for _, _, s, _ in rows])),
                          float(total.mean()), float(np.percentile(total, 95)), len(rows))


def side_by_side(parent: PlannedFigures, variant: PlannedFigures) -> str:
    """The parent and its variant in two columns, with the difference (variant - parent; latency also as the
    variant / parent ratio)."""
    def eta_text(f: PlannedFigures) -> str:
        return ("inf" if math.isinf(f.eta) else f"{f.eta:.4g}") + f" ({f.eta_source})"

    lines = [f"  {'':<22} {parent.name:>22} {variant.name:>22} {'variant - parent':>18}",
             f"  {'chosen eta':<22} {eta_text(parent):>22} {eta_text(variant):>22} {'':>18}",
             f"  {'mean true score':<22} {parent.score_mean:>22.2f} {variant.score_mean:>22.2f} "
             f"{variant.score_mean - parent.score_mean:>+18.2f}"]
    for label, a, b in (("latency mean (ms)", parent.latency_mean_ms, variant.latency_mean_ms),
                        ("latency p95 (ms)", parent.latency_p95_ms, variant.latency_p95_ms)):
        ratio = f" ({b / a:.2f}x)" if a > 0 else ""
        lines.append(f"  {label:<22} {a:>22.1f} {b:>22.1f} {f'{b - a:+.1f}{ratio}':>18}")
    lines.append(f"  {'scenes':<22} {parent.scenes:>22} {variant.scenes:>22}")
    return "\n".join(lines)


def _eta_source(bundle: Path, trusted_key: Path) -> tuple[float, str]:
    from runtime.bundle import load_bundle

    loaded = load_bundle(bundle, trusted_keys=[trusted_key])
    return float(loaded.eta), str(loaded.manifest["eta"]["provenance"]["source"])


def _variant_steps(args, out: Path, bundle: Path, scenes_dir: Path, to_trace, budget: float, key: Path, pub: Path,
                   parent_rows) -> int:
    """`--variant NAME`: build the variant of the calibrated demo bundle (awam optimize), verify it against
    its parent on the demo scenes (awam verify B2 --against B), trace it on the same scene sets, calibrate it
    on its own calibration traces for the parent's budget (a variant carries no eta from its parent), plan
    the demo scenes with its eta and print parent and variant side by side. Returns 1 when a step failed
    or was refused, or a plan differs from its replay; 0 otherwise, also when the variant is beyond its task
    tolerances (printed: a measured result, like a calibration that finds no eta)."""
    name = args.variant
    variant = out / f"bundle-{name}"
    trust = ["--trusted-key", str(pub)]
    _banner(f"variant {name}: build (awam optimize), verify against the fp32 parent")
    extra = []
    if name == "int8-qdq":  # calibration frames of the quantizer: the calibration scenes (the first scene set)
        extra = ["--calibration-scenes", str(to_trace[0][0])]
        if not args.calibration_scenes:
            print("NOTE: --calibration-scenes 0: the quantizer calibrates on the demo scenes it is then verified on")
    if _subcommand("export.optimize_cli", [str(bundle), "--out", str(variant), "--variant", name, "--threads",
                                           str(args.threads), "--key", str(key), *extra, *trust]):
        return 1
    verified = _subcommand("export.verify_cli", [str(variant), "--against", str(bundle), "--scenes", str(scenes_dir),
                                                 "--threads", str(args.threads), *trust])
    _banner(f"variant {name}: trace, calibrate on its own traces (budget {budget:.2f} ms, as the parent), plan")
    variant_traces = []
    for directory, path in to_trace:
        path = path.with_name(f"{path.stem}-{name}{path.suffix}")
        path.unlink(missing_ok=True)
        if _subcommand("calibration.trace_cli", [str(variant), "--scenes", str(directory), "--out", str(path),
                                                 "--threads", str(args.threads), *trust]):
            return 1
        variant_traces.append(path)
    rc = _subcommand("calibration.cli", [str(variant), "--traces", str(variant_traces[0]), "--budget-ms", f"{budget:.6f}",
                                         "--stat", args.stat, "--write-profile", "--json",
                                         str(out / f"calibration-{name}.json"), "--key", str(key), *trust])
    if rc:
        print(f"awam demo: calibration of {name} found no eta within the budget; it plans with the default eta",
              file=sys.stderr)
    rows, mismatches = _plan_scenes(variant, scenes_dir, variant_traces[-1], args.threads, pub, verbose=False)
    print(f"\nparent (fp32) and variant on the {len(rows)} demo scenes, each with the eta calibrated on its own "
          f"traces; latency from each bundle's plans above ({args.threads} threads, not interleaved)")
    print(side_by_side(planned_figures("fp32", *_eta_source(bundle, pub), parent_rows),
                       planned_figures(name, *_eta_source(variant, pub), rows)))
    print(f"verify {name} --against fp32 on the demo scenes: " + (
        "PASS" if verified == 0 else "FAIL: beyond the tolerances its manifest carries (the check table above); "
        "a measured result, so the demo goes on" if verified == 1 else f"refused (exit {verified})"))
    return int(verified > 1 or mismatches > 0)


def run(args) -> int:
    t0 = time.monotonic()
    out = Path(args.out)
    scenes_dir = Path(args.scenes)
    if not scenes_dir.is_dir():
        print(f"awam demo: scene directory {scenes_dir} does not exist", file=sys.stderr)
        return 2
    if out.exists() and not out.is_dir():
        print(f"awam demo: {out} exists and is not a directory", file=sys.stderr)
        return 2
    out.mkdir(parents=True, exist_ok=True)
    bundle, traces = out / "bundle", out / "traces.jsonl"
    key, pub = demo_keys(out)
    trust = ["--trusted-key", str(pub)]
    model, trained = (args.model, not args.model.startswith("random-init:")) if args.model else default_model()
    if not trained:
        print("NOTE: no trained default model in this checkout: the demo runs on a seeded RANDOM-INIT tiny model "
              f"({model}).\n      Its trajectories and Q values are meaningless; the pipeline, the parity checks "
              "and the timings are real.")
    print(f"model: {model}\nscenes: {scenes_dir}\nout: {out}")

    _banner("1/5 export")
    export_src = ["--config", model.split(":")[1], "--random-init", "--seed", model.split(":")[2]] \
        if model.startswith("random-init:") else ["--checkpoint", model]
    print(f"signing key: {key} (a throwaway pair made for this demo; every step trusts only {pub.name})")
    if _subcommand("export.cli", [*export_src, "--out", str(bundle), "--key", str(key)]):
        return 1
    _banner("2/5 verify: PyTorch vs onnxruntime, then the fixtures with the runtime alone")
    if _subcommand("export.verify_cli", [str(bundle), "--checkpoint", model, "--seeds", str(args.verify_seeds),
                                         *trust]):
        return 1
    if _subcommand("export.verify_cli", [str(bundle), *trust]):
        return 1
    _banner("3/5 trace every exit on the calibration scenes and the demo scenes")
    calibration_traces, to_trace = traces, [(scenes_dir, traces)]
    if args.calibration_scenes:
        calibration_dir, calibration_traces = out / "calibration_scenes", out / "calibration_traces.jsonl"
        print(f"calibration scenes: {args.calibration_scenes} generated into {calibration_dir} "
              f"(split {CALIBRATION_SPLIT}, seed {CALIBRATION_SEED}; kept for a rerun)")
        if _subcommand("scenes.cli", ["generate", "--n", str(args.calibration_scenes), "--split", CALIBRATION_SPLIT,
                                      "--seed", str(CALIBRATION_SEED), "--out", str(calibration_dir),
                                      "--workers", str(max(1, args.threads))]):
            return 1
        to_trace.insert(0, (calibration_dir, calibration_traces))
    for directory, path in to_trace:
        path.unlink(missing_ok=True)  # a fresh bundle: old traces belong to another export
        if _subcommand("calibration.trace_cli", [str(bundle), "--scenes", str(directory), "--out", str(path),
                                                 "--threads", str(args.threads), *trust]):
            return 1
    _banner("4/5 calibrate eta" + (f" on the {args.calibration_scenes} calibration scenes" if args.calibration_scenes else ""))
    budget = args.budget_ms
    if budget is None:
        budget = _fixed_b15_mean_ms(calibration_traces)
        print(f"budget: {budget:.2f} ms = the fixed-B15 policy's mean latency in this run (--budget-ms to change)")
    rc = _subcommand("calibration.cli", [str(bundle), "--traces", str(calibration_traces), "--budget-ms", f"{budget:.6f}",
                                         "--stat", args.stat, "--plots", str(out), "--write-profile",
                                         "--json", str(out / "calibration.json"), "--key", str(key), *trust])
    if rc:
        print("awam demo: calibration found no eta within the budget; planning with the exported default eta",
              file=sys.stderr)
    _banner("5/5 plan the scenes with the chosen eta")
    rows, mismatches = _plan_scenes(bundle, scenes_dir, traces, args.threads, pub)
    _plans_picture(rows, out / "plans.png")
    _banner("summary")
    if args.calibration_scenes:
        print(f"eta was calibrated on the {args.calibration_scenes} calibration scenes; the rows below are the "
              f"{len(rows)} demo scenes, which calibration did not see")
    _summary(out, traces, rows, bundle, pub)
    failed_variant = 0
    if args.variant:
        failed_variant = _variant_steps(args, out, bundle, scenes_dir, to_trace, budget, key, pub, rows)
    print(f"\nwrote {out / 'frontier.png'}, {out / 'exit_histogram.png'}, {out / 'plans.png'}")
    print(f"demo finished in {time.monotonic() - t0:.0f} s" + ("" if trained else " (random-init model, see NOTE above)"))
    return 0 if mismatches == 0 and not failed_variant else 1
