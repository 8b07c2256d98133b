"""Train / val scene directories for CLI tests: symlinks to the committed fixture scenes in tmp_path."""
from pathlib import Path

FIXTURES = Path(__file__).resolve().parents[1] / "scenes" / "fixtures"


def fixture_split(tmp_path: Path, n_train: int = 6, val: tuple[int, int] = (20, 22)) -> tuple[Path, Path]:
    """(tmp_path/train with the first n_train fixture scenes, tmp_path/val with fixtures val[0]:val[1])."""
    scenes = sorted(FIXTURES.glob("*.npz"))
    train, val_dir = tmp_path / "train", tmp_path / "val"
    for directory, files in ((train, scenes[:n_train]), (val_dir, scenes[val[0]:val[1]])):
        directory.mkdir()
        for f in files:
            (directory / f.name).symlink_to(f)
    return train, val_dir
