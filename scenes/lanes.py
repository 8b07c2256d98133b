"""Lane-level map layers NAVSIM's scorer queries, rebuilt from a scene's lane strips (ego frame).

NAVSIM asks its map (`PDMDrivableMap`) which LANE / LANE_CONNECTOR polygons contain each ego corner and
centre, which of them are on the route, and whether a point lies in an INTERSECTION polygon (navsim v1.1
`pdm_scorer.py` L240-291). highway-env has lanes but no lane ids shared with a route planner, no
roadblocks and no intersection polygons, so:

* **lanes**: each strip (a contiguous run of one highway-env lane) is one lane polygon, its centreline
  offset by the half width (no margin). Membership is a bit raster at `roadmap.RESOLUTION_M`: bit s of word
  s // 64 set where strip s covers the cell.
* **on-route lanes** (NAVSIM: the lanes of the route's roadblocks): the strips flagged `strip_on_route`,
  the strips the expert's box centre passes through in its 4 s, and, transitively, their same-direction
  neighbours (heading within 15 deg, centrelines one lane width apart: the other lanes of the
  roadblock) and their successors (start within 2 m of a route strip's end, heading within 30 deg), both
  legal-direction only. Two passes each.
* **intersection**: a cell covered by lanes whose headings span more than three 22.5-degree bins (lanes
  crossing at more than ~45-67 deg: junction cores, roundabout entries); highway merges and curves do not.
* **centreline** (PDM-Closed's `_centerline`, the route lane sequence from the ego's lane): from the
  on-route strip containing the ego centre, follow successors (preferring strips the expert visits, then
  on-route ones, then the straightest), extended straight by 200 m at both ends.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from scenes.frames import rear_axle_to_center, wrap_angle
from scenes.roadmap import RESOLUTION_M, X_MIN_M, Y_MAX_M, RoadRasters, _strip_polygon, _to_pixels, grid_shape
from scenes.scene import Scene

HEADING_BINS = 16
INTERSECTION_SPAN_BINS = 3
SIBLING_HEADING_RAD = np.deg2rad(15.0)
SIBLING_GAP_TOLERANCE_M = 0.6
SUCCESSOR_DISTANCE_M = 2.0
SUCCESSOR_HEADING_RAD = np.deg2rad(30.0)
PATH_EXTENSION_M = 200.0
CENTRELINE_MAX_STRIPS = 24


def _intersection_table() -> np.ndarray:
    """bool [2**16]: heading-bin sets that do not fit in INTERSECTION_SPAN_BINS consecutive bins."""
    codes = np.arange(1 << HEADING_BINS, dtype=np.int64)
    fits = codes == 0
    for start in range(HEADING_BINS):
        window = 0
        for k in range(INTERSECTION_SPAN_BINS):
            window |= 1 << ((start + k) % HEADING_BINS)
        fits |= (codes & ~window) == 0
    return ~fits


_INTERSECTION = _intersection_table()


@dataclass
class LaneMap:
    bits: np.ndarray  # uint64 [W, rows, cols], bit s % 64 of word s // 64: strip s covers the cell
    route_words: np.ndarray  # uint64 [W], the on-route strips' bits
    heading_bins: np.ndarray  # uint16 [rows, cols], bit b: a lane heading in bin b covers the cell
    on_route: np.ndarray  # bool [S]
    centreline: np.ndarray  # float64 [K, 2] (ego frame), with the straight extensions
    _distance: np.ndarray | None = None  # float32 [rows, cols] distance transform of the centreline (lazy)

    def lookup(self, xy: np.ndarray) -> np.ndarray:
        """uint64 [..., W] lane bits at points [..., 2] (0 outside the grid)."""
        row, col, inside = RoadRasters.cells(xy)
        words = self.bits[:, row, col]  # [W, ...]
        words = np.where(inside[None], words, np.uint64(0))
        return np.moveaxis(words, 0, -1)

    def multiple_lanes(self, corners: np.ndarray) -> np.ndarray:
        """NAVSIM's MULTIPLE_LANES (pdm_scorer.py v1.1 L271-281): more than one lane holds a corner and no
        lane holds all four. corners [..., 4, 2] -> bool [...]."""
        words = self.lookup(corners)  # [..., 4, W]
        union = np.bitwise_or.reduce(words, axis=-2)  # [..., W]
        common = np.bitwise_and.reduce(words, axis=-2)
        several = ((union & (union - np.uint64(1))) != 0).any(-1) | ((union != 0).sum(-1) > 1)
        return several & (common == 0).all(-1)

    def on_route_at(self, xy: np.ndarray) -> np.ndarray:
        """True where the point lies in an on-route lane (pdm_scorer.py v1.1 L288-291)."""
        return ((self.lookup(xy) & self.route_words) != 0).any(-1)

    def distance_to_centreline(self, xy: np.ndarray, band_m: tuple[float, float] = (0.15, 0.85)) -> np.ndarray:
        """Distance (m) of points [K, 2] to the centreline: a bilinearly sampled 0.25 m distance transform
        (error measured < 0.25 m: line pixelisation plus interpolation), recomputed exactly for points whose
        raster distance falls in `band_m` (around the 0.5 m lane-keeping limit) or that lie off the grid."""
        if self._distance is None:
            rows, cols = grid_shape()
            line = np.full((rows, cols), 255, np.uint8)
            cv2.polylines(line, [_to_pixels(self.centreline)], False, 0, thickness=1)
            self._distance = cv2.distanceTransform(line, cv2.DIST_L2, cv2.DIST_MASK_PRECISE).astype(np.float64) * RESOLUTION_M
        rows, cols = self._distance.shape
        fx = (xy[:, 0] - X_MIN_M) / RESOLUTION_M  # roadmap._to_pixels puts pixel centres on integer coordinates
        fy = (Y_MAX_M - xy[:, 1]) / RESOLUTION_M
        inside = (fx >= 0) & (fx < cols - 1) & (fy >= 0) & (fy < rows - 1)
        c0 = np.clip(np.floor(fx).astype(np.int64), 0, cols - 2)
        r0 = np.clip(np.floor(fy).astype(np.int64), 0, rows - 2)
        u, v = np.clip(fx - c0, 0, 1), np.clip(fy - r0, 0, 1)
        d = self._distance
        out = ((1 - u) * (1 - v) * d[r0, c0] + u * (1 - v) * d[r0, c0 + 1] + (1 - u) * v * d[r0 + 1, c0]
               + u * v * d[r0 + 1, c0 + 1])
        index = np.flatnonzero(~inside | ((out > band_m[0]) & (out < band_m[1])))
        index = index[np.argsort(xy[index, 0], kind="stable")]  # x-sorted chunks are compact: few segments each
        a, b = self.centreline[:-1], self.centreline[1:]
        lo, hi = np.minimum(a, b), np.maximum(a, b)
        for start in range(0, index.size, 512):
            chunk = index[start:start + 512]
            pts = xy[chunk]
            reach = out[chunk].max() + 1.0  # the nearest segment is within the raster distance + its error
            near = ((lo <= pts.max(axis=0) + reach) & (hi >= pts.min(axis=0) - reach)).all(axis=1)
            if not near.any() or not inside[chunk].all():
                near[:] = True
            out[chunk] = _segment_distance(a[near], b[near], pts)
        return out

    def in_intersection(self, xy: np.ndarray) -> np.ndarray:
        row, col, inside = RoadRasters.cells(xy)
        return inside & _INTERSECTION[self.heading_bins[row, col]]


def lane_map(scene: Scene) -> LaneMap:
    """The scene's LaneMap, built once (tens of ms) and cached on the scene."""
    if "lane_map" not in scene._cache:
        scene._cache["lane_map"] = build_lane_map(scene)
    return scene._cache["lane_map"]


