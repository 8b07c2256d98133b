"""One hand-made case per NAVSIM rule the evaluator follows (see the citations in scenes/evaluator.py)."""
import numpy as np
import pytest

from scenes.comfort import comfort_signals, is_comfortable, savgol
from scenes.evaluator import EPDMS_COLUMNS, evaluate, evaluate_all, raw_metrics, reference_metrics
from scenes.lanes import lane_map, project
from scenes.rollout import rollout_kinematics
from scenes.scene import EVAL_STATES
from scenes.synthetic import TIMES_S, straight, straight_road_scene

TIMES_10HZ = np.arange(EVAL_STATES) * 0.1


def with_track(scene, poses, valid, speed=5.0):
    """Replace the scene's agents by one track: box-centre poses [41, 3], valid [41]."""
    scene.agent_poses = np.asarray(poses, np.float32)[None]
    scene.agent_valid = np.asarray(valid, bool)[None]
    scene.agent_speed_mps = np.where(valid, speed, 0.0).astype(np.float32)[None]
    scene.agent_size = np.float32([[5.0, 2.0]])
    scene._cache.clear()
    return scene


def metric(scene, trajectory, name, which="pdms"):
    return float(evaluate_all(scene, trajectory[None])[which][name][0])


def beside_the_front(ego_y, angle_deg, states=(0, 1, 2)):
    """A track whose centre sits at `angle_deg` left of the ego rear axle (3 m ahead of it) at `states`."""
    poses = np.zeros((EVAL_STATES, 3))
    poses[:, 0] = 10.0 * TIMES_10HZ + 3.0
    poses[:, 1] = ego_y + 3.0 * np.tan(np.deg2rad(angle_deg))
    valid = np.zeros(EVAL_STATES, bool)
    valid[list(states)] = True
    return poses, valid


# ---- TTC ------------------------------------------------------------------------------------------------

def test_ttc_agent_at_30_degrees_counts_only_while_multi_lane():
    single = straight(10.0, y_m=0.0)  # inside lane 0 (y in [-2, 2])
    scene = with_track(straight_road_scene(), *beside_the_front(0.0, 30.5))
    assert metric(scene, single, "time_to_collision_within_bound") == 1.0
    scene = with_track(straight_road_scene(), *beside_the_front(0.0, 30.5))
    scene.lane_points[:, 1] -= 2.0  # the road moves 2 m right: the ego straddles lanes 0 and 1 (MULTIPLE_LANES)
    assert metric(scene, straight(10.0), "time_to_collision_within_bound") == 0.0
    # within 20 degrees ahead it counts in a single lane too
    scene = with_track(straight_road_scene(), *beside_the_front(0.0, 15.0))
    assert metric(scene, single, "time_to_collision_within_bound") == 0.0


def test_ttc_track_skipped_once_stays_skipped():
    poses, valid = beside_the_front(0.0, 30.5)
    poses[20:, 1] = 0.0  # later it stands dead ahead of the ego's projected box
    poses[20:, 0] = 28.0
    valid[20:] = True
    scene = with_track(straight_road_scene(), poses, valid)
    assert metric(scene, straight(10.0), "time_to_collision_within_bound") == 1.0
    fresh = poses.copy()
    fresh_valid = valid.copy()
    fresh_valid[:3] = False  # the same track, never met beside the ego first
    scene = with_track(straight_road_scene(), fresh, fresh_valid)
    assert metric(scene, straight(10.0), "time_to_collision_within_bound") == 0.0


def test_ttc_v2_checks_states_up_to_3_1_s_only():
    # the ego speeds up after 3 s; a car standing 45 m ahead at 4 s is reached only from the late states
    plan = straight(10.0)
    plan[:, 0] += 0.5 * 4.0 * np.maximum(TIMES_S - 3.0, 0.0) ** 2
    poses = np.zeros((EVAL_STATES, 3))
    poses[:, 0] = 47.5
    valid = np.zeros(EVAL_STATES, bool)
    valid[40] = True
    scene = with_track(straight_road_scene(), poses, valid, speed=0.0)
    result = evaluate_all(scene, plan[None])
    assert result["pdms"]["time_to_collision_within_bound"][0] == 0.0
    assert result["epdms"]["time_to_collision_within_bound"][0] == 1.0


# ---- NC -------------------------------------------------------------------------------------------------

def rear_ender(angle_deg, ego_y=0.0):
    """A faster track (16 m/s) reaching the ego's rear with its centre `angle_deg` from the ego heading."""
    dy = 2.95 * np.tan(np.deg2rad(180.0 - angle_deg))
    poses = np.zeros((EVAL_STATES, 3))
    poses[:, 0] = -3.55 + 16.0 * TIMES_10HZ
    poses[:, 1] = ego_y + dy
    return poses, np.ones(EVAL_STATES, bool)


