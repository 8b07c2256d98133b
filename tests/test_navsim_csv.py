"""NAVSIM PDM-score CSV ingestion in every format: summary rows, invalid rows, joins, malformed files."""
import numpy as np
import pytest

from calibration.navsim_csv import FORMATS, CsvError, read_navsim_csv
from calibration.scores import from_navsim_csvs
from calibration.synthetic import write_synthetic_trace
from calibration.traces import load_trace

V1_HEADER = ",token,valid," + ",".join(FORMATS["v1.1"]) + ",score"
V1_0_HEADER = (",token,valid,no_at_fault_collisions,drivable_area_compliance,driving_direction_compliance,"
               "ego_progress,time_to_collision_within_bound,comfort,score")
V2_HEADER = ",token,valid," + ",".join(FORMATS["v2.1-one-stage"]) + ",score"
V2_TWO_HEADER = ",token,valid," + ",".join(FORMATS["v2.2-two-stage"]) + ",score"


def _v1_row(i, token, score, valid="True", metrics=None):
    m = metrics if metrics is not None else ["1.0", "1.0", "0.8", "1.0", "1.0", "1.0"]
    return f"{i},{token},{valid}," + ",".join(m) + f",{score}"


def _write(path, header, rows):
    path.write_text("\n".join([header] + rows) + "\n", encoding="utf-8")
    return path


def test_v1_1_with_summary_and_failed_token(tmp_path):
    f = _write(tmp_path / "b5.csv", V1_HEADER, [
        _v1_row(0, "tokA", 0.9), _v1_row(1, "tokB", 0.5),
        "2,tokC,False,,,,,,,",  # pandas writes NaN as empty cells for failed tokens
        _v1_row(3, "average", 0.7),
    ])
    parsed = read_navsim_csv(f)
    assert parsed.format == "v1.1" and parsed.summary_rows == 1
    assert parsed.scores == {"tokA": 0.9, "tokB": 0.5}
    assert [(e.token, e.reason, e.line) for e in parsed.excluded] == [("tokC", "valid=False", 4)]
    with pytest.raises(CsvError, match=r"b5.csv:4: token 'tokC': valid=False"):
        read_navsim_csv(f, strict=True)


def test_v1_0_column_order_is_read_by_name(tmp_path):
    f = _write(tmp_path / "old.csv", V1_0_HEADER, ["0,tokA,True,1.0,1.0,1.0,0.8,1.0,1.0,0.83"])
    assert read_navsim_csv(f).scores == {"tokA": 0.83}


def test_v2_one_stage_nan_and_range(tmp_path):
    ok = ",".join(["1.0"] * 9)
    f = _write(tmp_path / "v2.csv", V2_HEADER, [
        f"0,t1,True,{ok},0.95",
        f"1,t2,True,{','.join(['1.0'] * 8)},nan,0.9",  # EC NaN
        f"2,t3,True,{ok},1.7",
        f"3,average_all_frames,True,{ok},0.9",
    ])
    parsed = read_navsim_csv(f)
    assert parsed.format == "v2.1-one-stage" and parsed.summary_rows == 1
    # a NaN two_frame_extended_comfort is valid in v2 (NAVSIM drops its weight): kept and counted
    assert parsed.scores == {"t1": 0.95, "t2": 0.9} and parsed.nan_extended_comfort == 1
    reasons = {e.token: e.reason for e in parsed.excluded}
    assert reasons["t3"].startswith("out of range [0, 1]: score=1.7")
    with pytest.raises(CsvError, match=r"v2.csv:4: token 't3': out of range"):
        read_navsim_csv(f, strict=True)


def test_v2_two_stage_rows_fill_one_stage(tmp_path):
    one, empty = ",".join(["1.0"] * 9), ",".join([""] * 9)
    f = _write(tmp_path / "two.csv", V2_TWO_HEADER, [
        f"0,s1,True,{one},{empty},0.9",
        f"1,s2,True,{empty},{one},0.8",
        f"2,s3,True,{one},{one},0.7",
        f"3,s4,True,{empty},{empty},0.7",
        f"4,extended_pdm_score_stage_one,True,{one},{empty},0.9",
        f"5,extended_pdm_score_stage_two,True,{empty},{one},0.8",
        f"6,extended_pdm_score_combined,True,{empty},{empty},0.72",
    ])
    parsed = read_navsim_csv(f)
    assert parsed.format == "v2.2-two-stage" and parsed.summary_rows == 3
    assert parsed.scores == {"s1": 0.9, "s2": 0.8} and parsed.stage == {"s1": 1, "s2": 2}
    assert {e.token: e.reason for e in parsed.excluded} == {"s3": "fills both stages' columns",
                                                           "s4": "fills neither stage's columns"}


