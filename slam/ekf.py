"""EKF baseline (robot_localization-style): odometry increments and lever-arm GNSS, with filterpy.

This is the filter most field robots run today (``robot_localization``'s ``ekf_node`` with the
odometry in differential mode and ``navsat_transform`` feeding ENU positions), reduced to the two
sensors the pose graph also gets, so that the smoother can be compared against it on the same input.

Model
-----
* State ``x = [x, y, z, roll, pitch, yaw]`` (m, rad) of ``T_world_base``, with
  ``R_world_base = Rz(yaw) Ry(pitch) Rx(roll)`` (REP 103), the 6 pose entries of
  robot_localization's 15-entry state. Roll and yaw are kept in (-pi, pi] (wrapped after every
  step); pitch comes from ``atan2`` in [-pi/2, pi/2]. The Euler Jacobians are singular at
  pitch = +-pi/2, which a ground robot never reaches (robot_localization shares the limitation).
* Prediction composes the odometry increment as a body-frame motion, ``T' = T @ T_from_to``. The
  step covariance is GTSAM's convention for ``BetweenFactorPose3`` (the pose graph's odometry
  factor): ``T_true = T_meas @ Exp(xi)``, ``xi = [rx ry rz tx ty tz] ~ N(0, cov)``, in the frame of
  the step's end. It enters the state through its Jacobian ``G``: ``Q = G cov G^T``.
* A GNSS fix inside a step splits it: the filter predicts to the fix stamp with the fraction
  ``alpha`` of the step (body increment ``Exp(alpha Log(T_from_to))``, covariance ``alpha cov``),
  updates, then predicts the rest. Fixes before the first or after the last keyframe are rejected as
  ``outside``.
* GNSS measures the antenna: ``h(x) = t_world_base + R_world_base @ t_base_antenna``; the Jacobian is
  analytic, ``[I, -[R t_base_antenna]x W(rpy)]`` with ``W`` the map from Euler-angle rates to
  world-frame angular velocity.
* Mahalanobis gating as robot_localization's ``*_rejection_threshold``: a fix is rejected when
  ``sqrt(y^T S^-1 y)`` exceeds the threshold (in sigmas), with ``y`` the innovation and ``S`` its
  covariance.

filterpy's :class:`~filterpy.kalman.ExtendedKalmanFilter` keeps the books (``x``, ``P``, ``F``, ``Q``,
``R`` and the Joseph-form ``update()``); the nonlinear motion model plugs in through ``predict_x``,
the extension point filterpy documents for it.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from filterpy.kalman import ExtendedKalmanFilter

from slam import se3
from slam.errors import ConfigError, DatasetError
from slam.trajectory import Trajectory

NDArrayF = npt.NDArray[np.float64]

log = logging.getLogger(__name__)

#: Odometry and GNSS stamps this close (s) count as the same instant (steps must chain end to start).
STAMP_TOL_S = 1e-9

#: Relative tolerance for a covariance's asymmetry, ``max|C - C^T| <= tol * max|C|``.
_SYM_TOL = 1e-9


@dataclass(frozen=True)
class EkfConfig:
    """Settings of :func:`run_ekf`. Frozen, so the default instance can be shared safely."""

    mahalanobis_threshold: float = 4.0
    """Gate in sigmas: reject a fix when ``sqrt(y^T S^-1 y)`` > this (robot_localization semantics).
    ``inf`` disables gating."""
    initial_pos_sigma_m: float = 1.0
    """1-sigma of the initial position, each axis, metres."""
    initial_rot_sigma_rad: float = 0.1
    """1-sigma of the initial roll and pitch, radians."""
    initial_yaw_sigma_rad: float = 0.2
    """1-sigma of the initial yaw, radians."""
    process_noise_scale: float = 1.0
    """Dimensionless factor on every odometry covariance (inflate for overconfident odometry)."""

    def __post_init__(self) -> None:
        if math.isnan(self.mahalanobis_threshold) or self.mahalanobis_threshold <= 0.0:
            raise ConfigError(
                f"EkfConfig.mahalanobis_threshold: expected sigmas > 0 (inf disables gating), "
                f"got {self.mahalanobis_threshold!r}"
            )
        for name in ("initial_pos_sigma_m", "initial_rot_sigma_rad", "initial_yaw_sigma_rad",
                     "process_noise_scale"):
            value = getattr(self, name)
            if not math.isfinite(value) or value <= 0.0:
                raise ConfigError(f"EkfConfig.{name}: expected a finite value > 0, got {value!r}")


@dataclass
class OdomStep:
    """Relative motion measured between two consecutive keyframes.

    ``T_from_to`` (4,4) is ``T_base(i)_base(j)``; ``cov`` (6,6) is its covariance in GTSAM's order
    (rotation first: rx ry rz [rad] tx ty tz [m]) in the body frame of keyframe j, as for
    ``gtsam.BetweenFactorPose3``. Stamps in seconds.
    """

    stamp_from: float
    stamp_to: float
    T_from_to: NDArrayF
    cov: NDArrayF


@dataclass
class GnssMeasurement:
    """An ENU position fix of the GNSS antenna phase centre.

    ``position_world`` (3,) in metres of the **antenna** (not the base), ``cov`` (3,3) in m^2,
    ``stamp`` in seconds.
    """

    stamp: float
    position_world: NDArrayF
    cov: NDArrayF


@dataclass
class EkfResult:
    """Output of :func:`run_ekf`."""

    trajectory: Trajectory
    """``T_world_base`` (filtered) at every keyframe: the first step's ``stamp_from``, then every
    ``stamp_to``."""
    n_gnss_used: int
    """Fixes that passed the gate and updated the filter."""
    rejected: list[tuple[float, str]]
    """``(stamp, reason)`` per rejected fix. The reason's first word is the kind: ``mahalanobis``
    (followed by the distance in sigmas and the threshold) or ``outside`` (the odometry span)."""
    update_time_s: float
    """Wall-clock seconds spent filtering (every predict and update; input checks excluded)."""


# --- rotation helpers (hand-written: scipy's Rotation costs ~20 us a call in this hot loop) -------


def wrap_angle(angle_rad: float) -> float:
    """Wrap an angle to (-pi, pi]."""
    wrapped = math.remainder(angle_rad, 2.0 * math.pi)  # in [-pi, pi]
    return math.pi if wrapped == -math.pi else wrapped


def rpy_to_R(rpy: NDArrayF) -> NDArrayF:
    """Rotation (3,3) from ``[roll, pitch, yaw]`` (rad): ``Rz(yaw) Ry(pitch) Rx(roll)`` (REP 103)."""
    cr, sr = math.cos(rpy[0]), math.sin(rpy[0])
    cp, sp = math.cos(rpy[1]), math.sin(rpy[1])
    cy, sy = math.cos(rpy[2]), math.sin(rpy[2])
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


def R_to_rpy(R: NDArrayF) -> NDArrayF:
    """``[roll, pitch, yaw]`` (rad) of a rotation (3,3); roll, yaw in (-pi, pi], pitch in [-pi/2, pi/2]."""
    roll = math.atan2(R[2, 1], R[2, 2])
    pitch = math.atan2(-R[2, 0], math.hypot(R[2, 1], R[2, 2]))
    yaw = math.atan2(R[1, 0], R[0, 0])
    return np.array([roll, pitch, yaw])


def _euler_rates_to_world(rpy: NDArrayF) -> NDArrayF:
    """``W`` (3,3): world-frame angular velocity per Euler-angle rate, ``R(rpy + d) ~ Exp(W d) R``.

    Columns are the axes the three rotations turn about, seen in world: ``Rz Ry e_x``, ``Rz e_y``, ``e_z``.
    """
    cp, sp = math.cos(rpy[1]), math.sin(rpy[1])
    cy, sy = math.cos(rpy[2]), math.sin(rpy[2])
    return np.array([[cy * cp, -sy, 0.0], [sy * cp, cy, 0.0], [-sp, 0.0, 1.0]])


def _world_to_euler_rates(rpy: NDArrayF) -> NDArrayF:
    """Inverse of :func:`_euler_rates_to_world` (closed form; singular at pitch = +-pi/2)."""
    cp, sp = math.cos(rpy[1]), math.sin(rpy[1])
    cy, sy = math.cos(rpy[2]), math.sin(rpy[2])
    return np.array([[cy / cp, sy / cp, 0.0], [-sy, cy, 0.0], [sp * cy / cp, sp * sy / cp, 1.0]])


def _skew(v: NDArrayF) -> NDArrayF:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def state_from_T(T_world_base: NDArrayF) -> NDArrayF:
    """State (6,) ``[x, y, z, roll, pitch, yaw]`` (m, rad) of a pose (4,4)."""
    return np.concatenate([T_world_base[:3, 3], R_to_rpy(T_world_base[:3, :3])])


def T_from_state(x: NDArrayF) -> NDArrayF:
    """Pose ``T_world_base`` (4,4) of a state (6,) ``[x, y, z, roll, pitch, yaw]``."""
    T = np.eye(4)
    T[:3, :3] = rpy_to_R(x[3:])
    T[:3, 3] = x[:3]
    return T


# --- models ---------------------------------------------------------------------------------------


def compose_increment(x: NDArrayF, T_inc: NDArrayF) -> tuple[NDArrayF, NDArrayF, NDArrayF]:
    """Motion model: apply a body-frame increment to the state, with its Jacobians.

    Args:
        x: state (6,) ``[x, y, z, roll, pitch, yaw]`` of ``T_world_base(i)`` (m, rad).
        T_inc: ``T_base(i)_base(j)`` (4,4).

    Returns:
        ``(x_next, F, G)``: the state (6,) of ``T_world_base(i) @ T_inc``; ``F = d x_next / d x`` (6,6);
        ``G = d x_next / d xi`` (6,6) for the increment's noise ``T_inc @ Exp(xi)``,
        ``xi = [rx ry rz tx ty tz]`` (GTSAM order).
    """
    R = rpy_to_R(x[3:])
    R_inc = T_inc[:3, :3]
    dt_world = R @ T_inc[:3, 3]
    R_next = R @ R_inc
    rpy_next = R_to_rpy(R_next)
    x_next = np.concatenate([x[:3] + dt_world, rpy_next])

    W = _euler_rates_to_world(x[3:])
    W_next_inv = _world_to_euler_rates(rpy_next)
    F = np.eye(6)
    # t' = t + R(rpy) dt: perturbing the angles turns dt_world by W d(rpy).
    F[:3, 3:] = -_skew(dt_world) @ W
    # R' = Exp(W d) R R_inc: the same world-frame rotation, read back as rates at the new angles.
    F[3:, 3:] = W_next_inv @ W
    G = np.zeros((6, 6))
    G[:3, 3:] = R_next  # t' = t + R (dt + R_inc xi_t)  (first order)
    G[3:, :3] = W_next_inv @ R_next  # R' = R R_inc Exp(xi_r) = Exp(R' xi_r) R'
    return x_next, F, G


def antenna_position(x: NDArrayF, t_base_antenna: NDArrayF) -> NDArrayF:
    """Measurement model ``h(x)`` (3,): antenna position in world (m), ``t + R(rpy) @ t_base_antenna``."""
    return x[:3] + rpy_to_R(x[3:]) @ t_base_antenna


def antenna_position_jacobian(x: NDArrayF, t_base_antenna: NDArrayF) -> NDArrayF:
    """``dh/dx`` (3,6) of :func:`antenna_position`: ``[I, -[R t_base_antenna]x W(rpy)]``."""
    H = np.zeros((3, 6))
    H[:, :3] = np.eye(3)
    H[:, 3:] = -_skew(rpy_to_R(x[3:]) @ t_base_antenna) @ _euler_rates_to_world(x[3:])
    return H


class _PoseEkf(ExtendedKalmanFilter):  # type: ignore[misc]  # filterpy ships no type hints
    """filterpy's EKF with the nonlinear body-increment motion model.

    ``predict(u=(T_inc, cov_inc))`` runs :meth:`predict_x` (state, ``F``, ``Q``) and then filterpy's
    ``P = F P F^T + Q``.
    """

    # filterpy's attributes, typed here for mypy: state (6,), covariance, Jacobian, process noise (6,6).
    x: NDArrayF
    P: NDArrayF
    F: NDArrayF
    Q: NDArrayF

    def predict_x(self, u: tuple[NDArrayF, NDArrayF]) -> None:
        T_inc, cov_inc = u
        x_next, F, G = compose_increment(self.x, T_inc)
        self.x, self.F, self.Q = x_next, F, G @ cov_inc @ G.T


# --- input checks ---------------------------------------------------------------------------------


def _check_cov(cov: NDArrayF, shape: tuple[int, ...], name: str) -> None:
    """Raise DatasetError unless ``cov`` (stack) has ``shape``, is finite and symmetric."""
    if cov.shape != shape:
        raise DatasetError(f"{name}: expected covariance shape {shape}, got {cov.shape}")
    if not np.all(np.isfinite(cov)):
        bad = int(np.where(~np.isfinite(cov).reshape(len(cov), -1).all(axis=1))[0][0])
        raise DatasetError(f"{name} {bad}: covariance contains NaN or inf")
    asym = np.max(np.abs(cov - np.swapaxes(cov, -1, -2)), axis=(1, 2))
    scale = np.max(np.abs(cov), axis=(1, 2))
    bad_idx = np.where(asym > _SYM_TOL * np.maximum(scale, 1e-300))[0]
    if len(bad_idx):
        i = int(bad_idx[0])
        raise DatasetError(f"{name} {i}: covariance is not symmetric (max |C - C^T| = {asym[i]:.2e})")
    diag = np.diagonal(cov, axis1=1, axis2=2)
    if np.any(diag < 0.0):
        i = int(np.where((diag < 0.0).any(axis=1))[0][0])
        raise DatasetError(f"{name} {i}: covariance has a negative variance, diagonal {diag[i].tolist()}")


def _check_steps(steps: Sequence[OdomStep]) -> tuple[NDArrayF, NDArrayF, NDArrayF]:
    """Validate the odometry once; return keyframe stamps (N+1,), increments (N,4,4), covs (N,6,6)."""
    if len(steps) == 0:
        raise DatasetError("run_ekf: steps is empty; the EKF needs at least one odometry step")
    stamp_from = np.array([s.stamp_from for s in steps], dtype=np.float64)
    stamp_to = np.array([s.stamp_to for s in steps], dtype=np.float64)
    if not (np.all(np.isfinite(stamp_from)) and np.all(np.isfinite(stamp_to))):
        raise DatasetError("odometry steps: stamps contain NaN or inf")
    bad = np.where(stamp_to <= stamp_from)[0]
    if len(bad):
        i = int(bad[0])
        raise DatasetError(
            f"odometry step {i}: stamp_to {stamp_to[i]!r} must be after stamp_from {stamp_from[i]!r}"
        )
    gap = np.where(np.abs(stamp_from[1:] - stamp_to[:-1]) > STAMP_TOL_S)[0]
    if len(gap):
        i = int(gap[0]) + 1
        raise DatasetError(
            f"odometry step {i}: stamp_from {stamp_from[i]!r} must equal the previous step's stamp_to "
            f"{stamp_to[i - 1]!r}; steps must chain consecutive keyframes"
        )
    increments = se3.check_transforms(np.stack([s.T_from_to for s in steps]), name="odometry step T_from_to")
    covs = np.stack([np.asarray(s.cov, dtype=np.float64) for s in steps])
    _check_cov(covs, (len(steps), 6, 6), "odometry step")
    return np.concatenate([stamp_from[:1], stamp_to]), increments, covs


def _check_gnss(gnss: Sequence[GnssMeasurement]) -> tuple[NDArrayF, NDArrayF, NDArrayF]:
    """Validate the fixes once; return stamps (M,), antenna positions (M,3), covariances (M,3,3)."""
    n = len(gnss)
    if n == 0:
        return np.zeros(0), np.zeros((0, 3)), np.zeros((0, 3, 3))
    stamps = np.array([g.stamp for g in gnss], dtype=np.float64)
    positions = np.empty((n, 3))
    covs = np.empty((n, 3, 3))
    for i, fix in enumerate(gnss):
        p = np.asarray(fix.position_world, dtype=np.float64)
        c = np.asarray(fix.cov, dtype=np.float64)
        if p.size != 3 or c.shape != (3, 3):
            raise DatasetError(
                f"gnss fix {i}: expected position_world (3,) and cov (3,3), got {p.shape} and {c.shape}"
            )
        positions[i] = p.reshape(3)
        covs[i] = c
    if not np.all(np.isfinite(stamps)):
        raise DatasetError("gnss: stamps contain NaN or inf")
    back = np.where(np.diff(stamps) <= 0.0)[0]
    if len(back):
        i = int(back[0]) + 1
        raise DatasetError(
            f"gnss fix {i}: stamps must be strictly increasing; got {stamps[i]!r} after {stamps[i - 1]!r}"
        )
    if not np.all(np.isfinite(positions)):
        i = int(np.where(~np.isfinite(positions).all(axis=1))[0][0])
        raise DatasetError(f"gnss fix {i}: position_world contains NaN or inf")
    _check_cov(covs, (n, 3, 3), "gnss fix")
    return stamps, positions, covs


# --- the filter -----------------------------------------------------------------------------------


def _gnss_update(
    ekf: _PoseEkf, z: NDArrayF, R_z: NDArrayF, t_base_antenna: NDArrayF, threshold: float
) -> float | None:
    """Gate and apply one fix; return the Mahalanobis distance if rejected, else None."""
    hx = antenna_position(ekf.x, t_base_antenna)
    H = antenna_position_jacobian(ekf.x, t_base_antenna)
    y = z - hx
    S = H @ ekf.P @ H.T + R_z
    try:
        d = math.sqrt(max(float(y @ np.linalg.solve(S, y)), 0.0))
    except np.linalg.LinAlgError:
        d = math.inf
    if not d <= threshold:  # also rejects NaN
        return d
    # filterpy re-evaluates h and H at ekf.x, which is where they were just evaluated: hand them over.
    ekf.update(z, HJacobian=lambda _x: H, Hx=lambda _x: hx, R=R_z)
    x = ekf.x
    x[3] = wrap_angle(float(x[3]))
    x[5] = wrap_angle(float(x[5]))
    ekf.P = 0.5 * (ekf.P + ekf.P.T)
    return None


def run_ekf(
    T_world_base0: NDArrayF,
    steps: Sequence[OdomStep],
    gnss: Sequence[GnssMeasurement],
    T_base_antenna: NDArrayF,
    config: EkfConfig = EkfConfig(),  # frozen, so sharing the default instance is safe
) -> EkfResult:
    """Filter odometry steps and GNSS fixes in time order; return the pose at every keyframe.

    Args:
        T_world_base0: (4,4) pose at the first step's ``stamp_from`` (the filter's initial mean; its
            covariance comes from ``config``).
        steps: consecutive odometry steps, each ``stamp_from`` equal to the previous ``stamp_to``.
        gnss: antenna fixes with strictly increasing stamps (s); any number, any rate.
        T_base_antenna: (4,4) lever arm; only its translation (m) matters for a position fix.
        config: gate, initial uncertainty and process-noise scale.

    Returns:
        :class:`EkfResult` with ``T_world_base`` at the N+1 keyframe stamps. With no fixes the result
        is dead reckoning ``T_world_base0 @ T_0 @ T_1 ...`` (to round-off).

    Raises:
        DatasetError: malformed poses, stamps or covariances (named by index).
    """
    T0 = se3.check_transform(T_world_base0, "T_world_base0")
    t_base_antenna = se3.check_transform(T_base_antenna, "T_base_antenna")[:3, 3].copy()
    kf_stamps, increments, step_covs = _check_steps(steps)
    g_stamps, g_positions, g_covs = _check_gnss(gnss)
    q_covs = step_covs * config.process_noise_scale
    threshold = config.mahalanobis_threshold

    start = time.perf_counter()
    ekf = _PoseEkf(dim_x=6, dim_z=3)
    ekf.x = state_from_T(T0)
    ekf.P = np.diag(
        [config.initial_pos_sigma_m**2] * 3
        + [config.initial_rot_sigma_rad**2] * 2
        + [config.initial_yaw_sigma_rad**2]
    )

    n_steps, n_gnss = len(increments), len(g_stamps)
    t_first, t_last = float(kf_stamps[0]), float(kf_stamps[-1])
    poses = np.empty((n_steps + 1, 4, 4))
    rejected: list[tuple[float, str]] = []
    n_used = 0
    g = 0

    def update(i: int) -> None:
        nonlocal n_used
        d = _gnss_update(ekf, g_positions[i], g_covs[i], t_base_antenna, threshold)
        if d is None:
            n_used += 1
        else:
            rejected.append((float(g_stamps[i]), f"mahalanobis {d:.2f} > {threshold:g}"))

    outside = f"outside odometry [{t_first:.3f}, {t_last:.3f}] s"
    while g < n_gnss and g_stamps[g] < t_first - STAMP_TOL_S:
        rejected.append((float(g_stamps[g]), outside))
        g += 1
    if g < n_gnss and g_stamps[g] <= t_first + STAMP_TOL_S:  # a fix at the first keyframe itself
        update(g)
        g += 1
    poses[0] = T_from_state(ekf.x)

    for k in range(n_steps):
        t_from, t_to = float(kf_stamps[k]), float(kf_stamps[k + 1])
        if g < n_gnss and g_stamps[g] <= t_to + STAMP_TOL_S:
            # Split the step at each fix: the body increment of a fraction of the step is the same
            # screw motion scaled, Exp(alpha Log(T)); its covariance scales with alpha (random walk).
            xi = se3.log_se3(increments[k])
            alpha_done = 0.0
            while g < n_gnss and g_stamps[g] <= t_to + STAMP_TOL_S:
                alpha = min((float(g_stamps[g]) - t_from) / (t_to - t_from), 1.0)
                frac = alpha - alpha_done
                if frac > 0.0:
                    ekf.predict(u=(se3.exp_se3(frac * xi), q_covs[k] * frac))
                update(g)
                g += 1
                alpha_done = alpha
            if alpha_done < 1.0:
                # The remainder against the measured increment itself, so the pieces compose to it.
                T_rest = se3.inv(se3.exp_se3(alpha_done * xi)) @ increments[k]
                ekf.predict(u=(T_rest, q_covs[k] * (1.0 - alpha_done)))
        else:
            ekf.predict(u=(increments[k], q_covs[k]))
        poses[k + 1] = T_from_state(ekf.x)

    while g < n_gnss:
        rejected.append((float(g_stamps[g]), outside))
        g += 1
    elapsed = time.perf_counter() - start

    log.debug("ekf: %d steps, %d/%d fixes used, %d rejected, %.3f s", n_steps, n_used, n_gnss,
              len(rejected), elapsed)
    return EkfResult(
        trajectory=Trajectory(kf_stamps.copy(), poses),
        n_gnss_used=n_used,
        rejected=rejected,
        update_time_s=elapsed,
    )
