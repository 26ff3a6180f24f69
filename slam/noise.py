"""Noise-model helpers. GTSAM orders Pose3 tangent vectors rotation first: ``[rx ry rz tx ty tz]``.

Every Pose3 noise model in the project is built here, by name, so that order is right once.
"""

from __future__ import annotations

from typing import Any, Literal

import gtsam
import numpy as np
import numpy.typing as npt

from slam.errors import ConfigError

NDArrayF = npt.NDArray[np.float64]
RobustKind = Literal["none", "huber", "cauchy", "tukey"]

#: The smallest sigma any model accepts (metres or radians): a zero sigma is a constraint, not a
#: measurement, and makes the information matrix infinite.
MIN_SIGMA = 1e-6


def _vec3(x: npt.ArrayLike, name: str) -> NDArrayF:
    a = np.asarray(x, dtype=np.float64).reshape(-1)
    if a.size not in (1, 3):
        raise ConfigError(f"{name}: expected 1 or 3 sigmas, got {a.size}")
    v = np.broadcast_to(a, (3,)).copy()
    if not np.all(np.isfinite(v)) or np.any(v < MIN_SIGMA):
        raise ConfigError(f"{name}: sigmas must be finite and >= {MIN_SIGMA}, got {v.tolist()}")
    return v


def pose3_sigmas(*, rot_rad: npt.ArrayLike, trans_m: npt.ArrayLike) -> NDArrayF:
    """Pose3 sigma vector (6,) in GTSAM's order ``[rot(3) rad, trans(3) m]``."""
    return np.concatenate([_vec3(rot_rad, "rot_rad"), _vec3(trans_m, "trans_m")])


def pose3_noise(*, rot_rad: npt.ArrayLike, trans_m: npt.ArrayLike) -> gtsam.noiseModel.Diagonal:
    """Diagonal Pose3 noise model; arguments by name so the rotation-first order cannot be swapped."""
    return gtsam.noiseModel.Diagonal.Sigmas(pose3_sigmas(rot_rad=rot_rad, trans_m=trans_m))


def pose3_noise_cov(cov_rot_trans: NDArrayF) -> gtsam.noiseModel.Gaussian:
    """Full Pose3 noise from a 6x6 covariance already in GTSAM's order (rotation block first)."""
    c = np.asarray(cov_rot_trans, dtype=np.float64)
    if c.shape != (6, 6) or not np.all(np.isfinite(c)):
        raise ConfigError(f"pose covariance must be a finite 6x6 matrix, got shape {c.shape}")
    return gtsam.noiseModel.Gaussian.Covariance(c)


def point3_noise(*, sigma_m: npt.ArrayLike) -> gtsam.noiseModel.Diagonal:
    """Diagonal noise for a 3-vector position measurement (east, north, up) in metres."""
    return gtsam.noiseModel.Diagonal.Sigmas(_vec3(sigma_m, "sigma_m"))


def robust(base: gtsam.noiseModel.Base, kind: RobustKind, k: float) -> gtsam.noiseModel.Base:
    """Wrap ``base`` in an M-estimator (threshold ``k`` in sigmas of the whitened error)."""
    if kind == "none":
        return base
    if kind not in ("huber", "cauchy", "tukey"):
        raise ConfigError(f"robust kernel must be one of none|huber|cauchy|tukey, got {kind!r}")
    if not (np.isfinite(k) and k > 0):
        raise ConfigError(f"robust kernel threshold must be a finite number > 0 sigmas, got {k}")
    kinds: dict[str, Any] = {
        "huber": gtsam.noiseModel.mEstimator.Huber,
        "cauchy": gtsam.noiseModel.mEstimator.Cauchy,
        "tukey": gtsam.noiseModel.mEstimator.Tukey,
    }
    est = kinds[kind].Create(k)
    return gtsam.noiseModel.Robust.Create(est, base)
