"""Scene generation with highway-env 1.12.1: a smooth IDM/MOBIL expert ego in one of seven scenarios,
logged at the 10 Hz physics rate and converted to NAVSIM's ego frame (see scenes/frames.py).

Traps handled here (shared/reference/highway_env_scenes.md): 10 Hz physics with 2 Hz steps (0.5 s per
step); IDMVehicle class constants mutated by the intersection env are restored before every scene so a
scene does not depend on what its worker generated before; the RL hooks that assume an MDPVehicle ego are
neutralised; scenes in which the expert crashes are dropped by the caller (`SceneDropped`).
"""
from __future__ import annotations

import os

os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")  # never "dummy": it renders black frames

import warnings
from dataclasses import dataclass

import numpy as np

with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    import gymnasium as gym
    import highway_env  # noqa: F401  (registers the environments)
    from highway_env.road.lane import StraightLane
    from highway_env.vehicle.behavior import IDMVehicle

from scenes import camera as camera_mod
from scenes.frames import (center_to_rear_axle, global_to_local, highway_to_right_handed,
                           highway_vectors_to_right_handed, rotate_vectors, wrap_angle)
from scenes.roadmap import build_road_rasters
from scenes.scene import (COMMANDS, EVAL_HZ, EVAL_STATES, FUTURE_POSES, HISTORY_FRAMES, REAR_AXLE_TO_CENTER_M,
                          SCENARIOS, Scene)

SIM_HZ, POLICY_HZ = 10, 2
FRAMES_PER_STEP = SIM_HZ // POLICY_HZ  # 5 physics frames = 0.5 s
HISTORY_LOG_FRAMES = HISTORY_FRAMES * FRAMES_PER_STEP  # 20 frames logged before t0 (t = -2.0 ... -0.1 s)
FUTURE_FRAMES = FUTURE_POSES * FRAMES_PER_STEP  # 40 frames after t0
AGENT_KEEP_RADIUS_M = 150.0
LANE_CROP_MARGIN_M = 20.0
SCENARIO_WEIGHTS = {"highway": 0.2, "merge": 0.1, "exit": 0.1, "intersection": 0.2, "roundabout": 0.2,
                    "two-way": 0.1, "u-turn": 0.1}
ENV_IDS = {"highway": "highway-fast-v0", "merge": "merge-v1", "exit": "exit-v0", "intersection": "intersection-v2",
           "roundabout": "roundabout-v1", "two-way": "two-way-v0", "u-turn": "u-turn-v1"}
WARMUP_MAX_S = {"highway": 4.0, "merge": 5.0, "exit": 5.0, "intersection": 6.0, "roundabout": 8.0,
                "two-way": 4.0, "u-turn": 5.0}
"""Random extra warm-up: long where it matters (turns happen late at junctions), short on open roads."""
_IDM_CONSTANTS = ("ACC_MAX", "COMFORT_ACC_MAX", "COMFORT_ACC_MIN", "DISTANCE_WANTED", "TIME_WANTED", "DELTA",
                  "POLITENESS", "LANE_CHANGE_MIN_ACC_GAIN", "LANE_CHANGE_MAX_BRAKING_IMPOSED", "LANE_CHANGE_DELAY")
_IDM_DEFAULTS = {name: getattr(IDMVehicle, name) for name in _IDM_CONSTANTS}  # snapshot before any env runs


class SceneDropped(Exception):
    """The expert crashed (or the scene is unusable); the reason is the message."""