def test_rear_ender_from_160_degrees_is_not_at_fault():
    scene = with_track(straight_road_scene(), *rear_ender(160.0), speed=16.0)
    assert metric(scene, straight(10.0), "no_at_fault_collisions") == 1.0


def test_lateral_hit_is_at_fault_only_in_multiple_lanes():
    poses = np.zeros((EVAL_STATES, 3))
    poses[:, 0] = 10.0 * TIMES_10HZ + 1.0  # alongside the ego centre, closing in from the left
    poses[:, 1] = 3.2 - 1.0 * TIMES_10HZ
    poses[:, 2] = 0.0
    scene = with_track(straight_road_scene(), poses, np.ones(EVAL_STATES, bool), speed=10.0)
    assert metric(scene, straight(10.0), "no_at_fault_collisions") == 1.0  # single lane: not at fault
    shifted = with_track(straight_road_scene(), poses, np.ones(EVAL_STATES, bool), speed=10.0)
    shifted.lane_points[:, 1] -= 1.2  # the ego now straddles lanes 0 and 1
    shifted._cache.clear()
    assert metric(shifted, straight(10.0), "no_at_fault_collisions") == 0.0


def test_front_bumper_contact_and_stopped_track_are_at_fault_stopped_ego_is_not():
    scene = with_track(straight_road_scene(), *beside_the_front(0.0, 0.0, states=range(EVAL_STATES)), speed=10.0)
    scene.agent_poses[0, :, 0] = 10.0 * TIMES_10HZ + 12.0  # 12 m ahead at 10 m/s ...
    scene.agent_poses[0, 20:, 0] = scene.agent_poses[0, 19, 0]  # ... then it stops dead: the ego drives into it
    scene._cache.clear()
    assert metric(scene, straight(10.0), "no_at_fault_collisions") == 0.0
    # a track standing still when first seen is at fault whatever the geometry (here: hit from the side)
    poses = np.zeros((EVAL_STATES, 3))
    poses[:, 0], poses[:, 1] = 10.0, 1.9
    scene = with_track(straight_road_scene(), poses, np.ones(EVAL_STATES, bool), speed=0.0)
    assert metric(scene, straight(10.0), "no_at_fault_collisions") == 0.0
    # a stopped ego is never at fault
    scene = with_track(straight_road_scene(speed_mps=0.0), *rear_ender(170.0), speed=16.0)
    scene.ego_history[:, 3] = 0.0
    scene.ego_history[:, 0] = 0.0
    assert metric(scene, np.zeros((8, 3), np.float32), "no_at_fault_collisions") == 1.0


def test_track_overlapping_at_t0_is_not_skipped():
    poses = np.zeros((EVAL_STATES, 3))
    poses[:, 0] = 4.5  # overlaps the ego's front at t = 0 and stands there
    scene = with_track(straight_road_scene(), poses, np.ones(EVAL_STATES, bool), speed=0.0)
    assert metric(scene, straight(10.0), "no_at_fault_collisions") == 0.0


# ---- comfort --------------------------------------------------------------------------------------------

def arc_scene_and_plan(speed, radius):
    scene = straight_road_scene(speed_mps=speed)
    yaw_rate = speed / radius
    t_hist = np.array([-1.5, -1.0, -0.5, 0.0])
    theta = yaw_rate * t_hist
    scene.ego_history[:, 0] = radius * np.sin(theta)
    scene.ego_history[:, 1] = radius * (1 - np.cos(theta))
    scene.ego_history[:, 2] = theta
    scene.ego_history[:, 3] = speed * np.cos(theta)
    scene.ego_history[:, 4] = speed * np.sin(theta)
    scene.ego_history[:, 5] = -speed**2 / radius * np.sin(theta)
    scene.ego_history[:, 6] = speed**2 / radius * np.cos(theta)
    theta = yaw_rate * TIMES_S
    plan = np.stack([radius * np.sin(theta), radius * (1 - np.cos(theta)), theta], axis=1).astype(np.float32)
    return scene, plan


def test_centripetal_only_roundabout_arc_passes_comfort():
    scene, plan = arc_scene_and_plan(10.0, 15.0)  # 6.7 m/s^2 centripetal, yaw rate 0.67 rad/s
    kin = rollout_kinematics(plan[None], scene.ego_velocity_mps, 10.0 / 15.0)
    assert np.abs(kin["lat_acc"]).max() == 0.0  # the kinematic bicycle writes ACCELERATION_Y = 0
    assert metric(scene, plan, "comfort") == 1.0
    tight, plan = arc_scene_and_plan(10.0, 8.0)  # yaw rate 1.25 rad/s > 0.95: fails on the yaw rate
    assert metric(tight, plan, "comfort") == 0.0


def test_history_comfort_reads_the_logged_lateral_acceleration():
    scene, plan = arc_scene_and_plan(10.0, 15.0)  # the logged history has 6.7 m/s^2 lateral: over 4.89
    assert metric(scene, plan, "history_comfort", "epdms") == 0.0
    gentle, plan = arc_scene_and_plan(10.0, 40.0)
    assert metric(gentle, plan, "history_comfort", "epdms") == 1.0


