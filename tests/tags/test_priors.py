"""Tag priors: the base pose and covariance from a sighting, attachment, gating and counting."""

from __future__ import annotations

import gtsam
import numpy as np

from slam import se3
from slam.graph import PoseGraph
from slam.noise import pose3_noise
from tags.priors import Sighting, add_tag_priors, base_prior
from tags.types import MapTag, TagPose

T_BASE_CAM = se3.make_T(np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]]), [0.45, 0.06, 0.65])


def _pose(T_cam_tag: np.ndarray, d: float = 0.3, ang: float = 0.0) -> TagPose:
    return TagPose(T_cam_tag, np.eye(6) * 1e-6, 0.1, 0.01, d, ang, 5000.0)


def test_base_prior_recovers_the_base_and_transports_the_covariance() -> None:
    rng = np.random.default_rng(0)
    T_world_base = se3.make_T(se3.rpy_to_R(0.01, -0.02, 1.1), [3.0, 4.0, 0.2])
    T_world_tag = T_world_base @ T_BASE_CAM @ se3.make_T(se3.rpy_to_R(0.1, 0.2, 0.05), [0.02, -0.01, 0.3])
    T_cam_tag = se3.inv(T_world_base @ T_BASE_CAM) @ T_world_tag
    cov = np.diag([0.02, 0.03, 0.01, 0.002, 0.003, 0.004]) ** 2
    T_wb, cov_b = base_prior(T_world_tag, _pose(T_cam_tag), T_BASE_CAM, cov)
    assert np.allclose(T_wb, T_world_base, atol=1e-12)
    # Monte Carlo: perturb the tag pose on the right, look at the base pose error on the right.
    L = np.linalg.cholesky(cov)
    errs = []
    for _ in range(4000):
        xi = L @ rng.normal(size=6)
        T_ct = T_cam_tag @ se3.exp_se3(xi)
        T_wb_s = T_world_tag @ se3.inv(T_ct) @ se3.inv(T_BASE_CAM)
        errs.append(se3.log_se3(se3.inv(T_wb) @ T_wb_s))
    emp = np.cov(np.array(errs).T)
    assert np.allclose(emp, cov_b, atol=0.1 * np.max(np.abs(cov_b)))


def _graph(n: int = 11) -> PoseGraph:
    pg = PoseGraph()
    for i in range(n):
        pg.add_keyframe(i, float(i), se3.make_T(t=[float(i), 0.0, 0.0]))
    for i in range(n - 1):
        pg.add_between(i, i + 1, se3.make_T(t=[1.0, 0.0, 0.0]), pose3_noise(rot_rad=0.01, trans_m=0.05), "vo_front")
    return pg


def test_gated_mode_admits_only_what_the_gate_passes_and_counts_the_rest() -> None:
    pg = _graph()
    T_world_base = se3.make_T(t=[4.25, 0.0, 0.0])
    T_world_tag = T_world_base @ T_BASE_CAM @ se3.make_T(se3.rpy_to_R(np.pi, 0.0, 0.0), [0.0, 0.0, 0.3])
    T_cam_tag = se3.inv(T_world_base @ T_BASE_CAM) @ T_world_tag
    tag_map = {7: MapTag(7, "tag36h11", 0.16, T_world_tag)}
    sightings = [Sighting(4.25, "cam_front", 7, "apriltag", _pose(T_cam_tag, 0.3)),
                 Sighting(6.0, "cam_front", 7, "apriltag", _pose(T_cam_tag, 1.2)),
                 Sighting(6.5, "cam_front", 9, "apriltag", _pose(T_cam_tag, 0.3))]

    def gate(p: TagPose) -> tuple[bool, str]:
        return (True, "ok") if p.distance_m < 0.4 else (False, "too_far")

    counts = add_tag_priors(pg, sightings, tag_map, {"cam_front": T_BASE_CAM}, "gated", gate,
                            lambda d, a: np.eye(6) * 1e-4)
    assert counts["added"] == 1
    rc = pg.rejection_counts()["tag"]
    assert rc == {"gate_too_far": 1, "unknown_tag": 1}
    # The prior sits on keyframe 4 and, with the odometry offset, says exactly where keyframe 4 is.
    n = [i for i, f in enumerate(pg.factors) if f.source == "tag"][0]
    assert pg.factors[n].keys == (gtsam.symbol("x", 4),)
    assert pg.whitened_chi2(n, pg.initial) < 1e-9


def test_ungated_mode_takes_every_sighting() -> None:
    pg = _graph()
    T_world_tag = se3.make_T(t=[5.0, 0.0, 0.5])
    T_cam_tag = se3.inv(se3.make_T(t=[4.0, 0.0, 0.0]) @ T_BASE_CAM) @ T_world_tag
    tag_map = {1: MapTag(1, "tag36h11", 0.16, T_world_tag)}
    s = [Sighting(4.0, "cam_front", 1, "apriltag", _pose(T_cam_tag, 1.0, 40.0))]
    counts = add_tag_priors(pg, s, tag_map, {"cam_front": T_BASE_CAM}, "ungated", None, lambda d, a: np.eye(6) * 1e-4)
    assert counts["added"] == 1 and pg.source_counts()["tag"] == 1
