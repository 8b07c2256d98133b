"""NAVSIM v1.1-style PDM evaluator on a Scene, vectorised over the candidates of one scene.

`evaluate(scene, trajectories [N, 8, 3]) -> {NAVSIM CSV column: float64 [N]}` and
`components(result) -> float32 [N, 6]` in the project order nc, dac, ddc, ttc, ep, comf.

Rules as implemented (the approximations are listed in scenes/README.md):
- rollout: scenes.rollout (exact tracking of a C1 interpolation at 10 Hz, 41 states t = 0 ... 4 s);
- NC: oriented-box overlap (SAT) of the ego box with every logged agent at every state. Agents already
  overlapping the ego at t = 0 are ignored; only the first contact with an agent is classified. A collision
  counts (NC = 0) unless the ego is stopped
  (< 0.05 m/s) or the agent hits the ego from behind; a lateral hit counts only while the ego straddles
  lanes or leaves the drivable area; a hit on a stopped agent always counts;
- DAC: every ego corner at every state inside the drivable raster (lanes widened by 1 m);
- DDC: distance driven with the box centre outside every lane heading within ~90 deg of the ego heading,
  maximum over 1 s windows: < 2 m -> 1, < 6 m -> 0.5, else 0 (weight 0 in the score, as in v1.1);
- TTC: at each state the ego box is moved forward at constant velocity by 0, 0.3, 0.6, 0.9 s and tested
  against the agents at that later time; a hit on an agent ahead of the ego centre gives TTC = 0
  (states with ego speed < 5e-3 m/s are skipped);
- EP: progress of the centre along the expert's path (extended straight 200 m at both ends), relative to
  the expert's own progress: EP = p*m / max(p*m, p_ref*m_ref) with m = NC*DAC; EP = 1 when that maximum
  is <= 5 m (0 where m = 0). The reference is the scene's expert, not PDM-Closed;
- comfort: nuPlan bounds on the 10 Hz states;
- score = NC * DAC * (5 TTC + 5 EP + 2 C) / 12.
"""
from __future__ import annotations

import numpy as np

from scenes.frames import box_corners, rear_axle_to_center
from scenes.roadmap import road_rasters
from scenes.rollout import DT_S, derivative, rollout_states
from scenes.scene import EVAL_STATES, FUTURE_POSES, Scene

COLUMNS = ("no_at_fault_collisions", "drivable_area_compliance", "ego_progress", "time_to_collision_within_bound",
           "comfort", "driving_direction_compliance", "score")
COMPONENT_COLUMNS = ("no_at_fault_collisions", "drivable_area_compliance", "driving_direction_compliance",
                     "time_to_collision_within_bound", "ego_progress", "comfort")
"""Project order nc, dac, ddc, ttc, ep, comf (models.config.COMPONENTS)."""

STOPPED_SPEED_MPS = 5e-2
TTC_STOPPED_SPEED_MPS = 5e-3
TTC_HORIZONS_S = (0.0, 0.3, 0.6, 0.9)
PROGRESS_THRESHOLD_M = 5.0
DDC_WINDOW_S = 1.0
DDC_FULL_M, DDC_HALF_M = 2.0, 6.0
COMFORT_BOUNDS = {"lon_acc_min": -4.05, "lon_acc_max": 2.40, "lat_acc": 4.89, "jerk": 8.37, "lon_jerk": 4.13,
                  "yaw_rate": 0.95, "yaw_acc": 1.93}
PATH_EXTENSION_M = 200.0


def evaluate(scene: Scene, trajectories: np.ndarray) -> dict[str, np.ndarray]:
    """Score candidate trajectories float32 [N, 8, 3] (ego frame) -> dict of float64 [N] per COLUMNS."""
    trajectories = np.asarray(trajectories)
    if trajectories.ndim != 3 or trajectories.shape[1:] != (FUTURE_POSES, 3):
        raise ValueError(f"trajectories must be [N, {FUTURE_POSES}, 3], got {list(trajectories.shape)}")
    if not np.all(np.isfinite(trajectories)):
        raise ValueError("trajectories contain non-finite values")
    if "expert_reference" not in scene._cache:  # the EP reference: the expert's masked progress, once per scene
        expert = _raw_metrics(scene, scene.expert_trajectory[None].astype(np.float64))
        scene._cache["expert_reference"] = float(expert["progress"][0] * expert["nc"][0] * expert["dac"][0])
    reference = scene._cache["expert_reference"]
    raw = _raw_metrics(scene, trajectories.astype(np.float64))
    nc, dac = raw["nc"], raw["dac"]
    multiplier = nc * dac
    masked = raw["progress"] * multiplier
    best = np.maximum(masked, reference)
    ep = np.where(best > PROGRESS_THRESHOLD_M, masked / np.maximum(best, 1e-9), 1.0)
    ep = np.where(multiplier == 0, 0.0, ep)
    score = multiplier * (5 * raw["ttc"] + 5 * ep + 2 * raw["comfort"]) / 12.0
    values = {"no_at_fault_collisions": nc, "drivable_area_compliance": dac, "ego_progress": ep,
              "time_to_collision_within_bound": raw["ttc"], "comfort": raw["comfort"],
              "driving_direction_compliance": raw["ddc"], "score": score}
    return {name: np.asarray(values[name], np.float64) for name in COLUMNS}


