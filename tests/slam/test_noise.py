"""slam.noise: rotation-first Pose3 sigmas, sigma validation, robust kernels down-weighting outliers."""

from __future__ import annotations

from typing import Any

import gtsam
import numpy as np
import pytest

from slam import noise
from slam.errors import ConfigError


def test_pose3_sigmas_order_is_rotation_first() -> None:
    s = noise.pose3_sigmas(rot_rad=0.01, trans_m=[0.5, 0.6, 0.7])
    np.testing.assert_array_equal(s, [0.01, 0.01, 0.01, 0.5, 0.6, 0.7])
    np.testing.assert_array_equal(noise.pose3_noise(rot_rad=0.01, trans_m=[0.5, 0.6, 0.7]).sigmas(), s)


def test_pose3_noise_order_matches_gtsam_tangent() -> None:
    # A 0.5 m translation error under trans sigma 0.5 m is 1 sigma (error 0.5 = chi2 / 2); with the
    # order swapped (0.5 m under 0.01) it would be 50 sigma.
    model = noise.pose3_noise(rot_rad=0.01, trans_m=0.5)
    f = gtsam.PriorFactorPose3(0, gtsam.Pose3(), model)
    v = gtsam.Values()
    v.insert(0, gtsam.Pose3(gtsam.Rot3(), np.array([0.5, 0.0, 0.0])))
    assert f.error(v) == pytest.approx(0.5, rel=1e-9)
    v.update(0, gtsam.Pose3(gtsam.Rot3.Rz(0.01), np.zeros(3)))
    assert f.error(v) == pytest.approx(0.5, rel=1e-6)  # 0.01 rad under 0.01 rad


@pytest.mark.parametrize("bad", [0.0, -0.1, [0.1, 0.0, 0.1], np.nan, np.inf, noise.MIN_SIGMA / 2])
def test_zero_negative_or_non_finite_sigma_raises(bad: object) -> None:
    with pytest.raises(ConfigError, match=r"rot_rad: sigmas must be finite and >= 1e-06"):
        noise.pose3_sigmas(rot_rad=bad, trans_m=1.0)  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match=r"trans_m: sigmas must be"):
        noise.pose3_noise(rot_rad=1.0, trans_m=bad)  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match=r"sigma_m: sigmas must be"):
        noise.point3_noise(sigma_m=bad)  # type: ignore[arg-type]


def test_wrong_length_sigma_raises_config_error() -> None:
    with pytest.raises(ConfigError, match="rot_rad"):
        noise.pose3_sigmas(rot_rad=[0.1, 0.1], trans_m=1.0)


def test_point3_noise_sigmas() -> None:
    np.testing.assert_array_equal(noise.point3_noise(sigma_m=[0.01, 0.02, 0.05]).sigmas(), [0.01, 0.02, 0.05])


def test_pose3_noise_cov() -> None:
    cov = np.diag([1e-4, 1e-4, 1e-4, 0.01, 0.01, 0.04])
    np.testing.assert_allclose(noise.pose3_noise_cov(cov).covariance(), cov, rtol=1e-9)
    with pytest.raises(ConfigError, match=r"finite 6x6.*\(3, 3\)"):
        noise.pose3_noise_cov(np.eye(3))
    bad = cov.copy()
    bad[0, 0] = np.nan
    with pytest.raises(ConfigError, match="finite 6x6"):
        noise.pose3_noise_cov(bad)


def test_robust_none_returns_the_base_model() -> None:
    base = noise.point3_noise(sigma_m=0.1)
    assert noise.robust(base, "none", 1.5) is base


@pytest.mark.parametrize("kind", ["huber", "cauchy", "tukey"])
def test_robust_downweights_a_10_sigma_residual(kind: str) -> None:
    sigma, k = 0.1, 1.5  # m, sigmas
    base = noise.point3_noise(sigma_m=sigma)
    model = noise.robust(base, kind, k)  # type: ignore[arg-type]
    assert isinstance(model, gtsam.noiseModel.Robust)
    e_big = np.array([10 * sigma, 0.0, 0.0])  # 10 sigma
    e_small = np.array([0.1 * sigma, 0.0, 0.0])  # 0.1 sigma: weight > 0.99 for every kernel at k = 1.5
    gauss_big, robust_big = np.linalg.norm(base.whiten(e_big)), np.linalg.norm(model.whiten(e_big))
    assert gauss_big == pytest.approx(10.0, rel=1e-12)
    assert robust_big < 0.5 * gauss_big  # down-weighted
    # Near zero the robust and Gaussian whitened errors agree to within 1 %.
    assert np.linalg.norm(model.whiten(e_small)) == pytest.approx(np.linalg.norm(base.whiten(e_small)), rel=0.01)
    # The factor-level cost grows slower than quadratically.
    f_gauss = gtsam.PriorFactorPoint3(0, np.zeros(3), base)
    f_robust = gtsam.PriorFactorPoint3(0, np.zeros(3), model)
    v = gtsam.Values()
    v.insert(0, e_big)
    assert f_gauss.error(v) == pytest.approx(50.0, rel=1e-9)  # 0.5 * 10^2
    assert f_robust.error(v) < 0.5 * f_gauss.error(v)


def test_huber_weight_is_k_over_error() -> None:
    model: Any = noise.robust(noise.point3_noise(sigma_m=1.0), "huber", 1.5)
    assert model.robust().weight(10.0) == pytest.approx(0.15, rel=1e-12)  # k / |e| beyond k
    assert model.robust().weight(1.0) == pytest.approx(1.0, rel=1e-12)  # quadratic core
    assert model.robust().loss(10.0) == pytest.approx(1.5 * 10.0 - 0.5 * 1.5**2, rel=1e-12)


def test_robust_rejects_unknown_kind_and_nonpositive_k() -> None:
    base = noise.point3_noise(sigma_m=1.0)
    with pytest.raises(ConfigError, match="huber"):
        noise.robust(base, "hubber", 1.5)  # type: ignore[arg-type]
    with pytest.raises(ConfigError):
        noise.robust(base, "huber", 0.0)
