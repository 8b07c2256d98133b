"""One writer per output file: an exclusive, non-blocking advisory lock on `<file>.lock` (fcntl.flock).

`awam trace` (and anything else that appends to a long-lived output) takes the lock before it reads,
truncates or writes the file, so a second run on the same `--out` is refused at once instead of
interleaving lines. The lock belongs to the open file description: it is released when the writer
closes it or its process dies (no stale locks); the empty `.lock` file itself may stay behind.
"""
from __future__ import annotations

import fcntl
import os
from pathlib import Path


class OutputLocked(ValueError):
    """Another process (or another writer in this one) holds the output file."""


class OutputLock:
    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(str(path) + ".lock")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(self._fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(self._fd)
            self._fd = None
            raise OutputLocked(f"{path}: another writer holds it (lock {self.path}); wait for it to finish or "
                               "write to another file") from None

    def release(self) -> None:
        if self._fd is not None:
            fcntl.flock(self._fd, fcntl.LOCK_UN)
            os.close(self._fd)
            self._fd = None
