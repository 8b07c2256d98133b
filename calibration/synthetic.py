"""Synthetic traces for tests and examples: explicit Q, true scores and stage times written in the real
trace format (no runtime involved)."""
from __future__ import annotations

import numpy as np

from calibration.traces import COMMON_STAGES, EXIT_STAGES, TraceWriter, make_header, make_record


def write_synthetic_trace(path, q, true_scores=None, *, exits=(5, 9, 15, 18, 22, 30), exit_ms=None,
                          common_ms=None, scene_ids=None, bundle_sha="0" * 64, true_scores_epdms=None,
                          **header_extra) -> list[str]:
    """Write a trace with Q [n, J]; true_scores, true_scores_epdms [n, J] (0-1, NaN = none); exit_ms [n, J, 3] or [J, 3] or
    None (segment 2 ms, head 1 ms, scorer 0.5 ms); common_ms [n, S] or [S] or None (1 ms each)."""
    q = np.asarray(q, dtype=np.float64)
    n, J = q.shape
    ids = list(scene_ids) if scene_ids is not None else [f"scene{i:04d}" for i in range(n)]
    ex = np.broadcast_to(np.asarray(exit_ms if exit_ms is not None else [2.0, 1.0, 0.5], dtype=np.float64),
                         (n, J, len(EXIT_STAGES)))
    cm = np.broadcast_to(np.asarray(common_ms if common_ms is not None else 1.0, dtype=np.float64),
                         (n, len(COMMON_STAGES)))
    rng = np.random.default_rng(0)
    header = make_header(bundle_manifest_sha256=bundle_sha, exits=exits, **header_extra)
    with TraceWriter(path, header) as w:
        for i, sid in enumerate(ids):
            ts, te = (None if table is None else [None if np.isnan(v) else float(v) for v in table[i]]
                      for table in (true_scores, true_scores_epdms))
            w.append(make_record(
                scene_id=sid, seed=i, exits=exits, trajectories=rng.normal(size=(J, 8, 3)),
                components=rng.uniform(size=(J, 6)), q=q[i],
                exit_ms={e: dict(zip(EXIT_STAGES, ex[i, j])) for j, e in enumerate(exits)},
                common_ms=dict(zip(COMMON_STAGES, cm[i])), true_scores=ts, true_scores_epdms=te))
    return ids
