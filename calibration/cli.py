"""`awam calibrate BUNDLE --traces T ...`: replay Algorithm 1 on traces, print the table, choose eta for
a latency budget (or a minimum score, or a risk level), write it into the bundle with provenance."""
from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("bundle", help="bundle directory (its manifest gets eta and, with --write-profile, the latency profile)")
    parser.add_argument("--traces", required=True, help="trace file from `awam trace` (docs/traces.md)")
    src = parser.add_mutually_exclusive_group()
    src.add_argument("--scores", help="awam-scores JSON file (default: the evaluator scores inside the trace)")
    src.add_argument("--navsim-csv", action="append", metavar="EXIT=FILE", default=[],
                     help="NAVSIM PDM-score CSV of one exit, e.g. 15=pdm_b15.csv; repeat once per exit")
    parser.add_argument("--metric", choices=("pdms", "epdms"), default="pdms",
                        help="true score to select on: NAVSIM v1.1 PDMS or v2.2 EPDMS (trace true_score / "
                             "true_score_epdms; NAVSIM CSVs must be of that metric's versions)")
    parser.add_argument("--strict-csv", action="store_true", help="refuse CSVs with any invalid row instead of excluding it")
    mode = parser.add_mutually_exclusive_group(required=True)
    mode.add_argument("--budget-ms", type=float, help="latency budget: highest mean score whose --stat fits")
    mode.add_argument("--min-score", type=float, help="cheapest eta whose mean score (0-100) reaches this")
    mode.add_argument("--risk", type=float, metavar="EPS",
                      help="Learn-then-Test: cheapest eta whose score loss (0-100 points) vs the reference is <= EPS "
                           "with probability >= 1 - --delta")
    parser.add_argument("--stat", default="mean", choices=["mean", "p50", "p90", "p95", "p99"],
                        help="latency statistic over scenes (default mean)")
    parser.add_argument("--delta", type=float, default=0.1, help="risk mode: allowed failure probability (default 0.1)")
    parser.add_argument("--risk-reference", default="full", choices=["full", "best-fixed"])
    parser.add_argument("--risk-loss", default="bounded", choices=["bounded", "zero-one"],
                        help="bounded: mean of max(0, ref - score) (Hoeffding-Bentkus); zero-one: share with "
                             "ref - score > --kappa (exact binomial)")
    parser.add_argument("--kappa", type=float, default=0.0, help="zero-one loss margin in score points")
    parser.add_argument("--deadline-ms", type=float, help="also report deadline-miss rate and score at this deadline")
    parser.add_argument("--deadline-stat", default="p95", help="profile statistic the deadline predicts with")
    parser.add_argument("--grid", default="0:100:5", help="eta grid lo:hi:step added to every distinct Q (default 0:100:5)")
    parser.add_argument("--show-eta", default="70,80,90,95",
                        help="eta rows shown besides the fixed exits and the chosen one: comma-separated values "
                             "(0-100 or inf), each replayed exactly, and 'bundle' for the eta the bundle holds now "
                             "(how a calibrated eta does on new traces); also in --json as 'shown'")
    parser.add_argument("--bootstrap", type=int, default=1000, help="bootstrap resamples (default 1000)")
    parser.add_argument("--seed", type=int, default=0, help="bootstrap seed (and the cross-validation split seed)")
    cv = parser.add_mutually_exclusive_group()
    cv.add_argument("--folds", type=int, default=None,
                    help="k-fold cross-validated estimate of the chosen eta (default 5 folds)")
    cv.add_argument("--holdout", type=float, default=None, metavar="FRACTION",
                    help="instead of k folds: choose on 1-FRACTION of the scenes, score on the held-out FRACTION")
    parser.add_argument("--json", dest="json_out", help="write the full table, choice and reports as JSON here")
    parser.add_argument("--plots", help="directory for frontier.png and exit_histogram.png")
    parser.add_argument("--write-profile", action="store_true", help="store the traces' latency profile in the bundle")
    parser.add_argument("--dry-run", action="store_true", help="choose and print, but do not write the bundle")
    sig = parser.add_argument_group("signature (docs/bundle.md, Calibration and signatures)")
    sig.add_argument("--key", metavar="PRIVATE", help="re-sign the edited manifest with this Ed25519 private key")
    sig.add_argument("--trusted-key", action="append", default=[], metavar="PUB",
                     help="keys the bundle's current signature may be by (besides --key's own)")
    sig.add_argument("--allow-unsigned", action="store_true",
                     help="edit a signed bundle without a key: its signature is dropped")


def _grid(text: str):
    import numpy as np

    try:
        lo, hi, step = (float(x) for x in text.split(":"))
        if step <= 0 or hi < lo:
            raise ValueError
    except ValueError:
        raise ValueError(f"--grid must be lo:hi:step with step > 0, got '{text}'") from None
    return np.arange(lo, hi + step / 2, step)


