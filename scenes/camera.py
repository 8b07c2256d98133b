"""Front-camera renderer (numpy + opencv): ground-plane ray casting into the road rasters, other
vehicles as projected 3-D boxes drawn far to near.

Camera frame is OpenCV's (x right, y down, z forward); the ego frame is NAVSIM's (x forward, y left,
z up) at the rear axle, on the ground. Output images are uint8 [H, W, 3] RGB.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np

from scenes.frames import global_to_local
from scenes.roadmap import RoadRasters

SKY_TOP = np.array([110, 160, 220], np.float32)
SKY_HORIZON = np.array([190, 210, 230], np.float32)
GRASS = np.array([84, 132, 62], np.float32)
ASPHALT = np.array([92, 92, 98], np.float32)
MARKING = np.array([235, 235, 225], np.float32)
HAZE = np.array([185, 200, 215], np.float32)
FOG_DISTANCE_M = 160.0
MAX_GROUND_DISTANCE_M = 300.0
VEHICLE_HEIGHT_M = 1.5
VEHICLE_COLORS = np.array([[200, 60, 50], [60, 90, 200], [230, 200, 60], [235, 235, 235], [60, 60, 70],
                           [150, 60, 160], [230, 130, 40], [70, 160, 170]], np.float32)


@dataclass(frozen=True)
class CameraModel:
    """A forward pinhole camera on the ego's roof. Sizes in pixels, positions in the rear-axle frame."""

    width: int = 256
    height: int = 128
    hfov_deg: float = 70.0
    mount_x_m: float = 1.5
    mount_z_m: float = 1.6
    pitch_down_deg: float = 3.0

    def intrinsics(self) -> np.ndarray:
        """K float32 [3, 3]: square pixels, principal point at the image centre."""
        focal = (self.width / 2.0) / np.tan(np.deg2rad(self.hfov_deg) / 2.0)
        return np.array([[focal, 0, self.width / 2.0], [0, focal, self.height / 2.0], [0, 0, 1]], np.float32)

    def camera_to_ego(self) -> np.ndarray:
        """T float32 [4, 4] mapping camera-frame points to ego rear-axle frame points."""
        theta = np.deg2rad(self.pitch_down_deg)
        rotation = np.stack([[0.0, -1.0, 0.0], [-np.sin(theta), 0.0, -np.cos(theta)],
                             [np.cos(theta), 0.0, -np.sin(theta)]], axis=1)  # columns: cam x, y, z in ego
        transform = np.eye(4)
        transform[:3, :3] = rotation
        transform[:3, 3] = [self.mount_x_m, 0.0, self.mount_z_m]
        return transform.astype(np.float32)


