"""`for item in progress(iterable, total, label)`: the project's one progress bar (awam.progress, tqdm)."""
from __future__ import annotations

from awam.progress import progress

__all__ = ["progress"]
