"""mapping.register: tiered KISS-ICP, the acceptance test, chaining, config errors, the PCL bunny."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import numpy.typing as npt
import pytest

from mapping.cloud import Cloud, load_cloud
from mapping.register import (
    RegisterConfig,
    global_registration,
    register_config_from_dict,
    register_scans,
    tiered_icp,
)
from slam import se3
from slam.errors import ConfigError, DatasetError

NDArrayF = npt.NDArray[np.float64]


def _structured(rng: np.random.Generator, n: int = 8000, size: float = 1.0) -> NDArrayF:
    """Three faces of a box corner and a sphere in it: constrained in all six directions."""
    parts = []
    for ax in range(3):
        p = rng.uniform(0.0, size, (n // 4, 3))
        p[:, ax] = 0.0
        parts.append(p)
    s = rng.normal(size=(n // 4, 3))
    parts.append(0.2 * size * s / np.linalg.norm(s, axis=1, keepdims=True) + 0.5 * size)
    return np.concatenate(parts)


def _plane(rng: np.random.Generator, n: int = 6000) -> Cloud:
    """A 1.5 m x 1 m plane z = 1 (a canopy wall seen face-on), normals towards the camera."""
    p = np.column_stack([rng.uniform(-0.75, 0.75, n), rng.uniform(-0.5, 0.5, n), np.full(n, 1.0)])
    p[:, 2] += rng.normal(0.0, 0.001, n)
    return Cloud(p, normals=np.tile([0.0, 0.0, -1.0], (n, 1)))


def _row_world(rng: np.random.Generator, length_m: float = 3.0) -> NDArrayF:
    """A ground plane and random boxes along x: a small structured 'row'."""
    parts = [np.column_stack([rng.uniform(-1, length_m + 1, 8000), rng.uniform(-0.5, 1.5, 8000), np.zeros(8000)])]
    for _ in range(14):
        lo = np.array([rng.uniform(-0.8, length_m + 0.6), rng.uniform(0.6, 1.2), 0.0])
        ext = rng.uniform(0.1, 0.4, 3)
        for ax in range(3):
            for side in (0.0, 1.0):
                f = rng.uniform(0.0, 1.0, (400, 3))
                f[:, ax] = side
                parts.append(lo + f * ext)
    return np.concatenate(parts)


def _scan(world: NDArrayF, T_world_cam: NDArrayF, rng: np.random.Generator, half_m: float = 1.0) -> Cloud:
    """World points near the camera (|x - x_cam| < half_m) in the camera frame, resampled with noise."""
    near = np.abs(world[:, 0] - T_world_cam[0, 3]) < half_m
    pts = world[near][rng.random(int(near.sum())) < 0.7]
    pts = pts + rng.normal(0.0, 0.001, pts.shape)
    return Cloud(se3.transform_points(se3.inv(T_world_cam), pts))


@pytest.mark.parametrize("plane_iterations", [0, 10])
def test_tiered_icp_recovers_a_small_transform(plane_iterations: int) -> None:
    rng = np.random.default_rng(0)
    world = _structured(rng)
    T_true = se3.make_T(se3.rpy_to_R(0.03, -0.02, 0.04), [0.05, -0.04, 0.03])
    src = se3.transform_points(se3.inv(T_true), _structured(rng)) + rng.normal(0.0, 0.001, (8000, 3))
    res = tiered_icp(src, world, np.eye(4), (0.20, 0.06, 0.02), voxel_size_m=0.01, plane_iterations=plane_iterations)
    err = se3.inv(T_true) @ res.T_map_source
    assert np.linalg.norm(err[:3, 3]) < 0.003  # m
    assert np.rad2deg(se3.rot_angle(err[:3, :3])) < 0.2  # deg
    assert res.fitness > 0.95 and res.rmse_m < 0.015  # independent samplings ~2 cm apart: NN distance ~1 cm
    assert res.min_eig > 0.05  # a box corner is not degenerate
    assert len(res.tier_poses) == 3 + (plane_iterations > 0)


def test_planar_scan_is_degenerate_and_keeps_its_seed() -> None:
    rng = np.random.default_rng(1)
    scans = [_plane(rng), _plane(rng)]
    # scan 1's seed is 1 cm off the plane and 3 cm along it: only the 1 cm is observable
    T_seed = np.stack([np.eye(4), se3.make_T(None, [0.03, 0.0, 0.01])])
    reg, fused = register_scans(scans, T_seed, RegisterConfig())
    assert not reg.accepted[1]
    assert reg.reasons[1].startswith("degenerate")
    assert reg.min_eig[1] < 1e-3
    np.testing.assert_allclose(reg.T_world_cam[1], T_seed[1])
    assert len(fused) > 0 and fused.normals is not None
    # projected: the normal offset is corrected, the in-plane seed kept
    reg_p, _ = register_scans(scans, T_seed, RegisterConfig(degenerate="project"))
    assert reg_p.accepted[1] and "kept" in reg_p.reasons[1]
    t = reg_p.T_world_cam[1, :3, 3]
    assert abs(t[2]) < 0.003 and abs(t[0] - 0.03) < 0.005 and abs(t[1]) < 0.005


def test_bad_fit_falls_back_to_the_seed() -> None:
    rng = np.random.default_rng(2)
    a = _structured(rng)
    b = rng.uniform(0.0, 1.0, (6000, 3))  # no surface at all: a cloud of noise in the same box
    T_seed = np.stack([np.eye(4), se3.make_T(None, [0.02, 0.0, 0.0])])
    reg, _ = register_scans([Cloud(a), Cloud(b)], T_seed, RegisterConfig())
    assert not reg.accepted[1]
    assert reg.reasons[1].startswith("fitness")
    np.testing.assert_allclose(reg.T_world_cam[1], T_seed[1])
    assert reg.moved_m[1] == 0.0
    d = reg.as_dict()
    assert d["n_rejected"] == 1 and d["moved_frames"] == []


def _sequence(n: int = 6, step_m: float = 0.25) -> tuple[list[Cloud], NDArrayF]:
    rng = np.random.default_rng(3)
    world = _row_world(rng)
    R = se3.rpy_to_R(-np.pi / 2, 0.0, 0.0)  # camera z forward = world +y (looking at the boxes)
    T_gt = np.stack([se3.make_T(R, [0.5 + step_m * k, -0.5, 0.8]) for k in range(n)])
    return [_scan(world, T, rng) for T in T_gt], T_gt


def test_icp_chaining_on_a_short_sequence() -> None:
    scans, T_gt = _sequence()
    reg, fused = register_scans(scans, T_gt, RegisterConfig(method="icp"))
    err = np.linalg.norm(reg.T_world_cam[:, :3, 3] - T_gt[:, :3, 3], axis=1)
    assert err.max() < 0.01  # m over 1.25 m
    assert reg.accepted[1:].all() and not reg.accepted[0]
    assert np.isfinite(reg.fitness[1:]).all()
    # seeds are the constant-velocity predictions
    np.testing.assert_allclose(reg.T_seed[0], T_gt[0])


def test_trajectory_method_corrects_noisy_seeds() -> None:
    scans, T_gt = _sequence()
    rng = np.random.default_rng(4)
    T_seed = T_gt.copy()
    T_seed[1:, :3, 3] += rng.normal(0.0, 0.02, (len(T_gt) - 1, 3))
    reg, _ = register_scans(scans, T_seed, RegisterConfig(method="trajectory"))
    err = np.linalg.norm(reg.T_world_cam[:, :3, 3] - T_gt[:, :3, 3], axis=1)
    seed_err = np.linalg.norm(T_seed[:, :3, 3] - T_gt[:, :3, 3], axis=1)
    assert reg.accepted[1:].all(), reg.reasons
    assert err.max() < 0.01 < seed_err.max()
    # relative seeds carry two poses' noise; in this sparse box world a 5 cm start slides to the
    # neighbouring box, so the relative mode gets seeds of 5 mm noise per axis (the row bench: 2 cm)
    T_rel = T_gt.copy()
    T_rel[1:, :3, 3] += rng.normal(0.0, 0.005, (len(T_gt) - 1, 3))
    rel, _ = register_scans(scans, T_rel, RegisterConfig(method="trajectory", seed_mode="relative"))
    assert rel.accepted[1:].all(), rel.reasons
    assert np.linalg.norm(rel.T_world_cam[:, :3, 3] - T_gt[:, :3, 3], axis=1).max() < 0.01
    none, _ = register_scans(scans, T_seed, RegisterConfig(method="none"))
    np.testing.assert_allclose(none.T_world_cam, T_seed)
    assert not none.accepted.any()


def test_config_validation() -> None:
    with pytest.raises(ConfigError, match="strictly decreasing"):
        RegisterConfig(distances_m=(0.02, 0.06))
    with pytest.raises(ConfigError, match="fitness_min"):
        RegisterConfig(fitness_min=0.0)
    with pytest.raises(ConfigError, match="method"):
        RegisterConfig(method="kiss")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="seed_mode"):
        RegisterConfig(seed_mode="chained")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="voxel_size_m"):
        RegisterConfig(voxel_size_m=0.05)
    with pytest.raises(ConfigError, match="mapping.register: unknown key.*rmse_max"):
        register_config_from_dict({"rmse_max": 0.02}, "mapping.register")
    with pytest.raises(ConfigError, match=r"register\.max_iterations: expected an integer"):
        register_config_from_dict({"max_iterations": 1.5})
    cfg = register_config_from_dict({"method": "icp", "distances_m": [0.3, 0.1, 0.03], "max_iterations": 50})
    assert cfg.distances_m == (0.3, 0.1, 0.03) and cfg.method == "icp"
    scans = [Cloud(np.random.default_rng(0).uniform(size=(100, 3)))] * 2
    with pytest.raises(ConfigError, match="needs T_seed"):
        register_scans(scans, None)
    with pytest.raises(DatasetError, match="2 scans"):
        register_scans(scans, np.stack([np.eye(4)] * 3))


def test_bunny_bun4_to_bun0(data_dir: Path) -> None:
    d = data_dir / "pcl_test_point_clouds"
    src, tgt = load_cloud(d / "bun4.pcd"), load_cloud(d / "bun0.pcd")
    T_init = global_registration(src, tgt, 0.005, seed=0)
    res = tiered_icp(src.points, tgt, T_init, (0.010, 0.005, 0.0025), voxel_size_m=0.001, gate_distance_m=0.005)
    # ~400 points each, 5-8 mm apart: a 3 mm RMSE is the sampling floor (bench/register.py: 2.9 mm)
    assert res.rmse_m < 0.0035 and res.fitness > 0.75
    angle = np.rad2deg(se3.rot_angle(res.T_map_source[:3, :3]))
    assert 30.0 < angle < 40.0  # bench/register.py: 35.0 deg (Open3D point-to-plane: 34.3 deg)
