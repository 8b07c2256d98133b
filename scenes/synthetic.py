"""Hand-built scenes with exactly known geometry (straight roads along +x), for tests and examples."""
from __future__ import annotations

import numpy as np

from scenes.camera import CameraModel
from scenes.scene import EVAL_STATES, Scene

TIMES_S = np.arange(1, 9) * 0.5


def straight_road_scene(speed_mps: float = 10.0, lanes: tuple[tuple[float, float], ...] = ((0.0, 0.0), (4.0, 0.0)),
                        agents: list[dict] | None = None, camera: CameraModel | None = None) -> Scene:
    """lanes: (centre y_m, heading_rad) per lane, each 4 m wide from x = -90 to 210 m; the ego drives lane 0
    at `speed_mps`. agents: dicts with x, y, heading, speed (constant-velocity along the heading)."""
    camera = camera or CameraModel(width=64, height=32)
    xs = np.arange(-90.0, 211.0, 2.0)
    points, heading, strip = [], [], []
    for k, (y, psi) in enumerate(lanes):
        order = xs if abs(psi) < 1.0 else xs[::-1]
        points.append(np.stack([order, np.full_like(order, y)], axis=1))
        heading.append(np.full(len(order), psi))
        strip.append(np.full(len(order), k))
    points, heading, strip = np.concatenate(points), np.concatenate(heading), np.concatenate(strip)
    times = np.arange(EVAL_STATES) * 0.1
    expert_states = np.stack([speed_mps * times, np.zeros_like(times), np.zeros_like(times)], axis=1)
    history = np.zeros((4, 7))
    history[:, 0] = speed_mps * np.array([-1.5, -1.0, -0.5, 0.0])
    history[:, 3] = speed_mps
    agents = agents or []
    poses = np.zeros((len(agents), EVAL_STATES, 3))
    for a, agent in enumerate(agents):
        poses[a, :, 0] = agent["x"] + np.cos(agent["heading"]) * agent["speed"] * times
        poses[a, :, 1] = agent["y"] + np.sin(agent["heading"]) * agent["speed"] * times
        poses[a, :, 2] = agent["heading"]
    return Scene(
        scene_id="hand-built", seed=0, scenario="highway", split="test",
        ego_history=history.astype(np.float32), command=np.array([0, 1, 0, 0], np.float32),
        expert_trajectory=expert_states[5::5].astype(np.float32), expert_states=expert_states.astype(np.float32),
        agent_poses=poses.astype(np.float32), agent_size=np.tile(np.float32([5.0, 2.0]), (len(agents), 1)),
        agent_valid=np.ones((len(agents), EVAL_STATES), bool),
        agent_speed_mps=np.array([[a["speed"]] * EVAL_STATES for a in agents], np.float32).reshape(len(agents), EVAL_STATES),
        lane_points=points.astype(np.float32), lane_heading_rad=heading.astype(np.float32),
        lane_half_width_m=np.full(len(points), 2.0, np.float32), lane_s_m=np.abs(points[:, 0] + 90).astype(np.float32),
        lane_strip=strip.astype(np.int32), strip_line_types=np.array([[2, 1]] * len(lanes), np.int8),
        strip_direction_valid=np.ones(len(lanes), bool),
        strip_on_route=np.array([abs(psi) < 1.0 for _, psi in lanes], bool),
        camera=np.zeros((camera.height, camera.width, 3), np.uint8),
        future_camera=np.zeros((8, camera.height, camera.width, 3), np.uint8),
        camera_intrinsics=camera.intrinsics(), camera_to_ego=camera.camera_to_ego(),
        meta={"ego_length_m": 5.0, "ego_width_m": 2.0, "rear_axle_to_center_m": 1.5})


def straight(speed_mps: float, y_m: float = 0.0) -> np.ndarray:
    return np.stack([speed_mps * TIMES_S, np.full(8, y_m), np.zeros(8)], axis=1).astype(np.float32)
