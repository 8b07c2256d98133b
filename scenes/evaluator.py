"""NAVSIM PDM score (v1.1) and extended PDM score (EPDMS, v2.2) on a Scene, vectorised over candidates.

`evaluate(scene, trajectories [N, 8, 3], metric="pdms"|"epdms") -> {NAVSIM CSV column: float64 [N]}`,
`evaluate_all(...)` gives both, `components(result)` float32 [N, 6] in the project order nc, dac, ddc,
ttc, ep, comf (from a PDMS result).

Each rule cites the NAVSIM line it follows (autonomousvision/navsim; "v1.1" = tag v1.1, "v2.2" = tag
v2.2; `scorer` = navsim/planning/simulation/planner/pdm_planner/scoring/pdm_scorer.py, `utils` =
.../scoring/pdm_scorer_utils.py, `idm utils` = nuplan-devkit
nuplan/planning/simulation/observation/idm/utils.py). What highway-env cannot supply, and the measured
effect of each substitute, is listed in scenes/README.md.

Candidates are scored each against the scene's cached reference (PDM-Closed by default, see
scenes/pdm_closed.py), as NAVSIM scores [pdm_closed, agent] together (navsim/evaluate/pdm_score.py v1.1
L107-117): EP is the only metric that couples them.
"""
from __future__ import annotations

import numpy as np

from scenes.comfort import is_comfortable
from scenes.frames import box_corners, rear_axle_to_center, wrap_angle
from scenes.lanes import lane_map, project
from scenes.roadmap import road_rasters
from scenes.rollout import DT_S, rollout_kinematics
from scenes.scene import EVAL_STATES, FUTURE_POSES, Scene

COLUMNS = ("no_at_fault_collisions", "drivable_area_compliance", "ego_progress", "time_to_collision_within_bound",
           "comfort", "driving_direction_compliance", "score")
"""NAVSIM v1.1 CSV score columns (navsim/common/dataclasses.py PDMResults v1.1)."""
EPDMS_COLUMNS = ("no_at_fault_collisions", "drivable_area_compliance", "driving_direction_compliance",
                 "traffic_light_compliance", "ego_progress", "time_to_collision_within_bound", "lane_keeping",
                 "history_comfort", "two_frame_extended_comfort", "score")
"""NAVSIM v2.2 one-stage CSV score columns (PDMResults v2.2 plus two_frame_extended_comfort and score)."""
COMPONENT_COLUMNS = ("no_at_fault_collisions", "drivable_area_compliance", "driving_direction_compliance",
                     "time_to_collision_within_bound", "ego_progress", "comfort")
"""Project order nc, dac, ddc, ttc, ep, comf (models.config.COMPONENTS)."""
METRICS = ("pdms", "epdms")
EP_REFERENCES = ("pdm", "expert")

EGO_STOPPED_MPS = 5e-2  # utils v1.1 L18 stopped_speed_threshold, `<=` at L33
TRACK_STOPPED_MPS = 5e-3  # idm utils is_track_stopped stopped_speed_threshhold, `<=`
TTC_STOPPED_MPS = 5e-3  # scorer v1.1 L48, `<` at L470
AHEAD_DEG, BEHIND_DEG = 20.0, 150.0  # idm utils is_agent_ahead / is_agent_behind angle_tolerance (strict)
TTC_STEPS = (0, 3, 6, 9)  # scorer v1.1 L426 np.arange(0, 10, 3) (v2.2 L504, window 1 s)
TTC_V2_LAST_STATE = 40 - max(TTC_STEPS)  # scorer v2.2 L536-538: states 0 ... 31 (3.1 s)
PROGRESS_THRESHOLD_M = 5.0  # scorer v1.1 L49
DDC_HORIZON_STATES = 10  # scorer v1.1 L45 + L377: int(1.0 s / 0.1 s)
DDC_FULL_M, DDC_HALF_M = 2.0, 6.0  # scorer v1.1 L46-47, strict `<` at L389-391
LANE_KEEPING_LIMIT_M = 0.5  # scorer v2.2 L59
LANE_KEEPING_STATES = 20  # scorer v2.2 L60 + L627: ceil(2.0 s / 0.1 s)
PDMS_WEIGHTS = {"ep": 5.0, "ttc": 5.0, "comfort": 2.0}  # scorer v1.1 L39-42 (DDC weight 0)
EPDMS_WEIGHTS = {"ep": 5.0, "ttc": 5.0, "lk": 2.0, "hc": 2.0, "ec": 2.0}  # scorer v2.2 L44-48
HISTORY_STATES = 14  # scorer v2.2 L670-678: 10 Hz over the 1.5 s of history, the last one dropped


