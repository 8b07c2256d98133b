"""Coordinate conversion between highway-env's world frame and NAVSIM's ego frame.

highway-env draws its world y-down: heading 0 is +x, +y is the driver's right, a positive heading change
is a right turn. NAVSIM uses x forward, y left, heading counter-clockwise, relative to the current rear
axle. A world pose (x, y, psi) in highway-env maps to the right-handed world (x, -y, -psi); expressing
that relative to the ego's current right-handed rear-axle pose gives the ego frame.

All poses here are arrays [..., 3] = (x_m, y_m, heading_rad); vectors are [..., 2].
"""
from __future__ import annotations

import numpy as np


def wrap_angle(angle_rad: np.ndarray) -> np.ndarray:
    """Wrap angles to [-pi, pi)."""
    return (np.asarray(angle_rad) + np.pi) % (2.0 * np.pi) - np.pi


def highway_to_right_handed(poses: np.ndarray) -> np.ndarray:
    """highway-env y-down world poses [..., 3] -> right-handed world poses (x, -y, -heading)."""
    poses = np.asarray(poses, dtype=np.float64)
    return np.stack([poses[..., 0], -poses[..., 1], wrap_angle(-poses[..., 2])], axis=-1)


def highway_vectors_to_right_handed(vectors: np.ndarray) -> np.ndarray:
    """highway-env y-down world vectors [..., 2] (velocity, acceleration) -> right-handed (x, -y)."""
    vectors = np.asarray(vectors, dtype=np.float64)
    return np.stack([vectors[..., 0], -vectors[..., 1]], axis=-1)


def center_to_rear_axle(poses: np.ndarray, rear_axle_to_center_m: float) -> np.ndarray:
    """Box-centre poses [..., 3] -> rear-axle poses: move back along the heading by the given offset."""
    poses = np.asarray(poses, dtype=np.float64)
    out = poses.copy()
    out[..., 0] -= rear_axle_to_center_m * np.cos(poses[..., 2])
    out[..., 1] -= rear_axle_to_center_m * np.sin(poses[..., 2])
    return out


def rear_axle_to_center(poses: np.ndarray, rear_axle_to_center_m: float) -> np.ndarray:
    """Rear-axle poses [..., 3] -> box-centre poses (inverse of `center_to_rear_axle`)."""
    return center_to_rear_axle(poses, -rear_axle_to_center_m)


def global_to_local(poses: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """Right-handed world poses [..., 3] -> poses relative to `origin` (3,), same handedness."""
    poses = np.asarray(poses, dtype=np.float64)
    ox, oy, oh = (float(v) for v in origin)
    c, s = np.cos(oh), np.sin(oh)
    dx, dy = poses[..., 0] - ox, poses[..., 1] - oy
    return np.stack([c * dx + s * dy, -s * dx + c * dy, wrap_angle(poses[..., 2] - oh)], axis=-1)


def local_to_global(poses: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """Poses relative to `origin` (3,) -> world poses (inverse of `global_to_local`)."""
    poses = np.asarray(poses, dtype=np.float64)
    ox, oy, oh = (float(v) for v in origin)
    c, s = np.cos(oh), np.sin(oh)
    x, y = poses[..., 0], poses[..., 1]
    return np.stack([ox + c * x - s * y, oy + s * x + c * y, wrap_angle(poses[..., 2] + oh)], axis=-1)


def rotate_vectors(vectors: np.ndarray, angle_rad: float) -> np.ndarray:
    """Rotate vectors [..., 2] by -angle: world-axis vectors -> the axes of a frame with heading angle."""
    vectors = np.asarray(vectors, dtype=np.float64)
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.stack([c * vectors[..., 0] + s * vectors[..., 1], -s * vectors[..., 0] + c * vectors[..., 1]], axis=-1)


def box_corners(poses: np.ndarray, length_m, width_m) -> np.ndarray:
    """Corners [..., 4, 2] of boxes centred at poses [..., 3]: front-left, front-right, rear-right, rear-left."""
    poses = np.asarray(poses, dtype=np.float64)
    half_l = np.asarray(length_m, dtype=np.float64)[..., None] / 2.0
    half_w = np.asarray(width_m, dtype=np.float64)[..., None] / 2.0
    sign_l = np.array([1.0, 1.0, -1.0, -1.0])
    sign_w = np.array([1.0, -1.0, -1.0, 1.0])
    lx, ly = sign_l * half_l, sign_w * half_w  # [..., 4]
    c, s = np.cos(poses[..., 2])[..., None], np.sin(poses[..., 2])[..., None]
    x = poses[..., 0][..., None] + c * lx - s * ly
    y = poses[..., 1][..., None] + s * lx + c * ly
    return np.stack([x, y], axis=-1)
