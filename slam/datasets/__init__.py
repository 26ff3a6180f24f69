"""Dataset readers, one module per on-disk layout, picked by :func:`guess_dataset`.

Stereo layouts (run folder, KITTI odometry, EuRoC MAV) share the :class:`StereoSource` protocol and
are registered in :data:`READERS`; :func:`guess_stereo_dataset` opens any of them by what is on disk.
"""

from __future__ import annotations

import os
from pathlib import Path

from slam.datasets.base import READERS, MonoFrame, MonoSource, ReaderSpec, StereoSource, guess_stereo_dataset, known_layouts
from slam.datasets.euroc import EurocCameraCalib, EurocStereo, ImuSamples
from slam.datasets.kitti import KittiMono, KittiStereo, read_kitti_calib
from slam.datasets.run_folder import RunFolder, RunFolderStereo
from slam.errors import DatasetError

__all__ = [
    "READERS",
    "EurocCameraCalib",
    "EurocStereo",
    "ImuSamples",
    "KittiMono",
    "KittiStereo",
    "MonoFrame",
    "MonoSource",
    "ReaderSpec",
    "RunFolder",
    "RunFolderStereo",
    "StereoSource",
    "guess_dataset",
    "guess_stereo_dataset",
    "read_kitti_calib",
]


def guess_dataset(path: str | os.PathLike[str]) -> RunFolder | StereoSource:
    """Pick the reader for ``path`` from what is on disk: a run folder (``rig.yaml``) as
    :class:`RunFolder`, otherwise any other registered stereo layout (KITTI, EuRoC)."""
    p = Path(path)
    if p.is_dir() and (p / "rig.yaml").is_file():
        return RunFolder(p)
    if p.is_dir():
        others = {k: s for k, s in READERS.items() if k != "run_folder"}
        for spec in others.values():
            if spec.matches(p):
                return spec.open(p)
        raise DatasetError(
            f"{p}: not a run folder (no rig.yaml; see docs/run_folder.md for the layout) and no other known "
            f"layout found (known layouts: {known_layouts()})"
        )
    raise DatasetError(f"{p}: no such run folder")