def evaluate(scene: Scene, trajectories: np.ndarray, metric: str = "pdms", ep_reference: str = "pdm") -> dict[str, np.ndarray]:
    """Score candidate trajectories float32 [N, 8, 3] (ego frame) -> dict of float64 [N] per COLUMNS
    (metric "pdms") or EPDMS_COLUMNS ("epdms")."""
    if metric not in METRICS:
        raise ValueError(f"metric must be one of {', '.join(METRICS)}, got {metric!r}")
    return evaluate_all(scene, trajectories, ep_reference)[metric]


def evaluate_all(scene: Scene, trajectories: np.ndarray, ep_reference: str = "pdm") -> dict[str, dict[str, np.ndarray]]:
    """{"pdms": {COLUMNS}, "epdms": {EPDMS_COLUMNS}} for trajectories [N, 8, 3], sharing one rollout."""
    trajectories = np.asarray(trajectories)
    if trajectories.ndim != 3 or trajectories.shape[1:] != (FUTURE_POSES, 3):
        raise ValueError(f"trajectories must be [N, {FUTURE_POSES}, 3], got {list(trajectories.shape)}")
    if not np.all(np.isfinite(trajectories)):
        raise ValueError("trajectories contain non-finite values")
    if ep_reference not in EP_REFERENCES:
        raise ValueError(f"ep_reference must be one of {', '.join(EP_REFERENCES)}, got {ep_reference!r}")
    ref = reference_metrics(scene, ep_reference)
    raw = raw_metrics(scene, trajectories.astype(np.float64))
    return {"pdms": pdms_scores(raw, ref), "epdms": epdms_scores(raw, ref)}


def reference_metrics(scene: Scene, kind: str = "pdm") -> dict[str, float]:
    """The EP reference's raw progress and multipliers, computed once per scene and cached on it."""
    key = f"ep_reference:{kind}"
    if key not in scene._cache:
        if kind == "pdm":
            from scenes.pdm_closed import pdm_closed_trajectory

            trajectory = pdm_closed_trajectory(scene)
        else:
            trajectory = scene.expert_trajectory.astype(np.float64)
        raw = raw_metrics(scene, np.asarray(trajectory, np.float64)[None])
        scene._cache[key] = {name: float(raw[name][0]) for name in ("progress", "nc", "dac", "ddc_v2")}
    return scene._cache[key]


def pdms_scores(raw: dict, ref: dict) -> dict[str, np.ndarray]:
    """NAVSIM v1.1 aggregation (scorer v1.1 L156-183): NC x DAC x (5 TTC + 5 EP + 2 C) / 12."""
    multiplier = raw["nc"] * raw["dac"]  # MultiMetricIndex v1.1: no collision, drivable area
    masked = raw["progress"] * multiplier
    best = np.maximum(masked, ref["progress"] * ref["nc"] * ref["dac"])  # L166-167, max over [pdm, agent]
    ep = np.where(best > PROGRESS_THRESHOLD_M, masked / np.maximum(best, 1e-12), 1.0)  # L168-171
    ep = np.where((best <= PROGRESS_THRESHOLD_M) & (multiplier == 0.0), 0.0, ep)  # L172
    w = PDMS_WEIGHTS
    score = multiplier * (w["ep"] * ep + w["ttc"] * raw["ttc_v1"] + w["comfort"] * raw["comfort"]) / sum(w.values())
    values = {"no_at_fault_collisions": raw["nc"], "drivable_area_compliance": raw["dac"], "ego_progress": ep,
              "time_to_collision_within_bound": raw["ttc_v1"], "comfort": raw["comfort"],
              "driving_direction_compliance": raw["ddc_v1"], "score": score}
    return {name: np.asarray(values[name], np.float64) for name in COLUMNS}


