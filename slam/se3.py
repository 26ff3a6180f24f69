"""SE(3) helpers on 4x4 float64 arrays: checks, construction, inverse, exp/log, interpolation.

Convention (DESIGN.md): ``T_a_b`` maps points from frame b into frame a, ``p_a = T_a_b @ p_b``.
Quaternions are converted here and only here; the order is always in the name (``quat_wxyz``,
``quat_xyzw``). ``gtsam.Pose3`` conversions live here too, so graph code never builds poses by hand.
"""

from __future__ import annotations

import gtsam
import numpy as np
import numpy.typing as npt
from scipy.spatial.transform import Rotation, Slerp

from slam.errors import FieldgraphError

NDArrayF = npt.NDArray[np.float64]

ORTHO_TOL = 1e-6


def check_transform(T: npt.ArrayLike, name: str = "transform", tol: float = ORTHO_TOL) -> NDArrayF:
    """Return ``T`` as a (4,4) float64 array after checking shape, finiteness and orthonormality.

    Raises FieldgraphError naming ``name`` on any failure. Use where data enters (readers, configs).
    """
    arr = np.asarray(T, dtype=np.float64)
    if arr.shape != (4, 4):
        raise FieldgraphError(f"{name}: expected a 4x4 matrix, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise FieldgraphError(f"{name}: contains NaN or inf")
    if not np.allclose(arr[3], [0.0, 0.0, 0.0, 1.0], atol=tol):
        raise FieldgraphError(f"{name}: last row must be [0 0 0 1], got {arr[3].tolist()}")
    R = arr[:3, :3]
    err = float(np.max(np.abs(R.T @ R - np.eye(3))))
    if err > tol or np.linalg.det(R) < 0:
        raise FieldgraphError(
            f"{name}: rotation is not orthonormal with det +1 (max |R^T R - I| = {err:.2e}); "
            "re-orthonormalize it (e.g. from a quaternion)"
        )
    return arr


def check_transforms(Ts: npt.ArrayLike, name: str = "poses", tol: float = ORTHO_TOL) -> NDArrayF:
    """Vectorized :func:`check_transform` for an (N,4,4) stack."""
    arr = np.asarray(Ts, dtype=np.float64)
    if arr.ndim != 3 or arr.shape[1:] != (4, 4):
        raise FieldgraphError(f"{name}: expected shape (N,4,4), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        bad = int(np.where(~np.isfinite(arr).all(axis=(1, 2)))[0][0])
        raise FieldgraphError(f"{name}: pose {bad} contains NaN or inf")
    R = arr[:, :3, :3]
    err = np.max(np.abs(np.einsum("nji,njk->nik", R, R) - np.eye(3)), axis=(1, 2))
    det = np.linalg.det(R)
    bad_idx = np.where((err > tol) | (det < 0))[0]
    if len(bad_idx):
        i = int(bad_idx[0])
        raise FieldgraphError(f"{name}: pose {i} rotation is not orthonormal (err {err[i]:.2e})")
    return arr


def make_T(R: npt.ArrayLike | None = None, t: npt.ArrayLike | None = None) -> NDArrayF:
    """Build a 4x4 transform from a rotation matrix (3,3) and translation (3,)."""
    T = np.eye(4)
    if R is not None:
        T[:3, :3] = np.asarray(R, dtype=np.float64)
    if t is not None:
        T[:3, 3] = np.asarray(t, dtype=np.float64).reshape(3)
    return T


def inv(T: NDArrayF) -> NDArrayF:
    """Inverse of a rigid transform (4,4) or a stack (N,4,4), without a general matrix inverse."""
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    out = np.zeros_like(T)
    Rt = np.swapaxes(R, -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, t)
    out[..., 3, 3] = 1.0
    return out


def transform_points(T_a_b: NDArrayF, points_b: NDArrayF) -> NDArrayF:
    """Map points (N,3) from frame b into frame a."""
    return points_b @ T_a_b[:3, :3].T + T_a_b[:3, 3]


def quat_xyzw_to_R(quat_xyzw: npt.ArrayLike) -> NDArrayF:
    """Rotation matrices (N,3,3) or (3,3) from quaternions ordered x, y, z, w (normalized here)."""
    q = np.asarray(quat_xyzw, dtype=np.float64)
    return np.asarray(Rotation.from_quat(q).as_matrix(), dtype=np.float64)


def R_to_quat_xyzw(R: npt.ArrayLike) -> NDArrayF:
    """Quaternions x, y, z, w with w >= 0 from rotation matrices (N,3,3) or (3,3)."""
    q = np.asarray(Rotation.from_matrix(np.asarray(R, dtype=np.float64)).as_quat(), dtype=np.float64)
    flip = q[..., 3] < 0
    q[flip] = -q[flip]
    return q


def quat_wxyz_to_R(quat_wxyz: npt.ArrayLike) -> NDArrayF:
    """Rotation matrices from quaternions ordered w, x, y, z."""
    q = np.asarray(quat_wxyz, dtype=np.float64)
    return quat_xyzw_to_R(np.roll(q, -1, axis=-1))


def R_to_quat_wxyz(R: npt.ArrayLike) -> NDArrayF:
    """Quaternions w, x, y, z from rotation matrices."""
    return np.roll(R_to_quat_xyzw(R), 1, axis=-1)


def rot_angle(R: NDArrayF) -> NDArrayF | float:
    """Rotation angle in radians of (3,3) or (N,3,3) rotation matrices, in [0, pi]."""
    tr = np.trace(R, axis1=-2, axis2=-1)
    return np.arccos(np.clip((tr - 1.0) / 2.0, -1.0, 1.0))


def yaw_of(T: NDArrayF) -> NDArrayF | float:
    """Heading (rotation about world z) in radians of a base pose (4,4) or stack (N,4,4)."""
    return np.arctan2(T[..., 1, 0], T[..., 0, 0])


def rpy_to_R(roll: float, pitch: float, yaw: float) -> NDArrayF:
    """Rotation matrix from roll, pitch, yaw in radians (R = Rz(yaw) Ry(pitch) Rx(roll), REP 103)."""
    return np.asarray(Rotation.from_euler("ZYX", [yaw, pitch, roll]).as_matrix(), dtype=np.float64)


def exp_se3(xi: npt.ArrayLike) -> NDArrayF:
    """SE(3) exponential of a twist ``[omega(3), v(3)]`` (rotation first, GTSAM's order)."""
    return np.asarray(gtsam.Pose3.Expmap(np.asarray(xi, dtype=np.float64)).matrix(), dtype=np.float64)


def log_se3(T: NDArrayF) -> NDArrayF:
    """SE(3) logarithm as a twist ``[omega(3), v(3)]`` (rotation first, GTSAM's order)."""
    return np.asarray(gtsam.Pose3.Logmap(to_pose3(T)), dtype=np.float64)


def adjoint(T: NDArrayF) -> NDArrayF:
    """(6,6) adjoint of ``T`` for twists ``[omega, v]`` (rotation first, GTSAM's order):
    ``T @ exp(xi) @ inv(T) = exp(adjoint(T) @ xi)``; so a right perturbation ``xi`` of ``A`` is the
    right perturbation ``adjoint(inv(B)) @ xi`` of ``A @ B``."""
    R, t = T[:3, :3], T[:3, 3]
    tx = np.array([[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]])
    A = np.zeros((6, 6))
    A[:3, :3] = R
    A[3:, 3:] = R
    A[3:, :3] = tx @ R
    return A


def interpolate(T_0: NDArrayF, T_1: NDArrayF, alpha: float) -> NDArrayF:
    """Interpolate between two poses: slerp on rotation, linear on translation (alpha in [0, 1])."""
    R = Slerp([0.0, 1.0], Rotation.from_matrix(np.stack([T_0[:3, :3], T_1[:3, :3]])))([alpha])
    return make_T(R.as_matrix()[0], (1.0 - alpha) * T_0[:3, 3] + alpha * T_1[:3, 3])


def to_pose3(T: NDArrayF) -> gtsam.Pose3:
    """gtsam.Pose3 from a 4x4 array (GTSAM's aTb is our T_a_b)."""
    return gtsam.Pose3(np.asarray(T, dtype=np.float64))


def from_pose3(pose: gtsam.Pose3) -> NDArrayF:
    """4x4 float64 array from a gtsam.Pose3."""
    return np.asarray(pose.matrix(), dtype=np.float64)


def pose2_to_T(pose: gtsam.Pose2) -> NDArrayF:
    """Lift a planar gtsam.Pose2 to a 4x4 transform (z = 0, rotation about z)."""
    c, s = np.cos(pose.theta()), np.sin(pose.theta())
    return make_T(np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]), [pose.x(), pose.y(), 0.0])


def fit_yaw_translation(points_src: NDArrayF, points_dst: NDArrayF, weights: NDArrayF | None = None) -> NDArrayF:
    """Least-squares 4-DoF fit (rotation about z, translation) mapping ``points_src`` (N,3) onto
    ``points_dst`` (N,3); returns ``T_dst_src``. Gravity-aligned frames make roll/pitch known, and a
    nearly planar path leaves them poorly observed, so only yaw is fitted (closed form)."""
    w = np.ones(len(points_src)) if weights is None else np.asarray(weights, dtype=np.float64)
    w = w / w.sum()
    cs = (w[:, None] * points_src).sum(axis=0)
    cd = (w[:, None] * points_dst).sum(axis=0)
    a = points_src - cs
    b = points_dst - cd
    s_sin = float(np.sum(w * (a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0])))
    s_cos = float(np.sum(w * (a[:, 0] * b[:, 0] + a[:, 1] * b[:, 1])))
    yaw = float(np.arctan2(s_sin, s_cos))
    R = rpy_to_R(0.0, 0.0, yaw)
    return make_T(R, cd - R @ cs)
