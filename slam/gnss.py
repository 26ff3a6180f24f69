"""GNSS/RTK factors: noise from fix type and reported sigmas, lever arm, attachment between keyframes.

Outlier handling is layered (each layer counts what it rejects, with its reason):

1. fix-type gate here: fixes below ``min_fix`` (always ``none``) never enter the graph;
2. chi-square gate against the current estimate, in the smoothers (``slam.smoothers``);
3. a robust kernel on every GNSS factor (Huber by default), online and offline;
4. GNC (graduated non-convexity) offline, ``BatchConfig(robust="gnc")``.

A fix at stamp ``t`` between keyframes ``i`` and ``i+1`` is *not* snapped to the nearest keyframe:
the base pose at ``t`` is interpolated (SE(3)) between the two keyframes' odometry poses, and the
factor is a native ``gtsam.GPSFactorArm`` on the nearer keyframe ``k`` whose lever arm is the
antenna expressed in ``base(k)``: ``l_k = T_base(k)_base(t) @ p_base_antenna``. The residual is
then exactly that of the antenna at time ``t`` for the estimated pose of ``k`` plus the measured
(odometry) motion from ``k`` to ``t``, which is at most half a keyframe interval.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import gtsam
import numpy as np
import numpy.typing as npt

from slam import se3
from slam.errors import ConfigError
from slam.geodesy import Datum
from slam.graph import PoseGraph, key
from slam.noise import MIN_SIGMA, RobustKind, robust
from slam.records import FIX_RANK, FIX_TYPES, FixType, GnssFix

NDArrayF = npt.NDArray[np.float64]


def _default_floor() -> dict[str, float]:
    # Lower bounds on the 1-sigma horizontal error by fix type, metres. Receivers report optimistic
    # sigmas; these floors follow typical RTK/PPP/SPS accuracy (RTK fixed 1-2 cm, float 0.2-0.5 m,
    # DGPS ~0.5-1 m, single point 1.5-5 m).
    return {"fixed": 0.01, "float": 0.2, "dgps": 0.5, "single": 1.5}


def _default_sigma() -> dict[str, float]:
    # Used when a receiver reports no sigma (0 or missing), metres.
    return {"fixed": 0.015, "float": 0.35, "dgps": 0.8, "single": 3.0}


@dataclass
class GnssConfig:
    """How GNSS fixes become factors."""

    min_fix: FixType = "single"
    """Lowest fix type admitted (none < single < dgps < float < fixed); ``none`` is always rejected."""
    sigma_floor_m: dict[str, float] = field(default_factory=_default_floor)
    """Per fix type, the smallest horizontal 1-sigma used (m); a reported sigma below it is raised."""
    sigma_default_m: dict[str, float] = field(default_factory=_default_sigma)
    """Per fix type, the horizontal 1-sigma used when the receiver reports 0 (m)."""
    vertical_ratio: float = 2.0
    """Vertical sigma = ratio x horizontal when the receiver reports no vertical sigma, and its floor."""
    robust: RobustKind = "huber"
    """Robust kernel on every GNSS factor (whitened units)."""
    robust_k: float = 1.5
    """Robust kernel threshold in sigmas."""
    max_attach_gap_s: float = 1.5
    """A fix farther than this (s) from both neighbouring keyframes is rejected (``no_keyframe``)."""

    def __post_init__(self) -> None:
        if self.robust not in ("none", "huber", "cauchy", "tukey"):
            raise ConfigError(f"gnss.robust must be one of none|huber|cauchy|tukey, got {self.robust!r}")
        if not (np.isfinite(self.robust_k) and self.robust_k > 0):
            raise ConfigError(f"gnss.robust_k must be > 0 sigmas, got {self.robust_k}")
        if self.min_fix not in FIX_TYPES:
            raise ConfigError(f"gnss.min_fix must be one of {'|'.join(FIX_TYPES)}, got {self.min_fix!r}")
        for name, table in (("sigma_floor_m", self.sigma_floor_m), ("sigma_default_m", self.sigma_default_m)):
            for fix in ("single", "dgps", "float", "fixed"):
                v = table.get(fix)
                if v is None or not np.isfinite(v) or v < MIN_SIGMA:
                    raise ConfigError(f"gnss.{name}.{fix} must be a sigma > 0 metres, got {v!r}")


def fix_sigmas(fix: GnssFix, cfg: GnssConfig) -> NDArrayF:
    """East, north, up 1-sigma (3,) in metres for one fix: reported, floored by fix type, never 0."""
    floor = cfg.sigma_floor_m[fix.fix]
    sh = fix.sigma_h if fix.sigma_h > 0 else cfg.sigma_default_m[fix.fix]
    sh = max(sh, floor)
    sv = fix.sigma_v if fix.sigma_v > 0 else cfg.vertical_ratio * sh
    sv = max(sv, cfg.vertical_ratio * floor)
    return np.array([sh, sh, sv])


def fix_positions(fixes: Sequence[GnssFix], datum: Datum) -> NDArrayF:
    """Antenna positions (N,3) in ``world`` ENU metres."""
    if not fixes:
        return np.zeros((0, 3))
    a = np.array([[f.lat, f.lon, f.alt] for f in fixes])
    return datum.wgs84_to_enu(a[:, 0], a[:, 1], a[:, 2])


@dataclass
class GnssAttachment:
    """Where one fix attaches: keyframe ``k`` and the antenna lever arm in ``base(k)``."""

    k: int
    lever_arm_k: NDArrayF
    offset_s: float


def attach(stamp: float, keyframe_stamps: NDArrayF, T_world_base_init: NDArrayF,
           p_base_antenna: NDArrayF, max_gap_s: float) -> GnssAttachment | None:
    """Attach a fix at ``stamp`` by SE(3) interpolation between the neighbouring keyframes.

    ``T_world_base_init`` (N,4,4) holds the odometry-chained keyframe poses, whose *relative* motion
    is used; returns None when the stamp is outside the keyframes or too far from them.
    """
    n = len(keyframe_stamps)
    j = int(np.searchsorted(keyframe_stamps, stamp))
    if j == 0:
        if n and abs(keyframe_stamps[0] - stamp) < 1e-9:
            return GnssAttachment(0, p_base_antenna.copy(), 0.0)
        return None
    if j >= n:
        if abs(keyframe_stamps[-1] - stamp) < 1e-9:
            return GnssAttachment(n - 1, p_base_antenna.copy(), 0.0)
        return None
    i = j - 1
    t0, t1 = keyframe_stamps[i], keyframe_stamps[j]
    if min(stamp - t0, t1 - stamp) > max_gap_s:
        return None
    alpha = (stamp - t0) / (t1 - t0)
    T_w_t = se3.interpolate(T_world_base_init[i], T_world_base_init[j], alpha)
    k = i if alpha <= 0.5 else j
    T_k_t = se3.inv(T_world_base_init[k]) @ T_w_t
    lever = T_k_t[:3, :3] @ p_base_antenna + T_k_t[:3, 3]
    return GnssAttachment(k, lever, float(stamp - keyframe_stamps[k]))


def add_gnss_factors(pg: PoseGraph, fixes: Sequence[GnssFix], datum: Datum, T_base_antenna: NDArrayF,
                     keyframe_stamps: NDArrayF, T_world_base_init: NDArrayF, cfg: GnssConfig) -> int:
    """Add one ``GPSFactorArm`` per admitted fix to ``pg`` (source ``gnss``); returns how many.

    Rejected fixes are recorded in ``pg.rejected`` with reason ``fix_type`` or ``no_keyframe``.
    """
    positions = fix_positions(fixes, datum)
    p_base_antenna = np.asarray(T_base_antenna, dtype=np.float64)[:3, 3]
    min_rank = max(FIX_RANK[cfg.min_fix], FIX_RANK["single"])
    n_added = 0
    for fix, p_world in zip(fixes, positions):
        if FIX_RANK[fix.fix] < min_rank:
            pg.reject("gnss", fix.stamp, "fix_type", f"fix {fix.fix} below {cfg.min_fix}")
            continue
        att = attach(fix.stamp, keyframe_stamps, T_world_base_init, p_base_antenna, cfg.max_attach_gap_s)
        if att is None:
            pg.reject("gnss", fix.stamp, "no_keyframe", "no keyframe within max_attach_gap_s")
            continue
        sig = fix_sigmas(fix, cfg)
        base = gtsam.noiseModel.Diagonal.Sigmas(sig)
        factor = gtsam.GPSFactorArm(key(att.k), p_world, att.lever_arm_k, robust(base, cfg.robust, cfg.robust_k))
        pg.add(factor, "gnss", fix.stamp, base, fix=fix.fix, sigma_h=float(sig[0]), k=att.k,
               position=p_world, lever=att.lever_arm_k)
        n_added += 1
    return n_added


def gnss_only_trajectory(fixes: Sequence[GnssFix], datum: Datum, T_base_antenna: NDArrayF, stamps: NDArrayF,
                         cfg: GnssConfig | None = None) -> NDArrayF:
    """The GNSS-only baseline: base poses (N,4,4) at ``stamps`` from the admitted fixes alone.

    Antenna positions are interpolated linearly in time (outages bridged by a straight line, ends held),
    heading comes from the direction of travel, roll and pitch are zero, and the lever arm is removed
    with that heading. This is what a robot that trusts its receiver and nothing else would report.
    """
    cfg = cfg or GnssConfig()
    min_rank = max(FIX_RANK[cfg.min_fix], FIX_RANK["single"])
    good = [f for f in fixes if FIX_RANK[f.fix] >= min_rank]
    if len(good) < 2:
        raise ConfigError(f"GNSS-only baseline needs at least 2 admitted fixes, got {len(good)}")
    p = fix_positions(good, datum)
    t = np.array([f.stamp for f in good])
    ant = np.column_stack([np.interp(stamps, t, p[:, k]) for k in range(3)])
    d = np.gradient(ant[:, :2], axis=0)
    moving = np.linalg.norm(d, axis=1) > 1e-3
    yaw = np.arctan2(d[:, 1], d[:, 0])
    if moving.any():
        # Hold the last heading while standing still.
        idx = np.where(moving, np.arange(len(yaw)), 0)
        np.maximum.accumulate(idx, out=idx)
        yaw = yaw[idx]
    out = np.tile(np.eye(4), (len(stamps), 1, 1))
    lever = np.asarray(T_base_antenna, dtype=np.float64)[:3, 3]
    for n in range(len(stamps)):
        R = se3.rpy_to_R(0.0, 0.0, float(yaw[n]))
        out[n, :3, :3] = R
        out[n, :3, 3] = ant[n] - R @ lever
    return out
