"""mapping.enhance: each step removes what it should on small synthetic clouds; config errors; real clouds."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from mapping.cloud import Cloud, load_cloud
from mapping.enhance import (
    STEPS,
    ClusterConfig,
    CropConfig,
    EnhanceConfig,
    InvalidConfig,
    NormalsConfig,
    RadiusConfig,
    VoxelConfig,
    crop_for_camera,
    enhance,
    enhance_config_from_dict,
    enhance_config_to_dict,
)
from slam.camera import CameraModel
from slam.errors import ConfigError

METHODS = ("grid", "open3d")


def only(step: str, **kw: object) -> EnhanceConfig:
    """A config with every step off but ``step`` (its fields from ``kw``)."""
    off = {name: dataclasses.replace(getattr(EnhanceConfig(), name), enabled=False) for name in STEPS}
    off[step] = dataclasses.replace(getattr(EnhanceConfig(), step), **{"enabled": True, **kw})
    return EnhanceConfig(**off)


def plane(n: int = 101, spacing_m: float = 0.005, z_m: float = 1.0) -> np.ndarray:
    """A square grid of n x n points at depth z_m (camera frame), centred on the optical axis."""
    s = (np.arange(n) - (n - 1) / 2) * spacing_m
    x, y = np.meshgrid(s, s)
    return np.column_stack([x.ravel(), y.ravel(), np.full(x.size, z_m)])


@pytest.mark.parametrize("method", METHODS)
def test_radius_removes_isolated_outliers(method: str) -> None:
    rng = np.random.default_rng(0)
    wall = plane()
    # 12 isolated points 0.2-0.4 m in front of the wall, at least 0.1 m from each other
    outliers = np.column_stack([np.linspace(-0.22, 0.22, 12), rng.uniform(-0.2, 0.2, 12), rng.uniform(0.6, 0.8, 12)])
    cloud = Cloud(np.concatenate([wall, outliers]))
    out, rep = enhance(cloud, only("radius", method=method))
    assert rep.removed["radius"] == 12
    assert len(out) == len(wall) and np.allclose(out.points, wall)
    assert sum(v for k, v in rep.removed.items() if k != "radius") == 0


@pytest.mark.parametrize("method", METHODS)
def test_cluster_removes_small_far_cluster(method: str) -> None:
    rng = np.random.default_rng(1)
    wall = plane()
    clump = rng.normal((0.0, 0.0, 0.5), 0.004, (25, 3))  # 25 points within ~1 cm, 0.5 m in front of the wall
    cloud = Cloud(np.concatenate([wall, clump]))
    out, rep = enhance(cloud, only("cluster", method=method, min_points=5, min_cluster_points=40))
    assert rep.removed["cluster"] == 25
    assert np.allclose(out.points, wall)
    # a clump at or above the size limit stays
    _, rep = enhance(cloud, only("cluster", method=method, min_points=5, min_cluster_points=25))
    assert rep.removed["cluster"] == 0


def test_crop_depth_frustum_and_box() -> None:
    rng = np.random.default_rng(2)
    cam = CameraModel(640, 480, 385.0, 385.0, 319.5, 239.5)
    pts = rng.uniform((-3, -3, -1), (3, 3, 4), (20000, 3))
    crop = crop_for_camera(cam, 0.04, 0.2, 3.0)
    out, rep = enhance(Cloud(pts), only("crop", **{f.name: getattr(crop, f.name) for f in dataclasses.fields(crop)}))
    z = pts[:, 2]
    front = z > 0
    uv = np.full((len(pts), 2), np.nan)
    uv[front] = cam.project(pts[front])
    inside = (front & (z >= 0.2) & (z <= 3.0) & (uv[:, 0] >= 0.04 * 640 - 0.5) & (uv[:, 0] <= 0.96 * 640 - 0.5)
              & (uv[:, 1] >= 0.04 * 480 - 0.5) & (uv[:, 1] <= 0.96 * 480 - 0.5))
    assert rep.removed["crop"] == int((~inside).sum()) > 0
    assert np.array_equal(out.points, pts[inside])
    # the default crop is that of the 640x480 side camera with a 4 % border
    assert np.allclose(CropConfig().x_over_z, crop.x_over_z) and np.allclose(CropConfig().y_over_z, crop.y_over_z)
    # a box alone
    box = dict(depth_min_m=None, depth_max_m=None, x_over_z=None, y_over_z=None, box_min_m=(-1.0, -0.5, 0.0),
               box_max_m=(1.0, 0.5, 2.0))
    out, rep = enhance(Cloud(pts), only("crop", **box))
    want = np.all((pts >= (-1, -0.5, 0)) & (pts <= (1, 0.5, 2)), axis=1)
    assert len(out) == int(want.sum()) and rep.removed["crop"] == int((~want).sum())
    # nothing to crop with CropConfig.none()
    _, rep = enhance(Cloud(pts), EnhanceConfig.file_cloud(**{s: dataclasses.replace(getattr(EnhanceConfig(), s),
                                                                                    enabled=False)
                                                             for s in STEPS if s != "crop"}))
    assert rep.removed["crop"] == 0


def test_invalid_drops_nonfinite_and_zero_points() -> None:
    pts = plane(11)
    pts[3] = np.nan
    pts[5, 2] = np.inf
    pts[7] = 0.0
    col = np.full((len(pts), 3), 0.5)
    col[9, 1] = np.nan
    out, rep = enhance(Cloud(pts, col), only("invalid"))
    assert rep.removed["invalid"] == 4 and len(out) == len(pts) - 4
    _, rep = enhance(Cloud(pts, col), only("invalid", drop_origin=False))
    assert rep.removed["invalid"] == 3


def test_voxel_count_and_colour_average_on_known_grid() -> None:
    # 10 x 10 x 2 voxels of 1 cm, each holding 8 points at +-2 mm around its centre; colours 0 and 1.
    # (+-2 mm, not +-2.5: open3d anchors its lattice half a voxel below the cloud's minimum corner,
    # 0.7 mm off this one; the groups fall in one voxel each either way.)
    centres = (np.stack(np.meshgrid(np.arange(10), np.arange(10), np.arange(2), indexing="ij"), -1).reshape(-1, 3)
               + 0.5) * 0.01 + (0.0, 0.0, 1.0)
    corners = np.stack(np.meshgrid(*[[-0.002, 0.002]] * 3, indexing="ij"), -1).reshape(-1, 3)
    pts = (centres[:, None, :] + corners[None]).reshape(-1, 3)
    col = np.tile(np.repeat([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]], 4, axis=0), (len(centres), 1))
    out, rep = enhance(Cloud(pts, col), only("voxel", size_m=0.01))
    assert len(out) == 200 and rep.removed["voxel"] == len(pts) - 200
    order = np.lexsort(out.points.T[::-1])
    assert np.allclose(out.points[order], centres[np.lexsort(centres.T[::-1])], atol=1e-9)
    assert out.colors is not None and np.allclose(out.colors, 0.5)


@pytest.mark.parametrize("method", METHODS)
def test_normals_face_the_viewpoint(method: str) -> None:
    wall = plane(61, 0.005, 1.0)
    out, _ = enhance(Cloud(wall), only("normals", method=method))
    assert out.normals is not None and np.allclose(out.normals, (0, 0, -1), atol=1e-6)
    out, _ = enhance(Cloud(wall), only("normals", method=method), viewpoint=np.array([0.0, 0.0, 5.0]))
    assert out.normals is not None and np.allclose(out.normals, (0, 0, 1), atol=1e-6)
    # a sphere seen from its centre: every normal along the radius, pointing in
    rng = np.random.default_rng(3)
    d = rng.normal(size=(20000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    centre = np.array([0.2, -0.1, 1.5])
    out, _ = enhance(Cloud(centre + 0.3 * d), only("normals", method=method), viewpoint=centre)
    assert out.normals is not None
    cos = np.einsum("ij,ij->i", out.normals, -d)
    assert np.all(cos > 0) and np.median(cos) > 0.99
    assert np.allclose(np.linalg.norm(out.normals, axis=1), 1.0)


def test_closed_form_smallest_eigenvector_matches_eigh() -> None:
    from mapping.enhance import _smallest_eigenvectors

    rng = np.random.default_rng(7)
    x = rng.normal(size=(2000, 12, 3)) * (1.0, 0.3, 0.01)  # flat, elongated neighbourhoods
    x = x @ np.linalg.qr(rng.normal(size=(2000, 3, 3)))[0]
    cov = np.einsum("mki,mkj->mij", x, x) / 12
    degenerate = np.array([np.zeros((3, 3)), np.diag([1.0, 0.0, 0.0]), np.eye(3), np.diag([2.0, 2.0, 1.0])])
    cov = np.concatenate([cov, degenerate])
    vec = _smallest_eigenvectors(cov)
    lam = np.linalg.eigvalsh(cov)[:, 0]
    assert np.allclose(np.linalg.norm(vec, axis=1), 1.0)
    assert np.allclose(np.einsum("mij,mj->mi", cov, vec), lam[:, None] * vec, atol=1e-12)
    assert np.allclose(np.abs(vec[-1]), (0, 0, 1))


def test_disabled_steps_remove_nothing() -> None:
    rng = np.random.default_rng(4)
    pts = np.concatenate([plane(), rng.uniform(-2, 2, (200, 3)), [[np.nan, 0, 1], [0, 0, 0]]])
    off = EnhanceConfig(**{s: dataclasses.replace(getattr(EnhanceConfig(), s), enabled=False) for s in STEPS})
    cloud = Cloud(pts.copy())
    out, rep = enhance(cloud, off)
    assert rep.n_in == rep.n_out == len(pts) and set(rep.removed) == set(STEPS)
    assert all(v == 0 for v in rep.removed.values()) and all(v == 0.0 for v in rep.seconds.values())
    assert out.points is not cloud.points and np.array_equal(out.points, pts, equal_nan=True)
    # each step off on its own: its slot stays 0 while the others run
    for s in STEPS:
        cfg = dataclasses.replace(EnhanceConfig(), **{s: dataclasses.replace(getattr(EnhanceConfig(), s), enabled=False)})
        _, rep = enhance(Cloud(pts.copy()), cfg)
        assert rep.removed[s] == 0 and rep.seconds[s] == 0.0


def test_defaults_on_a_noisy_wall_and_report() -> None:
    rng = np.random.default_rng(5)
    wall = plane(301, 0.0025, 1.0) + rng.normal(0, 0.001, (301 * 301, 3))  # 0.75 m square at 1 m
    specks = rng.uniform((-0.3, -0.2, 0.5), (0.3, 0.2, 0.9), (300, 3))  # inside the frustum
    far = rng.uniform((-0.2, -0.2, 3.2), (0.2, 0.2, 4.0), (100, 3))
    cloud = Cloud(np.concatenate([wall, specks, far]), rng.uniform(0, 1, (len(wall) + 400, 3)))
    before = cloud.points.copy()
    out, rep = enhance(cloud)
    assert np.array_equal(cloud.points, before)  # the input is not modified
    assert rep.removed["crop"] == 100
    assert rep.removed["radius"] + rep.removed["cluster"] >= 250  # the 300 specks are isolated (a few pair up)
    assert out.normals is not None and np.all(out.normals[:, 2] < 0)
    assert abs(np.median(out.points[:, 2]) - 1.0) < 0.005
    assert rep.n_in == len(cloud) and rep.n_out == len(out) == rep.n_in - sum(rep.removed.values())
    d = rep.as_dict()
    json.dumps(d)
    assert d["total_s"] == pytest.approx(sum(rep.seconds.values()))


def test_grid_and_open3d_agree_on_a_noisy_wall() -> None:
    rng = np.random.default_rng(6)
    wall = plane(201, 0.005, 1.0) + rng.normal(0, 0.002, (201 * 201, 3))
    specks = rng.uniform((-0.45, -0.45, 0.3), (0.45, 0.45, 0.8), (200, 3))
    cloud = Cloud(np.concatenate([wall, specks]))
    outs = {}
    for m in METHODS:
        cfg = dataclasses.replace(EnhanceConfig(), radius=RadiusConfig(method=m), cluster=ClusterConfig(method=m),  # type: ignore[arg-type]
                                  normals=NormalsConfig(method=m))  # type: ignore[arg-type]
        outs[m], _ = enhance(cloud, cfg)
    g, o = outs["grid"], outs["open3d"]
    assert abs(len(g) - len(o)) <= 0.01 * len(o)
    assert g.normals is not None and o.normals is not None
    assert np.median(np.abs(g.normals[:, 2])) > 0.99 and np.median(np.abs(o.normals[:, 2])) > 0.99


def test_config_from_dict_round_trip_and_presets() -> None:
    assert enhance_config_from_dict({}) == EnhanceConfig()
    assert enhance_config_from_dict({"preset": "file"}) == EnhanceConfig.file_cloud()
    cfg = enhance_config_from_dict({"voxel": {"size_m": 0.02}, "crop": {"box_min_m": [0, 0, 0], "box_max_m": [1, 1, 1]},
                                    "cluster": {"method": "open3d", "min_cluster_points": 50}})
    assert cfg.voxel.size_m == 0.02 and cfg.crop.box_max_m == (1.0, 1.0, 1.0) and cfg.cluster.method == "open3d"
    assert cfg.radius == RadiusConfig()
    doc = json.loads(json.dumps(enhance_config_to_dict(cfg)))
    assert enhance_config_from_dict(doc) == cfg
    assert enhance_config_from_dict(enhance_config_to_dict(EnhanceConfig.file_cloud())) == EnhanceConfig.file_cloud()


@pytest.mark.parametrize(("doc", "field"), [
    ({"radius": {"radius_m": -0.03}}, "enhance.radius.radius_m"),
    ({"radius": {"radius_m": "3cm"}}, "enhance.radius.radius_m"),
    ({"radius": {"min_neighbors": 0}}, "enhance.radius.min_neighbors"),
    ({"voxel": {"size_m": 0}}, "enhance.voxel.size_m"),
    ({"voxel": {"size": 0.01}}, "enhance.voxel"),
    ({"cluster": {"method": "hdbscan"}}, "enhance.cluster.method"),
    ({"cluster": {"min_cluster_points": 2.5}}, "enhance.cluster.min_cluster_points"),
    ({"normals": {"enabled": "yes"}}, "enhance.normals.enabled"),
    ({"crop": {"depth_min_m": 3.0, "depth_max_m": 0.2}}, "enhance.crop.depth_min_m"),
    ({"crop": {"box_min_m": [0, 0, 0]}}, "enhance.crop.box_min_m"),
    ({"crop": {"x_over_z": [0.5]}}, "enhance.crop.x_over_z"),
    ({"crop": {"x_over_z": [0.5, -0.5]}}, "enhance.crop.x_over_z"),
    ({"smoothing": {}}, "enhance: unknown key(s) smoothing"),
    ({"preset": "lidar"}, "enhance.preset"),
    ({"radius": 3}, "enhance.radius"),
])
def test_bad_config_names_the_field(doc: dict, field: str) -> None:  # type: ignore[type-arg]
    with pytest.raises(ConfigError, match=field.replace("(", r"\(").replace(")", r"\)")):
        enhance_config_from_dict(doc)


def test_bad_config_direct() -> None:
    with pytest.raises(ConfigError, match="voxel.size_m"):
        VoxelConfig(size_m=-1.0)
    with pytest.raises(ConfigError, match="normals.method"):
        NormalsConfig(method="pca")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="invalid"):
        EnhanceConfig(invalid=VoxelConfig())  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="viewpoint"):
        enhance(Cloud(plane(5)), viewpoint=np.array([1.0, 2.0]))
    assert InvalidConfig().enabled


def test_empty_cloud() -> None:
    out, rep = enhance(Cloud(np.zeros((0, 3))))
    assert len(out) == 0 and rep.n_in == rep.n_out == 0


# --- real clouds -------------------------------------------------------------------------------------
def test_protolidar_grapevine_scan(data_dir: Path) -> None:
    cloud = load_cloud(data_dir / "protolidar_grapevine_lidar" / "LIDAR_data_xyz.csv")
    assert len(cloud) == 6616
    # 28 scan lines 0.2 m apart, ~6 mm between returns along a line: neighbourhoods along the line
    cfg = EnhanceConfig.file_cloud(radius=RadiusConfig(radius_m=0.05, min_neighbors=3),
                                   cluster=ClusterConfig(eps_m=0.25, min_cluster_points=40),
                                   normals=NormalsConfig(radius_m=0.15))
    out, rep = enhance(cloud, cfg)
    assert rep.removed["crop"] == 0
    assert 0.05 * len(cloud) < rep.n_in - rep.n_out < 0.6 * len(cloud)
    assert rep.removed["radius"] + rep.removed["cluster"] < 0.2 * len(cloud)
    assert out.normals is not None and np.all(np.isfinite(out.normals))


@pytest.mark.parametrize(("name", "lo", "hi"), [("bunny", 0.0, 0.35), ("table_scene_mug_stereo_textured", 0.7, 0.99)])
def test_pcl_clouds(data_dir: Path, name: str, lo: float, hi: float) -> None:
    cloud = load_cloud(data_dir / "pcl_test_point_clouds" / f"{name}.pcd")
    if name == "bunny":  # 397 points over 15 cm: a world-frame cloud, finer voxels
        cfg = EnhanceConfig.file_cloud(voxel=VoxelConfig(size_m=0.003), radius=RadiusConfig(radius_m=0.02, min_neighbors=3),
                                       cluster=ClusterConfig(eps_m=0.02, min_cluster_points=20),
                                       normals=NormalsConfig(radius_m=0.02))
    else:  # an organized 640x480 stereo cloud in its camera frame: the camera defaults
        cfg = EnhanceConfig()
    out, rep = enhance(cloud, cfg)
    frac = 1.0 - rep.n_out / rep.n_in
    assert lo <= frac <= hi, (name, rep.as_dict())
    assert out.normals is not None and len(out) > 100
