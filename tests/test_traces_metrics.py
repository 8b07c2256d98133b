"""Trace version 2: PDMS and EPDMS true scores side by side; version-1 traces still read; calibrate --metric."""
import json

import numpy as np
import pytest

from calibration.calibrate import load_scored_trace
from calibration.navsim_csv import CsvError
from calibration.synthetic import write_synthetic_trace
from calibration.traces import TraceWriter, load_trace

EXITS = (5, 9)


def test_both_metrics_round_trip_and_select(tmp_path):
    q = np.full((3, 2), 50.0)
    pdms, epdms = np.full((3, 2), 0.8), np.full((3, 2), 0.6)
    epdms[2, 1] = np.nan
    write_synthetic_trace(tmp_path / "t.jsonl", q, pdms, exits=EXITS, true_scores_epdms=epdms)
    trace = load_trace(tmp_path / "t.jsonl")
    assert trace.header["version"] == 2
    assert np.array_equal(trace.true_scores("pdms"), pdms)
    np.testing.assert_array_equal(trace.true_scores("epdms"), epdms)
    scored = load_scored_trace(tmp_path / "t.jsonl", metric="epdms")
    assert scored.trace.scene_ids == ["scene0000", "scene0001"] and np.allclose(scored.scores, 0.6)
    assert len(load_scored_trace(tmp_path / "t.jsonl").trace) == 3


def test_version_1_traces_still_read(tmp_path):
    path = tmp_path / "v1.jsonl"
    write_synthetic_trace(path, np.full((2, 2), 50.0), np.full((2, 2), 0.7), exits=EXITS)
    lines = path.read_text().splitlines()
    header = json.loads(lines[0])
    header["version"] = 1
    path.write_text("\n".join([json.dumps(header)] + lines[1:]) + "\n")
    trace = load_trace(path)
    assert np.allclose(trace.true_scores("pdms"), 0.7) and np.isnan(trace.true_scores("epdms")).all()
    with pytest.raises(ValueError, match="no scene has a true score"):
        load_scored_trace(path, metric="epdms")
    with pytest.raises(Exception, match="version"):  # resuming needs the same version
        TraceWriter(path, {**header, "version": 2})


def test_navsim_csv_of_the_other_metric_is_refused(tmp_path):
    ids = write_synthetic_trace(tmp_path / "t.jsonl", np.full((2, 2), 50.0), exits=EXITS, scene_ids=["a", "b"])
    header = ",token,valid,no_at_fault_collisions,drivable_area_compliance,ego_progress,time_to_collision_within_bound,comfort,driving_direction_compliance,score"
    files = {}
    for e in EXITS:
        f = tmp_path / f"b{e}.csv"
        f.write_text(header + "\n" + "\n".join(f"{i},{t},True,1,1,1,1,1,1,0.9" for i, t in enumerate(ids)) + "\n")
        files[e] = str(f)
    assert len(load_scored_trace(tmp_path / "t.jsonl", navsim_csv=files, metric="pdms").trace) == 2
    with pytest.raises(CsvError, match=r"b5.csv: a v1.1 CSV holds the PDMS, but --metric epdms"):
        load_scored_trace(tmp_path / "t.jsonl", navsim_csv=files, metric="epdms")


def test_trace_records_carry_both_evaluator_scores():
    from types import SimpleNamespace

    from calibration.trace_cli import record_from_result
    from calibration.traces import COMMON_STAGES, EXIT_STAGES
    from scenes import evaluator
    from scenes.synthetic import straight, straight_road_scene

    scene = straight_road_scene()
    attempts = [SimpleNamespace(exit=e, trajectory=straight(v), components=np.ones(6), q=90.0)
                for e, v in zip(EXITS, (10.0, 4.0))]
    timings = {k: 1.0 for k in COMMON_STAGES} | {f"{s}@{e}": 1.0 for e in EXITS for s in EXIT_STAGES}
    result = SimpleNamespace(attempts=attempts, timings_ms=timings, total_ms=5.0, selected_exit=5)
    record = record_from_result("s0", 0, list(EXITS), result, evaluator, scene)
    both = evaluator.evaluate_all(scene, np.stack([a.trajectory for a in attempts]))
    assert [r["true_score"] for r in record["exits"]] == pytest.approx(both["pdms"]["score"].tolist())
    assert [r["true_score_epdms"] for r in record["exits"]] == pytest.approx(both["epdms"]["score"].tolist())