def _navsim_files(items: list[str]) -> dict[int, str]:
    out: dict[int, str] = {}
    for item in items:
        exit_text, sep, path = item.partition("=")
        if not sep or not exit_text.strip().lstrip("Bb").isdigit() or not path:
            raise ValueError(f"--navsim-csv expects EXIT=FILE (e.g. 15=pdm_b15.csv), got '{item}'")
        e = int(exit_text.strip().lstrip("Bb"))
        if e in out:
            raise ValueError(f"--navsim-csv: exit {e} given twice")
        out[e] = path
    return out


def _shown_etas(text: str, bundle) -> list[tuple[float, str]]:
    """--show-eta -> [(eta, label)]: numbers in [0, 100] or 'inf', and 'bundle' = the manifest's eta now
    (label 'bundle'; the manifest is read and checked the way calibration edits it)."""
    from calibration.manifest_edit import load_manifest

    out = []
    for item in (x.strip() for x in text.split(",")):
        if not item:
            continue
        if item.lower() == "bundle":
            value = load_manifest(bundle).get("eta", {}).get("value")
            if value is None:
                raise ValueError(f"--show-eta bundle: {bundle} holds no eta yet (calibrate it first)")
            out.append((float(value), "bundle"))
            continue
        try:
            eta = float(item)
        except ValueError:
            raise ValueError(f"--show-eta: '{item}' is not a number, 'inf' or 'bundle'") from None
        if not (0.0 <= eta <= 100.0 or eta == math.inf):  # nan fails both
            raise ValueError(f"--show-eta: {item} is outside [0, 100] (or inf)")
        out.append((eta, ""))
    return out


def _shown_policies(scored, shown: list[tuple[float, str]]) -> list:
    """Algorithm 1 replayed at each requested eta (any value, not only the table's candidates)."""
    import dataclasses

    from calibration.replay import replay_adaptive

    policies = []
    for eta, label in shown:
        p = replay_adaptive(scored.trace, scored.scores, eta)
        policies.append(dataclasses.replace(p, name=f"{p.name} ({label})") if label else p)
    return policies


def _with_comparison(rows: list[dict], policies: list, table, n_boot: int, seed: int) -> list[dict]:
    """Each row with 'vs_best_fixed': its paired score difference (x100) from the fixed exit that scores best
    on these traces (chosen on them, so the comparison leans against the adaptive policy)."""
    from calibration.selection import paired_difference

    best = max(table.fixed, key=lambda p: p.mean_score)
    out = []
    for row, policy in zip(rows, policies):
        d = paired_difference(100 * policy.score, 100 * best.score, n_boot=n_boot, seed=seed)
        out.append({**row, "vs_best_fixed": {"name": best.name, "score": 100 * best.mean_score, **d}})
    return out


def _choose_kwargs(args) -> dict:
    """The selection request of the command line (calibration.calibrate.choose's keywords)."""
    return {"budget_ms": args.budget_ms, "min_score": args.min_score, "risk": args.risk, "delta": args.delta,
            "stat": args.stat, "risk_reference": args.risk_reference, "risk_loss": args.risk_loss, "kappa": args.kappa}


