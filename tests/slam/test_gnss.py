"""slam.gnss: sigma floors, keyframe attachment with the interpolated lever arm, GPSFactorArm at truth."""

from __future__ import annotations

from typing import Any

import gtsam
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from slam import se3
from slam.errors import ConfigError
from slam.geodesy import Datum
from slam.gnss import GnssConfig, add_gnss_factors, attach, fix_sigmas, gnss_only_trajectory
from slam.graph import PoseGraph, key
from slam.records import GnssFix

DATUM = Datum(44.5, 11.3, 50.0)
P_ANT = np.array([0.3, -0.2, 1.2])  # antenna in base, m
#: The antenna's orientation is irrelevant to a position fix: only the translation may be used.
T_BASE_ANTENNA = se3.make_T(se3.rpy_to_R(0.3, -0.2, 1.0), P_ANT)


def _fix(stamp: float, p_world: np.ndarray, fix: str = "fixed", sigma_h: float = 0.02, sigma_v: float = 0.04) -> GnssFix:
    lat, lon, alt = DATUM.enu_to_wgs84(p_world)[0]
    return GnssFix(stamp, float(lat), float(lon), float(alt), fix, sigma_h, sigma_v)  # type: ignore[arg-type]


def _straight(n: int = 3, yaw: float = 0.0) -> np.ndarray:
    """Keyframe poses 1 m apart along the base's own +x, heading ``yaw`` (rad)."""
    R = se3.rpy_to_R(0.0, 0.0, yaw)
    return np.stack([se3.make_T(R, R @ [float(k), 0.0, 0.0] + [5.0, -3.0, 0.2]) for k in range(n)])


# --- config and sigmas ------------------------------------------------------------------------------


def test_config_validation() -> None:
    with pytest.raises(ConfigError, match=r"gnss\.min_fix must be one of none\|single\|dgps\|float\|fixed, got 'rtk'"):
        GnssConfig(min_fix="rtk")  # type: ignore[arg-type]
    floor = GnssConfig().sigma_floor_m | {"fixed": 0.0}
    with pytest.raises(ConfigError, match=r"gnss\.sigma_floor_m\.fixed must be a sigma > 0"):
        GnssConfig(sigma_floor_m=floor)
    with pytest.raises(ConfigError, match=r"gnss\.sigma_default_m\.dgps"):
        GnssConfig(sigma_default_m={"fixed": 0.01, "float": 0.3, "single": 3.0})


_sigma = st.one_of(st.just(0.0), st.floats(0.0, 20.0, allow_nan=False), st.floats(1e-300, 1e-3))


@settings(max_examples=200, deadline=None)
@given(st.sampled_from(["single", "dgps", "float", "fixed"]), _sigma, _sigma)
def test_fix_sigmas_floor_per_type_and_never_zero(fix: str, sigma_h: float, sigma_v: float) -> None:
    cfg = GnssConfig()
    s = fix_sigmas(GnssFix(0.0, 44.5, 11.3, 50.0, fix, sigma_h, sigma_v), cfg)  # type: ignore[arg-type]
    floor = cfg.sigma_floor_m[fix]
    assert s.shape == (3,) and np.all(np.isfinite(s)) and np.all(s > 0.0)
    assert s[0] == s[1]  # east = north = horizontal
    assert s[0] >= floor and s[2] >= cfg.vertical_ratio * floor
    if sigma_h == 0.0:
        assert s[0] == max(cfg.sigma_default_m[fix], floor)  # receiver reported nothing
    elif sigma_h >= floor:
        assert s[0] == sigma_h  # an honest sigma passes through
    if sigma_v == 0.0:
        assert s[2] == pytest.approx(cfg.vertical_ratio * s[0], rel=1e-12)
    elif sigma_v >= cfg.vertical_ratio * floor:
        assert s[2] == sigma_v


def test_fix_sigmas_known_values() -> None:
    cfg = GnssConfig()
    np.testing.assert_allclose(fix_sigmas(GnssFix(0, 0, 0, 0, "fixed", 0.001, 0.001), cfg), [0.01, 0.01, 0.02])
    np.testing.assert_allclose(fix_sigmas(GnssFix(0, 0, 0, 0, "single", 0.0, 0.0), cfg), [3.0, 3.0, 6.0])
    np.testing.assert_allclose(fix_sigmas(GnssFix(0, 0, 0, 0, "float", 0.5, 2.0), cfg), [0.5, 0.5, 2.0])


# --- attach -----------------------------------------------------------------------------------------


@pytest.mark.parametrize("k", [0, 1, 2])
def test_attach_at_a_keyframe_gives_zero_offset(k: int) -> None:
    stamps = np.array([0.0, 1.0, 2.0])
    att = attach(float(stamps[k]), stamps, _straight(), P_ANT, 1.5)
    assert att is not None
    assert att.k == k and att.offset_s == 0.0
    np.testing.assert_allclose(att.lever_arm_k, P_ANT, atol=1e-12)


