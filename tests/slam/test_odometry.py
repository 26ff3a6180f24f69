"""slam.odometry: VO through the extrinsic, segments at gaps, wheel integration, relative-pose fusion."""

from __future__ import annotations

import numpy as np
import pytest

from slam import se3
from slam.errors import ConfigError
from slam.odometry import CameraOdometry, OdomNoise, WheelOdometry, fuse_relatives
from slam.records import WheelOdom
from slam.trajectory import Trajectory

#: Forward-looking optical frame mounted 0.4 m ahead, 0.1 m left, 0.5 m up, slightly tilted down.
T_BASE_CAM = se3.make_T(se3.rpy_to_R(np.radians(-100.0), 0.05, np.radians(-90.0)), [0.4, 0.1, 0.5])


def _base(stamps: np.ndarray) -> np.ndarray:
    """A smooth 3D base trajectory ``T_world_base`` (N,4,4) at ``stamps`` (s)."""
    return np.stack([
        se3.make_T(se3.rpy_to_R(0.1 * np.sin(t), 0.05 * np.cos(2 * t), 0.3 * t), [2.0 * t, np.sin(t), 0.1 * t * t])
        for t in stamps
    ])


def _camera_odometry(stamps: np.ndarray, **kw: float) -> tuple[CameraOdometry, np.ndarray]:
    T_w_b = _base(stamps)
    # The VO's odometry frame is unrelated to world: an arbitrary rigid offset.
    T_odom_world = se3.make_T(se3.rpy_to_R(0.3, 0.2, -1.0), [5.0, -2.0, 1.0])
    T_odom_cam = np.einsum("ij,njk,kl->nil", T_odom_world, T_w_b, T_BASE_CAM)
    return CameraOdometry("vo_front", Trajectory(stamps, T_odom_cam), T_BASE_CAM, **kw), T_w_b


def test_camera_relative_motion_through_extrinsic_equals_base_motion() -> None:
    stamps = np.arange(0.0, 3.0, 0.1)
    vo, T_w_b = _camera_odometry(stamps)
    assert vo.period_s == pytest.approx(0.1, abs=1e-12)
    for i, j in [(0, 1), (3, 10), (29, 0), (5, 5)]:
        T = vo.relative(float(stamps[i]), float(stamps[j]))
        assert T is not None
        np.testing.assert_allclose(T, se3.inv(T_w_b[i]) @ T_w_b[j], atol=1e-9)  # m / rotation entries
    rel = vo.relatives(stamps[::3])
    for n, T in enumerate(rel):
        i, j = 3 * n, 3 * (n + 1)
        assert T is not None
        np.testing.assert_allclose(T, se3.inv(T_w_b[i]) @ T_w_b[j], atol=1e-9)


def test_relative_through_extrinsic_is_not_the_camera_motion() -> None:
    # Guard: with a rotated extrinsic, camera and base motions differ, so the test above can fail.
    stamps = np.arange(0.0, 1.0, 0.1)
    vo, T_w_b = _camera_odometry(stamps)
    T_ci_cj = se3.inv(vo.trajectory.poses[0]) @ vo.trajectory.poses[5]
    assert np.max(np.abs(T_ci_cj - se3.inv(T_w_b[0]) @ T_w_b[5])) > 0.1


def _gappy() -> np.ndarray:
    # 10 Hz, then a 1.0 s hole (10 periods), then a 0.25 s hole (2.5 periods, not a break), 10 Hz again.
    return np.concatenate([np.arange(0.0, 1.01, 0.1), np.arange(2.0, 2.51, 0.1), np.arange(2.75, 3.51, 0.1)])


