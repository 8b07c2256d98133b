"""Read the ego history of `awam plan --history FILE`: the 4 past poses a vehicle logs (docs/contracts.md).

JSON: a list of 4 rows, or {"history": [...]} with the same rows; CSV: a header row, then 4 rows. A row is
either 3 numbers (x_m, y_m, heading_rad) or 7 (x_m, y_m, heading_rad, vx_mps, vy_mps, ax_mps2, ay_mps2);
CSV headers name those columns (any order). Rows run oldest -> current at 2 Hz (t = -1.5, -1.0, -0.5,
0 s), in the current rear-axle frame (NAVSIM: x forward, y left), so the last pose is (0, 0, 0) up to
rounding. With poses only, velocities and accelerations come from finite differences over the 0.5 s steps
(numpy.gradient). Anything else raises HistoryFileError naming the file, the row and the field.
"""
from __future__ import annotations

import csv
import io
import json
import os

import numpy as np

POSE_COLUMNS = ("x_m", "y_m", "heading_rad")
ALL_COLUMNS = POSE_COLUMNS + ("vx_mps", "vy_mps", "ax_mps2", "ay_mps2")
ROWS = 4
STEP_S = 0.5
MAX_BYTES = 64 * 1024
CURRENT_POSE_TOLERANCE = 1e-3


class HistoryFileError(ValueError):
    """A history file that cannot be used; the message names the file and the problem."""


def _rows_from_json(text: str, where: str) -> list[list]:
    try:
        data = json.loads(text, parse_constant=lambda name: (_ for _ in ()).throw(ValueError(f"{name} not allowed")))
    except ValueError as exc:
        raise HistoryFileError(f"{where}: not valid JSON ({exc})") from None
    if isinstance(data, dict):
        if "history" not in data:
            raise HistoryFileError(f"{where}: a JSON object needs a 'history' list (keys: {', '.join(data)})")
        data = data["history"]
    if not isinstance(data, list):
        raise HistoryFileError(f"{where}: expected a list of {ROWS} rows, got {type(data).__name__}")
    return data


def _rows_from_csv(text: str, where: str) -> list[list]:
    reader = list(csv.reader(io.StringIO(text)))
    reader = [r for r in reader if any(cell.strip() for cell in r)]
    if not reader:
        raise HistoryFileError(f"{where}: empty CSV")
    header = [h.strip() for h in reader[0]]
    for columns in (ALL_COLUMNS, POSE_COLUMNS):
        if sorted(header) == sorted(columns):
            order = [header.index(c) for c in columns]
            break
    else:
        raise HistoryFileError(f"{where}: CSV header {header} must name {', '.join(POSE_COLUMNS)} "
                               f"(and optionally {', '.join(ALL_COLUMNS[3:])})")
    rows = []
    for i, row in enumerate(reader[1:], start=2):
        if len(row) != len(header):
            raise HistoryFileError(f"{where}: line {i} has {len(row)} fields, the header {len(header)}")
        rows.append([row[k].strip() for k in order])
    return rows


def read_history(path: str | os.PathLike) -> np.ndarray:
    """float32 [4, 7] ego history from a JSON or CSV file (see the module docstring)."""
    where = os.fspath(path)
    if not os.path.isfile(where):
        raise HistoryFileError(f"{where}: history file does not exist")
    if os.path.getsize(where) > MAX_BYTES:
        raise HistoryFileError(f"{where}: {os.path.getsize(where)} bytes, more than a 4-row history needs ({MAX_BYTES})")
    with open(where, "rb") as handle:
        raw = handle.read()
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError:
        raise HistoryFileError(f"{where}: not UTF-8 text") from None
    rows = _rows_from_json(text, where) if text.lstrip()[:1] in ("[", "{") else _rows_from_csv(text, where)
    if len(rows) != ROWS:
        raise HistoryFileError(f"{where}: {len(rows)} rows, expected {ROWS} (t = -1.5, -1.0, -0.5, 0 s)")
    width = None
    values = []
    for i, row in enumerate(rows):
        if not isinstance(row, list) or len(row) not in (3, 7):
            raise HistoryFileError(f"{where}: row {i} must hold 3 ({', '.join(POSE_COLUMNS)}) or 7 numbers, got {row!r}")
        if width is not None and len(row) != width:
            raise HistoryFileError(f"{where}: row {i} has {len(row)} numbers, row 0 has {width}")
        width = len(row)
        out = []
        for name, cell in zip(ALL_COLUMNS, row):
            try:
                if isinstance(cell, bool):
                    raise ValueError
                number = float(cell)
            except (TypeError, ValueError):
                raise HistoryFileError(f"{where}: row {i} {name}: not a number ({cell!r})") from None
            if not np.isfinite(number):
                raise HistoryFileError(f"{where}: row {i} {name}: not finite ({cell!r})")
            out.append(number)
        values.append(out)
    table = np.asarray(values, dtype=np.float64)
    if np.max(np.abs(table[-1, :3])) > CURRENT_POSE_TOLERANCE:
        raise HistoryFileError(f"{where}: the last row is the current pose and must be (0, 0, 0) in its own frame, "
                               f"got {table[-1, :3].tolist()}")
    if width == 3:
        velocity = np.gradient(table[:, :2], STEP_S, axis=0)
        acceleration = np.gradient(velocity, STEP_S, axis=0)
        table = np.concatenate([table, velocity, acceleration], axis=1)
    return table.astype(np.float32)