class SmoothIDM(IDMVehicle):
    """IDM/MOBIL expert with slow, comfortable lane changes (p95 lateral acceleration ~3 m/s^2).

    The KP_* gains are class attributes derived from TAU_* at class creation, so both are set here.
    Longitudinal constants are set explicitly so the intersection env's mutation of IDMVehicle's
    constants cannot leak into the expert.
    """

    TAU_HEADING = 0.5
    TAU_LATERAL = 1.5
    TAU_PURSUIT = 0.5 * TAU_HEADING
    KP_HEADING = 1 / TAU_HEADING
    KP_LATERAL = 1 / TAU_LATERAL
    ACC_MAX = 6.0
    COMFORT_ACC_MAX = 2.0
    COMFORT_ACC_MIN = -3.0
    DISTANCE_WANTED = 10.0
    TIME_WANTED = 1.5
    DELTA = 4.0
    JERK_MAX_MPS3 = 4.0
    """The IDM acceleration is rate-limited to this jerk (IDM alone jumps by several m/s^2 in one frame when
    a leader appears or a junction must be yielded), and braking stops at zero speed (no reversing)."""

    def act(self, action=None) -> None:
        previous = getattr(self, "_last_acceleration_mps2", None)
        super().act(action)
        if self.crashed or not self.action:
            return
        wanted = float(self.action["acceleration"])
        if previous is not None:
            step = self.JERK_MAX_MPS3 / SIM_HZ
            wanted = previous + float(np.clip(wanted - previous, -step, step))
        wanted = max(wanted, -max(float(self.speed), 0.0) * SIM_HZ)  # brake to a stop, never into reverse
        self.action["acceleration"] = wanted
        self._last_acceleration_mps2 = wanted


EGO_COLOR = (50, 200, 0)


@dataclass(frozen=True)
class SceneRequest:
    """Everything that determines one scene: the scenario and the env seed (itself from split/seed/index)."""

    scene_id: str
    split: str
    scenario: str
    env_seed: int
    camera: camera_mod.CameraModel


def choose_scenario(rng: np.random.Generator) -> str:
    names = list(SCENARIO_WEIGHTS)
    weights = np.array([SCENARIO_WEIGHTS[n] for n in names])
    return names[int(rng.choice(len(names), p=weights / weights.sum()))]


class SceneSimulator:
    """Holds one highway-env instance per scenario for a process; `generate` is deterministic per request."""

    def __init__(self) -> None:
        self._envs: dict[str, gym.Env] = {}

    def _env(self, scenario: str):
        if scenario not in self._envs:
            config = {"observation": {"type": "Kinematics"}, "simulation_frequency": SIM_HZ,
                      "policy_frequency": POLICY_HZ, "duration": 10000, "offscreen_rendering": True}
            if scenario == "intersection":
                config["destination"] = None
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                self._envs[scenario] = gym.make(ENV_IDS[scenario], config=config)
        return self._envs[scenario].unwrapped

    def generate(self, request: SceneRequest) -> Scene:
        """Simulate and convert one scene. Raises SceneDropped if the expert crashes."""
        if request.scenario not in SCENARIOS:
            raise ValueError(f"unknown scenario '{request.scenario}' (choose from {', '.join(SCENARIOS)})")
        rng = np.random.default_rng(request.env_seed)
        env = self._env(request.scenario)
        for name, value in _IDM_DEFAULTS.items():
            setattr(IDMVehicle, name, value)
        variety = _configure_variety(env, request.scenario, rng)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            env.reset(seed=int(request.env_seed % (2**32)))
        ego = _install_expert(env, request.scenario, rng)
        if request.scenario in ("highway", "exit"):
            env.road.vehicles = [v for v in env.road.vehicles if v is ego
                                 or -80.0 < (v.position[0] - ego.position[0]) < 200.0]  # both roads run along +x
        warmup_steps = int(rng.integers(0, int(WARMUP_MAX_S[request.scenario] * POLICY_HZ) + 1))
        log = _run(env, ego, warmup_steps)
        scene = _to_scene(env, ego, log, request, variety, warmup_steps)
        return scene


def _configure_variety(env, scenario: str, rng: np.random.Generator) -> dict:
    """Random traffic parameters applied to the env config before reset; returned for the metadata."""
    variety: dict = {}
    if scenario in ("highway", "exit"):
        variety["vehicles_count"] = int(rng.integers(8, 18))
        variety["vehicles_density"] = float(rng.uniform(0.7, 1.6))
        variety["lanes_count"] = int(rng.integers(2, 5))
    if scenario == "intersection":
        variety["spawn_probability"] = float(rng.uniform(0.2, 0.6))
        variety["initial_vehicle_count"] = int(rng.integers(5, 11))
    env.config.update(variety)
    return variety


