"""`--on-error skip` for long runs over a directory of scenes (`awam trace`, `awam scenes score`).

`SkipLog(side_file, mode)`: wrap the work on one item in `with log.guard(path):`. In mode 'stop' an
exception escapes as the caller's usual error, re-raised as `ItemError` naming the file unless it already
does; in mode 'skip' it is swallowed, `(file, reason)` is appended to `items` and to the side file (JSON
Lines, one object {"file": ..., "reason": ...} per bad item, written only when something was skipped),
and `last_failed` is True until the next guard. KeyboardInterrupt and SystemExit always escape.
"""
from __future__ import annotations

import contextlib
import json
import os

MODES = ("stop", "skip")


class ItemError(ValueError):
    """One item of a directory run failed; the message starts with the item's file."""


class SkipLog:
    def __init__(self, side_file: str | os.PathLike, mode: str = "stop") -> None:
        if mode not in MODES:
            raise ValueError(f"on_error must be one of {MODES}, got {mode!r}")
        self.side_file, self.mode = str(side_file), mode
        self.items: list[tuple[str, str]] = []
        self.last_failed = False
        self._handle = None
        if mode == "skip" and os.path.exists(self.side_file):
            os.remove(self.side_file)  # the list of this run, not of an earlier one

    @contextlib.contextmanager
    def guard(self, path):
        self.last_failed = False
        try:
            yield
        except (KeyboardInterrupt, SystemExit):
            raise
        except Exception as exc:  # noqa: BLE001 - any failure of one item is reported with its file
            reason = " ".join(str(exc).split()) or type(exc).__name__
            if not isinstance(exc, ValueError):
                reason = f"{type(exc).__name__}: {reason}"
            if self.mode == "stop":
                if str(path) in reason:
                    raise
                raise ItemError(f"{path}: {reason}") from exc
            self.last_failed = True
            self._record(str(path), reason)

    def _record(self, file: str, reason: str) -> None:
        self.items.append((file, reason))
        if self._handle is None:
            self._handle = open(self.side_file, "a", encoding="utf-8")
        self._handle.write(json.dumps({"file": file, "reason": reason}) + "\n")
        self._handle.flush()

    def report(self, prog: str) -> int:
        """Print the skipped items on stderr; the exit status of the run (1 when any was skipped, else 0)."""
        import sys

        if not self.items:
            return 0
        print(f"{prog}: SKIPPED {len(self.items)} bad scene(s), listed in {self.side_file}:", file=sys.stderr)
        for file, reason in self.items:
            print(f"  {file}: {reason}", file=sys.stderr)
        return 1

    def close(self) -> None:
        if self._handle is not None:
            self._handle.close()
            self._handle = None
