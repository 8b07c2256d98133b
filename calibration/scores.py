"""True scores per scene and exit (NAVSIM 0-1 scale), their sources, and their join with a trace.

Sources: the evaluator scores stored in the trace (`true_score` per exit, written by `awam trace`), an
`awam-scores` JSON file, or NAVSIM PDM-score CSVs, one per exit. Every scene left out of the join is
named in a JoinReport, never dropped silently.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from calibration.navsim_csv import CsvError, CsvScores, Excluded, read_navsim_csv
from calibration.traces import Trace

SCORES_FORMAT = "awam-scores"


@dataclass
class JoinReport:
    """What the join kept and why the rest was excluded."""

    source: str
    kept: int = 0
    trace_scenes: int = 0
    excluded_rows: list[Excluded] = field(default_factory=list)
    missing_from_exit: dict[int, list[str]] = field(default_factory=dict)
    not_in_trace: list[str] = field(default_factory=list)
    summary_rows: int = 0
    formats: dict[int, str] = field(default_factory=dict)
    nan_extended_comfort: int = 0  # kept v2 rows whose two_frame_extended_comfort is NaN (valid, see navsim_csv)

    @property
    def excluded_scenes(self) -> int:
        return self.trace_scenes - self.kept

    def to_dict(self) -> dict:
        return {"source": self.source, "kept": self.kept, "trace_scenes": self.trace_scenes,
                "excluded_scenes": self.excluded_scenes, "summary_rows_skipped": self.summary_rows,
                "formats": {str(k): v for k, v in self.formats.items()},
                "nan_extended_comfort_rows": self.nan_extended_comfort,
                "excluded_rows": [vars(e) for e in self.excluded_rows],
                "missing_from_exit": {str(k): v for k, v in self.missing_from_exit.items()},
                "not_in_trace": self.not_in_trace}

    def format(self, limit: int = 10) -> str:
        lines = [f"true scores from {self.source}: {self.kept} of {self.trace_scenes} traced scenes kept"]
        if self.formats:
            lines.append("  formats: " + ", ".join(f"B{k}: {v}" for k, v in self.formats.items()))
        if self.summary_rows:
            lines.append(f"  {self.summary_rows} summary row(s) skipped")
        if self.nan_extended_comfort:
            lines.append(f"  {self.nan_extended_comfort} v2 row(s) kept with NaN two_frame_extended_comfort "
                         "(NAVSIM drops that metric's weight)")
        if self.excluded_rows:
            lines.append(f"  {len(self.excluded_rows)} invalid row(s) excluded:")
            lines += [f"    {e}" for e in self.excluded_rows[:limit]]
            if len(self.excluded_rows) > limit:
                lines.append(f"    ... and {len(self.excluded_rows) - limit} more")
        for e, tokens in self.missing_from_exit.items():
            if tokens:
                shown = ", ".join(tokens[:limit]) + (" ..." if len(tokens) > limit else "")
                lines.append(f"  {len(tokens)} traced scene(s) without a valid score for exit B{e}, excluded: {shown}")
        if self.not_in_trace:
            shown = ", ".join(self.not_in_trace[:limit]) + (" ..." if len(self.not_in_trace) > limit else "")
            lines.append(f"  {len(self.not_in_trace)} scored token(s) not in the trace, ignored: {shown}")
        return "\n".join(lines)


def join(trace: Trace, per_exit: dict[int, dict[str, float]], source: str,
         report: JoinReport | None = None) -> tuple[Trace, np.ndarray, JoinReport]:
    """Keep the traced scenes with a score for every exit -> (sub-trace, scores [n, J], report)."""
    report = report or JoinReport(source)
    report.trace_scenes = len(trace)
    missing = set(trace.exits) - set(per_exit)
    if missing:
        raise ValueError(f"{source}: no scores for exit(s) {sorted(missing)} (trace exits {trace.exits})")
    extra = set(per_exit) - set(trace.exits)
    if extra:
        raise ValueError(f"{source}: scores for exit(s) {sorted(extra)} that are not in the trace {trace.exits}")
    ids = set(trace.scene_ids)
    keep = np.ones(len(trace), dtype=bool)
    for e in trace.exits:
        report.missing_from_exit[e] = [s for s in trace.scene_ids if s not in per_exit[e]]
        keep &= np.array([s in per_exit[e] for s in trace.scene_ids], dtype=bool)
    report.not_in_trace = sorted({t for e in trace.exits for t in per_exit[e]} - ids)
    sub = trace.subset(keep)
    scores = np.array([[per_exit[e][s] for e in trace.exits] for s in sub.scene_ids], dtype=np.float64)
    report.kept = len(sub)
    return sub, scores.reshape(len(sub), len(trace.exits)), report


def from_trace(trace: Trace, metric: str = "pdms") -> tuple[Trace, np.ndarray, JoinReport]:
    """Evaluator scores of `metric` ("pdms" or "epdms") stored in the trace; scenes with any missing exit
    score are excluded (a version-1 trace has no EPDMS)."""
    true = trace.true_scores(metric)
    per_exit = {e: {s: float(true[i, j]) for i, s in enumerate(trace.scene_ids)
                    if not math.isnan(true[i, j])} for j, e in enumerate(trace.exits)}
    return join(trace, per_exit, f"{trace.path} (evaluator {metric.upper()} scores in the trace)")


def from_navsim_csvs(trace: Trace, files: dict[int, str], strict: bool = False,
                     metric: str | None = None) -> tuple[Trace, np.ndarray, JoinReport]:
    """One NAVSIM CSV per exit ({exit: path}), joined by token = scene id. With `metric`, the files must
    hold it: v1.x layouts carry the PDMS, v2.x the EPDMS."""
    report = JoinReport("NAVSIM CSVs " + ", ".join(f"B{e}={p}" for e, p in sorted(files.items())))
    per_exit: dict[int, dict[str, float]] = {}
    for e, path in sorted(files.items()):
        parsed: CsvScores = read_navsim_csv(path, strict=strict)
        per_exit[e] = parsed.scores
        report.excluded_rows += parsed.excluded
        report.summary_rows += parsed.summary_rows
        report.formats[e] = parsed.format
        report.nan_extended_comfort += parsed.nan_extended_comfort
    if len(set(report.formats.values())) > 1:
        listing = ", ".join(f"B{e}={files[e]} ({f})" for e, f in sorted(report.formats.items()))
        raise CsvError(f"per-exit NAVSIM CSVs of different formats: {listing}; score every exit with one NAVSIM version")
    if metric is not None:
        for e, fmt in sorted(report.formats.items()):
            held = "pdms" if fmt.startswith("v1") else "epdms"
            if held != metric:
                raise CsvError(f"{files[e]}: a {fmt} CSV holds the {held.upper()}, but --metric {metric} was asked")
    return join(trace, per_exit, report.source, report)


def write_scores_file(path, exits, scene_ids, scores: np.ndarray, source: str) -> None:
    """awam-scores v1: {"format", "version", "exits", "scale": "0-1", "source", "scores": {id: [J]}}."""
    doc = {"format": SCORES_FORMAT, "version": 1, "exits": [int(e) for e in exits], "scale": "0-1",
           "source": source, "scores": {s: [float(x) for x in row] for s, row in zip(scene_ids, scores)}}
    Path(path).write_text(json.dumps(doc, indent=1, allow_nan=False) + "\n", encoding="utf-8")


def from_scores_file(trace: Trace, path) -> tuple[Trace, np.ndarray, JoinReport]:
    """Join an awam-scores file; entries that are null, NaN or outside [0, 1] are reported and excluded."""
    where = str(path)
    try:
        doc = json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"{where}: cannot read scores file ({exc})") from None
    if not isinstance(doc, dict) or doc.get("format") != SCORES_FORMAT or doc.get("version") != 1:
        raise ValueError(f"{where}: not an {SCORES_FORMAT} v1 file")
    exits, table = doc.get("exits"), doc.get("scores")
    if not isinstance(exits, list) or not isinstance(table, dict):
        raise ValueError(f"{where}: needs 'exits' (list) and 'scores' (object)")
    report = JoinReport(where)
    per_exit: dict[int, dict[str, float]] = {int(e): {} for e in exits}
    for sid, row in table.items():
        if not isinstance(row, list) or len(row) != len(exits):
            raise ValueError(f"{where}: scores['{sid}'] must be a list of {len(exits)} numbers")
        for e, v in zip(exits, row):
            ok = isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and 0 <= v <= 1
            if ok:
                per_exit[int(e)][sid] = float(v)
            else:
                report.excluded_rows.append(Excluded(where, 0, sid, f"exit B{e}: invalid score {v!r}"))
    return join(trace, per_exit, where, report)
