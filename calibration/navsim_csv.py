"""Read NAVSIM PDM-score CSVs (the official scorer's per-token output) as true scores.

Every layout NAVSIM's writers produced (autonomousvision/navsim, `navsim/planning/script/run_pdm_score*.py`
at each tag; pandas `to_csv`, so an unnamed index column comes first and NaN is an empty cell). Each
layout has its own format label:

| label | writer (tag: file lines) | columns after ,token,valid, | summary rows (token) |
|---|---|---|---|
| v1.0 | v1.0 run_pdm_score.py L72-82 (PDMResults v1.0 order) | nc, dac, ddc, ep, ttc, comfort, score | average |
| v1.1 | v1.1 run_pdm_score.py L141-151 (PDMResults v1.1 order) | nc, dac, ep, ttc, comfort, ddc, score | average |
| v2.0 | v2.0 run_pdm_score.py L535-576 | nc, dac, ddc, tlc, ep, ttc, lk, hc, two_frame_extended_comfort, score | average_all_frames, pseudo_closed_loop, average_expert_frames |
| v2.1-two-stage | v2.1 run_pdm_score.py L363-398 | as v2.0 | average_all_frames_extended_pdm_score, average_expert_frames_extended_pdm_score, extended_pdm_score |
| v2.1-one-stage | v2.1 and v2.2 run_pdm_score_one_stage.py L283-303 (identical) | as v2.0 | average_all_frames |
| v2.2-two-stage | v2.2 run_pdm_score.py L394-462 | the nine v2 metrics _stage_one, then _stage_two, score | extended_pdm_score_stage_one, _stage_two, _combined |
| v2-unsuffixed | a v2.0 / v2.1 layout without its summary rows (origin ambiguous) | as v2.0 | none |

v1.0 and v1.1 hold the same names and differ only in their order (v1.0's DDC is a multiplier of its
score, v1.1 reports it with weight 0), so they are told apart by the column order; any other order of
the v1 names is refused. Scores are on NAVSIM's 0-1 scale.

Accepted spellings: UTF-8 with or without a BOM, LF or CRLF line ends, `valid` as True/False,
true/false, 1/0 or 1.0/0.0. A v2 row whose `two_frame_extended_comfort` is NaN is valid and kept (v2.1
and v2.2 compute_final_scores drop that metric's weight and the score stands, run_pdm_score_one_stage.py
L164-184); such rows are counted in `nan_extended_comfort`.

What is refused (CsvError naming file, line, column): unreadable text, a file with a header but no row,
a header that matches no layout (missing columns named), a row with the wrong number of fields, a
non-numeric metric cell, a `valid` cell that is none of the spellings above. What is excluded and
reported (refused too when strict=True): rows with valid=False, NaN (other than the EC above) or
out-of-range [0, 1] values, a two-stage row filling both or neither stage, and every row of a token that
appears more than once.
"""
from __future__ import annotations

import csv
import io
import math
from dataclasses import dataclass, field
from pathlib import Path

V1_0_METRICS = ("no_at_fault_collisions", "drivable_area_compliance", "driving_direction_compliance",
                "ego_progress", "time_to_collision_within_bound", "comfort")  # PDMResults v1.0 dataclasses.py L504-514
V1_METRICS = ("no_at_fault_collisions", "drivable_area_compliance", "ego_progress",
              "time_to_collision_within_bound", "comfort", "driving_direction_compliance")  # v1.1 L557-568
V2_METRICS = ("no_at_fault_collisions", "drivable_area_compliance", "driving_direction_compliance",
              "traffic_light_compliance", "ego_progress", "time_to_collision_within_bound", "lane_keeping",
              "history_comfort", "two_frame_extended_comfort")  # PDMResults v2.x + the merged EC column
V2_TWO_STAGE_METRICS = tuple(f"{m}_stage_one" for m in V2_METRICS) + tuple(f"{m}_stage_two" for m in V2_METRICS)
EXTENDED_COMFORT = "two_frame_extended_comfort"
V2_SUMMARIES = {
    "v2.0": ("average_all_frames", "pseudo_closed_loop", "average_expert_frames"),
    "v2.1-two-stage": ("average_all_frames_extended_pdm_score", "average_expert_frames_extended_pdm_score",
                       "extended_pdm_score"),
    "v2.1-one-stage": ("average_all_frames",),
}
FORMATS = {
    "v1.0": V1_0_METRICS,
    "v1.1": V1_METRICS,
    "v2.0": V2_METRICS,
    "v2.1-two-stage": V2_METRICS,
    "v2.1-one-stage": V2_METRICS,
    "v2-unsuffixed": V2_METRICS,
    "v2.2-two-stage": V2_TWO_STAGE_METRICS,
}
SUMMARY_TOKENS = {"average", "extended_pdm_score_stage_one", "extended_pdm_score_stage_two",
                  "extended_pdm_score_combined"} | {t for names in V2_SUMMARIES.values() for t in names}
