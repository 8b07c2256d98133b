"""The committed fixture scenes: valid, small, covering the scenario mix and the commands."""
from pathlib import Path

from scenes.evaluator import evaluate
from scenes.io import iter_scenes
from scenes.scene import SCENARIOS

FIXTURES = Path(__file__).resolve().parents[1] / "scenes" / "fixtures"


def test_fixtures_load_and_cover_the_mix():
    scenes = list(iter_scenes(FIXTURES))
    assert 20 <= len(scenes) <= 30
    assert sum(p.stat().st_size for p in FIXTURES.glob("*.npz")) < 2_000_000
    assert {s.scenario for s in scenes} == set(SCENARIOS)
    assert {"left", "straight", "right"} <= {s.command_name for s in scenes}
    assert all(s.camera.shape == (128, 256, 3) for s in scenes)


def test_expert_scores_well_on_fixtures():
    scores = [float(evaluate(s, s.expert_trajectory[None])["score"][0]) for s in iter_scenes(FIXTURES)]
    assert sum(scores) / len(scores) > 0.8
