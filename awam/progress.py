"""Progress bars for every long command (export, trace, scenes generate/score, train): tqdm, wrapped once.

On a terminal a bar redraws in place. When stderr is not a terminal (CI, a log file, a subprocess pipe)
it goes out as a plain line at the start, at most every NON_TTY_INTERVAL_S seconds, and at the end,
never as carriage returns. Format: `LABEL [#####.....] done/total elapsed<left note`.
"""
from __future__ import annotations

import io
import sys
from collections.abc import Iterable, Iterator
from typing import TypeVar

from tqdm import tqdm

T = TypeVar("T")
NON_TTY_INTERVAL_S = 10.0
BAR_FORMAT = "{desc} [{bar:30}] {n_fmt}/{total_fmt} {elapsed}<{remaining}{postfix}"


class _Lines(io.TextIOBase):
    """A file for tqdm that turns each redraw into one plain line (and drops repeats)."""

    def __init__(self, stream) -> None:
        self.stream, self._last = stream, None

    def write(self, text: str) -> int:
        for part in text.replace("\r", "\n").split("\n"):
            line = part.rstrip()
            if line and line != self._last:
                self.stream.write(line + "\n")
                self._last = line
        return len(text)

    def flush(self) -> None:
        self.stream.flush()


def _is_tty(stream) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):
        return False


def bar(total: int, label: str, stream=None) -> tqdm:
    """A bar to drive by hand: `.update(n)`, `.set_postfix_str(note)`, `.close()` (or use it as a context)."""
    stream = sys.stderr if stream is None else stream
    tty = _is_tty(stream)
    return tqdm(total=total, desc=label, file=stream if tty else _Lines(stream), bar_format=BAR_FORMAT, ascii=" #",
                mininterval=0.2 if tty else NON_TTY_INTERVAL_S, leave=True)


def progress(items: Iterable[T], total: int, label: str, stream=None) -> Iterator[T]:
    """`for item in progress(items, total, label)`: iterate with a bar on stderr (or `stream`)."""
    with bar(total, label, stream) as b:
        for item in items:
            yield item
            b.update(1)
