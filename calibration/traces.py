"""The trace file: one JSON Lines file per run of every exit on a scene set (format in docs/traces.md).

Line 1 is the header, every further line one scene. Readers need only a JSON parser. This module reads,
validates, appends (resumable: a torn last line is dropped, scenes already present are skipped), shards
and merges trace files; it never imports the runtime.
"""
from __future__ import annotations

import hashlib
import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

FORMAT = "awam-trace"
VERSION = 2
READABLE_VERSIONS = (1, 2)
"""Version 2 adds the optional per-exit `true_score_epdms` (NAVSIM v2.2 EPDMS) next to `true_score`
(v1.1 PDMS); version-1 files still read (their EPDMS is NaN). docs/traces.md."""
TRUE_SCORE_KEYS = {"pdms": "true_score", "epdms": "true_score_epdms"}
COMMON_STAGES = ("preprocess", "text", "image_encoder", "prologue", "scorer_image")
"""Stages run once per frame, before or beside the first exit (names of PlanResult.timings_ms)."""
EXIT_STAGES = ("segment", "head", "scorer_traj")
"""Stages run once per attempted exit; the runtime names them `<stage>@<exit>` (PlanResult.timings_ms)."""


class TraceError(ValueError):
    """A trace file is malformed; the message names the file and line."""


@dataclass
class Trace:
    """A validated trace in arrays. n scenes, J exits, in file order (scene ids unique).

    q [n, J] predicted quality Q (0-100) per exit; components [n, J, 6]; trajectories [n, J, 8, 3];
    exit_ms [n, J, 3] measured times of EXIT_STAGES per exit; common_ms [n, len(stages)];
    true_score [n, J] in [0, 1] or NaN where the trace carries no evaluator score; seeds [n];
    true_score_epdms [n, J] the same for the EPDMS (NaN in version-1 traces).
    """

    path: str
    header: dict
    scene_ids: list[str]
    seeds: np.ndarray
    q: np.ndarray
    components: np.ndarray
    trajectories: np.ndarray
    exit_ms: np.ndarray
    common_ms: np.ndarray
    true_score: np.ndarray
    sha256: str = ""
    true_score_epdms: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.true_score_epdms is None:
            self.true_score_epdms = np.full(self.true_score.shape, np.nan)

    def true_scores(self, metric: str = "pdms") -> np.ndarray:
        """[n, J] evaluator scores of `metric` ("pdms" or "epdms")."""
        if metric not in TRUE_SCORE_KEYS:
            raise ValueError(f"metric must be one of {', '.join(TRUE_SCORE_KEYS)}, got {metric!r}")
        return self.true_score if metric == "pdms" else self.true_score_epdms

    @property
    def exits(self) -> list[int]:
        return list(self.header["exits"])

    @property
    def stages(self) -> list[str]:
        return list(self.header["stages"])

    def __len__(self) -> int:
        return len(self.scene_ids)

    def common_total_ms(self, stages: tuple[str, ...] | None = None) -> np.ndarray:
        """[n] sum of the common stages (all of them by default)."""
        names = self.stages
        use = [names.index(s) for s in (stages or names)]
        return self.common_ms[:, use].sum(axis=1)

    def exit_total_ms(self) -> np.ndarray:
        """[n, J] segment + head + scorer_traj of each exit."""
        return self.exit_ms.sum(axis=2)

    def subset(self, keep: np.ndarray) -> "Trace":
        """The scenes where the boolean or index array `keep` selects them, in order."""
        idx = np.flatnonzero(keep) if np.asarray(keep).dtype == bool else np.asarray(keep, dtype=int)
        return Trace(self.path, self.header, [self.scene_ids[i] for i in idx], self.seeds[idx], self.q[idx],
                     self.components[idx], self.trajectories[idx], self.exit_ms[idx], self.common_ms[idx],
                     self.true_score[idx], self.sha256, self.true_score_epdms[idx])


def make_header(*, bundle_manifest_sha256: str, exits, stages=COMMON_STAGES, **extra) -> dict:
    """The header line. `extra` (threads, host, created, bundle_source, seed_rule ...) is free-form."""
    header = {"format": FORMAT, "version": VERSION, "bundle_manifest_sha256": str(bundle_manifest_sha256),
              "exits": [int(e) for e in exits], "stages": list(stages), "exit_stages": list(EXIT_STAGES)}
    header.update(extra)
    return header


