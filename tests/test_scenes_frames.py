"""highway-env (y-down) -> NAVSIM ego frame (x forward, y left, heading CCW, rear axle)."""
import numpy as np

from scenes.frames import (box_corners, center_to_rear_axle, global_to_local, highway_to_right_handed,
                           local_to_global, rear_axle_to_center, rotate_vectors, wrap_angle)


def test_y_down_world_maps_to_left_positive():
    # highway-env: +y is the driver's right; a positive heading change is a right turn.
    ego_hw = np.array([100.0, 8.0, 0.0])
    right_neighbour_hw = np.array([110.0, 12.0, 0.0])  # 4 m to the right, 10 m ahead
    right_turn_hw = np.array([100.0, 8.0, 0.3])
    origin = highway_to_right_handed(ego_hw)
    local = global_to_local(highway_to_right_handed(right_neighbour_hw), origin)
    np.testing.assert_allclose(local, [10.0, -4.0, 0.0], atol=1e-12)
    turned = global_to_local(highway_to_right_handed(right_turn_hw), origin)
    assert turned[2] < 0  # right turn = clockwise = negative in NAVSIM


def test_heading_rotates_with_the_ego():
    origin = np.array([5.0, -3.0, np.pi / 2])  # ego facing +y (world)
    ahead = np.array([5.0, 7.0, np.pi / 2])
    left = np.array([-5.0, -3.0, np.pi])
    np.testing.assert_allclose(global_to_local(ahead, origin), [10.0, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(global_to_local(left, origin), [0.0, 10.0, np.pi / 2], atol=1e-12)


def test_round_trips():
    rng = np.random.default_rng(0)
    poses = rng.uniform(-50, 50, (20, 3))
    poses[:, 2] = wrap_angle(poses[:, 2])
    origin = np.array([3.0, -7.0, 2.5])
    np.testing.assert_allclose(local_to_global(global_to_local(poses, origin), origin), poses, atol=1e-9)
    np.testing.assert_allclose(highway_to_right_handed(highway_to_right_handed(poses)), poses, atol=1e-12)
    np.testing.assert_allclose(rear_axle_to_center(center_to_rear_axle(poses, 1.5), 1.5), poses, atol=1e-12)


def test_rear_axle_is_behind_the_centre_and_vectors_rotate():
    centre = np.array([10.0, 0.0, np.pi / 2])
    np.testing.assert_allclose(center_to_rear_axle(centre, 1.5), [10.0, -1.5, np.pi / 2], atol=1e-12)
    np.testing.assert_allclose(rotate_vectors(np.array([0.0, 3.0]), np.pi / 2), [3.0, 0.0], atol=1e-12)


def test_box_corners_order():
    corners = box_corners(np.array([0.0, 0.0, 0.0]), 4.0, 2.0)
    np.testing.assert_allclose(corners, [[2, 1], [2, -1], [-2, -1], [-2, 1]])