def build_lane_map(scene: Scene) -> LaneMap:
    rows, cols = grid_shape()
    count = scene.num_strips
    words = max(1, (count + 63) // 64)
    bits = np.zeros((words, rows, cols), np.uint64)
    heading_bins = np.zeros((rows, cols), np.uint16)
    slices = scene.strip_slices()
    for strip, sl in enumerate(slices):
        points = scene.lane_points[sl].astype(np.float64)
        if len(points) < 2:
            continue
        heading = scene.lane_heading_rad[sl].astype(np.float64)
        half = scene.lane_half_width_m[sl].astype(np.float64)
        mask, (r0, r1, c0, c1) = _fill(_to_pixels(_strip_polygon(points, heading, half)), rows, cols)
        if mask is not None:
            bits[strip // 64, r0:r1, c0:c1] |= mask.astype(np.uint64) << np.uint64(strip % 64)
        codes = np.round(wrap_angle(heading) / (2 * np.pi / HEADING_BINS)).astype(np.int64) % HEADING_BINS
        start = 0
        for end in range(1, len(points) + 1):
            if end == len(points) or codes[end] != codes[start]:
                run = slice(max(start - 1, 0), min(end + 1, len(points)))
                mask, (r0, r1, c0, c1) = _fill(_to_pixels(_strip_polygon(points[run], heading[run], half[run])),
                                               rows, cols)
                if mask is not None:
                    heading_bins[r0:r1, c0:c1] |= mask.astype(np.uint16) << np.uint16(codes[start])
                start = end
    lanes = LaneMap(bits=bits, route_words=np.zeros(words, np.uint64), heading_bins=heading_bins,
                    on_route=np.zeros(count, bool), centreline=np.zeros((0, 2)))
    visited = _expert_strips(scene, lanes)
    on_route = _route_strips(scene, np.asarray(scene.strip_on_route, bool) | visited, slices)
    route_words = np.zeros(words, np.uint64)
    for strip in np.flatnonzero(on_route):
        route_words[strip // 64] |= np.uint64(1) << np.uint64(strip % 64)
    lanes.on_route, lanes.route_words = on_route, route_words
    lanes.centreline = _centreline(scene, lanes, visited, slices)
    return lanes


def _fill(polygon_px: np.ndarray, rows: int, cols: int):
    c0, r0 = np.maximum(polygon_px.reshape(-1, 2).min(axis=0), 0)
    c1, r1 = np.minimum(polygon_px.reshape(-1, 2).max(axis=0) + 1, [cols, rows])
    if c1 <= c0 or r1 <= r0:
        return None, (0, 0, 0, 0)
    layer = np.zeros((r1 - r0, c1 - c0), np.uint8)
    cv2.fillPoly(layer, [polygon_px - np.array([c0, r0], np.int32)], 1)
    return layer, (r0, r1, c0, c1)


def _strips_of(lanes: LaneMap, xy: np.ndarray, count: int) -> np.ndarray:
    """bool [K, S]: which strips contain each point [K, 2]."""
    words = lanes.lookup(xy)  # [K, W]
    out = np.zeros((len(xy), count), bool)
    for s in range(count):
        out[:, s] = (words[:, s // 64] >> np.uint64(s % 64)) & np.uint64(1) != 0
    return out


def _expert_strips(scene: Scene, lanes: LaneMap) -> np.ndarray:
    centres = rear_axle_to_center(scene.expert_states.astype(np.float64), scene.rear_axle_to_center_m)
    return _strips_of(lanes, centres[:, :2], scene.num_strips).any(axis=0) & np.asarray(scene.strip_direction_valid, bool)


def _route_strips(scene: Scene, seed: np.ndarray, slices: list[slice]) -> np.ndarray:
    points = [scene.lane_points[sl].astype(np.float64) for sl in slices]
    heading = [np.unwrap(scene.lane_heading_rad[sl].astype(np.float64)) for sl in slices]
    half = [scene.lane_half_width_m[sl].astype(np.float64) for sl in slices]
    legal = np.asarray(scene.strip_direction_valid, bool)
    route = seed & legal
    for _ in range(2):
        for s in range(len(slices)):
            if route[s] or not legal[s] or len(points[s]) < 2:
                continue
            for r in np.flatnonzero(route):
                if len(points[r]) < 2:
                    continue
                if _is_sibling(points[s], heading[s], half[s], points[r], heading[r], half[r]) or \
                        _is_successor(points[r], heading[r], points[s], heading[s]):
                    route[s] = True
                    break
    return route


def _is_sibling(ps, hs, ws, pr, hr, wr) -> bool:
    """Strip s runs beside strip r, one lane over, in the same direction, for at least 5 samples."""
    d = np.linalg.norm(ps[:, None] - pr[None], axis=-1)  # [Ks, Kr]
    k = np.argmin(d, axis=1)
    rel = ps - pr[k]
    lateral = np.abs(-np.sin(hr[k]) * rel[:, 0] + np.cos(hr[k]) * rel[:, 1])
    along = np.abs(np.cos(hr[k]) * rel[:, 0] + np.sin(hr[k]) * rel[:, 1])
    gap = ws + wr[k]
    ok = ((np.abs(lateral - gap) < SIBLING_GAP_TOLERANCE_M) & (along < 2.5)
          & (np.abs(wrap_angle(hs - hr[k])) < SIBLING_HEADING_RAD))
    return int(ok.sum()) >= 5


def _is_successor(pr, hr, ps, hs) -> bool:
    return bool(np.linalg.norm(ps[0] - pr[-1]) < SUCCESSOR_DISTANCE_M
                and abs(float(wrap_angle(hs[0] - hr[-1]))) < SUCCESSOR_HEADING_RAD)


def _centreline(scene: Scene, lanes: LaneMap, visited: np.ndarray, slices: list[slice]) -> np.ndarray:
    count = len(slices)
    centre0 = np.array([[scene.rear_axle_to_center_m, 0.0]])
    containing = _strips_of(lanes, centre0, count)[0] & np.asarray(scene.strip_direction_valid, bool)
    candidates = np.flatnonzero(containing & lanes.on_route)
    if candidates.size == 0:
        candidates = np.flatnonzero(containing)
    points = [scene.lane_points[sl].astype(np.float64) for sl in slices]
    heading = [np.unwrap(scene.lane_heading_rad[sl].astype(np.float64)) for sl in slices]
    if candidates.size == 0:  # the ego is off every lane: fall back to the expert's own path
        path = rear_axle_to_center(scene.expert_states.astype(np.float64), scene.rear_axle_to_center_m)
        xy, head = path[:, :2], path[:, 2]
        keep = np.concatenate([[True], np.linalg.norm(np.diff(xy, axis=0), axis=1) > 0.05])
        return _extend(xy[keep], head[keep][0], head[keep][-1])

    expert = rear_axle_to_center(scene.expert_states.astype(np.float64), scene.rear_axle_to_center_m)[:, :2]

    def off_expert(s, start=0):
        """Mean distance of the strip's next ~10 samples to the expert's path (m); large if it leaves it."""
        ahead = points[s][start:start + 10]
        return float(np.linalg.norm(ahead[:, None] - expert[None], axis=-1).min(axis=1).mean())

    def start_index(s):
        return int(np.argmin(np.linalg.norm(points[s] - centre0, axis=1)))

    current = int(min(candidates, key=lambda s: (off_expert(s, start_index(s)) > 1.5, not visited[s],
                                                 abs(float(wrap_angle(heading[s][start_index(s)]))))))
    chain = [current]
    for _ in range(CENTRELINE_MAX_STRIPS):
        successors = [s for s in range(count) if s not in chain and len(points[s]) >= 2
                      and scene.strip_direction_valid[s]
                      and _is_successor(points[current], heading[current], points[s], heading[s])]
        if not successors:
            break
        current = min(successors, key=lambda s: (off_expert(s) > 1.5, off_expert(s), not lanes.on_route[s],
                                                 abs(float(wrap_angle(heading[s][0] - heading[chain[-1]][-1])))))
        chain.append(current)
    xy = np.concatenate([points[s] for s in chain])
    head = np.concatenate([heading[s] for s in chain])
    keep = np.concatenate([[True], np.linalg.norm(np.diff(xy, axis=0), axis=1) > 0.05])
    return _extend(xy[keep], head[keep][0], head[keep][-1])


def _extend(xy: np.ndarray, heading_start: float, heading_end: float) -> np.ndarray:
    back = xy[0] - PATH_EXTENSION_M * np.array([np.cos(heading_start), np.sin(heading_start)])
    front = xy[-1] + PATH_EXTENSION_M * np.array([np.cos(heading_end), np.sin(heading_end)])
    return np.concatenate([back[None], xy, front[None]])


def _segment_distance(a: np.ndarray, b: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Distance of points [P, 2] to the nearest of segments a -> b [K, 2]."""
    seg = b - a
    rel = points[:, None, :] - a[None]
    u = np.clip(np.einsum("pkd,kd->pk", rel, seg) / np.maximum(np.einsum("kd,kd->k", seg, seg), 1e-12), 0.0, 1.0)
    diff = rel - u[..., None] * seg[None]
    return np.sqrt(np.einsum("pkd,pkd->pk", diff, diff).min(axis=1))


def project(path: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(arc length along polyline `path` [K, 2] of the closest point, distance to it) for points [P, 2]."""
    a, b = path[:-1], path[1:]
    seg = b - a
    length = np.linalg.norm(seg, axis=1)
    arc0 = np.concatenate([[0.0], np.cumsum(length)])[:-1]
    rel = points[:, None, :] - a[None]
    u = np.clip(np.einsum("pkd,kd->pk", rel, seg) / np.maximum(length**2, 1e-12), 0.0, 1.0)
    closest = a[None] + u[..., None] * seg[None]
    dist = np.linalg.norm(points[:, None, :] - closest, axis=-1)
    k = np.argmin(dist, axis=1)
    rows = np.arange(len(points))
    return arc0[k] + u[rows, k] * length[k], dist[rows, k]