def _install_expert(env, scenario: str, rng: np.random.Generator) -> SmoothIDM:
    """Replace the RL ego by a SmoothIDM expert on the same route and neutralise the RL hooks."""
    old = env.vehicle
    ego = SmoothIDM.create_from(old)
    ego.color = EGO_COLOR
    if scenario == "roundabout":
        ego.plan_route_to(str(rng.choice(["exs", "nxs", "wxs"])))
    elif scenario == "exit" and rng.uniform() < 0.5:
        ego.plan_route_to("exit")
    if scenario == "two-way":
        # MOBIL cannot see oncoming cars in lane a->b 0 (they drive b->a 0, drawn on top), so it would move
        # there at once and stay against traffic: the expert keeps its right lane.
        ego.enable_lane_change = False
    if scenario == "intersection":
        ego.speed = float(rng.uniform(4.0, 8.0))
        ego.target_speed = 6.0
    else:
        ego.speed = float(old.speed * rng.uniform(0.75, 1.05))
        ego.target_speed = float(old.speed * rng.uniform(0.8, 1.15))
    index = env.road.vehicles.index(old)
    env.road.vehicles[index] = ego
    env.controlled_vehicles[0] = ego
    env.observation_type.observe = lambda: None  # the pandas-based observation costs ~30 % and is unused
    env._reward = lambda action: 0.0
    env._rewards = lambda action: {}
    env._info = lambda obs, action: {}
    env._is_terminated = lambda: False
    env._is_truncated = lambda: False
    return ego


def _snapshot(env) -> dict:
    return {v: (float(v.position[0]), float(v.position[1]), float(v.heading), float(v.speed), float(v.LENGTH),
                float(v.WIDTH), bool(v.crashed)) for v in env.road.vehicles}


def _run(env, ego, warmup_steps: int) -> list[dict]:
    """Warm up, then log every vehicle at every physics frame from t = -2.0 s to t = +4.0 s (61 frames)."""
    for _ in range(warmup_steps):
        env.step(None)
        if ego.crashed:
            raise SceneDropped("expert crashed during warm-up")
    log: list[dict] = []
    road_step = env.road.step

    def step_and_log(dt: float) -> None:
        road_step(dt)
        log.append(_snapshot(env))

    env.road.step = step_and_log
    try:
        log.append(_snapshot(env))
        for _ in range(HISTORY_FRAMES + FUTURE_POSES):
            env.step(None)
            if ego.crashed:
                raise SceneDropped("expert crashed")
            if ego not in env.road.vehicles:
                raise SceneDropped("expert left the simulation")
    finally:
        env.road.step = road_step
    expected = HISTORY_LOG_FRAMES + FUTURE_FRAMES + 1
    if len(log) != expected:
        raise RuntimeError(f"logged {len(log)} frames, expected {expected}")
    return log


def _to_scene(env, ego, log: list[dict], request: SceneRequest, variety: dict, warmup_steps: int) -> Scene:
    t0 = HISTORY_LOG_FRAMES
    ego_raw = np.array([frame[ego][:4] for frame in log])  # [61, 4] hw centre x, y, heading, speed
    ego_world = center_to_rear_axle(highway_to_right_handed(ego_raw[:, :3]), REAR_AXLE_TO_CENTER_M)
    origin = ego_world[t0]
    ego_local = global_to_local(ego_world, origin)
    velocity_world = highway_vectors_to_right_handed(
        ego_raw[:, 3:4] * np.stack([np.cos(ego_raw[:, 2]), np.sin(ego_raw[:, 2])], axis=-1))
    velocity_local = rotate_vectors(velocity_world, origin[2])
    accel_local = np.zeros_like(velocity_local)
    accel_local[1:] = np.diff(velocity_local, axis=0) * SIM_HZ
    rows = np.arange(HISTORY_FRAMES) * FRAMES_PER_STEP + FRAMES_PER_STEP  # 5, 10, 15, 20
    ego_history = np.concatenate([ego_local[rows], velocity_local[rows], accel_local[rows]], axis=1)
    ego_history[-1, :3] = 0.0
    expert_states = ego_local[t0:]
    expert_trajectory = expert_states[FRAMES_PER_STEP::FRAMES_PER_STEP]

    agents = _agents(log[t0:], ego, origin)
    lanes = _lanes(env, ego, origin, request.scenario)
    command = _command(env, ego, origin)
    net_config = env.road.network.to_config() if hasattr(env.road.network, "to_config") else None
    meta = {"env_id": ENV_IDS[request.scenario], "command_name": COMMANDS[int(np.argmax(command))],
            "warmup_s": warmup_steps / POLICY_HZ, "variety": variety, "ego_length_m": float(ego.LENGTH),
            "ego_width_m": float(ego.WIDTH), "rear_axle_to_center_m": REAR_AXLE_TO_CENTER_M,
            "eval_hz": EVAL_HZ, "env_seed": int(request.env_seed),
            "origin_world": [float(v) for v in origin], "origin_frame": "right-handed (x, -y, -heading) of highway-env",
            "highway_env_version": highway_env.__version__ if hasattr(highway_env, "__version__") else "1.12.1",
            "numpy_version": np.__version__, "camera": {"width": request.camera.width, "height": request.camera.height,
                                                      "hfov_deg": request.camera.hfov_deg},
            "road_network": net_config}
    scene = Scene(scene_id=request.scene_id, seed=int(request.env_seed), scenario=request.scenario,
                  split=request.split, ego_history=ego_history.astype(np.float32),
                  command=command, expert_trajectory=expert_trajectory.astype(np.float32),
                  expert_states=expert_states.astype(np.float32), **agents, **lanes,
                  camera=np.zeros((request.camera.height, request.camera.width, 3), np.uint8),
                  future_camera=np.zeros((FUTURE_POSES, request.camera.height, request.camera.width, 3), np.uint8),
                  camera_intrinsics=request.camera.intrinsics(), camera_to_ego=request.camera.camera_to_ego(),
                  meta=meta)
    render_scene_cameras(scene)
    return scene