def _raw_metrics(scene: Scene, proposals: np.ndarray) -> dict[str, np.ndarray]:
    """Per-proposal nc, dac, ttc, ddc, comfort (float64 [P]) and raw progress_m."""
    states = rollout_states(proposals, scene.ego_velocity_mps)  # [P, 41, 3] rear axle
    centres = rear_axle_to_center(states, scene.rear_axle_to_center_m)
    corners = box_corners(centres, scene.ego_length_m, scene.ego_width_m)  # [P, 41, 4, 2]
    velocity = derivative(centres[..., :2], 1)  # [P, 41, 2]
    speed = np.linalg.norm(velocity, axis=-1)
    rasters = road_rasters(scene)
    corner_ok = rasters.is_drivable(corners)  # [P, 41, 4]
    return {"dac": corner_ok.all(axis=(1, 2)).astype(np.float64),
            "nc": _no_at_fault_collisions(scene, centres, corners, speed, corner_ok.all(axis=2)),
            "ttc": _time_to_collision(scene, centres, speed), "ddc": _driving_direction(rasters, centres),
            "comfort": _comfort(states), "progress": _progress(scene, centres)}


def components(result: dict[str, np.ndarray]) -> np.ndarray:
    """float32 [N, 6] in the order nc, dac, ddc, ttc, ep, comf from an `evaluate` result."""
    missing = [name for name in COMPONENT_COLUMNS if name not in result]
    if missing:
        raise KeyError(f"evaluator result lacks {', '.join(missing)}")
    return np.stack([np.asarray(result[name], np.float64) for name in COMPONENT_COLUMNS], axis=-1).astype(np.float32)


# ---------------------------------------------------------------------------------------------------------