def test_long_gap_breaks_segments_and_is_listed() -> None:
    vo, T_w_b = _camera_odometry(_gappy())
    assert vo.period_s == pytest.approx(0.1, abs=1e-9)
    assert vo.gaps() == [(pytest.approx(1.0), pytest.approx(2.0))]
    assert vo.relative(0.2, 0.9) is not None
    assert vo.relative(0.5, 2.2) is None  # across the break
    assert vo.relative(1.0, 2.0) is None  # the gap's own ends are in different segments
    assert vo.relative(1.5, 1.6) is None  # inside the gap
    assert vo.relative(2.2, 3.2) is not None  # the 2.5-period hole is bridged
    assert vo.relative(-0.1, 0.5) is None and vo.relative(0.5, 3.6) is None  # outside
    st = vo.trajectory.stamps
    idx = [0, 5, 10, 11, 16, 18]  # frames at 0.0, 0.5, 1.0 | 2.0, 2.5, 2.85 s
    rel = vo.relatives(st[idx])
    assert [r is None for r in rel] == [False, False, True, False, False]
    for n in (0, 1, 3, 4):
        np.testing.assert_allclose(rel[n], se3.inv(T_w_b[idx[n]]) @ T_w_b[idx[n + 1]], atol=1e-9)  # type: ignore[arg-type]


def test_max_gap_periods_is_configurable() -> None:
    vo, _ = _camera_odometry(_gappy(), max_gap_periods=2.0)
    assert len(vo.gaps()) == 2
    assert vo.relative(2.2, 3.2) is None


def test_camera_odometry_needs_two_poses() -> None:
    with pytest.raises(ConfigError, match="vo_front: needs at least 2 poses, got 1"):
        CameraOdometry("vo_front", Trajectory(np.zeros(1), np.eye(4)[None]), T_BASE_CAM)


# --- wheel --------------------------------------------------------------------------------------------


def _wheel(vx: float, vy: float, wz: float, t_end: float = 2.0, rate_hz: float = 100.0) -> WheelOdometry:
    n = int(round(t_end * rate_hz)) + 1
    return WheelOdometry([WheelOdom(k / rate_hz, vx, vy, wz) for k in range(n)])


def test_wheel_constant_velocity_arc() -> None:
    vx, wz = 1.0, 0.1  # m/s, rad/s, for 1 s: an arc of radius 10 m
    (T,) = _wheel(vx, 0.0, wz).relatives(np.array([0.5, 1.5]))
    assert T is not None
    th = wz * 1.0
    expected = se3.make_T(se3.rpy_to_R(0.0, 0.0, th), [vx / wz * np.sin(th), vx / wz * (1.0 - np.cos(th)), 0.0])
    np.testing.assert_allclose(T, expected, atol=1e-3)  # m / rotation entries
    np.testing.assert_allclose(T, expected, atol=1e-6)  # midpoint rule at 100 Hz is far better than 1 mm


def test_wheel_lateral_velocity_and_sparse_records() -> None:
    # Records 0.4 s apart, stamps between them: zero-order hold of each record until the next.
    odom = WheelOdometry([WheelOdom(0.0, 1.0, 0.0, 0.0), WheelOdom(0.4, 0.0, 0.5, 0.0), WheelOdom(0.8, 0.0, 0.0, 0.0)])
    (T,) = odom.relatives(np.array([0.2, 0.6]))
    assert T is not None
    np.testing.assert_allclose(T[:3, 3], [0.2, 0.1, 0.0], atol=1e-12)  # 0.2 s at vx=1, then 0.2 s at vy=0.5


def _holey_wheel() -> WheelOdometry:
    """100 Hz records at 1 m/s on [0, 1] s and [2, 3] s, nothing in between."""
    recs = [WheelOdom(0.01 * k, 1.0, 0.0, 0.0) for k in range(101)]
    return WheelOdometry(recs + [WheelOdom(2.0 + 0.01 * k, 1.0, 0.0, 0.0) for k in range(101)])