def make_record(*, scene_id: str, seed: int, exits, trajectories, components, q, exit_ms: dict,
                common_ms: dict, true_scores=None, true_scores_epdms=None, extra: dict | None = None) -> dict:
    """One scene line. trajectories [J, 8, 3]; components [J, 6]; q [J]; exit_ms {exit: {stage: ms}};
    common_ms {stage: ms}; true_scores / true_scores_epdms [J] in [0, 1] (None entries allowed) or None."""
    rows = []
    for j, e in enumerate(exits):
        row = {"exit": int(e), "q": float(q[j]),
               "components": [float(c) for c in np.asarray(components[j]).reshape(6)],
               "trajectory": np.asarray(trajectories[j], dtype=np.float64).reshape(8, 3).tolist(),
               "ms": {s: float(exit_ms[e][s]) for s in EXIT_STAGES}}
        if true_scores is not None:
            row["true_score"] = None if true_scores[j] is None else float(true_scores[j])
        if true_scores_epdms is not None:
            row["true_score_epdms"] = None if true_scores_epdms[j] is None else float(true_scores_epdms[j])
        rows.append(row)
    record = {"scene_id": str(scene_id), "seed": int(seed), "common_ms": {k: float(v) for k, v in common_ms.items()},
              "exits": rows}
    if extra:
        record.update(extra)
    return record


def dumps(obj: dict) -> str:
    """One line of the file (floats in shortest round-trip repr, so Q compares bit-exactly on replay)."""
    return json.dumps(obj, separators=(",", ":"), allow_nan=False)


def validate_header(header, where: str) -> dict:
    if not isinstance(header, dict) or header.get("format") != FORMAT:
        raise TraceError(f"{where}: not an awam trace (header 'format' must be '{FORMAT}')")
    if header.get("version") not in READABLE_VERSIONS:
        raise TraceError(f"{where}: trace version {header.get('version')!r} is not supported "
                         f"(this reader: {', '.join(map(str, READABLE_VERSIONS))})")
    exits = header.get("exits")
    if (not isinstance(exits, list) or not exits or not all(isinstance(e, int) and not isinstance(e, bool) for e in exits)
            or exits != sorted(set(exits)) or exits[0] < 1):
        raise TraceError(f"{where}: header 'exits' must be a strictly increasing list of block counts, got {exits!r}")
    stages = header.get("stages")
    if not isinstance(stages, list) or not all(isinstance(s, str) for s in stages) or len(set(stages)) != len(stages):
        raise TraceError(f"{where}: header 'stages' must be a list of distinct stage names, got {stages!r}")
    if header.get("exit_stages", list(EXIT_STAGES)) != list(EXIT_STAGES):
        raise TraceError(f"{where}: header 'exit_stages' must be {list(EXIT_STAGES)}")
    if not isinstance(header.get("bundle_manifest_sha256"), str):
        raise TraceError(f"{where}: header 'bundle_manifest_sha256' must be a string")
    return header


def _finite(x, where, name, lo=-math.inf, hi=math.inf) -> float:
    if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x) or not lo <= x <= hi:
        raise TraceError(f"{where}: '{name}' must be a finite number in [{lo}, {hi}], got {x!r}")
    return float(x)


