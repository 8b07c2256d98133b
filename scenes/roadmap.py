"""Road rasters built from a scene's lane strips, in the ego frame: drivable area, legal driving
directions and lane markings. Used by the evaluator (DAC, DDC) and the camera renderer.

Grid: `RESOLUTION_M` metres per cell, x in [X_MIN_M, X_MAX_M) along columns, y in (Y_MIN_M, Y_MAX_M]
down the rows (row 0 is the leftmost y). Points outside the grid are off-road.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from scenes.frames import wrap_angle
from scenes.scene import LINE_CONTINUOUS, LINE_CONTINUOUS_LINE, LINE_STRIPED, Scene

RESOLUTION_M = 0.25
X_MIN_M, X_MAX_M = -100.0, 220.0
Y_MIN_M, Y_MAX_M = -160.0, 160.0
DRIVABLE_MARGIN_M = 1.25
"""Lanes are widened by this much for DAC: the union of lane strips has seams at joins (up to ~1 m at
roundabout entries with highway-env's lanes), see shared/reference/highway_env_scenes.md, trap 6. The
strips are also stroked with round caps so joins between consecutive strips leave no notch."""
DIRECTION_MARGIN_M = 0.5
DIRECTION_BINS = 8
"""Direction raster bit b is set where some legal lane heads within 90 degrees of b * 45 degrees."""
STRIPE_LENGTH_M, STRIPE_PERIOD_M = 3.0, 4.33  # highway-env's dashes


@dataclass
class RoadRasters:
    drivable: np.ndarray  # uint8 [rows, cols], 1 = drivable (with DRIVABLE_MARGIN_M)
    road: np.ndarray  # uint8 [rows, cols], 1 = inside a lane (no margin; what the camera paints)
    direction_bits: np.ndarray  # uint8 [rows, cols], bit b = a legal lane heads near bin b
    markings: np.ndarray  # uint8 [rows, cols], 1 = painted line

    @staticmethod
    def cells(xy: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Ego-frame points [..., 2] -> (row, col, inside) integer cell indices and an in-grid mask."""
        col = np.floor((xy[..., 0] - X_MIN_M) / RESOLUTION_M).astype(np.int64)
        row = np.floor((Y_MAX_M - xy[..., 1]) / RESOLUTION_M).astype(np.int64)
        rows, cols = grid_shape()
        inside = (col >= 0) & (col < cols) & (row >= 0) & (row < rows)
        return np.clip(row, 0, rows - 1), np.clip(col, 0, cols - 1), inside

    def lookup(self, raster: np.ndarray, xy: np.ndarray) -> np.ndarray:
        """Raster values at ego-frame points [..., 2]; 0 outside the grid."""
        row, col, inside = self.cells(xy)
        return np.where(inside, raster[row, col], 0)

    def is_drivable(self, xy: np.ndarray) -> np.ndarray:
        return self.lookup(self.drivable, xy) > 0

    def direction_ok(self, xy: np.ndarray, heading_rad: np.ndarray) -> np.ndarray:
        """True where the point lies in a legal lane heading within ~90 degrees of `heading_rad`."""
        bins = np.round(wrap_angle(heading_rad) / (2 * np.pi / DIRECTION_BINS)).astype(np.int64) % DIRECTION_BINS
        return ((self.lookup(self.direction_bits, xy).astype(np.int64) >> bins) & 1) > 0


def grid_shape() -> tuple[int, int]:
    return int(round((Y_MAX_M - Y_MIN_M) / RESOLUTION_M)), int(round((X_MAX_M - X_MIN_M) / RESOLUTION_M))


def road_rasters(scene: Scene) -> RoadRasters:
    """The scene's rasters, built once (a few ms) and cached on the scene."""
    if "road_rasters" not in scene._cache:
        scene._cache["road_rasters"] = build_road_rasters(scene)
    return scene._cache["road_rasters"]


def build_road_rasters(scene: Scene) -> RoadRasters:
    shape = grid_shape()
    drivable = np.zeros(shape, np.uint8)
    road = np.zeros(shape, np.uint8)
    direction_bits = np.zeros(shape, np.uint8)
    markings = np.zeros(shape, np.uint8)
    centres = np.arange(DIRECTION_BINS) * (2 * np.pi / DIRECTION_BINS)
    for strip, sl in enumerate(scene.strip_slices()):
        points = scene.lane_points[sl].astype(np.float64)
        if len(points) < 2:
            continue
        heading = scene.lane_heading_rad[sl].astype(np.float64)
        half_width = scene.lane_half_width_m[sl].astype(np.float64)
        cv2.fillPoly(drivable, [_to_pixels(_strip_polygon(points, heading, half_width + DRIVABLE_MARGIN_M))], 1)
        cv2.fillPoly(road, [_to_pixels(_strip_polygon(points, heading, half_width))], 1)
        stroke = int(round(2 * (float(half_width.min()) + DRIVABLE_MARGIN_M) / RESOLUTION_M))
        cv2.polylines(drivable, [_to_pixels(points)], False, 1, thickness=stroke)
        if scene.strip_direction_valid[strip]:
            masks = np.abs(wrap_angle(heading[:, None] - centres[None, :])) < np.pi / 2  # [P, bins]
            codes = (masks * (1 << np.arange(DIRECTION_BINS))).sum(axis=1)
            start = 0
            for end in range(1, len(points) + 1):
                if end == len(points) or codes[end] != codes[start]:
                    last = min(end + 1, len(points))
                    run = slice(start, last) if last - start >= 2 else slice(max(start - 1, 0), last)
                    polygon = _strip_polygon(points[run], heading[run], half_width[run] + DIRECTION_MARGIN_M)
                    _or_polygon(direction_bits, _to_pixels(polygon), int(codes[start]))
                    start = end
        _draw_markings(markings, points, heading, half_width, scene.lane_s_m[sl].astype(np.float64),
                       scene.strip_line_types[strip])
    return RoadRasters(drivable=drivable, road=road, direction_bits=direction_bits, markings=markings)


def strip_boundaries(points: np.ndarray, heading: np.ndarray, offset_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Left and right boundary polylines [P, 2] at `offset_m` from the centreline (ego frame, y left)."""
    normal = np.stack([-np.sin(heading), np.cos(heading)], axis=-1)
    return points + normal * offset_m[:, None], points - normal * offset_m[:, None]


def _strip_polygon(points, heading, offset_m) -> np.ndarray:
    left, right = strip_boundaries(points, heading, offset_m)
    return np.concatenate([left, right[::-1]], axis=0)


def _to_pixels(xy: np.ndarray) -> np.ndarray:
    """Ego-frame points [P, 2] -> int32 pixel (col, row) at 1/8-pixel precision for cv2 (shift=0 rounding)."""
    col = (xy[:, 0] - X_MIN_M) / RESOLUTION_M
    row = (Y_MAX_M - xy[:, 1]) / RESOLUTION_M
    return np.round(np.stack([col, row], axis=-1)).astype(np.int32).reshape(-1, 1, 2)


def _or_polygon(target: np.ndarray, polygon_px: np.ndarray, value: int) -> None:
    """target |= value inside the polygon, working on the polygon's bounding box only."""
    rows, cols = target.shape
    c0, r0 = np.maximum(polygon_px.reshape(-1, 2).min(axis=0), 0)
    c1, r1 = np.minimum(polygon_px.reshape(-1, 2).max(axis=0) + 1, [cols, rows])
    if c1 <= c0 or r1 <= r0:
        return
    layer = np.zeros((r1 - r0, c1 - c0), np.uint8)
    cv2.fillPoly(layer, [polygon_px - np.array([c0, r0], np.int32)], 1)
    target[r0:r1, c0:c1] |= layer * np.uint8(value)


def _draw_markings(markings, points, heading, half_width, s_m, line_types) -> None:
    # Densify to 0.5 m so dashes and curves are drawn faithfully.
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    if arc[-1] <= 0:
        return
    fine = np.arange(0.0, arc[-1] + 1e-9, 0.5)
    dense = np.stack([np.interp(fine, arc, points[:, 0]), np.interp(fine, arc, points[:, 1])], axis=-1)
    dense_heading = np.interp(fine, arc, np.unwrap(heading))
    dense_half = np.interp(fine, arc, half_width)
    dense_s = np.interp(fine, arc, s_m)
    left, right = strip_boundaries(dense, dense_heading, dense_half)
    for side, line in zip((left, right), line_types):
        if line in (LINE_CONTINUOUS, LINE_CONTINUOUS_LINE):
            cv2.polylines(markings, [_to_pixels(side)], False, 1, thickness=1)
        elif line == LINE_STRIPED:
            on = (dense_s % STRIPE_PERIOD_M) < STRIPE_LENGTH_M
            edges = np.flatnonzero(np.diff(np.concatenate([[0], on.astype(np.int8), [0]])))
            dashes = [_to_pixels(side[a:b]) for a, b in zip(edges[::2], edges[1::2]) if b - a >= 2]
            if dashes:
                cv2.polylines(markings, dashes, False, 1, thickness=1)
