"""NAVSIM CSVs as each NAVSIM version's writer builds them (pandas, test-only), read back.

The writers below repeat the few DataFrame lines of autonomousvision/navsim's scripts at each tag
(run_pdm_score.py v1.0 L72-82, v1.1 L141-151, v2.0 L535-576, v2.1 L363-398, v2.2 L394-462;
run_pdm_score_one_stage.py v2.1/v2.2 L283-303) so the column order, the unnamed index column, the NaN
cells and the summary rows are exactly what NAVSIM writes.
"""
import numpy as np
import pandas as pd
import pytest

from calibration.navsim_csv import V1_0_METRICS, V1_METRICS, CsvError, read_navsim_csv
from calibration.scores import from_navsim_csvs
from calibration.synthetic import write_synthetic_trace
from calibration.traces import load_trace

V2_RESULTS = ("no_at_fault_collisions", "drivable_area_compliance", "driving_direction_compliance",
              "traffic_light_compliance", "ego_progress", "time_to_collision_within_bound", "lane_keeping",
              "history_comfort")  # PDMResults v2.x fields written to the CSV (pdm_score is excluded by name)
TOKENS = ["tok0", "tok1", "tok2", "tok3"]


def write_v1(path, version, failed=("tok3",)):
    fields = V1_0_METRICS if version == "v1.0" else V1_METRICS
    score_rows = []
    for i, token in enumerate(TOKENS):
        row = {"token": token, "valid": True}
        if token in failed:
            row["valid"] = False  # the worker keeps only token and valid for a failed agent
        else:
            row.update({name: 1.0 for name in fields})
            row["score"] = 0.5 + 0.1 * i
        score_rows.append(row)
    df = pd.DataFrame(score_rows)
    average_row = df.drop(columns=["token", "valid"]).mean(skipna=True).astype(object)  # takes a str below
    average_row["token"] = "average"
    average_row["valid"] = df["valid"].all()
    df.loc[len(df)] = average_row
    df.to_csv(path)
    return path


def _v2_frame(ec=(1.0, np.nan, 1.0, 1.0)):
    rows = []
    for i, token in enumerate(TOKENS):
        row = {name: 1.0 for name in V2_RESULTS}
        row.update({"pdm_score": 0.9, "token": token, "valid": True, "frame_type": "original" if i < 2 else "synthetic",
                    "two_frame_extended_comfort": ec[i], "score": 0.6 + 0.1 * i, "weight": 1.0})
        rows.append(row)
    df = pd.DataFrame(rows)
    score_cols = [c for c in df.columns if (any(name in c for name in V2_RESULTS + ("pdm_score",))
                                            or c == "two_frame_extended_comfort" or c == "score") and c != "pdm_score"]
    return df, score_cols


def write_v2_unsuffixed(path, summaries, valid_as_float=False):
    df, score_cols = _v2_frame()
    average = df[score_cols].mean(skipna=True)
    df = df[["token", "valid"] + score_cols]
    if valid_as_float:
        df["valid"] = df["valid"].astype(float)
    for name in summaries:
        row = average.astype(object)  # a copy that takes the str token
        row["token"] = name
        row["valid"] = True
        df.loc[len(df)] = row
    df.to_csv(path)
    return path


def write_v2_2_two_stage(path):
    df, score_cols = _v2_frame()
    for col in score_cols:
        one, two = df["frame_type"] == "original", df["frame_type"] == "synthetic"
        df.loc[one, f"{col}_stage_one"] = df.loc[one, col]
        df.loc[two, f"{col}_stage_two"] = df.loc[two, col]
    df = df.drop(columns=score_cols)
    df["score"] = df["score_stage_one"].combine_first(df["score_stage_two"])
    df = df.drop(columns=["score_stage_one", "score_stage_two"])
    cols = ([f"{c}_stage_one" for c in score_cols if c != "score"] + [f"{c}_stage_two" for c in score_cols if c != "score"]
            + ["score"])
    df = df[["token", "valid"] + cols]
    summary = [{"token": name, "valid": True, "score": 0.7} for name in
               ("extended_pdm_score_stage_one", "extended_pdm_score_stage_two", "extended_pdm_score_combined")]
    pd.concat([df, pd.DataFrame(summary)], ignore_index=True).to_csv(path)
    return path


