"""Dataset readers, one module per on-disk layout, picked by :func:`guess_dataset`."""

from __future__ import annotations

import os
from pathlib import Path

from slam.datasets.run_folder import RunFolder
from slam.errors import DatasetError

__all__ = ["RunFolder", "guess_dataset"]


def guess_dataset(path: str | os.PathLike[str]) -> RunFolder:
    """Pick the reader for ``path`` from what is on disk."""
    p = Path(path)
    if p.is_dir() and (p / "rig.yaml").is_file():
        return RunFolder(p)
    if p.is_dir():
        raise DatasetError(f"{p}: not a run folder (no rig.yaml); see docs/run_folder.md for the layout")
    raise DatasetError(f"{p}: no such run folder")
