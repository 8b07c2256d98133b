"""The Scene record: one simulated driving frame with its 4 s future, in NAVSIM's ego frame.

Frames: every pose is (x_m forward, y_m left, heading_rad CCW) relative to the ego's rear axle at the
current frame (t = 0). Time bases: history and expert trajectory at 2 Hz, agents and the expert's own
rollout at the evaluator's 10 Hz (41 states, t = 0.0 ... 4.0 s). The file format is in scenes/README.md.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

FORMAT_VERSION = 1
COMMANDS = ("left", "straight", "right", "unknown")
"""NAVSIM driving-command one-hot order."""
SCENARIOS = ("highway", "merge", "exit", "intersection", "roundabout", "two-way", "u-turn")

HISTORY_FRAMES = 4
FUTURE_POSES = 8
POSE_INTERVAL_S = 0.5
EVAL_HZ = 10
EVAL_STATES = 41  # t = 0.0 ... 4.0 s at 10 Hz, t = 0 included
DEFAULT_CAMERA_WIDTH = 256
DEFAULT_CAMERA_HEIGHT = 128

# highway-env's default car (Vehicle.LENGTH, Vehicle.WIDTH) and our rear-axle convention.
EGO_LENGTH_M = 5.0
EGO_WIDTH_M = 2.0
REAR_AXLE_TO_CENTER_M = 1.5
"""Distance from the rear axle (the pose reference) forward to the box centre, as nuPlan's 1.46 m."""

LINE_NONE, LINE_STRIPED, LINE_CONTINUOUS, LINE_CONTINUOUS_LINE = 0, 1, 2, 3
"""Lane side line types, the values of highway_env.road.lane.LineType."""


@dataclass
class Scene:
    """One scene. Shapes: A agents, M lane sample points, S lane strips, H x W camera pixels.

    ego_history        float32 [4, 7]   x_m, y_m, heading_rad, vx_mps, vy_mps, ax_mps2, ay_mps2; oldest
                                        first, last row = current frame (0, 0, 0, ...), 2 Hz
    command            float32 [4]      one-hot left, straight, right, unknown (from the route)
    expert_trajectory  float32 [8, 3]   expert rear-axle poses at t = 0.5 ... 4.0 s
    expert_states      float32 [41, 3]  expert rear-axle poses at 10 Hz, t = 0.0 ... 4.0 s
    agent_poses        float32 [A, 41, 3] other vehicles' box-centre poses at 10 Hz (0 where invalid)
    agent_size         float32 [A, 2]   length_m, width_m
    agent_valid        bool    [A, 41]  the agent exists at that state
    agent_speed_mps    float32 [A, 41]  speed along the heading
    lane_points        float32 [M, 2]   lane centreline samples; strips are contiguous runs
    lane_heading_rad   float32 [M]      lane heading at each sample (direction of travel)
    lane_half_width_m  float32 [M]      half the lane width
    lane_s_m           float32 [M]      arc length along the source lane (for dashes)
    lane_strip         int32   [M]      strip id of each sample, non-decreasing, 0 ... S-1
    strip_line_types   int8    [S, 2]   left and right side line types (LINE_*)
    strip_direction_valid bool [S]      the strip's heading is a legal driving direction (DDC)
    strip_on_route     bool    [S]      the strip is on the ego's planned route
    camera             uint8   [H, W, 3] RGB front camera at t = 0
    future_camera      uint8   [8, H, W, 3] RGB front camera at t = 0.5 ... 4.0 s along the expert
    camera_intrinsics  float32 [3, 3]   pinhole K (pixels), OpenCV convention
    camera_to_ego      float32 [4, 4]   camera (x right, y down, z forward) -> ego rear-axle frame (z up)
    meta               dict             the JSON metadata (scenario, seed, ego size, versions, ...)
    """

    scene_id: str
    seed: int
    scenario: str
    split: str
    ego_history: np.ndarray
    command: np.ndarray
    expert_trajectory: np.ndarray
    expert_states: np.ndarray
    agent_poses: np.ndarray
    agent_size: np.ndarray
    agent_valid: np.ndarray
    agent_speed_mps: np.ndarray
    lane_points: np.ndarray
    lane_heading_rad: np.ndarray
    lane_half_width_m: np.ndarray
    lane_s_m: np.ndarray
    lane_strip: np.ndarray
    strip_line_types: np.ndarray
    strip_direction_valid: np.ndarray
    strip_on_route: np.ndarray
    camera: np.ndarray
    future_camera: np.ndarray
    camera_intrinsics: np.ndarray
    camera_to_ego: np.ndarray
    meta: dict[str, Any] = field(default_factory=dict)
    _cache: dict[str, Any] = field(default_factory=dict, init=False, repr=False, compare=False)

    @property
    def command_name(self) -> str:
        return COMMANDS[int(np.argmax(self.command))]

    @property
    def ego_length_m(self) -> float:
        return float(self.meta.get("ego_length_m", EGO_LENGTH_M))

    @property
    def ego_width_m(self) -> float:
        return float(self.meta.get("ego_width_m", EGO_WIDTH_M))

    @property
    def rear_axle_to_center_m(self) -> float:
        return float(self.meta.get("rear_axle_to_center_m", REAR_AXLE_TO_CENTER_M))

    @property
    def ego_velocity_mps(self) -> np.ndarray:
        """Current velocity (vx, vy) float64 [2] in the ego frame."""
        return self.ego_history[-1, 3:5].astype(np.float64)

    @property
    def num_agents(self) -> int:
        return int(self.agent_poses.shape[0])

    @property
    def num_strips(self) -> int:
        return int(self.strip_line_types.shape[0])

    def strip_slices(self) -> list[slice]:
        """Index ranges of each strip's samples in the lane_* arrays."""
        bounds = np.searchsorted(self.lane_strip, np.arange(self.num_strips + 1))
        return [slice(int(a), int(b)) for a, b in zip(bounds[:-1], bounds[1:])]
