"""PDM evaluator on hand-built scenes: each metric fails for the trajectory built to fail it."""
import numpy as np
import pytest

from scenes.evaluator import COLUMNS, components, evaluate
from scenes.synthetic import TIMES_S, straight, straight_road_scene


def score_one(scene, trajectory, ep_reference="expert"):
    result = evaluate(scene, trajectory[None], ep_reference=ep_reference)
    return {name: float(value[0]) for name, value in result.items()}


def test_output_columns_dtypes_and_component_order():
    scene = straight_road_scene()
    result = evaluate(scene, np.stack([straight(10.0), straight(5.0)]))
    assert tuple(result) == COLUMNS
    assert all(v.dtype == np.float64 and v.shape == (2,) for v in result.values())
    comps = components(result)
    assert comps.dtype == np.float32 and comps.shape == (2, 6)
    np.testing.assert_allclose(comps[:, 4], result["ego_progress"])  # nc, dac, ddc, ttc, ep, comf
    np.testing.assert_allclose(comps[:, 2], result["driving_direction_compliance"])


def test_expert_scores_high():
    scene = straight_road_scene(agents=[{"x": 60.0, "y": 4.0, "heading": 0.0, "speed": 8.0}])
    result = score_one(scene, scene.expert_trajectory)
    assert result["score"] == pytest.approx(1.0)


def test_trajectory_through_a_vehicle_loses_nc():
    scene = straight_road_scene(agents=[{"x": 25.0, "y": 0.0, "heading": 0.0, "speed": 0.0}])
    result = score_one(scene, straight(10.0))
    assert result["no_at_fault_collisions"] == 0.0 and result["score"] == 0.0
    clear = straight_road_scene(agents=[{"x": 25.0, "y": 4.0, "heading": 0.0, "speed": 0.0}])
    assert score_one(clear, straight(10.0))["no_at_fault_collisions"] == 1.0


def test_rear_end_by_another_vehicle_is_not_at_fault():
    scene = straight_road_scene(agents=[{"x": -12.0, "y": 0.0, "heading": 0.0, "speed": 16.0}])
    assert score_one(scene, straight(10.0))["no_at_fault_collisions"] == 1.0


def test_leaving_the_road_loses_dac():
    scene = straight_road_scene()
    off_road = straight(10.0)
    off_road[:, 1] = np.linspace(1.0, 14.0, 8)  # the road spans y in [-2, 6] (+1.25 m margin)
    off_road[:, 2] = 0.3
    result = score_one(scene, off_road)
    assert result["drivable_area_compliance"] == 0.0 and result["score"] == 0.0
    assert score_one(scene, straight(10.0, y_m=0.0))["drivable_area_compliance"] == 1.0


def test_hard_brake_loses_progress_only():
    scene = straight_road_scene()
    decel = 3.0
    t = np.minimum(TIMES_S, 10.0 / decel)
    brake = np.zeros((8, 3), np.float32)
    brake[:, 0] = 10.0 * t - 0.5 * decel * t**2
    result = score_one(scene, brake)
    assert result["ego_progress"] < 0.6
    assert result["no_at_fault_collisions"] == result["drivable_area_compliance"] == 1.0
    assert result["score"] < score_one(scene, scene.expert_trajectory)["score"]


def test_progress_below_five_metres_counts_as_full():
    scene = straight_road_scene(speed_mps=1.0)
    scene.ego_history[:, 3] = 1.0
    result = score_one(scene, straight(0.5))
    assert result["ego_progress"] == 1.0


def test_zig_zag_fails_comfort():
    scene = straight_road_scene()
    zig = straight(10.0)
    zig[:, 1] = np.where(np.arange(8) % 2 == 0, 1.0, -1.0)
    result = score_one(scene, zig)
    assert result["comfort"] == 0.0
    assert score_one(scene, straight(10.0))["comfort"] == 1.0


def test_driving_against_the_lane_direction_fails_ddc():
    # lane 0 (y = 0) heads +x, lane 1 (y = 4) is the oncoming lane (heading pi).
    scene = straight_road_scene(lanes=((0.0, 0.0), (4.0, np.pi)))
    wrong_side = straight(10.0, y_m=4.0)
    wrong_side[0, 1] = 2.0
    result = score_one(scene, wrong_side)
    assert result["driving_direction_compliance"] == 0.0
    assert result["drivable_area_compliance"] == 1.0
    assert score_one(scene, straight(10.0))["driving_direction_compliance"] == 1.0


def test_ttc_fails_when_closing_in_on_a_stopped_vehicle():
    scene = straight_road_scene(agents=[{"x": 30.0, "y": 0.0, "heading": 0.0, "speed": 0.0}])
    decel = 100.0 / (2 * 23.2)
    brake = np.zeros((8, 3), np.float32)
    brake[:, 0] = 10.0 * TIMES_S - 0.5 * decel * TIMES_S**2
    result = score_one(scene, brake)
    assert result["no_at_fault_collisions"] == 1.0
    assert result["time_to_collision_within_bound"] == 0.0


def test_candidates_are_scored_independently_and_bad_input_is_refused():
    scene = straight_road_scene()
    single = score_one(scene, straight(8.0))["score"]
    batch = evaluate(scene, np.stack([straight(8.0), straight(20.0), straight(10.0, y_m=30.0)]), ep_reference="expert")
    assert batch["score"][0] == pytest.approx(single)
    with pytest.raises(ValueError, match="8, 3"):
        evaluate(scene, np.zeros((2, 6, 3), np.float32))
    with pytest.raises(ValueError, match="non-finite"):
        evaluate(scene, np.full((1, 8, 3), np.nan, np.float32))


def test_release_geometry_forgets_the_big_caches_and_keeps_the_scores():
    """Training scores thousands of scenes: release_geometry drops the ~36 MB lane map and rasters of a
    scene, keeps the small EP reference, and the next evaluation rebuilds them to the same result."""
    from scenes.evaluator import GEOMETRY_CACHE_KEYS, evaluate, release_geometry
    from scenes.io import load_scene
    from tests.test_scenes_fixtures import FIXTURES

    scene = load_scene(FIXTURES / "fixtures-000004.npz")
    first = evaluate(scene, scene.expert_trajectory[None])
    assert all(key in scene._cache for key in GEOMETRY_CACHE_KEYS)
    release_geometry(scene)
    assert not any(key in scene._cache for key in GEOMETRY_CACHE_KEYS)
    assert any(key.startswith("ep_reference") for key in scene._cache)
    again = evaluate(scene, scene.expert_trajectory[None])
    assert {k: v.tolist() for k, v in first.items()} == {k: v.tolist() for k, v in again.items()}
