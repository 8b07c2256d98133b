"""A plan drawn for people: the camera image with the trajectories projected onto the ground, beside a
bird's-eye view zoomed to the trajectories (matplotlib, Agg backend).

One row per frame; every row shares one colour scale and one colour bar (true PDM score when a scene
gives the ground truth, else the scorer's Q / 100). The returned plan is drawn thick, the other attempted
exits thin, the expert (when known) dashed black on top of everything. Used by `awam plan --out` and
`awam demo` (plans.png).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from scenes.camera import CameraModel, project_points

PAD_M = 4.0


@dataclass
class PlanRow:
    """One frame. trajectories float [N, 8, 3] (x_m, y_m, heading_rad; current rear-axle frame)."""

    image: np.ndarray                 # uint8 [H, W, 3] RGB
    ego_history: np.ndarray           # [4, 7]
    trajectories: np.ndarray
    values: np.ndarray                # [N] in [0, 1]: colour of each trajectory
    labels: list[str]
    selected: int                     # index of the returned trajectory
    title: str
    intrinsics: np.ndarray | None = None   # K [3, 3] of `image`; None: the default camera scaled to it
    camera_to_ego: np.ndarray | None = None
    scene: object | None = None       # scenes.scene.Scene: road, other vehicles, expert


def default_camera(width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """(K, camera_to_ego) of the default front camera (scenes.camera.CameraModel) scaled to an image size."""
    model = CameraModel()
    k = model.intrinsics().astype(np.float64)
    k[0] *= width / model.width
    k[1] *= height / model.height
    return k, model.camera_to_ego()


def _ground_pixels(trajectory: np.ndarray, k: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Pixels of the trajectory's ground points (origin first) in front of the camera; [P, 2]."""
    points = np.concatenate([np.zeros((1, 2)), np.asarray(trajectory, np.float64)[:, :2]], axis=0)
    points = np.concatenate([points, np.zeros((len(points), 1))], axis=1)
    pixels, depth = project_points(points, k, t)
    return pixels[depth > 0.5]


def _bev_limits(row: PlanRow) -> tuple[tuple[float, float], tuple[float, float]]:
    pts = [np.zeros((1, 2)), row.ego_history[:, :2]] + [np.asarray(tr)[:, :2] for tr in row.trajectories]
    if row.scene is not None:
        pts.append(row.scene.expert_trajectory[:, :2])
    pts = np.concatenate(pts, axis=0).astype(np.float64)
    # plot axes: horizontal -y, vertical x
    lo_h, hi_h = -pts[:, 1].max() - PAD_M, -pts[:, 1].min() + PAD_M
    lo_v, hi_v = pts[:, 0].min() - PAD_M, pts[:, 0].max() + PAD_M
    half = max(hi_h - lo_h, (hi_v - lo_v) / 2.0) / 2.0  # the panel is twice as tall as wide
    mid_h = (lo_h + hi_h) / 2.0
    return (mid_h - half, mid_h + half), (lo_v, max(hi_v, lo_v + 4 * half))