@pytest.mark.parametrize("yaw", [0.0, 1.0, -2.5])
def test_attach_midpoint_of_a_straight_step_shifts_lever_half_a_metre(yaw: float) -> None:
    # The base moves 1 m along its own +x between keyframes: at the midpoint the antenna sits 0.5 m
    # ahead of where it is at the nearer keyframe (ties go to the earlier one), in that keyframe's frame.
    stamps = np.array([0.0, 1.0, 2.0])
    att = attach(0.5, stamps, _straight(yaw=yaw), P_ANT, 1.5)
    assert att is not None and att.k == 0 and att.offset_s == pytest.approx(0.5, abs=1e-12)
    np.testing.assert_allclose(att.lever_arm_k, P_ANT + [0.5, 0.0, 0.0], atol=1e-12)  # m
    att = attach(1.75, stamps, _straight(yaw=yaw), P_ANT, 1.5)
    assert att is not None and att.k == 2 and att.offset_s == pytest.approx(-0.25, abs=1e-12)
    np.testing.assert_allclose(att.lever_arm_k, P_ANT - [0.25, 0.0, 0.0], atol=1e-12)  # m


def test_attach_outside_range_or_too_far_returns_none() -> None:
    stamps = np.array([0.0, 1.0, 2.0])
    poses = _straight()
    assert attach(-0.01, stamps, poses, P_ANT, 1.5) is None
    assert attach(2.01, stamps, poses, P_ANT, 1.5) is None
    far = np.array([0.0, 10.0])
    assert attach(5.0, far, poses[:2], P_ANT, 1.5) is None  # 5 s from both keyframes
    assert attach(1.0, far, poses[:2], P_ANT, 1.5) is not None  # 1 s from keyframe 0


# --- add_gnss_factors ---------------------------------------------------------------------------------


def _truth() -> tuple[np.ndarray, np.ndarray]:
    """Keyframes at 1 s with a curving, climbing, rolling path (stamps (6,), poses (6,4,4))."""
    stamps = np.arange(6.0)
    poses = np.stack([
        se3.make_T(se3.rpy_to_R(0.05 * np.sin(k), 0.03 * k, 0.4 * k), [2.0 * np.cos(0.4 * k) + k, 2.0 * np.sin(0.4 * k), 0.1 * k])
        for k in range(6)
    ])
    return stamps, poses


def _true_pose(t: float, stamps: np.ndarray, poses: np.ndarray) -> np.ndarray:
    """Ground truth between keyframes: the SE(3) interpolation the attachment assumes."""
    i = min(int(np.searchsorted(stamps, t, side="right")) - 1, len(stamps) - 2)
    return se3.interpolate(poses[i], poses[i + 1], (t - stamps[i]) / (stamps[i + 1] - stamps[i]))


def _graph(stamps: np.ndarray, poses: np.ndarray) -> tuple[PoseGraph, gtsam.Values]:
    pg = PoseGraph()
    values = gtsam.Values()
    for i, (s, T) in enumerate(zip(stamps, poses)):
        pg.add_keyframe(i, s, T)
        values.insert(key(i), se3.to_pose3(T))
    return pg, values


def test_gps_factor_arm_has_zero_error_at_the_true_pose() -> None:
    stamps, truth = _truth()
    fix_stamps = [0.0, 0.3, 0.5, 1.0, 1.7, 2.5, 3.1, 3.9, 4.5, 4.9, 5.0]
    nearer_k = [0, 0, 0, 1, 2, 2, 3, 4, 4, 5, 5]  # ties (x.5) go to the earlier keyframe
    fixes = [_fix(t, se3.transform_points(_true_pose(t, stamps, truth), P_ANT[None])[0]) for t in fix_stamps]
    # The odometry frame is offset from world by an arbitrary rigid motion: only relative motion counts.
    T_odom_world = se3.make_T(se3.rpy_to_R(0.1, -0.05, 2.0), [100.0, -40.0, 3.0])
    init = np.einsum("ij,njk->nik", T_odom_world, truth)
    pg, values = _graph(stamps, truth)
    n = add_gnss_factors(pg, fixes, DATUM, T_BASE_ANTENNA, stamps, init, GnssConfig())
    assert n == len(fix_stamps) and len(pg) == n and not pg.rejected
    for idx, (t, k, info) in enumerate(zip(fix_stamps, nearer_k, pg.factors)):
        assert info.source == "gnss" and info.stamp == t
        assert info.meta["k"] == k and info.keys == (key(k),)
        f = pg.graph.at(idx)
        assert isinstance(f, gtsam.GPSFactorArm)
        r = np.asarray(f.unwhitenedError(values))
        np.testing.assert_allclose(r, 0.0, atol=1e-6)  # m: geodesy round trip, not the model, limits this
    # The test can fail: moving one keyframe by 10 cm shows up in its factors' residuals.
    moved = gtsam.Values(values)
    moved.update(key(2), se3.to_pose3(se3.make_T(t=[0.1, 0.0, 0.0]) @ truth[2]))
    factors: list[Any] = [pg.graph.at(i) for i in range(n)]  # gtsam's stubs type them as NonlinearFactor
    errs = [np.linalg.norm(factors[i].unwhitenedError(moved)) for i in range(n) if pg.factors[i].meta["k"] == 2]
    assert errs and all(abs(e - 0.1) < 1e-6 for e in errs)