def run(args) -> int:
    from calibration.calibrate import build_table, choose, load_scored_trace, replay_deadline, write_eta
    from calibration.latency import profile_from_trace, write_latency_profile
    from calibration.manifest_edit import ManifestError
    from calibration.navsim_csv import CsvError
    from calibration.replay import candidate_etas, policy_row
    from calibration.scorer_quality import exit_selection_diagnostics, format_exit_selection, json_ready
    from calibration.selection import NoFeasibleEta
    from calibration.traces import TraceError

    try:
        if not (Path(args.bundle) / "manifest.json").is_file():
            raise ValueError(f"{args.bundle}: not a bundle directory (no manifest.json)")
        requested = _shown_etas(args.show_eta, args.bundle)  # refused before the trace is read
        scored = load_scored_trace(args.traces, scores_file=args.scores, navsim_csv=_navsim_files(args.navsim_csv),
                                   strict_csv=args.strict_csv, metric=args.metric)
        print(scored.report.format())
        scorer = exit_selection_diagnostics(scored.trace.q, scored.scores) if len(scored.trace.exits) > 1 else None
        if scorer is not None:
            print(format_exit_selection(scorer, scored.trace.exits))
        table = build_table(scored, candidate_etas(scored.trace.q, _grid(args.grid)))
        shown = _shown_policies(scored, requested)
    except (ValueError, TraceError, CsvError, ManifestError, OSError) as exc:
        print(f"awam calibrate: {exc}", file=sys.stderr)
        return 2
    out = {"trace": args.traces, "trace_sha256": scored.trace.sha256, "metric": args.metric,
           "scores": scored.report.to_dict(),
           "scorer": None if scorer is None else json_ready(scorer), "table": table.to_json()}
    choice, err = None, None
    try:
        choice = choose(table, **_choose_kwargs(args), n_boot=args.bootstrap, seed=args.seed)
    except NoFeasibleEta as exc:
        err = str(exc)
    except ValueError as exc:
        print(f"awam calibrate: {exc}", file=sys.stderr)
        return 2
    chosen = [choice.policy] if choice is not None and choice.policy.eta not in {p.eta for p in shown} else []
    extra = shown + chosen
    print(table.text([], extra))
    compared = _with_comparison([policy_row(p, table.exits, table.by_block) for p in extra], extra, table,
                                args.bootstrap, args.seed)  # rows of shown, then the chosen one if not shown
    out["shown"] = compared[:len(shown)]
    for row in compared:
        c = row["vs_best_fixed"]
        print(f"{row['policy']} vs the best fixed exit here, {c['name']} ({c['score']:.2f}): {c['mean']:+.2f} "
              f"[{c['ci'][0]:+.2f}, {c['ci'][1]:+.2f}] (paired over scenes, {int(100 * c['level'])}% bootstrap CI)")
    if choice is not None and choice.risk_tests:
        print("risk tests (fixed sequence, strictest first): " + ", ".join(
            f"{t.policy.name}: loss {100 * t.risk_hat:.3f} p={t.p_value:.3g}{'' if t.rejected else ' STOP'}"
            for t in choice.risk_tests[: min(len(choice.risk_tests), 12)]) + (" ..." if len(choice.risk_tests) > 12 else ""))
    profile = profile_from_trace(scored.trace)
    if args.deadline_ms is not None:
        eta = choice.eta if choice is not None else math.inf
        d = replay_deadline(scored, eta, args.deadline_ms, profile, args.deadline_stat)
        out["deadline"] = d
        print(f"deadline {args.deadline_ms:g} ms at eta={'inf' if d['eta'] is None else d['eta']:}: miss rate "
              f"{100 * d['miss_rate']:.1f}%, stopped by the deadline {100 * d['deadline_hit_rate']:.1f}%, "
              f"mean score {d['mean_score']:.2f}, mean latency {d['latency_mean_ms']:.2f} ms")
    if args.plots:
        from calibration.plots import plot_exit_histograms, plot_frontier

        Path(args.plots).mkdir(parents=True, exist_ok=True)
        plot_frontier(Path(args.plots) / "frontier.png", table.fixed, table.adaptive, args.stat,
                      choice.policy if choice else None, args.budget_ms)
        plot_exit_histograms(Path(args.plots) / "exit_histogram.png", table.exits, extra or table.adaptive[-1:],
                             chosen=choice.policy if choice else None)
        print(f"wrote {Path(args.plots) / 'frontier.png'} and {Path(args.plots) / 'exit_histogram.png'}")
    cv_estimate = None
    if choice is not None:
        print(choice.summary())
        from calibration.crossval import cross_validate, format_comparison

        try:
            cv_estimate = cross_validate(scored, _choose_kwargs(args), _grid(args.grid), folds=args.folds,
                                         holdout=args.holdout, seed=args.seed)
            print(format_comparison(choice, cv_estimate, len(scored.trace)))
            out["cross_validated"] = cv_estimate.to_json()
        except ValueError as exc:  # too few scenes for the requested split
            print(f"no cross-validated estimate: {exc}")
        out["choice"] = {"eta": None if math.isinf(choice.eta) else choice.eta, "eta_is_inf": math.isinf(choice.eta),
                         "mode": choice.mode, "request": choice.request, "stat": choice.stat, "ci": choice.ci,
                         "mean_score": 100 * choice.policy.mean_score,
                         "latency_ms": choice.policy.stat_ms(choice.stat),
                         "vs_best_fixed": next(r["vs_best_fixed"] for p, r in zip(extra, compared)
                                               if p.eta == choice.policy.eta)}
    else:
        out["refused"] = err
    if args.json_out:
        Path(args.json_out).write_text(json.dumps(out, indent=1, allow_nan=False) + "\n", encoding="utf-8")
    if choice is None:
        print(f"awam calibrate: refused: {err}", file=sys.stderr)
        return 1
    if args.dry_run:
        print("dry run: bundle not changed")
        return 0
    try:
        signing = {"signing_key": args.key, "trusted_keys": args.trusted_key, "allow_unsigned": args.allow_unsigned}
        if args.write_profile:
            write_latency_profile(args.bundle, profile, **signing)
        digest = write_eta(args.bundle, choice, scored,
                           cross_validated=cv_estimate.to_json() if cv_estimate is not None else None, **signing)
    except (ValueError, ManifestError, OSError) as exc:
        print(f"awam calibrate: {exc}", file=sys.stderr)
        return 2
    print(f"wrote eta into {Path(args.bundle) / 'manifest.json'} (manifest_sha256 {digest[:16]}...)"
          + (", re-signed" if args.key else "; the bundle is UNSIGNED (no --key)"))
    return 0
