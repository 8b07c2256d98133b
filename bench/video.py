"""P5 hook: planning / full video generation, for bundles exported `--with-video` (the world-model issue).

`video_generation_arm(bundle, threads)` returns a callable taking one bench frame (bench.ratio_bench.
BenchFrame) and generating the full video with the bundle's video graphs, or None when the bundle has no
video graphs; the ratio table then says "not in this bundle". The video path fills this function in;
nothing else in bench needs to change.
"""
from __future__ import annotations

from typing import Callable

VIDEO_GRAPH_KINDS = ("video_prologue", "video_head", "video_decoder")


def video_generation_arm(bundle, threads: int | None) -> Callable | None:
    kinds = {spec.kind for spec in bundle.graphs.values()}
    if not kinds & set(VIDEO_GRAPH_KINDS):
        return None
    # The --with-video runtime path provides the generation call; until it exists, report it as absent.
    return None