def _draw_row(cam_ax, bev_ax, row: PlanRow, cmap, norm) -> None:
    from matplotlib.patches import Polygon

    height, width = row.image.shape[:2]
    k, t = (row.intrinsics, row.camera_to_ego) if row.intrinsics is not None else default_camera(width, height)
    cam_ax.imshow(row.image)
    order = [i for i in range(len(row.trajectories)) if i != row.selected] + [row.selected]
    for i in order:
        px = _ground_pixels(row.trajectories[i], k, t)
        if len(px):
            cam_ax.plot(px[:, 0], px[:, 1], "-o", color=cmap(norm(row.values[i])), ms=2,
                        lw=2.6 if i == row.selected else 1.0)
    if row.scene is not None:
        px = _ground_pixels(row.scene.expert_trajectory, k, t)
        cam_ax.plot(px[:, 0], px[:, 1], "--", color="k", lw=1.2)
    cam_ax.set_xlim(0, width)
    cam_ax.set_ylim(height, 0)
    cam_ax.set_title(row.title, fontsize=8)
    cam_ax.axis("off")

    (h0, h1), (v0, v1) = _bev_limits(row)
    if row.scene is not None:
        from scenes.frames import box_corners
        from scenes.roadmap import X_MAX_M, X_MIN_M, Y_MAX_M, Y_MIN_M, road_rasters

        rasters = road_rasters(row.scene)
        road = np.where(rasters.road > 0, 0.62, 0.95)
        road = np.where(rasters.markings > 0, 1.0, road)
        bev_ax.imshow(road.T, cmap="gray", vmin=0, vmax=1, origin="lower",
                      extent=(-Y_MAX_M, -Y_MIN_M, X_MIN_M, X_MAX_M), interpolation="nearest", zorder=0)
        scene = row.scene
        for a in range(scene.num_agents):
            if scene.agent_valid[a, 0]:
                c = box_corners(scene.agent_poses[a, 0].astype(np.float64), scene.agent_size[a, 0], scene.agent_size[a, 1])
                bev_ax.add_patch(Polygon(np.stack([-c[:, 1], c[:, 0]], 1), closed=True, fc="tab:blue", ec="k", lw=0.5,
                                         alpha=0.7, zorder=1))
    history = row.ego_history[:, :2]
    bev_ax.plot(-history[:, 1], history[:, 0], "o-", color="gray", ms=3, lw=1, label="history", zorder=2)
    for i in order:
        line = np.concatenate([np.zeros((1, 3)), np.asarray(row.trajectories[i])], axis=0)
        bev_ax.plot(-line[:, 1], line[:, 0], "-", color=cmap(norm(row.values[i])), zorder=3 + (i == row.selected),
                    lw=2.6 if i == row.selected else 1.0, label=row.labels[i])
    if row.scene is not None:
        expert = np.concatenate([np.zeros((1, 3)), row.scene.expert_trajectory], axis=0)
        bev_ax.plot(-expert[:, 1], expert[:, 0], "--", color="k", lw=1.4, label="expert", zorder=10)
    bev_ax.set_xlim(h0, h1)
    bev_ax.set_ylim(v0, v1)
    bev_ax.set_aspect("equal", adjustable="box")
    bev_ax.set_xlabel("-y [m]", fontsize=7)
    bev_ax.set_ylabel("x [m] forward", fontsize=7)
    bev_ax.tick_params(labelsize=6)
    bev_ax.legend(loc="center left", bbox_to_anchor=(1.02, 0.5), fontsize=6, frameon=False)


def plan_picture(path, rows: list[PlanRow], value_label: str) -> None:
    """Write one PNG with a row per PlanRow and one colour bar for `value_label` (values in [0, 1])."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not rows:
        raise ValueError("plan_picture needs at least one row")
    cmap, norm = plt.get_cmap("RdYlGn"), plt.Normalize(0.0, 1.0)
    height_in = 3.4 * len(rows) + 0.5
    fig = plt.figure(figsize=(11, height_in), dpi=100)
    # fixed margins in inches: room for each row's two-line title above and the axis label below
    grid = fig.add_gridspec(len(rows), 2, width_ratios=[2.2, 1.0], left=0.02, right=0.80, top=1 - 0.6 / height_in,
                            bottom=0.45 / height_in, wspace=0.08, hspace=0.35)
    for r, row in enumerate(rows):
        _draw_row(fig.add_subplot(grid[r, 0]), fig.add_subplot(grid[r, 1]), row, cmap, norm)
    bar = fig.add_axes([0.93, 0.1, 0.015, 0.8])
    fig.colorbar(plt.cm.ScalarMappable(cmap=cmap, norm=norm), cax=bar, label=value_label)
    fig.savefig(path)
    plt.close(fig)
