"""Mean PDM score and components of named candidates over a set of scenes (for the notes and `score DIR`)."""
from __future__ import annotations

from collections import Counter
from collections.abc import Iterable

import numpy as np

from scenes.candidates import NAMED
from scenes.evaluator import COLUMNS, EPDMS_COLUMNS, evaluate
from scenes.scene import Scene


def summarize(scenes: Iterable[Scene], candidate_names: list[str], metric: str = "pdms", ep_reference: str = "pdm") -> dict:
    """{"scenes": n, "scenarios": {...}, "commands": {...}, "candidates": {name: {column: mean}}} under
    `metric` (pdms: NAVSIM v1.1 columns, epdms: v2.2 columns; NaN columns average to NaN)."""
    columns = EPDMS_COLUMNS if metric == "epdms" else COLUMNS
    unknown = [name for name in candidate_names if name not in NAMED]
    if unknown:
        raise ValueError(f"unknown candidate '{unknown[0]}' (choose from {', '.join(NAMED)})")
    sums = {name: {column: 0.0 for column in columns} for name in candidate_names}
    scenarios: Counter = Counter()
    commands: Counter = Counter()
    per_scenario: dict[str, list[float]] = {}
    count = 0
    for scene in scenes:
        trajectories = np.stack([NAMED[name](scene) for name in candidate_names])
        result = evaluate(scene, trajectories, metric=metric, ep_reference=ep_reference)
        for k, name in enumerate(candidate_names):
            for column in columns:
                sums[name][column] += float(result[column][k])
        scenarios[scene.scenario] += 1
        commands[scene.command_name] += 1
        per_scenario.setdefault(scene.scenario, []).append(float(result["score"][0]))
        count += 1
    means = {name: {column: round(total / max(count, 1), 4) for column, total in values.items()}
             for name, values in sums.items()}
    return {"scenes": count, "metric": metric, "ep_reference": ep_reference, "scenarios": dict(sorted(scenarios.items())), "commands": dict(sorted(commands.items())),
            "candidates": means,
            f"{candidate_names[0]}_score_by_scenario": {k: round(float(np.mean(v)), 4) for k, v in sorted(per_scenario.items())}}
