"""A minimal progress bar on stderr (no dependency): `for item in progress(iterable, total, label)`."""
from __future__ import annotations

import sys
import time
from collections.abc import Iterable, Iterator
from typing import TypeVar

T = TypeVar("T")


def progress(items: Iterable[T], total: int, label: str, stream=None, width: int = 30) -> Iterator[T]:
    stream = stream or sys.stderr
    start = time.monotonic()
    done = 0

    def draw() -> None:
        elapsed = time.monotonic() - start
        fraction = done / total if total else 1.0
        eta = elapsed / done * (total - done) if done else 0.0
        bar = "#" * int(width * fraction) + "-" * (width - int(width * fraction))
        stream.write(f"\r{label} [{bar}] {done}/{total} {elapsed:5.0f}s elapsed, {eta:4.0f}s left")
        stream.flush()

    draw()
    for item in items:
        yield item
        done += 1
        draw()
    stream.write("\n")
    stream.flush()