def render_scene_cameras(scene: Scene) -> None:
    """Fill scene.camera (t = 0) and scene.future_camera (t = 0.5 ... 4 s along the expert) in place."""
    rasters = build_road_rasters(scene)
    scene._cache["road_rasters"] = rasters
    height, width = scene.camera.shape[:2]
    for k in range(FUTURE_POSES + 1):
        state = k * FRAMES_PER_STEP
        pose = np.zeros(3) if k == 0 else scene.expert_states[state].astype(np.float64)
        valid = scene.agent_valid[:, state]
        image = camera_mod.render_frame(rasters, pose, scene.agent_poses[valid, state].astype(np.float64),
                                        scene.agent_size[valid], scene.camera_intrinsics, scene.camera_to_ego,
                                        width, height)
        if k == 0:
            scene.camera[...] = image
        else:
            scene.future_camera[k - 1] = image


def _agents(future_log: list[dict], ego, origin: np.ndarray) -> dict:
    """Other vehicles over the 41 future states, kept if within AGENT_KEEP_RADIUS_M of the ego at any time."""
    vehicles = []
    for frame in future_log:
        for v in frame:
            if v is not ego and v not in vehicles:
                vehicles.append(v)
    ego_xy = np.array([[frame[ego][0], frame[ego][1]] for frame in future_log])
    poses, sizes, valid, speeds = [], [], [], []
    for v in vehicles:
        raw = np.zeros((EVAL_STATES, 4))
        present = np.zeros(EVAL_STATES, bool)
        for i, frame in enumerate(future_log):
            if v in frame:
                raw[i] = frame[v][:4]
                present[i] = True
        distance = np.linalg.norm(raw[:, :2] - ego_xy, axis=1)
        if not np.any(present & (distance < AGENT_KEEP_RADIUS_M)):
            continue
        local = global_to_local(highway_to_right_handed(raw[:, :3]), origin)
        local[~present] = 0.0
        poses.append(local)
        speeds.append(np.where(present, raw[:, 3], 0.0))
        valid.append(present)
        sizes.append([float(v.LENGTH), float(v.WIDTH)])
    count = len(poses)
    return {"agent_poses": np.array(poses, np.float32).reshape(count, EVAL_STATES, 3),
            "agent_size": np.array(sizes, np.float32).reshape(count, 2),
            "agent_valid": np.array(valid, bool).reshape(count, EVAL_STATES),
            "agent_speed_mps": np.array(speeds, np.float32).reshape(count, EVAL_STATES)}