def test_add_gnss_factors_records_noise_and_robust_kernel() -> None:
    stamps, truth = _truth()
    fixes = [_fix(1.2, truth[1][:3, 3], "float", 0.1, 0.0)]
    pg, _ = _graph(stamps, truth)
    assert add_gnss_factors(pg, fixes, DATUM, T_BASE_ANTENNA, stamps, truth, GnssConfig()) == 1
    info = pg.factors[0]
    assert info.meta["fix"] == "float" and info.meta["sigma_h"] == 0.2  # floored from 0.1
    np.testing.assert_allclose(info.base_noise.sigmas(), [0.2, 0.2, 0.4])  # type: ignore[union-attr]
    factor: Any = pg.graph.at(0)
    assert isinstance(factor.noiseModel(), gtsam.noiseModel.Robust)


def test_add_gnss_factors_rejects_by_fix_type_and_range() -> None:
    stamps, truth = _truth()
    p = truth[2][:3, 3]
    fixes = [_fix(0.5, p, "none"), _fix(1.0, p, "single"), _fix(1.5, p, "dgps"), _fix(2.0, p, "float"),
             _fix(2.5, p, "fixed"), _fix(9.0, p, "fixed")]
    pg, _ = _graph(stamps, truth)
    assert add_gnss_factors(pg, fixes, DATUM, T_BASE_ANTENNA, stamps, truth, GnssConfig(min_fix="none")) == 4
    assert [(r.stamp, r.reason) for r in pg.rejected] == [(0.5, "fix_type"), (9.0, "no_keyframe")]
    assert "fix none below none" in pg.rejected[0].detail

    pg, _ = _graph(stamps, truth)
    assert add_gnss_factors(pg, fixes, DATUM, T_BASE_ANTENNA, stamps, truth, GnssConfig(min_fix="float")) == 2
    assert pg.rejection_counts() == {"gnss": {"fix_type": 3, "no_keyframe": 1}}
    assert [f.meta["fix"] for f in pg.factors] == ["float", "fixed"]


# --- GNSS-only baseline ----------------------------------------------------------------------------


def test_gnss_only_trajectory_recovers_base_on_a_straight_line() -> None:
    yaw = np.radians(30.0)
    R = se3.rpy_to_R(0.0, 0.0, yaw)
    direction = R @ [1.0, 0.0, 0.0]

    def base(t: float) -> np.ndarray:
        return np.array([10.0, 20.0, 1.0]) + 1.5 * t * direction  # 1.5 m/s

    fixes = [_fix(t, base(t) + R @ P_ANT) for t in np.arange(0.0, 10.01, 0.5)]
    # 'none' fixes with garbage positions must be ignored.
    fixes += [_fix(t + 0.25, np.array([500.0, 500.0, 0.0]), "none") for t in range(5)]
    fixes.sort(key=lambda f: f.stamp)
    stamps = np.arange(0.1, 9.95, 0.3)
    out = gnss_only_trajectory(fixes, DATUM, T_BASE_ANTENNA, stamps)
    assert out.shape == (len(stamps), 4, 4)
    for T, t in zip(out, stamps):
        np.testing.assert_allclose(T[:3, 3], base(float(t)), atol=1e-6)  # m
        np.testing.assert_allclose(T[:3, :3], R, atol=1e-9)  # heading 30 deg, no roll/pitch


def test_gnss_only_trajectory_holds_heading_when_stopped() -> None:
    yaw = np.radians(-60.0)
    R = se3.rpy_to_R(0.0, 0.0, yaw)
    stop = np.array([2.0, 0.0, 0.0]) + 5.0 * (R @ [1.0, 0.0, 0.0])
    pos = [np.array([2.0, 0.0, 0.0]) + t * (R @ [1.0, 0.0, 0.0]) if t <= 5 else stop for t in range(11)]
    fixes = [_fix(float(t), p + R @ P_ANT) for t, p in enumerate(pos)]
    out = gnss_only_trajectory(fixes, DATUM, T_BASE_ANTENNA, np.arange(0.0, 10.0, 0.5))
    np.testing.assert_allclose(se3.yaw_of(out[-4:]), yaw, atol=1e-9)  # standing still at the end
    np.testing.assert_allclose(out[-1, :3, 3], stop, atol=1e-6)


def test_gnss_only_trajectory_needs_two_fixes() -> None:
    fixes = [_fix(0.0, np.zeros(3)), _fix(1.0, np.ones(3), "none")]
    with pytest.raises(ConfigError, match="at least 2 admitted fixes, got 1"):
        gnss_only_trajectory(fixes, DATUM, T_BASE_ANTENNA, np.array([0.0]))
