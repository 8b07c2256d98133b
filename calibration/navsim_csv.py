"""Read NAVSIM PDM-score CSVs (the official scorer's per-token output) as true scores.

Formats (reference/navsim_metrics.md), told apart by their header, column order free:
  v1.1        ,token,valid,no_at_fault_collisions,drivable_area_compliance,ego_progress,
              time_to_collision_within_bound,comfort,driving_direction_compliance,score  (summary 'average';
              v1.0 and earlier order the same names differently, also accepted)
  v2-one-stage ,token,valid,nc,dac,ddc,tlc,ep,ttc,lane_keeping,history_comfort,
              two_frame_extended_comfort,score  (summary 'average_all_frames')
  v2-two-stage ,token,valid, nine *_stage_one, nine *_stage_two, score  (summaries
              extended_pdm_score_stage_one/_two/_combined; each row fills one stage's columns)
Scores are on NAVSIM's 0-1 scale. pandas writes NaN as an empty cell; both '' and 'nan' read as NaN.

What is refused (CsvError naming file, line, column): unreadable text, a header that matches no format
(missing columns named), a row with the wrong number of fields, a non-numeric metric cell, a `valid`
cell that is not True/False. What is excluded and reported (refused too when strict=True): rows with
valid=False, NaN or out-of-range [0, 1] values, a two-stage row filling both or neither stage, and every
row of a token that appears more than once.
"""
from __future__ import annotations

import csv
import io
import math
from dataclasses import dataclass, field
from pathlib import Path

V1_METRICS = ("no_at_fault_collisions", "drivable_area_compliance", "ego_progress",
              "time_to_collision_within_bound", "comfort", "driving_direction_compliance")
V2_METRICS = ("no_at_fault_collisions", "drivable_area_compliance", "driving_direction_compliance",
              "traffic_light_compliance", "ego_progress", "time_to_collision_within_bound", "lane_keeping",
              "history_comfort", "two_frame_extended_comfort")
FORMATS = {
    "v1.1": V1_METRICS,
    "v2-one-stage": V2_METRICS,
    "v2-two-stage": tuple(f"{m}_stage_one" for m in V2_METRICS) + tuple(f"{m}_stage_two" for m in V2_METRICS),
}
SUMMARY_TOKENS = {"average", "average_all_frames", "extended_pdm_score_stage_one",
                  "extended_pdm_score_stage_two", "extended_pdm_score_combined"}


class CsvError(ValueError):
    """A NAVSIM CSV cannot be used; the message names the file, line and column."""


@dataclass
class Excluded:
    file: str
    line: int
    token: str
    reason: str

    def __str__(self) -> str:
        return f"{self.file}:{self.line}: token '{self.token}' excluded: {self.reason}"


@dataclass
class CsvScores:
    """Per-token scores of one file: scores {token: score 0-1}, stage {token: 1|2} for two-stage files."""

    file: str
    format: str
    scores: dict[str, float]
    stage: dict[str, int] = field(default_factory=dict)
    summary_rows: int = 0
    excluded: list[Excluded] = field(default_factory=list)


def detect_format(columns: list[str], where: str) -> str:
    have = set(columns)
    if "token" not in have or "valid" not in have or "score" not in have:
        missing = [c for c in ("token", "valid", "score") if c not in have]
        raise CsvError(f"{where}: not a NAVSIM PDM-score CSV: missing column(s) {missing}")
    best, best_missing = None, None
    for name, metrics in FORMATS.items():
        missing = [m for m in metrics if m not in have]
        if not missing:
            # The v2 one-stage columns are a superset of none of the others; pick the exact match.
            return name
        if best_missing is None or len(missing) < len(best_missing):
            best, best_missing = name, missing
    raise CsvError(f"{where}: header matches no NAVSIM format; closest {best} lacks column(s) {best_missing}")


def _number(cell: str, where: str, column: str) -> float:
    text = cell.strip()
    if text == "" or text.lower() == "nan":
        return math.nan
    try:
        return float(text)
    except ValueError:
        raise CsvError(f"{where}, column '{column}': not a number: {cell!r}") from None


def read_navsim_csv(path, strict: bool = False) -> CsvScores:
    """Parse one PDM-score CSV. Raises CsvError on a malformed file (and, if strict, on any excluded row)."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise CsvError(f"{path}: cannot read ({exc})") from None
    rows = list(csv.reader(io.StringIO(text)))
    if not rows:
        raise CsvError(f"{path}:1: empty file, no header")
    columns = [c.strip() for c in rows[0]]
    fmt = detect_format(columns, f"{path}:1")
    col = {c: i for i, c in enumerate(columns)}
    metrics = FORMATS[fmt]
    out = CsvScores(str(path), fmt, {})
    seen: dict[str, list[int]] = {}
    kept: dict[str, tuple[int, float, int]] = {}
    for line_no, row in enumerate(rows[1:], start=2):
        where = f"{path}:{line_no}"
        if not row or all(c.strip() == "" for c in row):
            continue
        if len(row) != len(columns):
            raise CsvError(f"{where}: {len(row)} fields, the header has {len(columns)}")
        token = row[col["token"]].strip()
        if token in SUMMARY_TOKENS:
            out.summary_rows += 1
            continue
        if token == "":
            raise CsvError(f"{where}, column 'token': empty token")
        seen.setdefault(token, []).append(line_no)
        valid_text = row[col["valid"]].strip()
        if valid_text not in ("True", "False", "true", "false", "1", "0"):
            raise CsvError(f"{where}, column 'valid': expected True or False, got {valid_text!r}")
        values = {m: _number(row[col[m]], where, m) for m in metrics}
        score = _number(row[col["score"]], where, "score")
        reason, stage = None, 0
        if valid_text in ("False", "false", "0"):
            reason = "valid=False"
        elif fmt == "v2-two-stage":
            filled = [s for s, suffix in ((1, "_stage_one"), (2, "_stage_two"))
                      if any(not math.isnan(v) for m, v in values.items() if m.endswith(suffix))]
            if len(filled) != 1:
                reason = "fills both stages' columns" if filled else "fills neither stage's columns"
            else:
                stage = filled[0]
                suffix = "_stage_one" if stage == 1 else "_stage_two"
                values = {m: v for m, v in values.items() if m.endswith(suffix)}
        if reason is None:
            bad = [m for m, v in list(values.items()) + [("score", score)] if math.isnan(v)]
            if bad:
                reason = f"NaN in column(s) {bad}"
            else:
                bad = [f"{m}={v}" for m, v in list(values.items()) + [("score", score)] if not 0.0 <= v <= 1.0]
                if bad:
                    reason = f"out of range [0, 1]: {', '.join(bad)}"
        if reason is not None:
            if strict:
                raise CsvError(f"{where}: token '{token}': {reason}")
            out.excluded.append(Excluded(str(path), line_no, token, reason))
            continue
        kept[token] = (line_no, score, stage)
    for token, lines in seen.items():
        if len(lines) > 1:
            reason = f"duplicate token (lines {', '.join(map(str, lines))})"
            if strict:
                raise CsvError(f"{path}:{lines[1]}, column 'token': {reason}")
            kept.pop(token, None)
            out.excluded.append(Excluded(str(path), lines[1], token, reason))
    out.scores = {t: s for t, (_, s, _) in kept.items()}
    if fmt == "v2-two-stage":
        out.stage = {t: st for t, (_, _, st) in kept.items()}
    return out
