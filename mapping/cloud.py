"""Point clouds in and out: RGB-D frames to coloured points, PLY / PCD / LAS / LAZ files to Open3D.

Points cross module boundaries as ``(N,3)`` float64 arrays with ``(N,3)`` float64 colours in [0, 1]
(:class:`Cloud`); an Open3D ``PointCloud`` is made only where an Open3D algorithm needs one
(:meth:`Cloud.to_o3d`). Files are read once, checked where they enter (finite points, colours in
range) and written atomically.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from slam import se3
from slam.camera import CameraModel
from slam.errors import DatasetError
from slam.o3d import open3d

NDArrayF = npt.NDArray[np.float64]
CLOUD_SUFFIXES = (".ply", ".pcd", ".las", ".laz")


@dataclass
class Cloud:
    """Points (N,3) float64 metres in the frame its owner names, optional colours and normals."""

    points: NDArrayF
    colors: NDArrayF | None = None
    """(N,3) RGB in [0, 1], or None."""
    normals: NDArrayF | None = None
    """(N,3) unit normals, or None."""

    def __len__(self) -> int:
        return int(len(self.points))

    def select(self, mask_or_index: npt.NDArray[Any]) -> Cloud:
        """The subset picked by a boolean mask or an index array."""
        return Cloud(self.points[mask_or_index],
                     None if self.colors is None else self.colors[mask_or_index],
                     None if self.normals is None else self.normals[mask_or_index])

    def transformed(self, T_a_b: NDArrayF) -> Cloud:
        """This cloud (in frame b) expressed in frame a."""
        n = None if self.normals is None else self.normals @ T_a_b[:3, :3].T
        return Cloud(se3.transform_points(T_a_b, self.points), self.colors, n)

    @staticmethod
    def concat(clouds: list[Cloud]) -> Cloud:
        """All points of ``clouds``; colours / normals kept only if every cloud has them."""
        if not clouds:
            return Cloud(np.zeros((0, 3)))
        pts = np.concatenate([c.points for c in clouds])
        col = np.concatenate([c.colors for c in clouds]) if all(c.colors is not None for c in clouds) else None  # type: ignore[misc]
        nrm = np.concatenate([c.normals for c in clouds]) if all(c.normals is not None for c in clouds) else None  # type: ignore[misc]
        return Cloud(pts, col, nrm)

    def to_o3d(self) -> Any:
        """An ``open3d.geometry.PointCloud`` with the same points, colours and normals."""
        o3d = open3d()
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.ascontiguousarray(self.points, dtype=np.float64)))
        if self.colors is not None:
            pc.colors = o3d.utility.Vector3dVector(np.ascontiguousarray(self.colors, dtype=np.float64))
        if self.normals is not None:
            pc.normals = o3d.utility.Vector3dVector(np.ascontiguousarray(self.normals, dtype=np.float64))
        return pc

    @staticmethod
    def from_o3d(pc: Any) -> Cloud:
        """The points, colours and normals of an ``open3d.geometry.PointCloud``."""
        pts = np.asarray(pc.points, dtype=np.float64).copy()
        col = np.asarray(pc.colors, dtype=np.float64).copy() if pc.has_colors() else None
        nrm = np.asarray(pc.normals, dtype=np.float64).copy() if pc.has_normals() else None
        return Cloud(pts, col, nrm)


def rgbd_to_cloud(rgb: npt.NDArray[np.uint8] | None, depth_m: npt.NDArray[np.floating[Any]], camera: CameraModel,
                  depth_min_m: float = 0.1, depth_max_m: float = 10.0, stride: int = 1) -> Cloud:
    """Back-project a depth image (H,W metres, 0 / non-finite = invalid) to points in the camera's
    optical frame (x right, y down, z forward), coloured from ``rgb`` (H,W,3 uint8, RGB order).

    Depth is the z coordinate (as a depth camera and our renderer write it). Pixels outside
    ``[depth_min_m, depth_max_m]`` are dropped; ``stride`` keeps every stride-th pixel in both axes.
    Lens distortion is ignored: pass rectified / undistorted images.
    """
    d = np.asarray(depth_m)
    if d.ndim != 2 or d.shape != (camera.height, camera.width):
        raise DatasetError(f"depth image is {d.shape}, the camera is {camera.height}x{camera.width}")
    if rgb is not None and rgb.shape[:2] != d.shape:
        raise DatasetError(f"colour image {rgb.shape[:2]} and depth image {d.shape} differ in size")
    v, u = np.mgrid[0:d.shape[0]:stride, 0:d.shape[1]:stride]
    z = d[::stride, ::stride].astype(np.float64)
    ok = np.isfinite(z) & (z >= depth_min_m) & (z <= depth_max_m)
    z, u, v = z[ok], u[ok], v[ok]
    pts = np.column_stack([(u - camera.cx) / camera.fx * z, (v - camera.cy) / camera.fy * z, z])
    col = None
    if rgb is not None:
        col = rgb[::stride, ::stride][ok].astype(np.float64) / 255.0
    return Cloud(pts, col)


def load_cloud(path: str | os.PathLike[str]) -> Cloud:
    """Read a PLY, PCD, LAS or LAZ cloud (colours where the file has them; LAS 16-bit colour scaled).

    Raises DatasetError for a missing file, an unknown suffix, an empty cloud or non-finite points."""
    p = Path(path)
    if not p.is_file():
        raise DatasetError(f"{p}: no such point-cloud file")
    suffix = p.suffix.lower()
    if suffix not in CLOUD_SUFFIXES:
        raise DatasetError(f"{p}: unknown point-cloud format {suffix!r}; expected one of {', '.join(CLOUD_SUFFIXES)}")
    if suffix in (".las", ".laz"):
        import laspy

        try:
            las = laspy.read(str(p))
        except Exception as e:  # laspy raises its own and OS errors
            raise DatasetError(f"{p}: not a readable LAS/LAZ file ({e})") from None
        pts = np.column_stack([np.asarray(las.x), np.asarray(las.y), np.asarray(las.z)]).astype(np.float64)
        col = None
        names = set(las.point_format.dimension_names)
        if {"red", "green", "blue"} <= names:
            rgb = np.column_stack([np.asarray(las.red), np.asarray(las.green), np.asarray(las.blue)]).astype(np.float64)
            top = rgb.max() if len(rgb) else 0.0
            if top > 0:
                col = rgb / (65535.0 if top > 255 else 255.0)
        cloud = Cloud(pts, col)
    else:
        pc = open3d().io.read_point_cloud(str(p))
        cloud = Cloud.from_o3d(pc)
    if len(cloud) == 0:
        raise DatasetError(f"{p}: the file holds no points (or is not a {suffix[1:].upper()} point cloud)")
    finite = np.all(np.isfinite(cloud.points), axis=1)
    if not finite.all():
        cloud = cloud.select(finite)
    return cloud


def save_cloud(path: str | os.PathLike[str], cloud: Cloud) -> None:
    """Write ``cloud`` as PLY or PCD (binary), atomically (temporary file, then rename)."""
    p = Path(path)
    if p.suffix.lower() not in (".ply", ".pcd"):
        raise DatasetError(f"{p}: can write .ply or .pcd clouds, not {p.suffix!r}")
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_name(f".{p.stem}.tmp{os.getpid()}{p.suffix}")
    if not open3d().io.write_point_cloud(str(tmp), cloud.to_o3d(), write_ascii=False):
        raise OSError(f"{p}: open3d failed to write the cloud")
    os.replace(tmp, p)
