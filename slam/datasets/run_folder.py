"""Reader for the fieldgraph run folder (DESIGN.md, docs/run_folder.md)."""

from __future__ import annotations

import os
from pathlib import Path

from slam.build import GraphInputs
from slam.camera import Rig
from slam.errors import CalibrationError, DatasetError
from slam.geodesy import Datum
from slam.odometry import CameraOdometry, WheelOdometry
from slam.records import GnssFix, WheelOdom, read_gnss_csv, read_wheel_csv
from slam.trajectory import Trajectory


class RunFolder:
    """A recorded (or simulated) run: ``rig.yaml``, ``gnss.csv``, ``wheel.csv``, ``odometry/*.tum``,
    ``groundtruth.tum``. Files are read lazily and checked where they enter."""

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        if not (self.path / "rig.yaml").is_file():
            raise DatasetError(f"{self.path}: not a run folder (no rig.yaml)")
        self.rig = Rig.load(self.path / "rig.yaml")

    @property
    def has_groundtruth(self) -> bool:
        return (self.path / "groundtruth.tum").is_file()

    def groundtruth(self) -> Trajectory:
        return Trajectory.read(self.path / "groundtruth.tum")

    def gnss(self) -> list[GnssFix]:
        p = self.path / "gnss.csv"
        return read_gnss_csv(p) if p.is_file() else []

    def wheel(self) -> list[WheelOdom]:
        p = self.path / "wheel.csv"
        return read_wheel_csv(p) if p.is_file() else []

    def odometry_files(self) -> dict[str, Path]:
        d = self.path / "odometry"
        return {p.stem: p for p in sorted(d.glob("*.tum"))} if d.is_dir() else {}

    def camera_odometry(self) -> list[CameraOdometry]:
        """Every ``odometry/<camera-source>.tum``; ``vo_front`` uses ``cam_front``'s extrinsic, etc."""
        out = []
        for name, p in self.odometry_files().items():
            cam = "cam_" + name.removeprefix("vo_")
            if cam not in self.rig.cameras:
                raise CalibrationError(
                    f"{p}: odometry source {name!r} needs camera {cam!r} in rig.yaml (found: "
                    f"{', '.join(self.rig.cameras) or 'none'})"
                )
            out.append(CameraOdometry(name, Trajectory.read(p), self.rig.cameras[cam].T_base_cam))
        return out

    def images(self, camera: str, stream: str = "left") -> list[tuple[float, Path]]:
        """``cameras/<camera>/<stream>/<stamp_ns>.png`` in time order as (stamp s, path)."""
        d = self.path / "cameras" / camera / stream
        if not d.is_dir():
            return []
        out = []
        for p in d.glob("*.png"):
            try:
                ns = int(p.stem)
            except ValueError:
                raise DatasetError(f"{p}: image names must be the stamp in integer nanoseconds") from None
            out.append((ns * 1e-9, p))
        return sorted(out)

    @property
    def tags_yaml(self) -> Path | None:
        p = self.path / "tags.yaml"
        return p if p.is_file() else None

    def inputs(self) -> GraphInputs:
        """Everything the graph builder needs."""
        wheel = self.wheel()
        fixes = self.gnss()
        datum = self.rig.datum
        if fixes and datum is None:
            # The datum defaults to the first fix that is not 'none' (DESIGN.md).
            first = next((f for f in fixes if f.fix != "none"), None)
            datum = Datum(first.lat, first.lon, first.alt) if first else None
        return GraphInputs(
            odometry=self.camera_odometry(),
            wheel=WheelOdometry(wheel) if len(wheel) >= 2 else None,
            gnss=fixes,
            datum=datum,
            T_base_antenna=self.rig.T_base_antenna,
        )