@lru_cache(maxsize=8)
def _ground_rays(intrinsics_bytes: bytes, extrinsics_bytes: bytes, width: int, height: int):
    """Per-pixel ground hit points (ego frame, relative to the camera pose) and distances; NaN for sky."""
    intrinsics = np.frombuffer(intrinsics_bytes, np.float32).reshape(3, 3).astype(np.float64)
    cam_to_ego = np.frombuffer(extrinsics_bytes, np.float32).reshape(4, 4).astype(np.float64)
    u, v = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    pixels = np.stack([u, v, np.ones_like(u)], axis=-1)
    rays = pixels @ np.linalg.inv(intrinsics).T @ cam_to_ego[:3, :3].T  # [H, W, 3] ego-frame directions
    origin = cam_to_ego[:3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(rays[..., 2] < -1e-6, -origin[2] / rays[..., 2], np.nan)
    ground = origin[None, None, :2] + t[..., None] * rays[..., :2]
    distance = t * np.linalg.norm(rays, axis=-1)
    sky = ~(distance < MAX_GROUND_DISTANCE_M)
    ground[sky] = np.nan
    # Elevation of each ray for the sky gradient, 0 at the horizon, 1 straight up.
    elevation = np.clip(rays[..., 2] / np.linalg.norm(rays, axis=-1), 0.0, 1.0)
    return ground, np.where(sky, np.nan, distance), elevation


def render_frame(rasters: RoadRasters, pose: np.ndarray, agent_poses: np.ndarray, agent_size: np.ndarray,
                 intrinsics: np.ndarray, camera_to_ego: np.ndarray, width: int, height: int) -> np.ndarray:
    """One RGB frame uint8 [height, width, 3] seen from the ego at `pose` (3,) in the scene's ego frame.

    agent_poses [A, 3] are box-centre poses of the vehicles present at that instant, agent_size [A, 2]
    their (length_m, width_m).
    """
    intrinsics = np.ascontiguousarray(intrinsics, np.float32)
    camera_to_ego = np.ascontiguousarray(camera_to_ego, np.float32)
    view = _view(intrinsics.tobytes(), camera_to_ego.tobytes(), width, height)
    c, s = np.cos(pose[2]), np.sin(pose[2])
    gx, gy = view["ground_x"], view["ground_y"]
    world = np.stack([pose[0] + c * gx - s * gy, pose[1] + s * gx + c * gy], axis=-1)
    row, col, inside = rasters.cells(world)
    surface = (rasters.road[row, col] + (rasters.road[row, col] & rasters.markings[row, col])) * inside
    surface = np.where(view["is_ground"], surface.astype(np.int64), 3)  # 0 grass, 1 asphalt, 2 marking, 3 sky
    image = view["palette"][surface * view["pixels"] + view["pixel_index"]].reshape(height, width, 3)
    _draw_vehicles(image, pose, agent_poses, agent_size, intrinsics.astype(np.float64),
                   camera_to_ego.astype(np.float64))
    return image


@lru_cache(maxsize=8)
def _view(intrinsics_bytes: bytes, extrinsics_bytes: bytes, width: int, height: int) -> dict:
    """Per-camera constants: ground hit points (flattened pixels), fogged palettes per pixel, the sky."""
    ground, distance, elevation = _ground_rays(intrinsics_bytes, extrinsics_bytes, width, height)
    is_ground = np.isfinite(distance).reshape(-1)
    fog = (1.0 - np.exp(-np.nan_to_num(distance, nan=0.0) / FOG_DISTANCE_M)).reshape(-1, 1)
    palette = np.stack([GRASS, ASPHALT, MARKING])  # [3, 3]
    ground_palette = np.round(palette[:, None, :] * (1.0 - fog[None]) + HAZE * fog[None]).astype(np.uint8)
    sky = np.round(SKY_HORIZON + (SKY_TOP - SKY_HORIZON) * np.sqrt(elevation.reshape(-1, 1))).astype(np.uint8)
    flat = np.nan_to_num(ground.reshape(-1, 2), nan=1e9)
    palette_per_pixel = np.concatenate([ground_palette.reshape(-1, 3), sky], axis=0)  # [4 * pixels, 3]
    return {"ground_x": flat[:, 0], "ground_y": flat[:, 1], "is_ground": is_ground, "palette": palette_per_pixel,
            "pixels": width * height, "pixel_index": np.arange(width * height)}


def project_points(points_ego: np.ndarray, intrinsics: np.ndarray, camera_to_ego: np.ndarray):
    """Ego-frame 3-D points [..., 3] -> (pixels [..., 2], depth [...]) for the camera."""
    ego_to_camera = np.linalg.inv(np.asarray(camera_to_ego, np.float64))
    cam = points_ego @ ego_to_camera[:3, :3].T + ego_to_camera[:3, 3]
    depth = cam[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        pixels = (cam @ np.asarray(intrinsics, np.float64).T)[..., :2] / depth[..., None]
    return pixels, depth


def box_corners_3d(poses: np.ndarray, size: np.ndarray) -> np.ndarray:
    """Corners [A, 8, 3] of vehicle boxes (bottom 4 then top 4) at centre poses [A, 3]."""
    half_l, half_w = size[:, 0:1] / 2.0, size[:, 1:2] / 2.0
    sx = np.array([1, 1, -1, -1, 1, 1, -1, -1], np.float64)
    sy = np.array([1, -1, -1, 1, 1, -1, -1, 1], np.float64)
    z = np.array([0, 0, 0, 0, 1, 1, 1, 1], np.float64) * VEHICLE_HEIGHT_M
    lx, ly = sx * half_l, sy * half_w
    c, s = np.cos(poses[:, 2:3]), np.sin(poses[:, 2:3])
    x = poses[:, 0:1] + c * lx - s * ly
    y = poses[:, 1:2] + s * lx + c * ly
    return np.stack([x, y, np.broadcast_to(z, x.shape)], axis=-1)


_FACES = ((4, 5, 6, 7), (0, 1, 5, 4), (3, 2, 6, 7), (0, 3, 7, 4), (1, 2, 6, 5))  # top, front, back, left, right
_FACE_SHADE = (1.0, 0.8, 0.8, 0.65, 0.65)


def _draw_vehicles(image, pose, agent_poses, agent_size, intrinsics, camera_to_ego) -> None:
    if len(agent_poses) == 0:
        return
    height, width = image.shape[:2]
    local = global_to_local(agent_poses, pose)
    corners = box_corners_3d(local, np.asarray(agent_size, np.float64))  # [A, 8, 3]
    pixels, depth = project_points(corners, intrinsics, camera_to_ego)
    camera_position = camera_to_ego[:3, 3]
    faces = corners[:, np.array(_FACES)]  # [A, 5, 4, 3]
    face_centre = faces.mean(axis=2)
    outward = face_centre - corners.mean(axis=1)[:, None, :]
    visible = np.einsum("afk,afk->af", outward, face_centre - camera_position) < 0  # [A, 5]
    in_front = depth.min(axis=1) > 0.5
    on_screen = (pixels[..., 0].max(axis=1) >= 0) & (pixels[..., 0].min(axis=1) < width) & \
                (pixels[..., 1].max(axis=1) >= 0) & (pixels[..., 1].min(axis=1) < height)
    distance = np.linalg.norm(local[:, :2] - camera_position[:2], axis=1)
    fog = 1.0 - np.exp(-distance / FOG_DISTANCE_M)
    for index in np.argsort(-distance):  # painter's order, far to near
        if not (in_front[index] and on_screen[index]) or np.abs(pixels[index]).max() > 50 * width:
            continue
        base = VEHICLE_COLORS[int(index) % len(VEHICLE_COLORS)]
        for face in np.flatnonzero(visible[index]):
            color = base * _FACE_SHADE[face] * (1 - fog[index]) + HAZE * fog[index]
            polygon = np.round(pixels[index, list(_FACES[face])]).astype(np.int32)
            cv2.fillConvexPoly(image, polygon, tuple(int(v) for v in color))
            cv2.polylines(image, [polygon], True, tuple(int(v * 0.4) for v in color), 1)
