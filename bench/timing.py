"""Interleaved side-by-side timing: every arm runs on every frame, in a rotating order.

`interleave(arms, frames, warmup, clock)` calls each arm (a callable taking one frame) once per frame;
the order rotates by one arm per frame so that no arm always runs first (cold caches) or right after the
same neighbour. Only frames after `warmup` are kept. `clock` returns seconds (time.perf_counter by
default; tests pass a fake clock).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable


@dataclass
class ArmSamples:
    name: str
    ms: list[float] = field(default_factory=list)
    results: list = field(default_factory=list)
    frame_index: list[int] = field(default_factory=list)


def interleave(arms: dict[str, Callable], frames: list, warmup: int = 0, clock: Callable[[], float] = time.perf_counter,
               on_frame: Callable[[int], None] | None = None) -> dict[str, ArmSamples]:
    names = list(arms)
    out = {n: ArmSamples(n) for n in names}
    for k, frame in enumerate(frames):
        shift = k % len(names) if names else 0
        for name in names[shift:] + names[:shift]:
            t = clock()
            result = arms[name](frame)
            ms = (clock() - t) * 1e3
            if k >= warmup:
                out[name].ms.append(ms)
                out[name].results.append(result)
                out[name].frame_index.append(k)
        if on_frame is not None:
            on_frame(k)
    return out
