"""slam.imu: gyro integration."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from slam.errors import ConfigError
from slam.imu import integrate_gyro


def test_constant_rate_integrates_to_its_exponential() -> None:
    stamps = np.arange(0.0, 1.0001, 0.005)
    w = np.array([0.3, -0.2, 1.1])
    R = integrate_gyro(stamps, np.tile(w, (len(stamps), 1)), 0.1, 0.8)
    np.testing.assert_allclose(R, Rotation.from_rotvec(w * 0.7).as_matrix(), atol=1e-12)


def test_varying_rate_composes_on_the_right() -> None:
    # rate about z, then about x: the order matters (R = Rz(a) Rx(b), not Rx(b) Rz(a))
    stamps = np.linspace(0.0, 2.0, 2001)
    gyro = np.zeros((len(stamps), 3))
    gyro[stamps < 1.0, 2] = 0.5
    gyro[stamps >= 1.0, 0] = 0.5
    R = integrate_gyro(stamps, gyro, 0.0, 2.0)
    expected = Rotation.from_rotvec([0, 0, 0.5]).as_matrix() @ Rotation.from_rotvec([0.5, 0, 0]).as_matrix()
    assert np.degrees(Rotation.from_matrix(R.T @ expected).magnitude()) < 0.05


def test_outside_the_samples_is_an_error() -> None:
    with pytest.raises(ConfigError, match="outside the samples"):
        integrate_gyro([0.0, 1.0], np.zeros((2, 3)), 0.5, 1.5)