def _lanes(env, ego, origin: np.ndarray, scenario: str) -> dict:
    """Lane centreline samples inside the raster extent, split into contiguous strips."""
    from scenes.roadmap import X_MAX_M, X_MIN_M, Y_MAX_M, Y_MIN_M

    route_edges = {(a, b) for a, b, _ in (ego.route or [])}
    points, headings, halves, s_values, strip_ids, line_types, direction_valid, on_route = [], [], [], [], [], [], [], []
    ego_hw = ego.position
    for start, targets in env.road.network.graph.items():
        for end, lanes in targets.items():
            for lane_id, lane in enumerate(lanes):
                if isinstance(lane, StraightLane):
                    s_ego = float(lane.local_coordinates(ego_hw)[0])
                    lo, hi = max(0.0, s_ego - 300.0), min(lane.length, s_ego + 300.0)
                    step = 2.0
                else:
                    lo, hi, step = 0.0, lane.length, 1.0
                if hi <= lo:
                    continue
                s = np.unique(np.concatenate([np.arange(lo, hi, step), [hi]]))
                xy_hw = np.array([lane.position(si, 0.0) for si in s])
                heading_hw = np.array([lane.heading_at(si) for si in s])
                width = np.array([lane.width_at(si) for si in s])
                local = global_to_local(highway_to_right_handed(np.column_stack([xy_hw, heading_hw])), origin)
                inside = ((local[:, 0] > X_MIN_M - LANE_CROP_MARGIN_M) & (local[:, 0] < X_MAX_M + LANE_CROP_MARGIN_M)
                          & (local[:, 1] > Y_MIN_M - LANE_CROP_MARGIN_M) & (local[:, 1] < Y_MAX_M + LANE_CROP_MARGIN_M))
                edges = np.flatnonzero(np.diff(np.concatenate([[0], inside.astype(np.int8), [0]])))
                for a, b in zip(edges[::2], edges[1::2]):
                    if b - a < 2:
                        continue
                    strip = len(line_types)
                    points.append(local[a:b, :2])
                    headings.append(local[a:b, 2])
                    halves.append(width[a:b] / 2.0)
                    s_values.append(s[a:b])
                    strip_ids.append(np.full(b - a, strip))
                    line_types.append([int(lane.line_types[0]), int(lane.line_types[1])])  # hw left = -lat
                    # two-way: the left lane a->b is the oncoming lane b->a, drawn twice; its legal direction is b->a.
                    direction_valid.append(not (scenario == "two-way" and (start, end, lane_id) == ("a", "b", 0)))
                    on_route.append((start, end) in route_edges)
    if not points:
        raise SceneDropped("no lane inside the map extent")
    return {"lane_points": np.concatenate(points).astype(np.float32),
            "lane_heading_rad": np.concatenate(headings).astype(np.float32),
            "lane_half_width_m": np.concatenate(halves).astype(np.float32),
            "lane_s_m": np.concatenate(s_values).astype(np.float32),
            "lane_strip": np.concatenate(strip_ids).astype(np.int32),
            "strip_line_types": np.array(line_types, np.int8).reshape(-1, 2),
            "strip_direction_valid": np.array(direction_valid, bool),
            "strip_on_route": np.array(on_route, bool)}


def _command(env, ego, origin: np.ndarray) -> np.ndarray:
    """NAVSIM one-hot from the route: heading change to the end of the route's last lane.

    |change| < 0.5 rad -> straight; > 2.5 rad (u-turn) -> left or right by the side the end lies on;
    otherwise the sign (CCW positive) gives left or right. No usable route -> unknown.
    """
    command = np.zeros(len(COMMANDS), np.float32)
    try:
        route = ego.route or [ego.lane_index]
        last = route[-1]
        lane = env.road.network.get_lane((last[0], last[1], last[2] if last[2] is not None else 0))
        end_hw = np.array([*lane.position(lane.length, 0.0), lane.heading_at(lane.length)])
    except (KeyError, IndexError, TypeError):
        command[3] = 1.0
        return command
    end = global_to_local(highway_to_right_handed(end_hw), origin)
    change = float(wrap_angle(end[2]))
    if abs(change) < 0.5:
        name = "straight"
    elif abs(change) > 2.5:
        name = "left" if end[1] > 0 else "right"
    else:
        name = "left" if change > 0 else "right"
    command[COMMANDS.index(name)] = 1.0
    return command
