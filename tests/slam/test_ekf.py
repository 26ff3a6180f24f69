"""Tests for slam.ekf: the robot_localization-style EKF baseline (odometry + lever-arm GNSS)."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
import pytest

from slam import se3
from slam.ekf import (
    EkfConfig,
    GnssMeasurement,
    OdomStep,
    R_to_rpy,
    T_from_state,
    _gnss_update,
    _PoseEkf,
    antenna_position,
    antenna_position_jacobian,
    compose_increment,
    rpy_to_R,
    run_ekf,
    state_from_T,
    wrap_angle,
)
from slam.errors import ConfigError, DatasetError

NDArrayF = npt.NDArray[np.float64]

DT_S = 0.5  # keyframe spacing
LEVER_ARM = np.array([-0.2, 0.1, 0.9])  # antenna behind, left of and above the base (m)


def _twists_vineyard(n: int) -> NDArrayF:
    """Body twists (n,6) ``[w(3), v(3)]`` per keyframe step: straight, curve, straight, curve back.

    1 m/s forward, turns at 0.2 rad/s, and a gentle roll/pitch wobble so the 3D Jacobians matter.
    """
    k = np.arange(n)
    yaw_rate = np.where((k >= n // 4) & (k < n // 2), 0.2, 0.0) - np.where(k >= 3 * n // 4, 0.2, 0.0)
    tw = np.zeros((n, 6))
    tw[:, 0] = 0.02 * np.sin(0.05 * k)
    tw[:, 1] = 0.02 * np.cos(0.07 * k)
    tw[:, 2] = yaw_rate
    tw[:, 3] = 1.0
    return tw * DT_S


def _chain(T0: NDArrayF, increments: NDArrayF) -> NDArrayF:
    out = [T0]
    for T_inc in increments:
        out.append(out[-1] @ T_inc)
    return np.stack(out)


def _simulate(
    twists: NDArrayF,
    T0: NDArrayF,
    rng: np.random.Generator,
    *,
    rot_sigma_rad: float,
    trans_frac: float,
    gnss_sigma_m: float,
    gnss_offset_s: float,
    gnss_every: int,
    t_base_antenna: NDArrayF,
) -> tuple[NDArrayF, NDArrayF, list[OdomStep], list[GnssMeasurement]]:
    """Ground truth, noisy odometry (GTSAM's ``T_true = T_meas Exp(xi)``) and antenna fixes.

    Returns ``(stamps (N+1,), poses_gt (N+1,4,4), steps, fixes)``. Fixes fall ``gnss_offset_s`` after
    every ``gnss_every``-th keyframe, so the filter has to split steps.
    """
    n = len(twists)
    stamps = np.arange(n + 1, dtype=np.float64) * DT_S
    increments_gt = np.stack([se3.exp_se3(tw) for tw in twists])
    poses_gt = _chain(T0, increments_gt)
    steps = []
    for k in range(n):
        step_len = float(np.linalg.norm(twists[k, 3:]))
        sig = np.concatenate([[rot_sigma_rad] * 3, [max(trans_frac * step_len, 1e-4)] * 3])
        xi = rng.normal(size=6) * sig
        T_meas = increments_gt[k] @ se3.exp_se3(-xi)
        steps.append(OdomStep(float(stamps[k]), float(stamps[k + 1]), T_meas, np.diag(sig**2)))
    fixes = []
    for k in range(0, n, gnss_every):
        alpha = gnss_offset_s / DT_S
        T_gt = poses_gt[k] @ se3.exp_se3(alpha * twists[k])
        p = T_gt[:3, :3] @ t_base_antenna + T_gt[:3, 3] + rng.normal(size=3) * gnss_sigma_m
        fixes.append(GnssMeasurement(float(stamps[k] + gnss_offset_s), p, np.eye(3) * gnss_sigma_m**2))
    return stamps, poses_gt, steps, fixes


def _rmse(a: NDArrayF, b: NDArrayF) -> float:
    return float(np.sqrt(np.mean(np.sum((a - b) ** 2, axis=1))))


def _yaw_errors(poses_a: NDArrayF, poses_b: NDArrayF) -> NDArrayF:
    """Wrapped heading differences (N,) in rad between two pose stacks (N,4,4)."""
    d = np.arctan2(poses_a[:, 1, 0], poses_a[:, 0, 0]) - np.arctan2(poses_b[:, 1, 0], poses_b[:, 0, 0])
    return np.array([wrap_angle(float(a)) for a in d])


def _antenna(t: NDArrayF) -> NDArrayF:
    return se3.make_T(t=t)


@pytest.fixture(scope="module")
def vineyard() -> tuple[NDArrayF, NDArrayF, list[OdomStep], list[GnssMeasurement]]:
    # 200 m at 1 m/s, 2 Hz keyframes and fixes. Odometry noise: 1 % of the step in translation and
    # 2 mrad per step in rotation, which dead-reckons to ~1 % of distance travelled at the end.
    rng = np.random.default_rng(7)
    T0 = se3.make_T(se3.rpy_to_R(0.0, 0.0, 0.4), [10.0, -5.0, 2.0])
    return _simulate(
        _twists_vineyard(400), T0, rng, rot_sigma_rad=0.002, trans_frac=0.01, gnss_sigma_m=0.02,
        gnss_offset_s=0.3, gnss_every=1, t_base_antenna=LEVER_ARM,
    )


# --- end to end -------------------------------------------------------------------------------------


def test_gnss_fusion_beats_dead_reckoning(vineyard: tuple) -> None:
    stamps, poses_gt, steps, fixes = vineyard
    res = run_ekf(poses_gt[0], steps, fixes, _antenna(LEVER_ARM))
    dr = run_ekf(poses_gt[0], steps, [], _antenna(LEVER_ARM))

    np.testing.assert_allclose(res.trajectory.stamps, stamps)
    ekf_rmse = _rmse(res.trajectory.positions, poses_gt[:, :3, 3])
    dr_rmse = _rmse(dr.trajectory.positions, poses_gt[:, :3, 3])
    assert dr_rmse > 0.5, f"dead reckoning should drift for this test to mean anything ({dr_rmse:.3f} m)"
    assert ekf_rmse < 0.05, f"EKF position RMSE {ekf_rmse:.4f} m"
    assert ekf_rmse < 0.1 * dr_rmse
    # 4-sigma gate on correctly modelled noise: nearly every fix is used.
    assert res.n_gnss_used >= 0.97 * len(fixes)
    assert res.n_gnss_used + len(res.rejected) == len(fixes)
    yaw_err = _yaw_errors(res.trajectory.poses, poses_gt)
    assert float(np.sqrt(np.mean(yaw_err**2))) < 0.01
    assert res.update_time_s > 0.0


def test_outlier_is_rejected_and_does_not_move_the_estimate(vineyard: tuple) -> None:
    _, poses_gt, steps, fixes = vineyard
    k_bad = 100
    bad = fixes[k_bad]
    outlier = GnssMeasurement(bad.stamp, bad.position_world + np.array([30.0, 0.0, 0.0]), bad.cov)
    with_outlier = fixes[:k_bad] + [outlier] + fixes[k_bad + 1:]
    without = fixes[:k_bad] + fixes[k_bad + 1:]

    res = run_ekf(poses_gt[0], steps, with_outlier, _antenna(LEVER_ARM))
    ref = run_ekf(poses_gt[0], steps, without, _antenna(LEVER_ARM))

    bad_rejections = [(s, r) for s, r in res.rejected if s == outlier.stamp]
    assert len(bad_rejections) == 1
    reason = bad_rejections[0][1]
    assert reason.startswith("mahalanobis")
    assert float(reason.split()[1]) > 100.0  # 30 m against centimetre-level uncertainty
    assert res.n_gnss_used == ref.n_gnss_used
    # Only the step split at the rejected stamp differs (covariance propagated in two pieces).
    np.testing.assert_allclose(res.trajectory.positions, ref.trajectory.positions, atol=1e-4)

    # The same fix unguarded drags the estimate: the check above can fail.
    ungated = run_ekf(poses_gt[0], steps, with_outlier, _antenna(LEVER_ARM),
                      EkfConfig(mahalanobis_threshold=float("inf")))
    k_kf = int(np.searchsorted(res.trajectory.stamps, outlier.stamp))
    jump = np.linalg.norm(ungated.trajectory.positions[k_kf] - ref.trajectory.positions[k_kf])
    assert jump > 1.0


def test_lever_arm_keeps_a_robot_rotating_in_place_still() -> None:
    rng = np.random.default_rng(3)
    lever = np.array([0.5, 0.0, 0.0])
    twists = np.zeros((80, 6))
    twists[:, 2] = 0.15  # 6 rad in all: nearly a full turn, the antenna sweeps a 0.5 m circle
    T0 = se3.make_T(t=[3.0, 4.0, 0.0])
    _, poses_gt, steps, fixes = _simulate(
        twists, T0, rng, rot_sigma_rad=0.002, trans_frac=0.0, gnss_sigma_m=0.01,
        gnss_offset_s=0.25, gnss_every=1, t_base_antenna=lever,
    )
    with_arm = run_ekf(T0, steps, fixes, _antenna(lever))
    # Horizontal only: with the lever arm along x and only yaw changing, z and pitch trade off
    # (h_z = z - 0.5 sin(pitch)), so the vertical is not observable in this manoeuvre.
    dev_xy = np.linalg.norm(with_arm.trajectory.positions[:, :2] - poses_gt[:, :2, 3], axis=1)
    # The first fixes see a short arc, so position and yaw separate only as the antenna sweeps.
    assert dev_xy.max() < 0.1
    assert dev_xy[20:].max() < 0.02, f"base moved {dev_xy[20:].max():.3f} m while rotating in place"

    no_arm = run_ekf(T0, steps, fixes, np.eye(4), EkfConfig(mahalanobis_threshold=float("inf")))
    dev_no_arm = np.linalg.norm(no_arm.trajectory.positions[:, :2] - poses_gt[:, :2, 3], axis=1)
    assert dev_no_arm[20:].max() > 0.3  # ignoring the lever arm, the base follows the antenna's circle


def test_yaw_wraps_across_pi() -> None:
    # A 5 m circle starting just below +pi heading: yaw crosses +-pi on every turn (almost four). The initial
    # estimate is 0.06 rad off on the other side of the wrap, so an update also has to cross it.
    rng = np.random.default_rng(11)
    twists = np.zeros((240, 6))
    twists[:, 2] = 0.2 * DT_S
    twists[:, 3] = 1.0 * DT_S
    yaw0 = np.pi - 0.03
    T0_gt = se3.make_T(se3.rpy_to_R(0.0, 0.0, yaw0), [0.0, 0.0, 0.0])
    _, poses_gt, steps, fixes = _simulate(
        twists, T0_gt, rng, rot_sigma_rad=0.002, trans_frac=0.01, gnss_sigma_m=0.02,
        gnss_offset_s=0.1, gnss_every=1, t_base_antenna=LEVER_ARM,
    )
    T0_guess = se3.make_T(se3.rpy_to_R(0.0, 0.0, -np.pi + 0.03), [0.0, 0.0, 0.0])
    res = run_ekf(T0_guess, steps, fixes, _antenna(LEVER_ARM))

    poses = res.trajectory.poses
    assert np.abs(_yaw_errors(poses, poses_gt)[20:]).max() < 0.02
    assert _rmse(res.trajectory.positions[20:], poses_gt[20:, :3, 3]) < 0.05
    # Consecutive headings differ by the turn per step, never by ~2 pi.
    d_yaw = _yaw_errors(poses[21:], poses[20:-1])
    assert np.abs(d_yaw - 0.1).max() < 0.02
    assert res.n_gnss_used >= 0.97 * len(fixes)


def test_state_yaw_stays_wrapped_through_prediction() -> None:
    x = np.array([1.0, 2.0, 0.0, 0.0, 0.0, np.pi - 0.01])
    T_inc = se3.make_T(se3.rpy_to_R(0.0, 0.0, 0.03), [1.0, 0.0, 0.0])
    x_next, F, _ = compose_increment(x, T_inc)
    assert x_next[5] == pytest.approx(-np.pi + 0.02, abs=1e-12)
    assert F[5, 5] == pytest.approx(1.0)
    assert wrap_angle(3 * np.pi) == pytest.approx(np.pi)
    assert wrap_angle(-np.pi) == pytest.approx(np.pi)
    assert wrap_angle(-3 * np.pi / 2) == pytest.approx(np.pi / 2)


def test_state_yaw_stays_wrapped_through_update() -> None:
    # The filter believes yaw = pi - 0.01; the fix puts the antenna where yaw = -pi + 0.02 would.
    # The additive Kalman step lands at ~pi + 0.02, which must come back as ~-pi + 0.02.
    t_ba = np.array([0.0, 1.0, 0.0])
    ekf = _PoseEkf(dim_x=6, dim_z=3)
    ekf.x = np.array([0.0, 0.0, 0.0, 0.0, 0.0, np.pi - 0.01])
    ekf.P = np.diag([1e-8] * 3 + [1e-8, 1e-8, 0.04])
    z = antenna_position(np.array([0.0, 0.0, 0.0, 0.0, 0.0, -np.pi + 0.02]), t_ba)
    assert _gnss_update(ekf, z, np.eye(3) * 1e-8, t_ba, threshold=4.0) is None
    assert -np.pi < ekf.x[5] <= np.pi
    assert ekf.x[5] == pytest.approx(-np.pi + 0.02, abs=1e-3)


def test_no_gnss_is_dead_reckoning_exactly(vineyard: tuple) -> None:
    stamps, poses_gt, steps, _ = vineyard
    res = run_ekf(poses_gt[0], steps, [], _antenna(LEVER_ARM))
    expected = _chain(poses_gt[0], np.stack([s.T_from_to for s in steps]))
    assert res.n_gnss_used == 0 and res.rejected == []
    np.testing.assert_allclose(res.trajectory.stamps, stamps)
    np.testing.assert_allclose(res.trajectory.poses, expected, atol=1e-9)


def test_fixes_outside_the_odometry_are_rejected() -> None:
    rng = np.random.default_rng(5)
    _, poses_gt, steps, fixes = _simulate(
        _twists_vineyard(20), np.eye(4), rng, rot_sigma_rad=0.002, trans_frac=0.01,
        gnss_sigma_m=0.02, gnss_offset_s=0.0, gnss_every=5, t_base_antenna=LEVER_ARM,
    )
    p_end = poses_gt[-1][:3, :3] @ LEVER_ARM + poses_gt[-1][:3, 3]
    cov = np.eye(3) * 0.02**2
    early = GnssMeasurement(-1.0, fixes[0].position_world, cov)
    at_end = GnssMeasurement(steps[-1].stamp_to, p_end, cov)
    late = GnssMeasurement(steps[-1].stamp_to + 0.5, p_end, cov)
    res = run_ekf(poses_gt[0], steps, [early, *fixes, at_end, late], _antenna(LEVER_ARM))
    assert [s for s, _ in res.rejected] == [-1.0, late.stamp]
    assert all(r.startswith("outside") for _, r in res.rejected)
    assert res.n_gnss_used == len(fixes) + 1  # a fix on the first and on the last keyframe counts


# --- Jacobians against central differences -------------------------------------------------------


def _numeric_jacobian(f, x0: NDArrayF, eps: float = 1e-6, angles: slice = slice(0, 0)) -> NDArrayF:  # type: ignore[no-untyped-def]
    cols = []
    for i in range(len(x0)):
        d = np.zeros_like(x0)
        d[i] = eps
        diff = f(x0 + d) - f(x0 - d)
        diff[angles] = [wrap_angle(float(a)) for a in diff[angles]]
        cols.append(diff / (2 * eps))
    return np.stack(cols, axis=1)


STATES = [
    np.array([1.0, -2.0, 0.5, 0.1, -0.2, 0.7]),
    np.array([-3.0, 4.0, 1.0, -0.3, 0.25, -2.5]),
    np.array([0.0, 0.0, 0.0, 0.05, 0.1, np.pi - 1e-3]),  # next to the yaw wrap
]


@pytest.mark.parametrize("x", STATES)
def test_gnss_jacobian_matches_numeric(x: NDArrayF) -> None:
    t_ba = np.array([0.4, -0.3, 1.1])
    H = antenna_position_jacobian(x, t_ba)
    H_num = _numeric_jacobian(lambda s: antenna_position(s, t_ba), x)
    np.testing.assert_allclose(H, H_num, atol=1e-8)
    assert np.abs(H[:, 3:]).max() > 0.1  # the lever arm makes the angles observable


@pytest.mark.parametrize("x", STATES)
def test_motion_jacobians_match_numeric(x: NDArrayF) -> None:
    T_inc = se3.exp_se3([0.03, -0.02, 0.2, 0.6, 0.05, -0.02])
    _, F, G = compose_increment(x, T_inc)
    F_num = _numeric_jacobian(lambda s: compose_increment(s, T_inc)[0], x, angles=slice(3, 6))
    G_num = _numeric_jacobian(
        lambda xi: compose_increment(x, T_inc @ se3.exp_se3(xi))[0], np.zeros(6), angles=slice(3, 6)
    )
    np.testing.assert_allclose(F, F_num, atol=1e-7)
    np.testing.assert_allclose(G, G_num, atol=1e-7)


def test_euler_helpers_match_se3() -> None:
    rng = np.random.default_rng(0)
    for _ in range(20):
        rpy = rng.uniform([-np.pi, -1.4, -np.pi], [np.pi, 1.4, np.pi])
        R = rpy_to_R(rpy)
        np.testing.assert_allclose(R, se3.rpy_to_R(*rpy), atol=1e-12)
        np.testing.assert_allclose(R_to_rpy(R), rpy, atol=1e-9)
        T = se3.make_T(R, rng.normal(size=3))
        np.testing.assert_allclose(T_from_state(state_from_T(T)), T, atol=1e-12)


# --- bad input ---------------------------------------------------------------------------------------


def test_bad_input_raises() -> None:
    cov = np.eye(6) * 1e-4
    a = OdomStep(0.0, 1.0, np.eye(4), cov)
    gap = OdomStep(1.5, 2.0, np.eye(4), cov)
    with pytest.raises(DatasetError, match="step 1: stamp_from"):
        run_ekf(np.eye(4), [a, gap], [], np.eye(4))
    with pytest.raises(DatasetError, match="empty"):
        run_ekf(np.eye(4), [], [], np.eye(4))
    with pytest.raises(DatasetError, match="covariance"):
        run_ekf(np.eye(4), [OdomStep(0.0, 1.0, np.eye(4), np.eye(3))], [], np.eye(4))
    fix = GnssMeasurement(0.5, np.zeros(3), np.eye(3))
    with pytest.raises(DatasetError, match="strictly increasing"):
        run_ekf(np.eye(4), [a], [fix, fix], np.eye(4))
    with pytest.raises(ConfigError, match="mahalanobis_threshold"):
        EkfConfig(mahalanobis_threshold=0.0)
    with pytest.raises(ConfigError, match="initial_yaw_sigma_rad"):
        EkfConfig(initial_yaw_sigma_rad=-1.0)