def test_duplicate_tokens_are_excluded_or_refused(tmp_path):
    f = _write(tmp_path / "dup.csv", V1_HEADER, [_v1_row(0, "tokA", 0.9), _v1_row(1, "tokB", 0.4),
                                                 _v1_row(2, "tokA", 0.1)])
    parsed = read_navsim_csv(f)
    assert parsed.scores == {"tokB": 0.4}
    assert parsed.excluded[0].token == "tokA" and "duplicate token (lines 2, 4)" in parsed.excluded[0].reason
    with pytest.raises(CsvError, match=r"dup.csv:4, column 'token': duplicate token \(lines 2, 4\)"):
        read_navsim_csv(f, strict=True)


@pytest.mark.parametrize("header, rows, message", [
    (",token,valid,no_at_fault_collisions,score", ["0,a,True,1.0,0.5"],
     r"bad.csv:1: header matches no NAVSIM format; closest .* lacks column\(s\)"),
    (",token,no_at_fault_collisions,score", ["0,a,1.0,0.5"], r"bad.csv:1: not a NAVSIM PDM-score CSV: missing column\(s\) \['valid'\]"),
    (V1_HEADER, ["0,a,True,1.0,1.0"], r"bad.csv:2: 5 fields, the header has 10"),
    (V1_HEADER, [_v1_row(0, "a", 0.5, metrics=["1.0", "yes", "1", "1", "1", "1"])],
     r"bad.csv:2, column 'drivable_area_compliance': not a number: 'yes'"),
    (V1_HEADER, [_v1_row(0, "a", 0.5, valid="maybe")], r"bad.csv:2, column 'valid': expected True/False or 1.0/0.0"),
    ("", [], r"bad.csv:1: empty file"),
])
def test_malformed_files_are_refused_naming_file_line_column(tmp_path, header, rows, message):
    f = tmp_path / "bad.csv"
    if header:
        _write(f, header, rows)
    else:
        f.write_text("")
    with pytest.raises(CsvError, match=message):
        read_navsim_csv(f)


def test_join_by_token_reports_tokens_missing_from_an_exit(tmp_path):
    ids = ["a", "b", "c", "d"]
    write_synthetic_trace(tmp_path / "t.jsonl", np.full((4, 2), 50.0), exits=(5, 30), scene_ids=ids)
    trace = load_trace(tmp_path / "t.jsonl")
    b5 = _write(tmp_path / "b5.csv", V1_HEADER, [_v1_row(i, t, 0.1 * (i + 1)) for i, t in enumerate(ids)]
                + [_v1_row(9, "stranger", 0.5), _v1_row(10, "average", 0.3)])
    b30 = _write(tmp_path / "b30.csv", V1_HEADER, [_v1_row(0, "a", 0.9), "1,b,False,,,,,,,", _v1_row(2, "c", 0.7)])
    sub, scores, rep = from_navsim_csvs(trace, {5: str(b5), 30: str(b30)})
    assert sub.scene_ids == ["a", "c"]
    assert np.allclose(scores, [[0.1, 0.9], [0.3, 0.7]])
    assert rep.missing_from_exit == {5: [], 30: ["b", "d"]} and rep.not_in_trace == ["stranger"]
    assert rep.summary_rows == 1 and rep.kept == 2 and rep.excluded_scenes == 2
    text = rep.format()
    assert "2 of 4 traced scenes kept" in text and "without a valid score for exit B30, excluded: b, d" in text
    assert "token 'b' excluded: valid=False" in text and "not in the trace, ignored: stranger" in text
    with pytest.raises(ValueError, match=r"no scores for exit\(s\) \[30\]"):
        from_navsim_csvs(trace, {5: str(b5)})
