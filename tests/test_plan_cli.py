"""`awam plan` on what a user has, through the real CLI in a subprocess: a scene file (scored by the
evaluator against its ground truth), an image with a history file, the picture, and the refusals."""
from __future__ import annotations

import json
import os
import subprocess
import sys

import cv2
import numpy as np
import pytest

from models.config import tiny
from runtime.fake_bundle import write_fake_bundle
from runtime.history_file import HistoryFileError, read_history
from runtime.text import build_caption
from scenes.evaluator import evaluate
from scenes.io import load_scene

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SCENE = os.path.join(REPO, "scenes", "fixtures", "fixtures-000003.npz")
EXAMPLE = os.path.join(REPO, "docs", "example")


@pytest.fixture(scope="module")
def bundle(tmp_path_factory):
    return write_fake_bundle(str(tmp_path_factory.mktemp("plan_cli") / "bundle"), tiny().to_dict(), seed=5)


def awam_plan(*args) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "awam", "plan", *args, "--threads", "1", "--warm-up", "0", "--allow-unsigned"], cwd=REPO,
                          capture_output=True, text=True, timeout=300, env=dict(os.environ, OMP_NUM_THREADS="1"))


def test_scene_plan_is_scored_against_the_ground_truth_and_drawn(bundle, tmp_path):
    png = tmp_path / "plan.png"
    proc = awam_plan(bundle, "--scene", SCENE, "--json", "--out", str(png))
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    scene = load_scene(SCENE)
    assert out["caption"] == build_caption(scene.ego_history, tiny().to_dict())
    assert out["caption"].startswith("Vehicle ") and out["caption"].endswith(" m/s in urban environment.")
    expected = evaluate(scene, np.asarray([out["trajectory"], scene.expert_trajectory], np.float32))["score"]
    assert out["truth"]["score"] == pytest.approx(expected[0]) and out["truth"]["expert"] == pytest.approx(expected[1])
    picture = cv2.imread(str(png))
    assert picture is not None and picture.shape[0] > 200 and picture.shape[1] > 600
    text = awam_plan(bundle, "--scene", SCENE)
    assert text.returncode == 0 and "caption: " + out["caption"] in text.stdout
    assert "true PDM score of the plan" in text.stdout


def test_image_with_a_history_file(bundle, tmp_path):
    history = read_history(os.path.join(EXAMPLE, "history.json"))
    proc = awam_plan(bundle, "--image", os.path.join(EXAMPLE, "camera.png"), "--history",
                     os.path.join(EXAMPLE, "history.json"), "--command", "straight", "--json")
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout)["caption"] == build_caption(history, tiny().to_dict())
    csv_path = tmp_path / "h.csv"
    csv_path.write_text("heading_rad,x_m,y_m\n0,-6,1\n0,-4,0.5\n0,-2,0.2\n0,0,0\n")
    table = read_history(csv_path)
    np.testing.assert_allclose(table[:, :2], [[-6, 1], [-4, 0.5], [-2, 0.2], [0, 0]])
    np.testing.assert_allclose(table[-1, 3:5], [4.0, -0.4], atol=1e-6)  # backward difference over 0.5 s
    assert "turning right" in build_caption(table)


@pytest.mark.parametrize("text, match", [
    ("x_m,y_m,heading_rad\n0,0,0\n", "1 rows, expected 4"),
    ("x_m,y_m,heading_rad\n-3,0,0\n-2,0,0\n-1,0,nan\n0,0,0\n", "row 2 heading_rad: not finite"),
    ("x_m,y_m,heading_rad\n-3,0,0\n-2,0,0\n-1,0,0\n5,0,0\n", "must be \\(0, 0, 0\\)"),
    ('{"history": [[0, 0], [0, 0], [0, 0], [0, 0]]}', "row 0 must hold 3"),
    ("speed\n1\n", "CSV header"),
])
def test_bad_history_files_are_refused_naming_the_problem(tmp_path, text, match):
    path = tmp_path / "h.txt"
    path.write_text(text)
    with pytest.raises(HistoryFileError, match=match):
        read_history(path)


def test_refusals_name_what_exists(bundle):
    proc = awam_plan(bundle, "--scene", SCENE, "--mode", "fixed")
    assert proc.returncode == 2 and "one of the bundle's exits 5, 9, 15, 18, 22, 30" in proc.stderr
    proc = awam_plan(bundle, "--image", os.path.join(EXAMPLE, "camera.png"), "--command", "left")
    assert proc.returncode == 2 and "--speed V or --history FILE" in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1
