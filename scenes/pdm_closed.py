"""A PDM-Closed-style reference planner on a scene's lanes: NAVSIM's EP reference.

NAVSIM normalises ego progress by the progress of PDM-Closed's trajectory, cached per scene in the metric
cache (navsim/planning/metric_caching/metric_cache_processor.py v1.1 L48-61, L216-219). This module builds
the same kind of planner on the scene's route centreline (scenes/lanes.py):

* proposals: the centreline and its lateral offsets -1 m, +1 m (L59 `lateral_offsets=[-1.0, 1.0]` next to
  the centreline), times IDM target speeds 0.2, 0.4, ... 1.0 x the speed limit (L52
  `speed_limit_fraction`), 15 proposals;
* longitudinal control: IDM with min gap 1.0 m, headway 1.5 s, a_max 1.5 m/s^2, b 3.0 m/s^2 (L53-57),
  exponent 4 (nuPlan's IDM default), against the nearest track ahead within 1.5 m of the proposal's
  path; tracks are forecast at constant velocity from t = 0, as PDM-Closed's observation does
  (pdm_observation.py v1.1 L166-174), not read from the log;
* lateral: the ego's current offset from the path decays to 0 over 2 s (smoothstep), standing in for the
  LQR tracker;
* selection: every proposal is scored with the project's PDMS rules among the proposals (EP normalised by
  the best of them, as PDM-Closed's internal scorer does) and the best one is kept (ties: first).

The speed limit is the largest `speed_limit` of the scene's road network (highway-env lanes carry one),
else PDM-Closed's fallback 15 m/s (L53 `fallback_target_velocity`). No emergency-brake fallback.
"""
from __future__ import annotations

import numpy as np

from scenes.frames import wrap_angle
from scenes.lanes import lane_map, project
from scenes.scene import FUTURE_POSES, POSE_INTERVAL_S, Scene

SPEED_FRACTIONS = (0.2, 0.4, 0.6, 0.8, 1.0)
LATERAL_OFFSETS_M = (-1.0, 0.0, 1.0)
FALLBACK_SPEED_MPS = 15.0
MIN_GAP_M, HEADWAY_S, ACCEL_MAX, DECEL_MAX, IDM_EXPONENT = 1.0, 1.5, 1.5, 3.0, 4.0
LEAD_CORRIDOR_M = 1.5
LATERAL_SETTLE_S = 2.0
DT_S = 0.1
STEPS = int(round(FUTURE_POSES * POSE_INTERVAL_S / DT_S))


def speed_limit(scene: Scene) -> float:
    limits = []
    for targets in (scene.meta.get("road_network") or {}).values():
        for lanes in targets.values():
            for lane in lanes:
                value = (lane.get("config") or {}).get("speed_limit")
                if isinstance(value, (int, float)) and value > 0:
                    limits.append(float(value))
    return max(limits) if limits else FALLBACK_SPEED_MPS


def proposals(scene: Scene) -> np.ndarray:
    """The 15 PDM-Closed proposals float64 [15, 8, 3] (rear-axle poses, ego frame)."""
    path = lane_map(scene).centreline
    seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    path_heading = np.arctan2(np.diff(path[:, 1]), np.diff(path[:, 0]))
    s0, _ = project(path, np.zeros((1, 2)))
    s0 = float(s0[0])
    k0 = min(int(np.searchsorted(arc, s0, side="right")) - 1, len(path_heading) - 1)
    normal0 = np.array([-np.sin(path_heading[k0]), np.cos(path_heading[k0])])
    origin_on_path = _point_at(path, arc, s0)
    offset0 = float(np.dot(-origin_on_path, normal0))  # the ego's signed offset from the path (left +)
    v0 = float(np.linalg.norm(scene.ego_velocity_mps))
    lead_s, lead_v, lead_lat = _tracks_along(scene, path, arc, path_heading)  # [A, STEPS + 1] each
    limit = speed_limit(scene)
    out = []
    for offset in LATERAL_OFFSETS_M:
        for fraction in SPEED_FRACTIONS:
            s = _idm(s0, v0, fraction * limit, lead_s, lead_v, lead_lat, offset)
            times = np.arange(1, FUTURE_POSES + 1) * POSE_INTERVAL_S
            idx = np.round(times / DT_S).astype(int)
            blend = np.clip(times / LATERAL_SETTLE_S, 0.0, 1.0)
            smooth = blend * blend * (3 - 2 * blend)
            lateral = offset0 + (offset - offset0) * smooth
            poses = []
            for si, li in zip(s[idx], lateral):
                k = min(max(int(np.searchsorted(arc, si, side="right")) - 1, 0), len(path_heading) - 1)
                h = path_heading[k]
                xy = _point_at(path, arc, si) + li * np.array([-np.sin(h), np.cos(h)])
                poses.append([xy[0], xy[1], h])
            poses = np.array(poses)
            poses[:, 2] = np.unwrap(np.concatenate([[0.0], wrap_angle(poses[:, 2])]))[1:]
            out.append(poses)
    return np.array(out)