def validate_record(record, header: dict, where: str) -> dict:
    """Check one scene line against the header; returns it. Raises TraceError naming `where`."""
    if not isinstance(record, dict):
        raise TraceError(f"{where}: a scene line must be a JSON object")
    if not isinstance(record.get("scene_id"), str) or not record["scene_id"]:
        raise TraceError(f"{where}: 'scene_id' must be a non-empty string")
    if isinstance(record.get("seed"), bool) or not isinstance(record.get("seed"), int):
        raise TraceError(f"{where}: 'seed' must be an integer")
    common = record.get("common_ms")
    if not isinstance(common, dict) or sorted(common) != sorted(header["stages"]):
        raise TraceError(f"{where}: 'common_ms' must have exactly the header stages {header['stages']}")
    for k, v in common.items():
        _finite(v, where, f"common_ms.{k}", 0.0)
    rows = record.get("exits")
    if not isinstance(rows, list) or [r.get("exit") if isinstance(r, dict) else None for r in rows] != header["exits"]:
        raise TraceError(f"{where}: 'exits' must list one entry per header exit {header['exits']}, in order")
    for r in rows:
        e = r["exit"]
        _finite(r.get("q"), where, f"exits[{e}].q")
        comps = r.get("components")
        if not isinstance(comps, list) or len(comps) != 6:
            raise TraceError(f"{where}: exits[{e}].components must be 6 numbers")
        for c in comps:
            _finite(c, where, f"exits[{e}].components")
        traj = r.get("trajectory")
        if not isinstance(traj, list) or len(traj) != 8 or not all(isinstance(p, list) and len(p) == 3 for p in traj):
            raise TraceError(f"{where}: exits[{e}].trajectory must be 8 poses of 3 numbers")
        for p in traj:
            for v in p:
                _finite(v, where, f"exits[{e}].trajectory")
        ms = r.get("ms")
        if not isinstance(ms, dict) or sorted(ms) != sorted(EXIT_STAGES):
            raise TraceError(f"{where}: exits[{e}].ms must have exactly {list(EXIT_STAGES)}")
        for k, v in ms.items():
            _finite(v, where, f"exits[{e}].ms.{k}", 0.0)
        for key in TRUE_SCORE_KEYS.values():
            if r.get(key) is not None:
                _finite(r[key], where, f"exits[{e}].{key}", 0.0, 1.0)
    return record


