"""Non-reactive ego rollout of submitted trajectories at the evaluator's 10 Hz.

Simplification (documented in scenes/README.md): NAVSIM tracks the plan with an LQR controller and a
kinematic bicycle model. Here the ego follows a C1 cubic-Hermite interpolation of the 8 poses exactly:
positions through (0, 0) at t = 0 and the 8 poses, with the current ego velocity as the tangent at t = 0,
central differences inside and the last chord's speed along the last heading at the end; the heading
follows the direction of motion (see rollout_kinematics). Velocities are the curve's analytic derivative;
the comfort filters are NAVSIM's (scenes/comfort.py).
"""
from __future__ import annotations

from functools import lru_cache

import numpy as np

from scenes.frames import wrap_angle
from scenes.scene import EVAL_HZ, EVAL_STATES, FUTURE_POSES, POSE_INTERVAL_S

DT_S = 1.0 / EVAL_HZ
HEADING_FROM_MOTION_MPS = 0.5


@lru_cache(maxsize=2)
def _hermite_matrices(order: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(P [41, 9], T [41, 9]): the order-th time derivative of the 10 Hz curve = P @ knots + T @ tangents,
    for knots and their tangents at t = 0 ... 4 s (order 0: positions, 1: velocities)."""
    knots = FUTURE_POSES + 1
    times = np.arange(EVAL_STATES) * DT_S
    seg = np.minimum((times / POSE_INTERVAL_S).astype(int), knots - 2)
    u = times / POSE_INTERVAL_S - seg
    if order == 0:
        h00, h10 = 2 * u**3 - 3 * u**2 + 1, u**3 - 2 * u**2 + u
        h01, h11 = -2 * u**3 + 3 * u**2, u**3 - u**2
        scale = 1.0
    else:  # d/dt = (d/du) / POSE_INTERVAL_S
        h00, h10 = 6 * u**2 - 6 * u, 3 * u**2 - 4 * u + 1
        h01, h11 = -6 * u**2 + 6 * u, 3 * u**2 - 2 * u
        scale = 1.0 / POSE_INTERVAL_S
    p = np.zeros((EVAL_STATES, knots))
    t = np.zeros((EVAL_STATES, knots))
    rows = np.arange(EVAL_STATES)
    p[rows, seg] += h00 * scale
    p[rows, seg + 1] += h01 * scale
    t[rows, seg] += POSE_INTERVAL_S * scale * h10
    t[rows, seg + 1] += POSE_INTERVAL_S * scale * h11
    return p, t


def _tangents(knots_xy: np.ndarray, end_heading: np.ndarray, v0: np.ndarray) -> np.ndarray:
    """Knot tangents [N, 9, 2]: the current velocity at t = 0, central differences inside, and at the end the
    last chord's speed along the last pose's heading (a bicycle's rear axle moves along its heading)."""
    tangents = np.empty_like(knots_xy)
    tangents[:, 0] = v0
    tangents[:, 1:-1] = (knots_xy[:, 2:] - knots_xy[:, :-2]) / (2 * POSE_INTERVAL_S)
    chord = np.linalg.norm(knots_xy[:, -1] - knots_xy[:, -2], axis=-1) / POSE_INTERVAL_S
    tangents[:, -1] = chord[:, None] * np.stack([np.cos(end_heading), np.sin(end_heading)], axis=-1)
    return tangents


def rollout_states(trajectories: np.ndarray, velocity_mps: np.ndarray) -> np.ndarray:
    """Rear-axle poses float64 [N, 41, 3] at t = 0 ... 4 s from trajectories [N, 8, 3] (ego frame)
    and the current velocity (vx, vy) [2]. State 0 is the current pose (0, 0, 0)."""
    return rollout_kinematics(trajectories, velocity_mps)["poses"]


def rollout_kinematics(trajectories: np.ndarray, velocity_mps: np.ndarray, yaw_rate_rps: float = 0.0) -> dict:
    """The 10 Hz ego states NAVSIM's scorer reads, from trajectories [N, 8, 3] (ego frame):

    poses [N, 41, 3] rear axle; velocity [N, 41, 2] (analytic derivative of the C1 position curve);
    speed [N, 41] (its norm); lon_speed [N, 41] (velocity along the heading, the bicycle model's
    VELOCITY_X); lon_acc [N, 41] (central difference of lon_speed, the bicycle model's ACCELERATION_X);
    lat_acc [N, 41] = 0 (the kinematic bicycle writes ACCELERATION_Y = 0, navsim v1.1
    batch_kinematic_bicycle.py L109). Headings: at each knot the direction of motion where the ego moves
    forward faster than HEADING_FROM_MOTION_MPS (a bicycle's rear axle cannot move sideways), the planned
    heading when it (nearly) stands; a C1 cubic Hermite of those knot headings in between (tangent at t = 0:
    `yaw_rate_rps`).
    """
    trajectories = np.asarray(trajectories, np.float64)
    n = trajectories.shape[0]
    knots = np.concatenate([np.zeros((n, 1, 3)), trajectories], axis=1)  # [N, 9, 3]
    v0 = np.asarray(velocity_mps, np.float64)
    planned_knots = np.unwrap(knots[..., 2], axis=1)
    tangents = _tangents(knots[..., :2], planned_knots[:, -1], v0)
    pos, tan = _hermite_matrices(0)
    dpos, dtan = _hermite_matrices(1)
    xy = np.einsum("tk,nkd->ntd", pos, knots[..., :2]) + np.einsum("tk,nkd->ntd", tan, tangents)
    velocity = np.einsum("tk,nkd->ntd", dpos, knots[..., :2]) + np.einsum("tk,nkd->ntd", dtan, tangents)
    # A kinematic bicycle's rear axle moves along its heading: at each knot the heading is the direction of
    # the path's tangent where the ego moves forward faster than HEADING_FROM_MOTION_MPS (blended from the
    # planned heading over the 1.5 m/s below it; never for backward motion), and a C1 cubic Hermite in
    # between, so the yaw rate stays continuous as a tracked bicycle's does.
    knot_speed = np.linalg.norm(tangents, axis=-1)
    motion = wrap_angle(np.arctan2(tangents[..., 1], tangents[..., 0]) - planned_knots)
    weight = np.clip((knot_speed - HEADING_FROM_MOTION_MPS) / 1.5, 0.0, 1.0) * (np.cos(motion) > 0)
    weight[:, 0] = 0.0  # state 0 is the current pose (heading 0 in the ego frame)
    heading_knots = planned_knots + weight * motion
    heading_tangents = np.zeros_like(heading_knots)
    heading_tangents[:, 0] = float(yaw_rate_rps)
    heading_tangents[:, 1:-1] = (heading_knots[:, 2:] - heading_knots[:, :-2]) / (2 * POSE_INTERVAL_S)
    heading_tangents[:, -1] = (heading_knots[:, -1] - heading_knots[:, -2]) / POSE_INTERVAL_S
    heading = (pos @ heading_knots.T).T + (tan @ heading_tangents.T).T
    speed = np.linalg.norm(velocity, axis=-1)
    direction = np.stack([np.cos(heading), np.sin(heading)], axis=-1)
    lon_speed = np.einsum("ntd,ntd->nt", velocity, direction)
    lon_acc = np.gradient(lon_speed, DT_S, axis=1)
    return {"poses": np.concatenate([xy, heading[..., None]], axis=-1), "velocity": velocity,
            "speed": speed, "lon_speed": lon_speed, "lon_acc": lon_acc,
            "lat_acc": np.zeros_like(lon_acc)}