def test_comfort_bounds_are_strict_and_jerk_is_the_derivative_of_the_magnitude():
    t = TIMES_10HZ[None]
    at_bound = np.full((1, EVAL_STATES), 2.40)
    assert not is_comfortable(at_bound, np.zeros_like(at_bound), np.zeros_like(at_bound))[0, 0]
    assert is_comfortable(at_bound - 1e-6, np.zeros_like(at_bound), np.zeros_like(at_bound))[0, 0]
    # |a| constant while a rotates: zero magnitude jerk although the jerk vector is not zero
    lon, lat = 2.0 * np.cos(t), 2.0 * np.sin(t)
    assert np.abs(comfort_signals(lon, lat, np.zeros_like(t))["jerk"]).max() < 1e-6


def test_savgol_matches_scipy_semantics():
    # polynomials up to the order are reproduced exactly, derivatives included
    t = TIMES_10HZ[None]
    np.testing.assert_allclose(savgol(3 * t**2 - t, 5, 2, 1), 6 * t - 1, atol=1e-9)
    np.testing.assert_allclose(savgol(t**3, 5, 3, 2), 6 * t, atol=1e-8)
    # an even window is evaluated half a sample late inside, exactly at the ends (scipy's convolution)
    smoothed = savgol(t, 8, 2)
    np.testing.assert_allclose(smoothed[0, 4:-4], t[0, 4:-4] + 0.05, atol=1e-12)
    np.testing.assert_allclose(smoothed[0, :4], t[0, :4], atol=1e-12)


# ---- DDC, lane keeping, EP, EPDMS -----------------------------------------------------------------------

def test_ddc_counts_lanes_off_the_route_and_v2_ignores_intersections():
    scene = straight_road_scene(lanes=((0.0, 0.0), (4.0, 0.0), (30.0, 0.0)))
    scene.strip_on_route[:] = False  # the route comes from the expert's lane and its neighbours
    lanes = lane_map(scene)
    assert lanes.on_route.tolist() == [True, True, False]  # lane 1 is lane 0's neighbour, lane 2 is far
    far = straight(10.0, y_m=30.0)
    far[0, 1] = 10.0
    assert metric(scene, far, "driving_direction_compliance", "epdms") == 0.0
    assert metric(scene, straight(10.0, y_m=4.0), "driving_direction_compliance", "epdms") == 1.0


def test_lane_keeping_fails_after_2_s_off_the_centreline():
    scene = straight_road_scene()
    offset = straight(10.0, y_m=1.0)
    offset[:, 1] = np.minimum(TIMES_S, 0.5) * 2.0  # 1 m off the centreline from 0.5 s on
    assert metric(scene, offset, "lane_keeping", "epdms") == 0.0
    assert metric(scene, straight(10.0), "lane_keeping", "epdms") == 1.0
    # the raster distance (refined near the limit) classifies exactly as the exact projection does
    from scenes.io import load_scene
    from tests.test_scenes_fixtures import FIXTURES

    for name in ("fixtures-000004.npz", "fixtures-000010.npz"):
        lanes = lane_map(load_scene(FIXTURES / name))
        rng = np.random.default_rng(1)
        points = lanes.centreline[1:-1][rng.integers(0, len(lanes.centreline) - 2, 4000)] + rng.normal(0, 0.6, (4000, 2))
        exact = project(lanes.centreline, points)[1]
        assert np.array_equal(lanes.distance_to_centreline(points) > 0.5, exact > 0.5)


def test_ep_is_referenced_to_pdm_closed_and_cached_per_scene():
    scene = straight_road_scene()  # no speed limit in the scene: PDM-Closed targets 15 m/s > the expert's 10
    expert = scene.expert_trajectory
    ep_pdm = metric(scene, expert, "ego_progress")
    assert 0.6 < ep_pdm < 0.95
    assert "ep_reference:pdm" in scene._cache
    assert float(evaluate(scene, expert[None], ep_reference="expert")["ego_progress"][0]) == 1.0
    ref = reference_metrics(scene)
    assert ref["progress"] > raw_metrics(scene, expert[None].astype(np.float64))["progress"][0]


def test_epdms_columns_nan_extended_comfort_and_weights():
    scene = straight_road_scene()
    result = evaluate(scene, straight(10.0)[None], metric="epdms", ep_reference="expert")
    assert tuple(result) == EPDMS_COLUMNS
    assert np.isnan(result["two_frame_extended_comfort"][0]) and result["traffic_light_compliance"][0] == 1.0
    expected = (5 * result["ego_progress"][0] + 5 * 1.0 + 2 * 1.0 + 2 * 1.0) / 14
    assert result["score"][0] == pytest.approx(expected)
    with pytest.raises(ValueError, match="metric"):
        evaluate(scene, straight(10.0)[None], metric="nope")
