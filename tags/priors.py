"""Tag and QR sightings to pose priors on the base, admitted by the alignment gate.

A sighting is one tag seen by one camera at one stamp, with its PnP pose ``T_cam_tag``. With the
surveyed ``T_world_tag`` it gives the base pose at that stamp:
``T_world_base(t) = T_world_tag @ inv(T_cam_tag) @ inv(T_base_cam)``. Like a GNSS fix it is attached
to the nearer keyframe ``k`` through the odometry between the two neighbouring keyframes (SE(3)
interpolation), so the native ``PriorFactorPose3`` on ``X(k)`` holds
``T_world_base(k) = T_world_base(t) @ inv(T_base(k)_base(t))``.

Modes (the ablation of the issue):

- ``gated``: a sighting becomes a prior only if the ``AlignmentGate`` passes (the robot servoed to
  the stand-off pose); its covariance is the fitted error model's at the sighting's distance and angle;
- ``ungated``: every sighting with a valid PnP pose becomes a prior, with the covariance a naive system
  uses everywhere: the model's at the stand-off pose (0.30 m, on the normal);
- ``none``: no tag factors.

Every sighting that does not enter the graph is counted with its reason (``unknown_tag``, the PnP
rejection reason, the gate's reason, ``no_keyframe``).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Literal

import gtsam
import numpy as np
import numpy.typing as npt

from slam import se3
from slam.errors import ConfigError
from slam.gnss import attach
from slam.graph import PoseGraph, key
from slam.noise import RobustKind, robust
from tags.pose import T_world_base_from_sighting, cov_base_from_sighting
from tags.types import MapTag, TagPose

NDArrayF = npt.NDArray[np.float64]
TagMode = Literal["none", "ungated", "gated"]
TAG_MODES: tuple[str, ...] = ("none", "ungated", "gated")


@dataclass
class Sighting:
    """One tag seen by one camera: stamp (s), camera name, tag id and kind, and its PnP pose."""

    stamp: float
    camera: str
    tag_id: int
    kind: str
    pose: TagPose


@dataclass
class PriorConfig:
    """How sightings become priors."""

    robust: RobustKind = "huber"
    robust_k: float = 1.5
    max_attach_gap_s: float = 1.0
    min_sigma_trans_m: float = 0.003
    """Floor on the translation sigma of a tag prior (survey and mounting error of the tag), m."""
    min_sigma_rot_rad: float = 0.003
    """Floor on the rotation sigma, rad."""
    max_per_tag_visit: int = 3
    """At most this many priors per tag per visit (consecutive sightings at a stop are not independent)."""
    visit_gap_s: float = 20.0
    """Sightings of one tag further apart than this are separate visits."""


def base_prior(T_world_tag: NDArrayF, pose: TagPose, T_base_cam: NDArrayF, cov_cam_tag: NDArrayF
               ) -> tuple[NDArrayF, NDArrayF]:
    """``T_world_base`` from a sighting and its covariance (6x6, GTSAM order, base tangent), from the
    tag-pose covariance ``cov_cam_tag`` (see ``tags.pose.cov_base_from_sighting``)."""
    return (T_world_base_from_sighting(T_world_tag, pose.T_cam_tag, T_base_cam),
            cov_base_from_sighting(pose.T_cam_tag, T_base_cam, cov_cam_tag))


def add_tag_priors(pg: PoseGraph, sightings: Sequence[Sighting], tag_map: dict[int, MapTag],
                   T_base_cams: dict[str, NDArrayF], mode: TagMode,
                   gate: Callable[[TagPose], tuple[bool, str]] | None,
                   cov_model: Callable[[float, float], NDArrayF],
                   config: PriorConfig | None = None) -> dict[str, int]:
    """Add the priors of ``sightings`` to ``pg`` per ``mode``; returns counts by outcome.

    ``gate(pose) -> (ok, reason)`` is the alignment gate (required for ``gated``); ``cov_model(distance_m,
    view_angle_deg) -> (6,6)`` is the fitted tag-pose covariance (camera frame, GTSAM order).
    """
    cfg = config or PriorConfig()
    if mode not in TAG_MODES:
        raise ConfigError(f"tag mode must be one of {'|'.join(TAG_MODES)}, got {mode!r}")
    if mode == "gated" and gate is None:
        raise ConfigError("gated tag priors need an alignment gate")
    counts: dict[str, int] = {"sightings": len(sightings), "added": 0}
    if mode == "none":
        return counts
    stamps = pg.stamps_array()
    T_init = pg.poses(pg.initial)
    nominal = cov_model(0.30, 0.0)
    last_visit: dict[int, tuple[float, int]] = {}
    for s in sorted(sightings, key=lambda x: x.stamp):
        source = "qr" if s.kind == "qr" else "tag"
        tag = tag_map.get(s.tag_id)
        if tag is None:
            pg.reject(source, s.stamp, "unknown_tag", f"id {s.tag_id} not in tags.yaml")
            continue
        if s.camera not in T_base_cams:
            raise ConfigError(f"sighting from camera {s.camera!r}, which the rig does not have")
        if mode == "gated":
            assert gate is not None
            ok, reason = gate(s.pose)
            if not ok:
                pg.reject(source, s.stamp, f"gate_{reason}", f"tag {s.tag_id} at {s.pose.distance_m:.2f} m, "
                          f"{s.pose.view_angle_deg:.0f} deg")
                continue
            cov = cov_model(s.pose.distance_m, s.pose.view_angle_deg)
        else:
            cov = nominal
        t_prev, n_prev = last_visit.get(s.tag_id, (-np.inf, 0))
        n_visit = n_prev + 1 if s.stamp - t_prev <= cfg.visit_gap_s else 1
        if n_visit > cfg.max_per_tag_visit:
            pg.reject(source, s.stamp, "visit_limit", f"tag {s.tag_id}: more than {cfg.max_per_tag_visit} per visit")
            last_visit[s.tag_id] = (s.stamp, n_visit)
            continue
        T_wb_t, cov_b = base_prior(tag.T_world_tag, s.pose, T_base_cams[s.camera], cov)
        att = attach(s.stamp, stamps, T_init, np.zeros(3), cfg.max_attach_gap_s)
        if att is None:
            pg.reject(source, s.stamp, "no_keyframe", "no keyframe near the sighting")
            continue
        k = att.k
        T_k_t = se3.inv(T_init[k]) @ se3.interpolate(*_neighbours(T_init, stamps, s.stamp))
        T_wb_k = T_wb_t @ se3.inv(T_k_t)
        # Right perturbation of T(t) maps to one of T(k) through Ad(T_t_k) ... T_k_t is tiny (< half a
        # keyframe step), so the covariance is carried over unchanged.
        sig_floor = np.concatenate([np.full(3, cfg.min_sigma_rot_rad), np.full(3, cfg.min_sigma_trans_m)]) ** 2
        cov_b = cov_b + np.diag(sig_floor)
        base = gtsam.noiseModel.Gaussian.Covariance(cov_b)
        f = gtsam.PriorFactorPose3(key(k), se3.to_pose3(T_wb_k), robust(base, cfg.robust, cfg.robust_k))
        pg.add(f, source, s.stamp, base, tag_id=s.tag_id, distance_m=s.pose.distance_m,
               view_angle_deg=s.pose.view_angle_deg, k=k)
        last_visit[s.tag_id] = (s.stamp, n_visit)
        counts["added"] += 1
    return counts


def _neighbours(T: NDArrayF, stamps: NDArrayF, t: float) -> tuple[NDArrayF, NDArrayF, float]:
    j = int(np.clip(np.searchsorted(stamps, t), 1, len(stamps) - 1))
    a = float(np.clip((t - stamps[j - 1]) / (stamps[j] - stamps[j - 1]), 0.0, 1.0))
    return T[j - 1], T[j], a
