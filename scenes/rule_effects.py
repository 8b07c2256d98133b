"""Measurements behind scenes/README.md's evaluator section (not used by the package itself).

    python -m scenes.rule_effects table DIR [--n 1000]   # expert / constant velocity / hard brake means,
                                                         # PDMS and EPDMS columns, EP under both references
    python -m scenes.rule_effects effects                # per-substitute effect on the fixtures x 35 candidates

`effects` re-runs the evaluator with one rule or substitute switched back at a time (by patching this
package's module attributes inside this process only) and prints a markdown table.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

FIXTURES = Path(__file__).resolve().parent / "fixtures"


def table(directory: str, n: int) -> dict:
    from scenes.candidates import NAMED
    from scenes.evaluator import COLUMNS, EPDMS_COLUMNS, evaluate_all
    from scenes.io import load_scene, scene_paths

    paths = sorted(scene_paths(directory))[:n]
    sums = {name: {"pdms": [], "epdms": []} for name in NAMED}
    expert_ref = []
    start = time.time()
    for path in paths:
        scene = load_scene(path)
        trajectories = np.stack([NAMED[name](scene) for name in NAMED])
        result = evaluate_all(scene, trajectories)
        for k, name in enumerate(NAMED):
            sums[name]["pdms"].append([result["pdms"][c][k] for c in COLUMNS])
            sums[name]["epdms"].append([result["epdms"][c][k] for c in EPDMS_COLUMNS])
        by_expert = evaluate_all(scene, trajectories[:1], ep_reference="expert")
        expert_ref.append([by_expert["pdms"]["ego_progress"][0], by_expert["pdms"]["score"][0],
                           by_expert["epdms"]["ego_progress"][0], by_expert["epdms"]["score"][0]])
    out = {"scenes": len(paths), "wall_s": round(time.time() - start, 1)}
    for name in NAMED:
        out[name] = {"pdms": dict(zip(COLUMNS, np.nanmean(sums[name]["pdms"], axis=0).round(4).tolist())),
                     "epdms": dict(zip(EPDMS_COLUMNS, np.nanmean(sums[name]["epdms"], axis=0).round(4).tolist()))}
    mean = np.mean(expert_ref, axis=0)
    out["expert_with_expert_ep_reference"] = {"pdms_ep": round(float(mean[0]), 4), "pdms": round(float(mean[1]), 4),
                                             "epdms_ep": round(float(mean[2]), 4), "epdms": round(float(mean[3]), 4)}
    return out


def fixture_candidates(scene) -> np.ndarray:
    """35 candidates: the 3 named ones, 20 noisy experts, 6 lateral offsets, 6 speed scalings."""
    from scenes.candidates import NAMED, lateral_offset

    base = [NAMED[name](scene) for name in NAMED]
    rng = np.random.default_rng(0)
    noisy = [(scene.expert_trajectory + rng.normal(0, 0.7, (8, 3)) * [1, 1, 0.03]).astype(np.float32) for _ in range(20)]
    offsets = [lateral_offset(scene, o) for o in (-3, -1.5, -0.5, 0.5, 1.5, 3)]
    speeds = [(scene.expert_trajectory * [f, 1, 1]).astype(np.float32) for f in (0.5, 0.8, 1.2, 1.5, 2.0, 0.3)]
    return np.stack(base + noisy + offsets + speeds)


def effects() -> list[str]:
    import scenes.evaluator as ev
    import scenes.lanes as lanes_mod
    import scenes.rollout as rollout_mod
    from scenes.frames import box_corners
    from scenes.io import iter_scenes

    scene_list = list(iter_scenes(FIXTURES))
    candidates = [fixture_candidates(s) for s in scene_list]
    lines = ["| variant | PDMS | EPDMS | NC | TTC v1.1 | C | EP v1.1 | DDC v2 | LK | TTC v2 |",
             "|---|---|---|---|---|---|---|---|---|---|"]

    def run(label, **kw):
        pdms, epdms, comps = [], [], []
        for scene, cand in zip(scene_list, candidates):
            scene._cache.clear()
            r = ev.evaluate_all(scene, cand, **kw)
            pdms.append(r["pdms"]["score"])
            epdms.append(r["epdms"]["score"])
            comps.append(np.stack([r["pdms"][k] for k in ("no_at_fault_collisions", "time_to_collision_within_bound",
                                                          "comfort", "ego_progress")]
                                  + [r["epdms"][k] for k in ("driving_direction_compliance", "lane_keeping",
                                                             "time_to_collision_within_bound")], axis=1))
        comp = np.concatenate(comps).mean(axis=0)
        lines.append(f"| {label} | {100 * np.concatenate(pdms).mean():.1f} | {100 * np.concatenate(epdms).mean():.1f} | "
                     + " | ".join(f"{x:.3f}" for x in comp) + " |")
        print(lines[-1], flush=True)

    run("as implemented")
    run("EP referenced to the expert", ep_reference="expert")
    saved = ev.AHEAD_DEG
    ev.AHEAD_DEG = 90.0
    run("TTC: every track ahead of the rear axle counts (close to the old rule)")
    ev.AHEAD_DEG = saved
    saved_ttc = ev._time_to_collision

    def tracks_cut_earlier(scene, agents, *args):
        # the scenes miss v1.1's tracks from 4.0 to 4.9 s; losing 0.9 s of tracks one second earlier
        # (after 3.1 s) shows the size of such a cut on the v1.1 TTC
        cut = dict(agents)
        cut["valid"] = agents["valid"].copy()
        cut["valid"][:, 32:] = False
        return saved_ttc(scene, cut, *args)

    ev._time_to_collision = tracks_cut_earlier
    run("TTC with tracks cut 0.9 s short (3.1 s): size of the missing 4.0-4.9 s")
    ev._time_to_collision = saved_ttc
    saved = lanes_mod.LaneMap.in_intersection
    lanes_mod.LaneMap.in_intersection = lambda self, xy: np.zeros(xy.shape[:-1], bool)
    run("no intersection layer")
    lanes_mod.LaneMap.in_intersection = saved
    saved = lanes_mod._route_strips
    lanes_mod._route_strips = lambda scene, seed, slices: (np.asarray(scene.strip_on_route, bool)
                                                           & np.asarray(scene.strip_direction_valid, bool))
    run("on-route lanes = the scene's strip_on_route only")
    lanes_mod._route_strips = saved
    saved = ev._agent_geometry

    def skip_t0(scene):
        g = saved(scene)
        ego0 = box_corners(np.array([[scene.rear_axle_to_center_m, 0.0, 0.0]]), scene.ego_length_m, scene.ego_width_m)
        at0 = ev._boxes_overlap(np.repeat(ego0, len(g["corners"]), axis=0), g["corners"][:, 0]) & g["valid"][:, 0]
        g["valid"] = g["valid"] & ~at0[:, None]
        return g

    ev._agent_geometry = skip_t0
    run("tracks overlapping at t = 0 skipped (the old rule)")
    ev._agent_geometry = saved
    saved = ev.rollout_kinematics

    def with_centripetal(*args, **kw):
        out = saved(*args, **kw)
        out["lat_acc"] = out["lon_speed"] * np.gradient(out["poses"][..., 2], 0.1, axis=1)
        return out

    ev.rollout_kinematics = with_centripetal
    run("centripetal lateral acceleration checked (a real vehicle's)")
    ev.rollout_kinematics = saved
    saved = rollout_mod.HEADING_FROM_MOTION_MPS
    rollout_mod.HEADING_FROM_MOTION_MPS = 1e12
    run("headings as planned, not from the motion")
    rollout_mod.HEADING_FROM_MOTION_MPS = saved
    return lines


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m scenes.rule_effects")
    sub = parser.add_subparsers(dest="what", required=True)
    t = sub.add_parser("table")
    t.add_argument("directory")
    t.add_argument("--n", type=int, default=1000)
    sub.add_parser("effects")
    args = parser.parse_args(argv)
    if args.what == "table":
        print(json.dumps(table(args.directory, args.n), indent=1))
    else:
        effects()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
