"""Inertial helpers: body-rate (gyro) integration between two stamps."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
from scipy.spatial.transform import Rotation

from slam.errors import ConfigError

NDArrayF = npt.NDArray[np.float64]


def integrate_gyro(stamps: npt.ArrayLike, gyro: npt.ArrayLike, t0: float, t1: float) -> NDArrayF:
    """``R_b0_b1`` (3,3): the body rotation from ``t0`` to ``t1`` from body rates ``gyro`` (N,3) rad/s
    sampled at ``stamps`` (N,) s, midpoint rate per interval, ``R <- R Exp(w dt)``; the rates at
    ``t0`` and ``t1`` are interpolated. Subtract a known bias from ``gyro`` first."""
    st = np.asarray(stamps, dtype=np.float64).reshape(-1)
    w_all = np.asarray(gyro, dtype=np.float64).reshape(-1, 3)
    if len(st) != len(w_all) or len(st) < 2:
        raise ConfigError(f"integrate_gyro: need >= 2 stamps and as many (3,) rates, got {len(st)} and {len(w_all)}")
    if not st[0] <= t0 <= t1 <= st[-1]:
        raise ConfigError(f"integrate_gyro: [{t0}, {t1}] s is outside the samples [{st[0]}, {st[-1]}] s")
    inside = (st > t0) & (st < t1)
    ts = np.concatenate([[t0], st[inside], [t1]])
    w = np.column_stack([np.interp(ts, st, w_all[:, i]) for i in range(3)])
    R = np.eye(3)
    for k in range(len(ts) - 1):
        R = R @ Rotation.from_rotvec(0.5 * (w[k] + w[k + 1]) * (ts[k + 1] - ts[k])).as_matrix()
    return np.asarray(R, dtype=np.float64)
