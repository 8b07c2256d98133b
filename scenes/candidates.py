"""Reference candidate trajectories built from a scene's current state (ego frame, [8, 3] float32)."""
from __future__ import annotations

import numpy as np

from scenes.scene import FUTURE_POSES, POSE_INTERVAL_S, Scene

TIMES_S = np.arange(1, FUTURE_POSES + 1) * POSE_INTERVAL_S


def constant_velocity(scene: Scene) -> np.ndarray:
    """Keep the current velocity vector and heading for 4 s."""
    velocity = scene.ego_velocity_mps
    out = np.zeros((FUTURE_POSES, 3), np.float32)
    out[:, 0] = velocity[0] * TIMES_S
    out[:, 1] = velocity[1] * TIMES_S
    return out


def hard_brake(scene: Scene, decel_mps2: float = 3.0) -> np.ndarray:
    """Brake straight ahead at `decel_mps2` from the current speed until stopped."""
    speed = float(np.linalg.norm(scene.ego_velocity_mps))
    t_stop = speed / decel_mps2
    t = np.minimum(TIMES_S, t_stop)
    out = np.zeros((FUTURE_POSES, 3), np.float32)
    out[:, 0] = speed * t - 0.5 * decel_mps2 * t**2
    return out


def lateral_offset(scene: Scene, offset_m: float) -> np.ndarray:
    """The expert trajectory shifted sideways by `offset_m` (left positive) in the ego frame."""
    out = scene.expert_trajectory.astype(np.float32).copy()
    out[:, 1] += offset_m * np.minimum(TIMES_S / 2.0, 1.0)
    return out


NAMED = {"expert": lambda scene: scene.expert_trajectory.astype(np.float32), "constant-velocity": constant_velocity,
         "hard-brake": hard_brake}