def _boxes_overlap(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Separating-axis test for oriented boxes: corners a, b [K, 4, 2] -> bool [K]."""
    def edge_normals(c):
        e1, e2 = c[:, 1] - c[:, 0], c[:, 2] - c[:, 1]
        return np.stack([-e1[:, 1], -e2[:, 1]], axis=1), np.stack([e1[:, 0], e2[:, 0]], axis=1)  # [K, 2] each
    nax, nay = edge_normals(a)
    nbx, nby = edge_normals(b)
    axis_x = np.concatenate([nax, nbx], axis=1)[:, :, None]  # [K, 4, 1]
    axis_y = np.concatenate([nay, nby], axis=1)[:, :, None]
    pa = axis_x * a[:, None, :, 0] + axis_y * a[:, None, :, 1]  # [K, 4 axes, 4 corners]
    pb = axis_x * b[:, None, :, 0] + axis_y * b[:, None, :, 1]
    separated = (pa.max(-1) < pb.min(-1)) | (pb.max(-1) < pa.min(-1))
    return ~separated.any(-1)


def _pairwise_overlaps(ego_centres, ego_corners, agent_poses, agent_corners, agent_valid, reach):
    """Candidate (p, t, a) triples that overlap: ego [P, T, ...] vs agents [A, T, ...] -> index arrays."""
    diff = ego_centres[:, :, None, :2] - agent_poses[None, :, :, :2].transpose(0, 2, 1, 3)  # [P, T, A, 2]
    near = (np.einsum("ptad,ptad->pta", diff, diff) < reach[None, None, :] ** 2) & agent_valid.T[None]
    p, t, a = np.nonzero(near)
    if p.size == 0:
        return p, t, a
    hit = _boxes_overlap(ego_corners[p, t], agent_corners[a, t])
    return p[hit], t[hit], a[hit]


def _agent_geometry(scene: Scene):
    poses = scene.agent_poses.astype(np.float64)  # [A, 41, 3]
    corners = box_corners(poses, scene.agent_size[:, 0:1].astype(np.float64), scene.agent_size[:, 1:2].astype(np.float64))
    ego_diag = np.hypot(scene.ego_length_m, scene.ego_width_m) / 2
    reach = ego_diag + np.hypot(scene.agent_size[:, 0], scene.agent_size[:, 1]).astype(np.float64) / 2 + 0.1
    # Agents overlapping the ego at t = 0 are ignored, as NAVSIM ignores tracks colliding at the start.
    ego0 = box_corners(np.array([[scene.rear_axle_to_center_m, 0.0, 0.0]]), scene.ego_length_m, scene.ego_width_m)
    at_start = _boxes_overlap(np.repeat(ego0, len(corners), axis=0), corners[:, 0]) & scene.agent_valid[:, 0]
    valid = scene.agent_valid & ~at_start[:, None]
    return poses, corners, valid, reach


def _no_at_fault_collisions(scene, centres, corners, speed, corners_drivable) -> np.ndarray:
    p_count = centres.shape[0]
    nc = np.ones(p_count)
    if scene.num_agents == 0:
        return nc
    poses, agent_corners, valid, reach = _agent_geometry(scene)
    p, t, a = _pairwise_overlaps(centres, corners, poses, agent_corners, valid, reach)
    if p.size == 0:
        return nc
    # Only the first contact with each agent is classified, as NAVSIM skips tracks already collided with
    # (a logged agent that rear-ends the ego drives on through it, which must not turn into a front hit).
    order = np.lexsort((t, a, p))
    p, t, a = p[order], t[order], a[order]
    first = np.concatenate([[True], (p[1:] != p[:-1]) | (a[1:] != a[:-1])])
    p, t, a = p[first], t[first], a[first]
    ego = centres[p, t]
    rel = poses[a, t, :2] - ego[:, :2]
    c, s = np.cos(ego[:, 2]), np.sin(ego[:, 2])
    rel_x, rel_y = c * rel[:, 0] + s * rel[:, 1], -s * rel[:, 0] + c * rel[:, 1]
    ego_stopped = speed[p, t] < STOPPED_SPEED_MPS
    agent_stopped = scene.agent_speed_mps[a, t] < STOPPED_SPEED_MPS
    front = rel_x >= np.abs(rel_y)
    rear = -rel_x >= np.abs(rel_y)
    lateral = ~front & ~rear
    straddling = np.zeros(p.shape, bool)
    if lateral.any():  # NAVSIM: lateral hits are at fault while the ego is in multiple lanes or off-road
        straddling[lateral] = _straddles_lanes(scene, ego[lateral]) | ~corners_drivable[p[lateral], t[lateral]]
    at_fault = ~ego_stopped & (agent_stopped | front | (lateral & straddling))
    nc[np.unique(p[at_fault])] = 0.0
    return nc


def _time_to_collision(scene, centres, speed) -> np.ndarray:
    p_count, t_count = centres.shape[:2]
    ttc = np.ones(p_count)
    if scene.num_agents == 0:
        return ttc
    poses, agent_corners, valid, reach = _agent_geometry(scene)
    heading = centres[..., 2]
    direction = np.stack([np.cos(heading), np.sin(heading)], axis=-1)
    moving = speed >= TTC_STOPPED_SPEED_MPS
    for horizon in TTC_HORIZONS_S:
        shift = int(round(horizon / DT_S))
        later = np.minimum(np.arange(t_count) + shift, t_count - 1)
        projected = centres.copy()
        projected[..., :2] += direction * (speed * horizon)[..., None]
        proj_corners = box_corners(projected, scene.ego_length_m, scene.ego_width_m)
        p, t, a = _pairwise_overlaps(projected, proj_corners, poses[:, later], agent_corners[:, later],
                                     valid[:, later], reach)
        if p.size == 0:
            continue
        rel = poses[a, later[t], :2] - centres[p, t, :2]
        ahead = np.einsum("kd,kd->k", rel, direction[p, t]) > 0
        counted = ahead & moving[p, t]
        ttc[np.unique(p[counted])] = 0.0
    return ttc


def _driving_direction(rasters, centres) -> np.ndarray:
    ok = rasters.direction_ok(centres[..., :2], centres[..., 2])  # [P, 41]
    step = np.linalg.norm(np.diff(centres[..., :2], axis=1), axis=-1)  # [P, 40]
    against = step * ~ok[:, 1:]
    window = int(round(DDC_WINDOW_S / DT_S))
    cumulative = np.concatenate([np.zeros((against.shape[0], 1)), np.cumsum(against, axis=1)], axis=1)
    worst = (cumulative[:, window:] - cumulative[:, :-window]).max(axis=1)
    return np.where(worst < DDC_FULL_M, 1.0, np.where(worst < DDC_HALF_M, 0.5, 0.0))


def _comfort(states) -> np.ndarray:
    xy, heading = states[..., :2], np.unwrap(states[..., 2], axis=1)
    accel = derivative(xy, 2)
    direction = np.stack([np.cos(heading), np.sin(heading)], axis=-1)
    normal = np.stack([-np.sin(heading), np.cos(heading)], axis=-1)
    lon_acc = np.einsum("ptd,ptd->pt", accel, direction)
    lat_acc = np.einsum("ptd,ptd->pt", accel, normal)
    jerk = np.linalg.norm(derivative(accel, 1), axis=-1)
    lon_jerk = derivative(lon_acc, 1)
    yaw_rate = derivative(heading, 1)
    yaw_acc = derivative(heading, 2)
    b = COMFORT_BOUNDS
    ok = ((lon_acc >= b["lon_acc_min"]) & (lon_acc <= b["lon_acc_max"]) & (np.abs(lat_acc) <= b["lat_acc"])
          & (jerk <= b["jerk"]) & (np.abs(lon_jerk) <= b["lon_jerk"]) & (np.abs(yaw_rate) <= b["yaw_rate"])
          & (np.abs(yaw_acc) <= b["yaw_acc"]))
    return ok.all(axis=1).astype(np.float64)


def comfort_signals(states: np.ndarray) -> dict[str, np.ndarray]:
    """The comfort quantities [P, 41] of rollout states (for inspection and tests)."""
    xy, heading = states[..., :2], np.unwrap(states[..., 2], axis=1)
    accel = derivative(xy, 2)
    direction = np.stack([np.cos(heading), np.sin(heading)], axis=-1)
    normal = np.stack([-np.sin(heading), np.cos(heading)], axis=-1)
    lon_acc = np.einsum("ptd,ptd->pt", accel, direction)
    return {"lon_acc": lon_acc, "lat_acc": np.einsum("ptd,ptd->pt", accel, normal),
            "jerk": np.linalg.norm(derivative(accel, 1), axis=-1), "lon_jerk": derivative(lon_acc, 1),
            "yaw_rate": derivative(heading, 1), "yaw_acc": derivative(heading, 2)}


def _reference_path(scene: Scene) -> np.ndarray:
    """The expert's centre path [K, 2] with straight extensions at both ends (ego frame)."""
    path = rear_axle_to_center(scene.expert_states.astype(np.float64), scene.rear_axle_to_center_m)
    xy = path[:, :2]
    keep = np.concatenate([[True], np.linalg.norm(np.diff(xy, axis=0), axis=1) > 0.05])
    xy, heading = xy[keep], path[keep, 2]
    back = xy[0] - PATH_EXTENSION_M * np.array([np.cos(heading[0]), np.sin(heading[0])])
    front = xy[-1] + PATH_EXTENSION_M * np.array([np.cos(heading[-1]), np.sin(heading[-1])])
    return np.concatenate([back[None], xy, front[None]])


def _progress(scene: Scene, centres: np.ndarray) -> np.ndarray:
    if "reference_path" not in scene._cache:
        scene._cache["reference_path"] = _reference_path(scene)
    path = scene._cache["reference_path"]
    start = _project(path, centres[:, 0, :2])
    end = _project(path, centres[:, -1, :2])
    return np.maximum(end - start, 0.0)


def _project(path: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Arc length along polyline `path` [K, 2] of the closest point to each of `points` [P, 2]."""
    a, b = path[:-1], path[1:]
    seg = b - a
    length = np.linalg.norm(seg, axis=1)
    arc0 = np.concatenate([[0.0], np.cumsum(length)])[:-1]
    rel = points[:, None, :] - a[None]
    u = np.clip(np.einsum("pkd,kd->pk", rel, seg) / np.maximum(length**2, 1e-12), 0.0, 1.0)
    closest = a[None] + u[..., None] * seg[None]
    dist = np.linalg.norm(points[:, None, :] - closest, axis=-1)
    k = np.argmin(dist, axis=1)
    return arc0[k] + u[np.arange(len(points)), k] * length[k]


def _straddles_lanes(scene: Scene, centres: np.ndarray) -> np.ndarray:
    """For centre poses [K, 3]: True where the ego box reaches beyond the lane nearest to its centre."""
    if "lane_tree" not in scene._cache:
        scene._cache["lane_tree"] = (scene.lane_points.astype(np.float64), scene.lane_heading_rad.astype(np.float64),
                                     scene.lane_half_width_m.astype(np.float64))
    points, heading, half = scene._cache["lane_tree"]
    flat = centres.reshape(-1, 3)
    out = np.zeros(len(flat), bool)
    for start in range(0, len(flat), 2048):
        chunk = flat[start:start + 2048, :2]
        d2 = ((chunk[:, None, :] - points[None]) ** 2).sum(-1)
        k = np.argmin(d2, axis=1)
        rel = chunk - points[k]
        lateral = np.abs(-np.sin(heading[k]) * rel[:, 0] + np.cos(heading[k]) * rel[:, 1])
        out[start:start + 2048] = lateral + scene.ego_width_m / 2 > half[k] + 0.3
    return out.reshape(centres.shape[:-1])