def test_wheel_gaps_and_range_give_none() -> None:
    rel = _holey_wheel().relatives(np.array([-0.5, 0.5, 0.8, 1.7, 2.5, 3.2, 3.6]))
    assert rel[0] is None  # starts before the first record
    assert rel[1] is not None  # 0.5 -> 0.8 s, inside the data
    np.testing.assert_allclose(rel[1][:3, 3], [0.3, 0.0, 0.0], atol=1e-9)  # type: ignore[index]
    assert rel[2] is None  # 0.8 -> 1.7 s: the last record (1.0 s) would be held 0.7 s > max_gap_s
    assert rel[4] is not None  # ends 0.2 s after the last record: held for less than max_gap_s
    np.testing.assert_allclose(rel[4][:3, 3], [0.7, 0.0, 0.0], atol=1e-9)  # type: ignore[index]
    assert rel[5] is None  # ends 0.6 s after the last record
    with pytest.raises(ConfigError, match="at least 2 records"):
        WheelOdometry([WheelOdom(0.0, 0.0, 0.0, 0.0)])


def test_wheel_step_starting_inside_a_hole_is_none() -> None:
    (rel,) = _holey_wheel().relatives(np.array([1.7, 2.5]))
    assert rel is None  # [1.7, 2.0] s would use the 1.0 s record, 0.7 s > max_gap_s = 0.5 s stale


# --- fusion and noise ---------------------------------------------------------------------------------


def test_fuse_two_equal_covariance_measurements_gives_their_mean() -> None:
    cov = np.diag([1e-4] * 3 + [1e-2] * 3)
    R = se3.rpy_to_R(0.1, 0.2, 0.3)
    A = se3.make_T(R, [1.0, 0.0, 0.0])
    B = se3.make_T(R, [1.2, -0.1, 0.05])
    T, cov_f = fuse_relatives([(A, cov), (B, cov)])
    np.testing.assert_allclose(T, se3.make_T(R, [1.1, -0.05, 0.025]), atol=1e-12)  # mean translation
    np.testing.assert_allclose(cov_f, cov / 2.0, rtol=1e-12)
    # Rotation-only disagreement: the mean is the half-way rotation.
    A = se3.make_T(se3.rpy_to_R(0.0, 0.0, 0.2))
    B = se3.make_T(se3.rpy_to_R(0.0, 0.0, 0.3))
    T, _ = fuse_relatives([(A, cov), (B, cov)])
    np.testing.assert_allclose(T, se3.make_T(se3.rpy_to_R(0.0, 0.0, 0.25)), atol=1e-12)


def test_fuse_general_poses_is_symmetric_and_information_weighted() -> None:
    cov = np.diag([1e-4] * 3 + [1e-2] * 3)
    A = se3.make_T(se3.rpy_to_R(0.1, 0.0, 0.5), [1.0, 0.2, 0.0])
    B = se3.make_T(se3.rpy_to_R(0.12, -0.02, 0.55), [1.05, 0.25, 0.01])
    np.testing.assert_allclose(fuse_relatives([(A, cov), (B, cov)])[0], fuse_relatives([(B, cov), (A, cov)])[0], atol=1e-12)
    # Translation-only, cov_B = 4 cov_A: weights 4:1.
    A, B = se3.make_T(t=[1.0, 0.0, 0.0]), se3.make_T(t=[2.0, 1.0, 0.0])
    T, cov_f = fuse_relatives([(A, cov), (B, 4.0 * cov)])
    np.testing.assert_allclose(T[:3, 3], [1.2, 0.2, 0.0], atol=1e-12)
    np.testing.assert_allclose(cov_f, cov * 4.0 / 5.0, rtol=1e-12)
    T, cov_f = fuse_relatives([(A, cov)])
    np.testing.assert_allclose(T, A, atol=1e-15)