def epdms_scores(raw: dict, ref: dict) -> dict[str, np.ndarray]:
    """NAVSIM v2.2 aggregation (scorer v2.2 L223-251): NC x DAC x DDC x TLC x (5 EP + 5 TTC + 2 LK + 2 HC
    [+ 2 EC]) / 14 [16]. Two-frame extended comfort needs the plan of the previous frame; a single scene
    has none, so EC is NaN and its weight is dropped, exactly as the scorer's own aggregation does
    (L240-246). Traffic-light compliance is 1: highway-env scenes have no traffic lights."""
    tlc = np.ones_like(raw["nc"])
    multiplier = raw["nc"] * raw["dac"] * raw["ddc_v2"] * tlc
    best = np.maximum(raw["progress"] * multiplier, ref["progress"] * ref["nc"] * ref["dac"] * ref["ddc_v2"])
    ep = np.where(best > PROGRESS_THRESHOLD_M, np.clip(raw["progress"] / np.maximum(best, 1e-12), 0.0, 1.0), 1.0)  # L232-237
    w = EPDMS_WEIGHTS
    weighted = (w["ep"] * ep + w["ttc"] * raw["ttc_v2"] + w["lk"] * raw["lane_keeping"] + w["hc"] * raw["history_comfort"])
    score = multiplier * weighted / (w["ep"] + w["ttc"] + w["lk"] + w["hc"])
    values = {"no_at_fault_collisions": raw["nc"], "drivable_area_compliance": raw["dac"],
              "driving_direction_compliance": raw["ddc_v2"], "traffic_light_compliance": tlc, "ego_progress": ep,
              "time_to_collision_within_bound": raw["ttc_v2"], "lane_keeping": raw["lane_keeping"],
              "history_comfort": raw["history_comfort"], "two_frame_extended_comfort": np.full_like(tlc, np.nan),
              "score": score}
    return {name: np.asarray(values[name], np.float64) for name in EPDMS_COLUMNS}


def components(result: dict[str, np.ndarray]) -> np.ndarray:
    """float32 [N, 6] in the order nc, dac, ddc, ttc, ep, comf from an `evaluate` (pdms) result."""
    missing = [name for name in COMPONENT_COLUMNS if name not in result]
    if missing:
        raise KeyError(f"evaluator result lacks {', '.join(missing)}")
    return np.stack([np.asarray(result[name], np.float64) for name in COMPONENT_COLUMNS], axis=-1).astype(np.float32)


GEOMETRY_CACHE_KEYS = ("lane_map", "road_rasters")


def release_geometry(scene: Scene) -> None:
    """Forget the scene's cached lane map and road rasters (about 36 MB a scene at 0.25 m cells), keeping the
    small per-scene results (EP reference, history states). Loops that score thousands of scenes call this
    after each one; the next `evaluate` of the scene rebuilds them (about 45 ms)."""
    for key in GEOMETRY_CACHE_KEYS:
        scene._cache.pop(key, None)


# ---------------------------------------------------------------------------------------------------------

def initial_yaw_rate(scene: Scene) -> float:
    """Yaw rate at t = 0 (rad/s) from the last two history headings (2 Hz)."""
    return float(wrap_angle(0.0 - float(scene.ego_history[-2, 2]))) / 0.5


def raw_metrics(scene: Scene, proposals: np.ndarray) -> dict[str, np.ndarray]:
    """Per-proposal float64 [P] metrics before aggregation: nc, dac, ddc_v1, ddc_v2, ttc_v1, ttc_v2,
    comfort, history_comfort, lane_keeping, progress (m)."""
    kin = rollout_kinematics(proposals, scene.ego_velocity_mps, initial_yaw_rate(scene))
    states = kin["poses"]  # [P, 41, 3] rear axle
    speed = kin["speed"]
    centres = rear_axle_to_center(states, scene.rear_axle_to_center_m)
    corners = box_corners(centres, scene.ego_length_m, scene.ego_width_m)  # [P, 41, 4, 2] FL, FR, RR, RL
    rasters, lanes = road_rasters(scene), lane_map(scene)
    # Ego areas (scorer v1.1 L240-291): off-road = a corner outside every drivable polygon; multiple lanes;
    # oncoming = centre in no on-route lane.
    off_road = ~rasters.is_drivable(corners).all(axis=-1)  # [P, 41]
    multi = lanes.multiple_lanes(corners)
    oncoming = ~lanes.on_route_at(centres[..., :2])
    centre_in_junction = lanes.in_intersection(centres[..., :2])
    rear_in_junction = lanes.in_intersection(states[..., :2])
    agents = _agent_geometry(scene)
    ttc_v1, ttc_v2 = _time_to_collision(scene, agents, states, centres, speed, multi | off_road | rear_in_junction)
    progress = _progress(lanes.centreline, centres)
    return {"nc": _no_at_fault_collisions(scene, agents, states, centres, corners, speed, multi | off_road),
            "dac": (~off_road.any(axis=1)).astype(np.float64),  # scorer v1.1 L351-358
            "ddc_v1": _driving_direction(centres, oncoming), "ddc_v2": _driving_direction(centres, oncoming & ~centre_in_junction),
            "ttc_v1": ttc_v1, "ttc_v2": ttc_v2,
            "comfort": is_comfortable(kin["lon_acc"], kin["lat_acc"], states[..., 2]).all(-1).astype(np.float64),
            "history_comfort": _history_comfort(scene, kin, states),
            "lane_keeping": _lane_keeping(lanes, centres, centre_in_junction),
            "progress": progress}