def pdm_closed_trajectory(scene: Scene) -> np.ndarray:
    """The best proposal [8, 3] under the project's PDMS rules among the proposals."""
    from scenes.evaluator import PDMS_WEIGHTS, PROGRESS_THRESHOLD_M, raw_metrics

    candidates = proposals(scene)
    raw = raw_metrics(scene, candidates)
    multiplier = raw["nc"] * raw["dac"]
    masked = raw["progress"] * multiplier
    best = masked.max()
    ep = masked / best if best > PROGRESS_THRESHOLD_M else np.where(multiplier == 0, 0.0, 1.0)
    w = PDMS_WEIGHTS
    score = multiplier * (w["ep"] * ep + w["ttc"] * raw["ttc_v1"] + w["comfort"] * raw["comfort"]) / sum(w.values())
    return candidates[int(np.argmax(score))]


def _point_at(path, arc, s):
    s = float(np.clip(s, arc[0], arc[-1]))
    return np.array([np.interp(s, arc, path[:, 0]), np.interp(s, arc, path[:, 1])])


def _tracks_along(scene, path, arc, path_heading):
    """Constant-velocity forecasts of the tracks seen at t = 0, as (arc length, speed along the path,
    lateral offset) [A, STEPS + 1]."""
    valid0 = np.asarray(scene.agent_valid[:, 0], bool)
    poses = scene.agent_poses[valid0, 0].astype(np.float64)
    speed = scene.agent_speed_mps[valid0, 0].astype(np.float64)
    if len(poses) == 0:
        empty = np.zeros((0, STEPS + 1))
        return empty, empty, empty
    times = np.arange(STEPS + 1) * DT_S
    xy = poses[:, None, :2] + (speed[:, None, None] * times[None, :, None]
                               * np.stack([np.cos(poses[:, 2]), np.sin(poses[:, 2])], -1)[:, None])
    s, dist = project(path, xy.reshape(-1, 2))
    k = np.clip(np.searchsorted(arc, s, side="right") - 1, 0, len(path_heading) - 1)
    h = path_heading[k]
    rel = xy.reshape(-1, 2) - np.stack([np.interp(s, arc, path[:, 0]), np.interp(s, arc, path[:, 1])], -1)
    lateral = -np.sin(h) * rel[:, 0] + np.cos(h) * rel[:, 1]
    along_speed = np.repeat(speed, STEPS + 1) * np.cos(wrap_angle(np.repeat(poses[:, 2], STEPS + 1) - h))
    shape = (len(poses), STEPS + 1)
    return s.reshape(shape), along_speed.reshape(shape), lateral.reshape(shape)


def _idm(s0, v0, target, lead_s, lead_v, lead_lat, offset) -> np.ndarray:
    """Arc length of the ego's rear axle [STEPS + 1] under IDM at 10 Hz."""
    s = np.zeros(STEPS + 1)
    s[0], v = s0, v0
    front = 5.0  # rear axle to a point ~1 m ahead of the bumper (rear axle -> centre 1.5 m + half length)
    target = max(target, 0.1)
    for i in range(STEPS):
        gap, dv = np.inf, 0.0
        if lead_s.size:
            ahead = (np.abs(lead_lat[:, i] - offset) < LEAD_CORRIDOR_M + 1.0) & (lead_s[:, i] > s[i])
            if ahead.any():
                j = np.flatnonzero(ahead)[np.argmin(lead_s[ahead, i])]
                gap = max(lead_s[j, i] - s[i] - front - 2.5, 0.01)
                dv = v - lead_v[j, i]
        desired = MIN_GAP_M + max(0.0, v * HEADWAY_S + v * dv / (2 * np.sqrt(ACCEL_MAX * DECEL_MAX)))
        accel = ACCEL_MAX * (1 - (v / target) ** IDM_EXPONENT - (desired / gap) ** 2 if np.isfinite(gap)
                             else 1 - (v / target) ** IDM_EXPONENT)
        accel = max(accel, -DECEL_MAX * 3)
        v = max(v + accel * DT_S, 0.0)
        s[i + 1] = s[i] + v * DT_S
    return s