def test_odom_noise_grows_with_motion_and_has_floors() -> None:
    n = OdomNoise()
    rot, trans = n.sigmas(np.eye(4))
    np.testing.assert_allclose(rot, [0.001] * 3)  # floors, standing still
    np.testing.assert_allclose(trans, [0.003] * 3)
    rot, trans = n.sigmas(se3.make_T(se3.rpy_to_R(0.0, 0.0, 0.5), [10.0, 0.0, 0.0]))
    np.testing.assert_allclose(trans, [0.2] * 3)  # 2 % of 10 m
    np.testing.assert_allclose(rot, [0.002 * 10 + 0.02 * 0.5] * 3)
    rot, trans = OdomNoise(planar=True).sigmas(se3.make_T(t=[1.0, 0.0, 0.0]))
    np.testing.assert_allclose(rot, [0.02, 0.02, 0.002])
    np.testing.assert_allclose(trans, [0.02, 0.02, 0.05])


def _steps_of(T_odom_cam: np.ndarray) -> np.ndarray:
    steps = np.empty_like(T_odom_cam)
    steps[0] = np.eye(4)
    steps[1:] = np.einsum("nij,njk->nik", se3.inv(T_odom_cam[:-1]), T_odom_cam[1:])
    return steps


def test_from_steps_breaks_segments_at_failed_steps_even_without_a_stamp_gap() -> None:
    stamps = np.arange(0.0, 3.0, 0.1)
    vo, T_w_b = _camera_odometry(stamps)
    ok = np.ones(len(stamps), dtype=bool)
    ok[10] = False  # the step 9 -> 10 was not measured
    src = CameraOdometry.from_steps("vo_front", stamps, _steps_of(vo.trajectory.poses), ok, T_BASE_CAM)
    assert src.segment_ids[9] == 0 and src.segment_ids[10] == 1 and src.segment_ids[-1] == 1
    assert src.relative(float(stamps[9]), float(stamps[10])) is None
    assert src.relative(float(stamps[5]), float(stamps[12])) is None
    T = src.relative(float(stamps[10]), float(stamps[20]))
    assert T is not None
    np.testing.assert_allclose(T, se3.inv(T_w_b[10]) @ T_w_b[20], atol=1e-9)
    rel = src.relatives(stamps[::5])
    assert rel[1] is None and rel[2] is not None  # keyframes 5->10 cross the failure, 10->15 do not
    assert [(round(a, 6), round(b, 6)) for a, b in src.gaps()] == [(0.9, 1.0)]


def test_relative_covs_propagate_step_covariances_like_monte_carlo() -> None:
    rng = np.random.default_rng(3)
    stamps = np.arange(0.0, 1.01, 0.1)
    vo, _ = _camera_odometry(stamps)
    steps = _steps_of(vo.trajectory.poses)
    L = np.diag([0.004, 0.002, 0.003, 0.01, 0.02, 0.005])
    C = L @ L.T
    cov = np.broadcast_to(C, (len(stamps), 6, 6)).copy()
    src = CameraOdometry.from_steps("vo_front", stamps, steps, np.ones(len(stamps), bool), T_BASE_CAM, cov)
    kf = stamps[[0, 10]]
    (C_est,) = src.relative_covs(kf)
    assert C_est is not None
    T_nom = src.relatives(kf)[0]
    assert T_nom is not None
    # Perturb every step on the right, compose in the camera, map to the base, compare the spread.
    samples = []
    T_cb = se3.inv(T_BASE_CAM)
    for _ in range(3000):
        T = np.eye(4)
        for n in range(1, 11):
            T = T @ steps[n] @ se3.exp_se3(L @ rng.standard_normal(6))
        samples.append(se3.log_se3(se3.inv(T_nom) @ (T_BASE_CAM @ T @ T_cb)))
    C_mc = np.cov(np.array(samples).T)
    np.testing.assert_allclose(np.sqrt(np.diag(C_est)), np.sqrt(np.diag(C_mc)), rtol=0.08)
    # Without step covariances there is nothing measured.
    assert vo.relative_covs(kf) == [None]


def test_from_steps_rejects_mismatched_shapes() -> None:
    with pytest.raises(ConfigError, match="need N stamps"):
        CameraOdometry.from_steps("vo_front", np.arange(3.0), np.tile(np.eye(4), (2, 1, 1)), [True] * 3, T_BASE_CAM)