def read_lines(path) -> tuple[dict | None, list[dict], int]:
    """(header, records, valid_bytes) of a possibly torn file: a last line without newline that does not
    parse is ignored (valid_bytes stops before it); any other bad line raises TraceError."""
    path = Path(path)
    data = path.read_bytes()
    header, records, offset, line_no = None, [], 0, 0
    while offset < len(data):
        end = data.find(b"\n", offset)
        torn = end < 0
        raw = data[offset:] if torn else data[offset:end]
        line_no += 1
        where = f"{path}:{line_no}"
        try:
            obj = json.loads(raw.decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            if torn:
                break
            raise TraceError(f"{where}: not a JSON line ({exc})") from None
        if header is None:
            header = validate_header(obj, where)
        else:
            records.append(validate_record(obj, header, where))
        if torn:
            # A complete JSON object without its newline: keep it, the appender adds the newline.
            offset = len(data)
            break
        offset = end + 1
    return header, records, offset


def file_sha256(path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def load_trace(path) -> Trace:
    """Read and validate a complete trace file (duplicated scene ids are an error)."""
    header, records, _ = read_lines(path)
    if header is None:
        raise TraceError(f"{path}: empty file, no header line")
    seen: dict[str, int] = {}
    for i, r in enumerate(records):
        if r["scene_id"] in seen:
            raise TraceError(f"{path}:{i + 2}: scene '{r['scene_id']}' already on line {seen[r['scene_id']] + 2}")
        seen[r["scene_id"]] = i
    n, J, S = len(records), len(header["exits"]), len(header["stages"])
    q = np.array([[x["q"] for x in r["exits"]] for r in records], dtype=np.float64).reshape(n, J)
    comps = np.array([[x["components"] for x in r["exits"]] for r in records], dtype=np.float64).reshape(n, J, 6)
    trajs = np.array([[x["trajectory"] for x in r["exits"]] for r in records], dtype=np.float64).reshape(n, J, 8, 3)
    exit_ms = np.array([[[x["ms"][s] for s in EXIT_STAGES] for x in r["exits"]] for r in records],
                       dtype=np.float64).reshape(n, J, len(EXIT_STAGES))
    common = np.array([[r["common_ms"][s] for s in header["stages"]] for r in records], dtype=np.float64).reshape(n, S)
    true, true_epdms = (np.array([[np.nan if x.get(key) is None else x[key] for x in r["exits"]] for r in records],
                                 dtype=np.float64).reshape(n, J) for key in TRUE_SCORE_KEYS.values())
    return Trace(str(path), header, [r["scene_id"] for r in records], np.array([r["seed"] for r in records], dtype=np.int64),
                 q, comps, trajs, exit_ms, common, true, file_sha256(path), true_epdms)


class TraceWriter:
    """Append scene lines to a trace file, resuming an earlier run of the same header.

    Opening an existing file checks that its header matches (format, version, bundle, exits, stages),
    truncates a torn last line and exposes `done` (scene ids already present) so the caller skips them.
    Every line is flushed and fsync'ed, so an interrupted run loses at most the scene in flight.
    """

    MATCH_KEYS = ("format", "version", "bundle_manifest_sha256", "exits", "stages", "exit_stages")

    def __init__(self, path, header: dict):
        from calibration.output_lock import OutputLock, OutputLocked

        self.path = Path(path)
        self.done: set[str] = set()
        validate_header(header, f"{self.path} (new header)")
        try:  # one writer per file, taken before the file is read, truncated or written
            self._lock = OutputLock(self.path)
        except OutputLocked as exc:
            raise TraceError(str(exc)) from None
        try:
            self._open(header)
        except BaseException:
            self._lock.release()
            raise

    def _open(self, header: dict) -> None:
        if self.path.exists() and self.path.stat().st_size > 0:
            old, records, valid = read_lines(self.path)
            if old is None:
                valid = 0
            else:
                diff = [k for k in self.MATCH_KEYS if old.get(k) != header.get(k)]
                if diff:
                    raise TraceError(f"{self.path}: cannot resume, header differs in {diff} "
                                     f"(another bundle or stage set); write to a new file")
                self.done = {r["scene_id"] for r in records}
            with open(self.path, "r+b") as f:
                f.truncate(valid)
                if valid and (f.seek(valid - 1), f.read(1))[1] != b"\n":
                    f.write(b"\n")
            self._f = open(self.path, "a", encoding="utf-8")
            if old is None:
                self._write(header)
        else:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._f = open(self.path, "w", encoding="utf-8")
            self._write(header)

    def _write(self, obj: dict) -> None:
        self._f.write(dumps(obj) + "\n")
        self._f.flush()
        os.fsync(self._f.fileno())

    def append(self, record: dict) -> None:
        if record["scene_id"] in self.done:
            raise TraceError(f"{self.path}: scene '{record['scene_id']}' is already in the trace")
        self._write(record)
        self.done.add(record["scene_id"])

    def close(self) -> None:
        self._f.close()
        self._lock.release()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def parse_shard(text: str) -> tuple[int, int]:
    """'i/n' with 0 <= i < n -> (i, n)."""
    try:
        i, n = (int(x) for x in text.split("/"))
    except ValueError:
        raise ValueError(f"--shard must look like i/n (e.g. 0/4), got '{text}'") from None
    if n < 1 or not 0 <= i < n:
        raise ValueError(f"--shard {text}: need 0 <= i < n")
    return i, n


def shard_of(scene_id: str, n_shards: int) -> int:
    """Stable shard of a scene id: sha256(id) mod n (independent of listing order and machine)."""
    return int.from_bytes(hashlib.sha256(scene_id.encode("utf-8")).digest()[:8], "big") % n_shards


@dataclass
class MergeReport:
    out: str
    parts: list[str]
    scenes: int
    per_part: list[int] = field(default_factory=list)


def merge_traces(out, parts) -> MergeReport:
    """Concatenate shard files into `out` after checking that headers agree (format, version, bundle,
    exits, stages) and that no scene appears twice. Floats are re-serialised in shortest round-trip form, so
    values are bit-identical to the parts."""
    if not parts:
        raise TraceError("merge: no input traces given")
    out = Path(out)
    if any(Path(p).resolve() == out.resolve() for p in parts):
        raise TraceError(f"merge: output {out} is also an input")
    first, seen, per_part, lines = None, {}, [], []
    for p in parts:
        header, records, _ = read_lines(p)
        if header is None:
            raise TraceError(f"{p}: empty file, no header line")
        if first is None:
            first = (p, header)
        else:
            diff = [k for k in TraceWriter.MATCH_KEYS if header.get(k) != first[1].get(k)]
            if diff:
                raise TraceError(f"merge: {p} disagrees with {first[0]} in header {diff}")
        for r in records:
            if r["scene_id"] in seen:
                raise TraceError(f"merge: scene '{r['scene_id']}' is in both {seen[r['scene_id']]} and {p}")
            seen[r["scene_id"]] = p
            lines.append(dumps(r))
        per_part.append(len(records))
    header = dict(first[1])
    header["merged_from"] = [str(p) for p in parts]
    tmp = out.with_name(out.name + ".tmp")
    with open(tmp, "w", encoding="utf-8") as f:
        f.write(dumps(header) + "\n")
        for line in lines:
            f.write(line + "\n")
    os.replace(tmp, out)
    return MergeReport(str(out), [str(p) for p in parts], len(lines), per_part)