def _boxes_overlap(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Separating-axis test for convex quads: corners a, b [K, 4, 2] -> bool [K] (touching counts)."""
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


def _segment_hits_box(p0: np.ndarray, p1: np.ndarray, box: np.ndarray) -> np.ndarray:
    """Segment p0-p1 [K, 2] intersects convex box [K, 4, 2] (SAT with the segment normal) -> bool [K]."""
    seg = np.stack([p0, p1], axis=1)  # [K, 2, 2]
    e1, e2 = box[:, 1] - box[:, 0], box[:, 2] - box[:, 1]
    d = p1 - p0
    axes = np.stack([np.stack([-e1[:, 1], e1[:, 0]], -1), np.stack([-e2[:, 1], e2[:, 0]], -1),
                     np.stack([-d[:, 1], d[:, 0]], -1)], axis=1)  # [K, 3, 2]
    ps = np.einsum("kad,kpd->kap", axes, seg)
    pb = np.einsum("kad,kpd->kap", axes, box)
    separated = (ps.max(-1) < pb.min(-1)) | (pb.max(-1) < ps.min(-1))
    return ~separated.any(-1)


def _relative_angle(ego_pose: np.ndarray, point: np.ndarray) -> np.ndarray:
    """idm utils get_agent_relative_angle: angle (rad) between the ego heading and ego -> point; [K]."""
    v = point - ego_pose[:, :2]
    norm = np.linalg.norm(v, axis=-1)
    cos = (np.cos(ego_pose[:, 2]) * v[:, 0] + np.sin(ego_pose[:, 2]) * v[:, 1]) / np.where(norm > 0, norm, np.nan)
    return np.arccos(np.clip(cos, -1.0, 1.0))  # NaN (neither ahead nor behind) where the points coincide


def _agent_geometry(scene: Scene):
    poses = scene.agent_poses.astype(np.float64)  # [A, 41, 3] box centres
    corners = box_corners(poses, scene.agent_size[:, 0:1].astype(np.float64), scene.agent_size[:, 1:2].astype(np.float64))
    ego_diag = np.hypot(scene.ego_length_m, scene.ego_width_m) / 2
    reach = ego_diag + np.hypot(scene.agent_size[:, 0], scene.agent_size[:, 1]).astype(np.float64) / 2 + 0.1
    # NAVSIM keeps every track, also one overlapping the ego at t = 0: the scorer's collided_track_ids start
    # empty (pdm_observation.py update_detections_tracks, v1.1 L258, v2.2 L349).
    valid = np.asarray(scene.agent_valid, bool)
    # The tracked object NAVSIM classifies is the first one seen (pdm_observation.py v1.1 L247-248).
    first = np.argmax(valid, axis=1)
    first_speed = np.abs(scene.agent_speed_mps[np.arange(len(first)), first].astype(np.float64))
    return {"poses": poses, "corners": corners, "valid": valid, "reach": reach,
            "stopped_at_first_sight": valid.any(axis=1) & (first_speed <= TRACK_STOPPED_MPS)}


def _pairwise_overlaps(ego_centres, ego_corners, agent_poses, agent_corners, agent_valid, reach):
    """Overlapping (p, t, a) triples: ego [P, T, ...] vs agents [A, T, ...] at the same index t."""
    diff = ego_centres[:, :, None, :2] - agent_poses[None, :, :, :2].transpose(0, 2, 1, 3)  # [P, T, A, 2]
    near = (np.einsum("ptad,ptad->pta", diff, diff) < reach[None, None, :] ** 2) & agent_valid.T[None]
    p, t, a = np.nonzero(near)
    if p.size == 0:
        return p, t, a
    hit = _boxes_overlap(ego_corners[p, t], agent_corners[a, t])
    return p[hit], t[hit], a[hit]


def _first_per_pair(p, a, *later):
    """Keep the first hit of each (proposal, agent) in the order given by the `later` keys (primary first)."""
    order = np.lexsort(tuple(reversed(later)) + (a, p))
    p, a = p[order], a[order]
    later = [k[order] for k in later]
    first = np.concatenate([[True], (p[1:] != p[:-1]) | (a[1:] != a[:-1])]) if p.size else np.zeros(0, bool)
    return p[first], a[first], [k[first] for k in later]


def _no_at_fault_collisions(scene, agents, states, centres, corners, speed, multi_or_off) -> np.ndarray:
    """scorer v1.1 L293-349 with utils v1.1 get_collision_type L13-65."""
    nc = np.ones(centres.shape[0])
    if scene.num_agents == 0:
        return nc
    p, t, a = _pairwise_overlaps(centres, corners, agents["poses"], agents["corners"], agents["valid"], agents["reach"])
    if p.size == 0:
        return nc
    # A track that collides without fault is skipped from then on (scorer L346-347); one that collides at
    # fault sets NC = 0 already (L340-343): only each track's first contact decides.
    p, a, (t,) = _first_per_pair(p, a, t)
    ego = states[p, t]
    ego_stopped = speed[p, t] <= EGO_STOPPED_MPS  # utils L33, L41
    track_stopped = agents["stopped_at_first_sight"][a]  # utils L45 (is_track_stopped on the first-seen object)
    behind = _relative_angle(ego, agents["poses"][a, t, :2]) > np.deg2rad(BEHIND_DEG)  # utils L49 (rear axle)
    front = _segment_hits_box(corners[p, t, 0], corners[p, t, 1], agents["corners"][a, t])  # utils L53-58: FL-FR
    lateral_at_fault = multi_or_off[p, t]  # scorer L337-339: lateral only in multiple lanes or off-road
    at_fault = ~ego_stopped & (track_stopped | (~behind & (front | lateral_at_fault)))
    # Every track here is a vehicle (AGENT_TYPES): 0; NAVSIM gives 0.5 for static objects (L340), none exist here.
    nc[np.unique(p[at_fault])] = 0.0
    return nc


def _time_to_collision(scene, agents, states, centres, speed, counts_sideways) -> tuple[np.ndarray, np.ndarray]:
    """scorer v1.1 L414-498 (and v2.2 L492-580). The ego box at state t, moved along its heading at its
    speed by k * 0.1 s, against the tracks at state t + k. Returns (v1.1, v2.2) TTC [P].

    v1.1 checks states 0 ... 40 against tracks up to 4.9 s; the scenes log tracks to 4.0 s, so the v1.1
    variant drops the (t, k) pairs with t + k > 40 (the last 0.9 s of projections). v2.2 checks states
    0 ... 31 only (L536-538), which needs nothing past 4.0 s: exact."""
    p_count = centres.shape[0]
    if scene.num_agents == 0:
        return np.ones(p_count), np.ones(p_count)
    heading = states[..., 2]
    direction = np.stack([np.cos(heading), np.sin(heading)], axis=-1)
    hits = []
    for k in TTC_STEPS:
        last = EVAL_STATES - 1 - k
        projected = centres[:, :last + 1].copy()
        projected[..., :2] += direction[:, :last + 1] * (speed[:, :last + 1] * k * DT_S)[..., None]  # L447-451
        proj_corners = box_corners(projected, scene.ego_length_m, scene.ego_width_m)
        p, t, a = _pairwise_overlaps(projected, proj_corners, agents["poses"][:, k:], agents["corners"][:, k:],
                                     agents["valid"][:, k:], agents["reach"])
        hits.append((p, t, a, np.full(p.shape, k)))
    p, t, a, k = (np.concatenate(x) for x in zip(*hits))
    moving = speed[p, t] >= TTC_STOPPED_MPS  # L470: skipped, not remembered
    p, t, a, k = p[moving], t[moving], a[moving], k[moving]
    out = []
    for last_state in (EVAL_STATES - 1, TTC_V2_LAST_STATE):
        keep = t <= last_state
        pp, aa, (tt, kk) = _first_per_pair(p[keep], a[keep], t[keep], k[keep])  # L456-457 loop order; L495-496
        angle = _relative_angle(states[pp, tt], agents["poses"][aa, tt + kk, :2])  # rear axle vs track centroid
        ahead = angle < np.deg2rad(AHEAD_DEG)
        behind = angle > np.deg2rad(BEHIND_DEG)
        counted = ahead | (counts_sideways[pp, tt] & ~behind)  # L484-492 (multi-lane, off-road, intersection)
        ttc = np.ones(p_count)
        ttc[np.unique(pp[counted])] = 0.0
        out.append(ttc)
    return out[0], out[1]


def _driving_direction(centres, oncoming) -> np.ndarray:
    """scorer v1.1 L360-396: distance driven in oncoming traffic over any [t - 1 s, t] (11 states)."""
    step = np.zeros(oncoming.shape)
    step[:, 1:] = np.linalg.norm(np.diff(centres[..., :2], axis=1), axis=-1)
    step[~oncoming] = 0.0
    cumulative = np.concatenate([np.zeros((step.shape[0], 1)), np.cumsum(step, axis=1)], axis=1)
    index = np.arange(step.shape[1])
    window = cumulative[:, index + 1] - cumulative[:, np.maximum(index - DDC_HORIZON_STATES, 0)]
    worst = window.max(axis=1)
    return np.where(worst < DDC_FULL_M, 1.0, np.where(worst < DDC_HALF_M, 0.5, 0.0))


def _progress(centreline, centres) -> np.ndarray:
    """scorer v1.1 L398-412: centre progress along the route centreline between t = 0 and 4 s, >= 0."""
    start, _ = project(centreline, centres[:, 0, :2])
    end, _ = project(centreline, centres[:, -1, :2])
    return np.maximum(end - start, 0.0)


def _lane_keeping(lanes, centres, in_junction) -> np.ndarray:
    """scorer v2.2 L615-654: 0 once the centre stays > 0.5 m from the centreline for 20 consecutive
    states; states in an intersection are skipped without resetting the count (L640-641)."""
    distance = lanes.distance_to_centreline(centres[..., :2].reshape(-1, 2))
    exceed = distance.reshape(centres.shape[:2]) > LANE_KEEPING_LIMIT_M
    count = np.zeros(centres.shape[0], np.int64)
    failed = np.zeros(centres.shape[0], bool)
    for t in range(centres.shape[1]):
        active = ~in_junction[:, t]
        count = np.where(active, np.where(exceed[:, t], count + 1, 0), count)
        failed |= count >= LANE_KEEPING_STATES
    return (~failed).astype(np.float64)


def _history_states(scene: Scene) -> dict[str, np.ndarray]:
    """The logged ego at 10 Hz over t = -1.5 ... -0.2 s (scorer v2.2 L663-682: arange(start, end, 0.1 s)
    without its last element), linearly interpolated from the 2 Hz history; accelerations in body axes."""
    if "history_states" not in scene._cache:
        history = scene.ego_history.astype(np.float64)
        times = np.array([-1.5, -1.0, -0.5, 0.0])
        query = np.round(np.arange(-1.5, 0.0 - 1e-9, DT_S), 6)[:-1]
        heading = np.unwrap(history[:, 2])
        c, s = np.cos(heading), np.sin(heading)
        lon = c * history[:, 5] + s * history[:, 6]
        lat = -s * history[:, 5] + c * history[:, 6]
        scene._cache["history_states"] = {"heading": np.interp(query, times, heading),
                                          "lon_acc": np.interp(query, times, lon),
                                          "lat_acc": np.interp(query, times, lat)}
    return scene._cache["history_states"]


def _history_comfort(scene, kin, states) -> np.ndarray:
    """scorer v2.2 L656-700: the comfort check over the history states followed by the 41 simulated ones."""
    hist = _history_states(scene)
    count = states.shape[0]
    pad = lambda h, x: np.concatenate([np.broadcast_to(h, (count, len(h))), x], axis=1)  # noqa: E731
    heading = np.unwrap(np.concatenate([np.broadcast_to(hist["heading"], (count, len(hist["heading"]))),
                                        states[..., 2]], axis=1), axis=1)
    ok = is_comfortable(pad(hist["lon_acc"], kin["lon_acc"]), pad(hist["lat_acc"], kin["lat_acc"]), heading)
    return ok.all(-1).astype(np.float64)
