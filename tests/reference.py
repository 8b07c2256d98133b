"""Reference state-dict tables (key<TAB>shape<TAB>numel), copied from the team's shared/reference into
tests/data so that a clean clone checks them without the shared folder. Missing tables fail loudly."""
from pathlib import Path

DATA = Path(__file__).resolve().parent / "data"


def reference_table(name: str) -> Path:
    path = DATA / name
    if not path.is_file():
        raise FileNotFoundError(f"reference table {path} is missing from the repository")
    return path