VALID_TRUE, VALID_FALSE = ("True", "true", "1", "1.0"), ("False", "false", "0", "0.0")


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
    nan_extended_comfort: int = 0  # kept v2 rows whose two_frame_extended_comfort is NaN


def detect_format(columns: list[str], where: str, summary_tokens: set[str] | None = None) -> str:
    """The layout label of a header (and, for the unsuffixed v2 layouts, of the summary rows present)."""
    have = set(columns)
    if "token" not in have or "valid" not in have or "score" not in have:
        missing = [c for c in ("token", "valid", "score") if c not in have]
        raise CsvError(f"{where}: not a NAVSIM PDM-score CSV: missing column(s) {missing}")
    if set(V1_METRICS) <= have:
        order = [c for c in columns if c in V1_METRICS]
        for name in ("v1.0", "v1.1"):
            if tuple(order) == FORMATS[name]:
                return name
        raise CsvError(f"{where}: v1 columns in an order no NAVSIM version wrote: {order}")
    if set(V2_TWO_STAGE_METRICS) <= have:
        return "v2.2-two-stage"
    if set(V2_METRICS) <= have:
        present = summary_tokens or set()
        if not present:
            return "v2-unsuffixed"
        if present == {"average_all_frames"}:
            return "v2.1-one-stage"
        for name in ("v2.0", "v2.1-two-stage"):
            if present <= set(V2_SUMMARIES[name]):
                return name
        raise CsvError(f"{where}: summary rows {sorted(present)} mix the layouts of different NAVSIM versions")
    best, best_missing = None, None
    for name, metrics in FORMATS.items():
        missing = [m for m in metrics if m not in have]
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
        text = path.read_bytes().decode("utf-8-sig")  # a BOM is dropped; csv handles LF and CRLF
    except (OSError, UnicodeDecodeError) as exc:
        raise CsvError(f"{path}: cannot read ({exc})") from None
    rows = list(csv.reader(io.StringIO(text, newline="")))
    if not rows:
        raise CsvError(f"{path}:1: empty file, no header")
    columns = [c.strip() for c in rows[0]]
    body = [(n, r) for n, r in enumerate(rows[1:], start=2) if r and not all(c.strip() == "" for c in r)]
    if not body:
        raise CsvError(f"{path}: a header and no row: not a scorer output")
    col = {c: i for i, c in enumerate(columns)}
    tokens = {r[col["token"]].strip() for _, r in body if "token" in col and len(r) > col["token"]}
    fmt = detect_format(columns, f"{path}:1", tokens & SUMMARY_TOKENS)
    metrics = FORMATS[fmt]
    out = CsvScores(str(path), fmt, {})
    seen: dict[str, list[int]] = {}
    kept: dict[str, tuple[int, float, int]] = {}
    nan_ec_tokens: set[str] = set()
    for line_no, row in body:
        where = f"{path}:{line_no}"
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
        if valid_text not in VALID_TRUE + VALID_FALSE:
            raise CsvError(f"{where}, column 'valid': expected True/False or 1.0/0.0, got {valid_text!r}")
        values = {m: _number(row[col[m]], where, m) for m in metrics}
        score = _number(row[col["score"]], where, "score")
        reason, stage = None, 0
        if valid_text in VALID_FALSE:
            reason = "valid=False"
        elif fmt == "v2.2-two-stage":
            filled = [s for s, suffix in ((1, "_stage_one"), (2, "_stage_two"))
                      if any(not math.isnan(v) for m, v in values.items() if m.endswith(suffix))]
            if len(filled) != 1:
                reason = "fills both stages' columns" if filled else "fills neither stage's columns"
            else:
                stage = filled[0]
                suffix = "_stage_one" if stage == 1 else "_stage_two"
                values = {m: v for m, v in values.items() if m.endswith(suffix)}
        nan_ec = False
        if reason is None and fmt.startswith("v2"):
            ec = [m for m in values if m.startswith(EXTENDED_COMFORT)]
            nan_ec = any(math.isnan(values[m]) for m in ec)
            values = {m: v for m, v in values.items() if not (m in ec and math.isnan(v))}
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
        if nan_ec:
            nan_ec_tokens.add(token)
    for token, lines in seen.items():
        if len(lines) > 1:
            reason = f"duplicate token (lines {', '.join(map(str, lines))})"
            if strict:
                raise CsvError(f"{path}:{lines[1]}, column 'token': {reason}")
            kept.pop(token, None)
            out.excluded.append(Excluded(str(path), lines[1], token, reason))
    out.scores = {t: s for t, (_, s, _) in kept.items()}
    out.nan_extended_comfort = len(nan_ec_tokens & set(kept))
    if fmt == "v2.2-two-stage":
        out.stage = {t: st for t, (_, _, st) in kept.items()}
    return out
