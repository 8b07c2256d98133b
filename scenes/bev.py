"""`awam scenes show` picture: the front camera beside an ego-frame bird's-eye view with the expert and
candidate trajectories coloured by PDM score (matplotlib, Agg backend)."""
from __future__ import annotations

import numpy as np

from scenes.frames import box_corners, rear_axle_to_center
from scenes.roadmap import X_MAX_M, X_MIN_M, Y_MAX_M, Y_MIN_M, road_rasters
from scenes.scene import Scene

VIEW_BACK_M, VIEW_AHEAD_M, VIEW_SIDE_M = 20.0, 80.0, 40.0


def draw_scene(scene: Scene, path: str, trajectories: np.ndarray | None = None,
               scores: np.ndarray | None = None, labels: list[str] | None = None) -> None:
    """Write a PNG to `path`. trajectories float [N, 8, 3] (ego frame), scores [N] in [0, 1]."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Polygon

    rasters = road_rasters(scene)
    fig = plt.figure(figsize=(12, 5.2), dpi=100)
    cam_ax = fig.add_axes([0.02, 0.30, 0.50, 0.55])
    cam_ax.imshow(scene.camera)
    cam_ax.set_title(f"{scene.scene_id}  {scene.scenario}  command: {scene.command_name}", fontsize=10)
    cam_ax.axis("off")
    strip_ax = fig.add_axes([0.02, 0.05, 0.50, 0.22])
    strip = np.concatenate([scene.future_camera[k] for k in (1, 3, 5, 7)], axis=1)
    strip_ax.imshow(strip)
    strip_ax.set_title("future camera at t = 1, 2, 3, 4 s (along the expert)", fontsize=9)
    strip_ax.axis("off")

    ax = fig.add_axes([0.57, 0.10, 0.33, 0.84])
    # Plot axes: horizontal = -y (left of the ego is left), vertical = x (forward is up).
    road = np.where(rasters.road > 0, 0.55, 0.95)
    road = np.where(rasters.markings > 0, 1.0, road)
    # Raster rows run down y and columns along x; transposed, rows are x (up) and columns are -y.
    ax.imshow(road.T, cmap="gray", vmin=0, vmax=1, origin="lower",
              extent=(-Y_MAX_M, -Y_MIN_M, X_MIN_M, X_MAX_M), interpolation="nearest")
    for a in range(scene.num_agents):
        if not scene.agent_valid[a, 0]:
            continue
        corners = box_corners(scene.agent_poses[a, 0].astype(np.float64), scene.agent_size[a, 0], scene.agent_size[a, 1])
        ax.add_patch(Polygon(np.stack([-corners[:, 1], corners[:, 0]], 1), closed=True, fc="tab:blue", ec="k", lw=0.6))
        future = scene.agent_poses[a][scene.agent_valid[a]]
        ax.plot(-future[:, 1], future[:, 0], color="tab:blue", lw=0.8, alpha=0.5)
    ego = box_corners(rear_axle_to_center(np.zeros(3), scene.rear_axle_to_center_m), scene.ego_length_m, scene.ego_width_m)
    ax.add_patch(Polygon(np.stack([-ego[:, 1], ego[:, 0]], 1), closed=True, fc="tab:green", ec="k", lw=0.8))
    history = scene.ego_history[:, :2]
    ax.plot(-history[:, 1], history[:, 0], "o-", color="gray", ms=3, lw=1, label="history")
    cmap = plt.get_cmap("RdYlGn")
    if trajectories is not None:
        for k, trajectory in enumerate(np.asarray(trajectories)):
            score = float(scores[k]) if scores is not None else 0.5
            line = np.concatenate([np.zeros((1, 3)), trajectory], axis=0)
            label = labels[k] if labels and k < len(labels) else None
            ax.plot(-line[:, 1], line[:, 0], "-", color=cmap(score), lw=1.6, alpha=0.9,
                    label=f"{label} ({score:.2f})" if label else None)
    expert = np.concatenate([np.zeros((1, 3)), scene.expert_trajectory], axis=0)
    ax.plot(-expert[:, 1], expert[:, 0], "k--", lw=1.2, label="expert")
    ax.set_xlim(-VIEW_SIDE_M, VIEW_SIDE_M)
    ax.set_ylim(-VIEW_BACK_M, VIEW_AHEAD_M)
    ax.set_aspect("equal")
    ax.set_xlabel("-y [m] (left <-> right)")
    ax.set_ylabel("x [m] (forward)")
    ax.legend(loc="lower left", fontsize=7)
    if trajectories is not None:
        mappable = plt.cm.ScalarMappable(cmap=cmap, norm=plt.Normalize(0, 1))
        fig.colorbar(mappable, cax=fig.add_axes([0.92, 0.10, 0.015, 0.8]), label="PDM score")
    fig.savefig(path)
    plt.close(fig)