V2_0 = ("average_all_frames", "pseudo_closed_loop", "average_expert_frames")
V2_1_TWO = ("average_all_frames_extended_pdm_score", "average_expert_frames_extended_pdm_score", "extended_pdm_score")


@pytest.mark.parametrize("version", ["v1.0", "v1.1"])
def test_v1_layouts_get_their_own_label(tmp_path, version):
    parsed = read_navsim_csv(write_v1(tmp_path / f"{version}.csv", version))
    assert parsed.format == version and parsed.summary_rows == 1
    assert sorted(parsed.scores) == ["tok0", "tok1", "tok2"]
    assert [e.reason for e in parsed.excluded] == ["valid=False"]


@pytest.mark.parametrize("summaries, label", [(V2_0, "v2.0"), (V2_1_TWO, "v2.1-two-stage"),
                                               (("average_all_frames",), "v2.1-one-stage"), ((), "v2-unsuffixed")])
def test_v2_layouts_with_their_summary_rows_parse_with_the_right_token_count(tmp_path, summaries, label):
    parsed = read_navsim_csv(write_v2_unsuffixed(tmp_path / "v2.csv", summaries))
    assert parsed.format == label and parsed.summary_rows == len(summaries)
    assert sorted(parsed.scores) == TOKENS  # 4 tokens, no summary row read as one
    assert parsed.nan_extended_comfort == 1 and parsed.scores["tok1"] == pytest.approx(0.7)  # NaN EC kept


def test_v2_2_two_stage_layout(tmp_path):
    parsed = read_navsim_csv(write_v2_2_two_stage(tmp_path / "two.csv"))
    assert parsed.format == "v2.2-two-stage" and parsed.summary_rows == 3
    assert sorted(parsed.scores) == TOKENS and parsed.stage == {"tok0": 1, "tok1": 1, "tok2": 2, "tok3": 2}
    assert parsed.nan_extended_comfort == 1


def test_bom_crlf_and_float_valid_are_accepted(tmp_path):
    plain = write_v2_unsuffixed(tmp_path / "plain.csv", V2_0, valid_as_float=True)
    text = plain.read_text(encoding="utf-8")
    assert ",1.0," in text  # valid written as 1.0
    odd = tmp_path / "odd.csv"
    odd.write_bytes(b"\xef\xbb\xbf" + text.replace("\n", "\r\n").encode("utf-8"))
    parsed = read_navsim_csv(odd)
    assert parsed.format == "v2.0" and sorted(parsed.scores) == TOKENS


def test_header_only_is_refused(tmp_path):
    f = write_v1(tmp_path / "full.csv", "v1.1")
    header_only = tmp_path / "header.csv"
    header_only.write_text(f.read_text().splitlines()[0] + "\n")
    with pytest.raises(CsvError, match="header.csv: a header and no row"):
        read_navsim_csv(header_only)


def test_v1_names_in_an_unknown_order_are_refused(tmp_path):
    f = tmp_path / "odd.csv"
    f.write_text(",token,valid," + ",".join(reversed(V1_METRICS)) + ",score\n0,a,True,1,1,1,1,1,1,1\n")
    with pytest.raises(CsvError, match="order no NAVSIM version wrote"):
        read_navsim_csv(f)


def test_per_exit_files_of_different_formats_are_refused_naming_the_files(tmp_path):
    write_synthetic_trace(tmp_path / "t.jsonl", np.full((4, 2), 50.0), exits=(5, 30), scene_ids=TOKENS)
    trace = load_trace(tmp_path / "t.jsonl")
    b5 = write_v1(tmp_path / "b5.csv", "v1.1", failed=())
    b30 = write_v2_unsuffixed(tmp_path / "b30.csv", V2_0)
    with pytest.raises(CsvError, match=r"different formats: B5=.*b5.csv \(v1.1\), B30=.*b30.csv \(v2.0\)"):
        from_navsim_csvs(trace, {5: str(b5), 30: str(b30)})
    same = write_v1(tmp_path / "b30b.csv", "v1.1", failed=())
    sub, scores, rep = from_navsim_csvs(trace, {5: str(b5), 30: str(same)})
    assert rep.kept == 4 and rep.formats == {5: "v1.1", 30: "v1.1"}
