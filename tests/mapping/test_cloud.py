"""mapping.cloud: RGB-D back-projection, file round trips, text clouds, bad files."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from mapping.cloud import Cloud, load_cloud, read_protolidar_csv, rgbd_to_cloud, save_cloud
from slam.camera import CameraModel
from slam.errors import DatasetError

CAM = CameraModel(64, 48, 50.0, 52.0, 31.2, 23.7)


def test_rgbd_to_cloud_back_projects_a_plane_exactly() -> None:
    depth = np.full((48, 64), 1.5, dtype=np.float32)
    rgb = np.random.default_rng(0).integers(0, 256, (48, 64, 3), dtype=np.uint8)
    c = rgbd_to_cloud(rgb, depth, CAM)
    assert len(c) == 48 * 64 and np.allclose(c.points[:, 2], 1.5)
    v, u = np.mgrid[0:48, 0:64]
    uv = CAM.project(c.points)
    assert np.allclose(uv, np.column_stack([u.ravel(), v.ravel()]), atol=1e-9)
    assert c.colors is not None and np.allclose(c.colors, rgb.reshape(-1, 3) / 255.0)


def test_rgbd_to_cloud_tilted_plane_range_and_stride() -> None:
    # the plane z = 1 + 0.5 x seen by the camera: depth(u) = 1 / (1 - 0.5 (u - cx) / fx)
    v, u = np.mgrid[0:48, 0:64]
    depth = (1.0 / (1.0 - 0.5 * (u - CAM.cx) / CAM.fx)).astype(np.float64)
    depth[0, 0] = 0.0
    depth[1, 1] = np.nan
    depth[2, 2] = 20.0
    c = rgbd_to_cloud(None, depth, CAM)
    assert len(c) == 48 * 64 - 3 and c.colors is None
    assert np.allclose(c.points[:, 2], 1.0 + 0.5 * c.points[:, 0], atol=1e-12)
    s = rgbd_to_cloud(None, depth, CAM, stride=2)
    assert len(s) == 24 * 32 - 2  # (0,0) and (2,2) are on the stride-2 lattice, (1,1) is not
    with pytest.raises(DatasetError, match="depth image"):
        rgbd_to_cloud(None, depth[:-1], CAM)


def _cloud(n: int = 500, seed: int = 1) -> Cloud:
    rng = np.random.default_rng(seed)
    nrm = rng.normal(size=(n, 3))
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    return Cloud(rng.uniform(-2, 2, (n, 3)), rng.integers(0, 256, (n, 3)) / 255.0, nrm)


@pytest.mark.parametrize("suffix", [".ply", ".pcd"])
def test_ply_pcd_round_trip(tmp_path: Path, suffix: str) -> None:
    c = _cloud()
    p = tmp_path / "sub" / f"cloud{suffix}"
    save_cloud(p, c)
    r = load_cloud(p)
    assert np.allclose(r.points, c.points, atol=1e-6)
    assert r.colors is not None and np.allclose(r.colors, c.colors, atol=1 / 255)  # type: ignore[arg-type]
    assert r.normals is not None and np.allclose(r.normals, c.normals, atol=1e-6)  # type: ignore[arg-type]
    assert not [f for f in p.parent.iterdir() if f.name.startswith(".")]  # no temporary left behind


def test_las_round_trip(tmp_path: Path) -> None:
    import laspy

    c = _cloud()
    las = laspy.create(point_format=2, file_version="1.2")
    las.header.scales = [0.0001] * 3
    las.header.offsets = [0.0] * 3
    las.x, las.y, las.z = c.points.T
    rgb16 = np.round(c.colors * 65535).astype(np.uint16)  # type: ignore[operator]
    las.red, las.green, las.blue = rgb16.T
    p = tmp_path / "cloud.las"
    las.write(p)
    r = load_cloud(p)
    assert np.allclose(r.points, c.points, atol=1e-4)
    assert r.colors is not None and np.allclose(r.colors, c.colors, atol=1e-4)  # type: ignore[arg-type]


def test_text_clouds(tmp_path: Path) -> None:
    p = tmp_path / "a.csv"
    p.write_text("x,y,z\n0,0,1\n1.5,-2,3\n")
    r = load_cloud(p)
    assert np.allclose(r.points, [[0, 0, 1], [1.5, -2, 3]]) and r.colors is None
    p = tmp_path / "b.xyz"
    p.write_text("0 0 1 255 0 0\n\n1 1 1 0 128 255\n")
    r = load_cloud(p)
    assert r.colors is not None and np.allclose(r.colors, [[1, 0, 0], [0, 128 / 255, 1]])
    p.write_text("0 0 1\n1 nope 1\n")
    with pytest.raises(DatasetError, match="line 2"):
        load_cloud(p)
    p.write_text("0 0 1\n1 1\n")
    with pytest.raises(DatasetError, match="line 2.*columns"):
        load_cloud(p)
    p.write_text("0 0\n")
    with pytest.raises(DatasetError, match="line 1"):
        load_cloud(p)


def test_bad_files_raise_dataset_error(tmp_path: Path) -> None:
    with pytest.raises(DatasetError, match="no such"):
        load_cloud(tmp_path / "missing.ply")
    bad = tmp_path / "cloud.obj"
    bad.write_text("v 0 0 0\n")
    with pytest.raises(DatasetError, match="unknown point-cloud format"):
        load_cloud(bad)
    for name in ("empty.ply", "empty.pcd", "empty.csv"):
        (tmp_path / name).write_bytes(b"")
        with pytest.raises(DatasetError, match="no points"):
            load_cloud(tmp_path / name)
    (tmp_path / "junk.las").write_bytes(b"not a las file")
    with pytest.raises(DatasetError, match="LAS"):
        load_cloud(tmp_path / "junk.las")
    with pytest.raises(DatasetError, match="can write"):
        save_cloud(tmp_path / "out.las", _cloud(5))
    (tmp_path / "header.csv").write_text("V1_width_x,V2_height_y\n1,2\n")
    with pytest.raises(DatasetError, match="line 2"):
        load_cloud(tmp_path / "header.csv")


def test_protolidar_reader(data_dir: Path, tmp_path: Path) -> None:
    c = load_cloud(data_dir / "protolidar_grapevine_lidar" / "LIDAR_data_xyz.csv")
    assert len(c) == 10108 - 3492 and c.colors is None
    rng_m = np.hypot(c.points[:, 0], c.points[:, 1])
    assert rng_m.max() < 8.18 and rng_m.min() > 0.1  # metres now, no-echo codes gone
    assert 0.0 < c.points[:, 2].min() < 0.02 and 5.7 < c.points[:, 2].max() < 5.8
    p = tmp_path / "scan.csv"
    p.write_text("V1_width_x,V2_height_y,V3_front_z\n500,-300,0.5\n0,-8191,0.5\n")
    r = read_protolidar_csv(p)
    assert np.allclose(r.points, [[0.5, -0.3, 0.5]])
