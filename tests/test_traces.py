"""The trace file format: round trip, torn last line, resumption, header checks, sharding, merge."""
import json

import numpy as np
import pytest

from calibration.synthetic import write_synthetic_trace
from calibration.traces import (TraceError, TraceWriter, load_trace, make_header, merge_traces, read_lines,
                                shard_of)
from runtime.noise import scene_seed

EXITS = (5, 9, 15)


def _q(n, seed=0):
    return np.random.default_rng(seed).uniform(0, 100, size=(n, len(EXITS)))


def test_round_trip_is_bit_exact(tmp_path):
    q = _q(5)
    path = tmp_path / "t.jsonl"
    ids = write_synthetic_trace(path, q, np.full((5, 3), 0.5), exits=EXITS)
    t = load_trace(path)
    assert t.scene_ids == ids and t.exits == list(EXITS)
    assert np.array_equal(t.q, q)  # shortest round-trip floats: replay compares Q exactly
    assert t.trajectories.shape == (5, 3, 8, 3) and t.exit_ms.shape == (5, 3, 3)
    assert len(t.sha256) == 64
    # readable without this project: plain JSON lines
    lines = path.read_text().splitlines()
    assert json.loads(lines[0])["format"] == "awam-trace" and len(lines) == 6


def test_torn_last_line_is_dropped_and_resume_appends(tmp_path):
    path = tmp_path / "t.jsonl"
    write_synthetic_trace(path, _q(4), exits=EXITS)
    data = path.read_bytes()
    cut = data.rfind(b"\n", 0, len(data) - 1)
    path.write_bytes(data[: cut + 1 + 40])  # the 4th scene half written
    header, records, _ = read_lines(path)
    assert [r["scene_id"] for r in records] == ["scene0000", "scene0001", "scene0002"]
    with TraceWriter(path, header) as w:
        assert w.done == {"scene0000", "scene0001", "scene0002"}
        last = json.loads(data[cut + 1:].decode())
        w.append(last)
    t = load_trace(path)
    assert t.scene_ids == ["scene0000", "scene0001", "scene0002", "scene0003"]


def test_resume_refuses_another_bundle_and_duplicates(tmp_path):
    path = tmp_path / "t.jsonl"
    write_synthetic_trace(path, _q(2), exits=EXITS)
    other = make_header(bundle_manifest_sha256="f" * 64, exits=EXITS)
    with pytest.raises(TraceError, match="cannot resume, header differs in \\['bundle_manifest_sha256'\\]"):
        TraceWriter(path, other)
    header, records, _ = read_lines(path)
    with TraceWriter(path, header) as w, pytest.raises(TraceError, match="already in the trace"):
        w.append(records[0])


@pytest.mark.parametrize("mutate, message", [
    (lambda r: r.pop("seed"), "'seed' must be an integer"),
    (lambda r: r["exits"].pop(), "one entry per header exit"),
    (lambda r: r["exits"][0].__setitem__("q", "high"), "exits\\[5\\].q"),
    (lambda r: r["exits"][1]["trajectory"].pop(), "8 poses"),
    (lambda r: r["exits"][2]["ms"].pop("head"), "ms must have exactly"),
    (lambda r: r["common_ms"].__setitem__("prologue", -1.0), "common_ms.prologue"),
    (lambda r: r["exits"][0].__setitem__("true_score", 1.5), "true_score"),
])
def test_malformed_lines_are_refused_with_file_and_line(tmp_path, mutate, message):
    path = tmp_path / "t.jsonl"
    write_synthetic_trace(path, _q(3), exits=EXITS)
    lines = path.read_text().splitlines()
    rec = json.loads(lines[2])
    mutate(rec)
    lines[2] = json.dumps(rec)
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(TraceError, match=message) as info:
        load_trace(path)
    assert f"{path}:3" in str(info.value)


def test_duplicate_scene_in_one_file_is_refused(tmp_path):
    path = tmp_path / "t.jsonl"
    write_synthetic_trace(path, _q(2), exits=EXITS)
    lines = path.read_text().splitlines()
    path.write_text("\n".join(lines + [lines[1]]) + "\n")
    with pytest.raises(TraceError, match=":4: scene 'scene0000' already on line 2"):
        load_trace(path)


def test_not_a_trace_and_wrong_version(tmp_path):
    path = tmp_path / "t.jsonl"
    path.write_text('{"format": "something"}\n')
    with pytest.raises(TraceError, match="not an awam trace"):
        load_trace(path)
    path.write_text(json.dumps({**make_header(bundle_manifest_sha256="0", exits=EXITS), "version": 9}) + "\n")
    with pytest.raises(TraceError, match="version 9 is not supported"):
        load_trace(path)


def test_sharding_is_a_stable_partition_and_merge_checks(tmp_path):
    ids = [f"s{i}" for i in range(60)]
    shards = [[s for s in ids if shard_of(s, 3) == k] for k in range(3)]
    assert sorted(sum(shards, [])) == sorted(ids) and all(shards)
    assert shard_of("s7", 3) == shard_of("s7", 3) and scene_seed("s7") == scene_seed("s7") != scene_seed("s8")
    q = _q(60)
    parts = []
    for k, part_ids in enumerate(shards):
        p = tmp_path / f"part{k}.jsonl"
        write_synthetic_trace(p, q[[ids.index(s) for s in part_ids]], exits=EXITS, scene_ids=part_ids)
        parts.append(p)
    rep = merge_traces(tmp_path / "all.jsonl", parts)
    merged = load_trace(tmp_path / "all.jsonl")
    assert rep.scenes == 60 and sorted(merged.scene_ids) == sorted(ids)
    order = [ids.index(s) for s in merged.scene_ids]
    assert np.array_equal(merged.q, q[order])
    with pytest.raises(TraceError, match="is in both"):
        merge_traces(tmp_path / "dup.jsonl", [parts[0], parts[0]])
    other = tmp_path / "other.jsonl"
    write_synthetic_trace(other, _q(1), exits=(5, 9, 30), scene_ids=["zz"])
    with pytest.raises(TraceError, match="disagrees .* in header \\['exits'\\]"):
        merge_traces(tmp_path / "bad.jsonl", [parts[0], other])
