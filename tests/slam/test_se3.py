"""slam.se3: transform checks, inverse, exp/log, quaternion orders, interpolation, 4-DoF fit, Pose3."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from slam import se3
from slam.errors import FieldgraphError

# --- strategies -----------------------------------------------------------------------------------

_unit = st.floats(-1.0, 1.0, allow_nan=False)
_metres = st.floats(-100.0, 100.0, allow_nan=False)
#: Rotation vectors with angle < 3 rad, so log() returns the same vector (no wrap at pi).
rotvecs = st.tuples(_unit, _unit, _unit).map(lambda v: np.array(v) * (3.0 / np.sqrt(3.0)) * 0.999)
translations = st.tuples(_metres, _metres, _metres).map(np.array)


@st.composite
def poses(draw: st.DrawFn) -> np.ndarray:
    return se3.make_T(Rotation.from_rotvec(draw(rotvecs)).as_matrix(), draw(translations))


def _rz(yaw: float) -> np.ndarray:
    return se3.rpy_to_R(0.0, 0.0, yaw)


# --- check_transform ------------------------------------------------------------------------------


def test_check_transform_accepts_a_valid_pose_and_returns_float64() -> None:
    T = se3.make_T(_rz(0.3), [1, 2, 3])
    out = se3.check_transform(T.tolist(), "T_base_cam")
    assert out.dtype == np.float64 and out.shape == (4, 4)
    np.testing.assert_array_equal(out, T)


@pytest.mark.parametrize(
    ("T", "fragment"),
    [
        (np.eye(4)[:3], "expected a 4x4 matrix, got shape (3, 4)"),
        (np.eye(3), "expected a 4x4 matrix, got shape (3, 3)"),
        (se3.make_T(t=[np.nan, 0, 0]), "NaN or inf"),
        (se3.make_T(t=[np.inf, 0, 0]), "NaN or inf"),
        (se3.make_T(1.1 * np.eye(3)), "not orthonormal"),
        (se3.make_T(np.diag([1.0, 1.0, -1.0])), "det +1"),  # a reflection: orthonormal, det -1
        (np.vstack([np.eye(4)[:3], [0.0, 0.0, 1.0, 1.0]]), "last row must be [0 0 0 1]"),
    ],
    ids=["3x4", "3x3", "nan", "inf", "scaled", "reflection", "last-row"],
)
def test_check_transform_errors_name_the_input_and_the_problem(T: np.ndarray, fragment: str) -> None:
    with pytest.raises(FieldgraphError) as e:
        se3.check_transform(T, "T_base_cam")
    msg = str(e.value)
    assert msg.startswith("T_base_cam: ")
    assert fragment in msg


def test_check_transform_tolerance_is_on_rotation_entries() -> None:
    R = _rz(0.2)
    R[0, 0] += 1e-8  # far below ORTHO_TOL = 1e-6
    se3.check_transform(se3.make_T(R))
    R[0, 0] += 1e-4
    with pytest.raises(FieldgraphError):
        se3.check_transform(se3.make_T(R))


def test_check_transforms_names_the_bad_pose_index() -> None:
    Ts = np.tile(np.eye(4), (5, 1, 1))
    Ts[3, :3, :3] = np.diag([1.0, -1.0, 1.0])
    with pytest.raises(FieldgraphError, match=r"poses: pose 3 rotation is not orthonormal"):
        se3.check_transforms(Ts)
    Ts[3] = np.eye(4)
    Ts[2, 1, 3] = np.nan
    with pytest.raises(FieldgraphError, match=r"poses: pose 2 contains NaN"):
        se3.check_transforms(Ts)
    with pytest.raises(FieldgraphError, match=r"expected shape \(N,4,4\)"):
        se3.check_transforms(np.eye(4))


# --- inverse, exp/log -----------------------------------------------------------------------------


@settings(max_examples=60, deadline=None)
@given(poses())
def test_inv_matches_general_matrix_inverse(T: np.ndarray) -> None:
    # Translations up to 100 m: 1e-9 relative -> absolute 1e-7 m at most.
    np.testing.assert_allclose(se3.inv(T), np.linalg.inv(T), atol=1e-9 * 100)
    np.testing.assert_allclose(se3.inv(T) @ T, np.eye(4), atol=1e-9 * 100)


@settings(max_examples=20, deadline=None)
@given(st.lists(poses(), min_size=1, max_size=5))
def test_inv_of_a_stack_inverts_each_pose(Ts: list[np.ndarray]) -> None:
    stack = np.stack(Ts)
    np.testing.assert_allclose(se3.inv(stack), np.linalg.inv(stack), atol=1e-7)


@settings(max_examples=60, deadline=None)
@given(rotvecs, translations)
def test_exp_log_round_trip(omega: np.ndarray, v: np.ndarray) -> None:
    xi = np.concatenate([omega, v])
    T = se3.exp_se3(xi)
    se3.check_transform(T)
    # rotation first (GTSAM order): the rotation block is exp of omega alone.
    np.testing.assert_allclose(T[:3, :3], Rotation.from_rotvec(omega).as_matrix(), atol=1e-9)
    np.testing.assert_allclose(se3.log_se3(T), xi, atol=1e-6)  # rad / m
    np.testing.assert_allclose(se3.exp_se3(se3.log_se3(T)), T, atol=1e-7)


def test_exp_of_a_pure_translation_twist() -> None:
    np.testing.assert_allclose(se3.exp_se3([0, 0, 0, 1.0, -2.0, 3.0]), se3.make_T(t=[1.0, -2.0, 3.0]), atol=1e-12)


# --- quaternions ----------------------------------------------------------------------------------


@settings(max_examples=60, deadline=None)
@given(st.tuples(_unit, _unit, _unit, _unit).filter(lambda q: np.linalg.norm(q) > 0.1))
def test_quaternion_conversions_match_scipy_both_orders(q_raw: tuple[float, float, float, float]) -> None:
    q = np.array(q_raw) / np.linalg.norm(q_raw)  # x y z w
    R_ref = Rotation.from_quat(q).as_matrix()
    np.testing.assert_allclose(se3.quat_xyzw_to_R(q), R_ref, atol=1e-12)
    np.testing.assert_allclose(se3.quat_wxyz_to_R(np.roll(q, 1)), R_ref, atol=1e-12)

    q_xyzw = se3.R_to_quat_xyzw(R_ref)
    q_wxyz = se3.R_to_quat_wxyz(R_ref)
    assert q_xyzw.shape == (4,) and q_wxyz.shape == (4,)
    assert q_xyzw[3] >= 0.0 and q_wxyz[0] >= 0.0
    q_ref = q if q[3] >= 0 else -q  # the unique representative with w >= 0
    if abs(q_ref[3]) > 1e-9:  # at w = 0 both signs are valid
        np.testing.assert_allclose(q_xyzw, q_ref, atol=1e-9)
    np.testing.assert_allclose(q_wxyz, np.roll(q_xyzw, 1), atol=0)
    np.testing.assert_allclose(se3.quat_xyzw_to_R(q_xyzw), R_ref, atol=1e-12)


def test_quaternion_of_a_stack_has_w_nonnegative_everywhere() -> None:
    rng = np.random.default_rng(1)
    R = Rotation.random(200, random_state=rng).as_matrix()
    q = se3.R_to_quat_xyzw(R)
    assert q.shape == (200, 4)
    assert np.all(q[:, 3] >= 0.0)
    np.testing.assert_allclose(se3.quat_xyzw_to_R(q), R, atol=1e-12)
    qw = se3.R_to_quat_wxyz(R)
    assert np.all(qw[:, 0] >= 0.0)
    np.testing.assert_allclose(se3.quat_wxyz_to_R(qw), R, atol=1e-12)


def test_quat_to_R_normalizes_and_known_value() -> None:
    # 90 deg about z: x y z w = (0, 0, sin45, cos45); a scaled copy gives the same matrix.
    q = np.array([0.0, 0.0, np.sqrt(0.5), np.sqrt(0.5)])
    expected = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    np.testing.assert_allclose(se3.quat_xyzw_to_R(q), expected, atol=1e-12)
    np.testing.assert_allclose(se3.quat_xyzw_to_R(3.0 * q), expected, atol=1e-12)
    np.testing.assert_allclose(se3.quat_wxyz_to_R([np.sqrt(0.5), 0.0, 0.0, np.sqrt(0.5)]), expected, atol=1e-12)


def test_rpy_to_R_is_Rz_Ry_Rx() -> None:
    r, p, y = 0.1, -0.2, 0.3
    Rx = Rotation.from_euler("x", r).as_matrix()
    Ry = Rotation.from_euler("y", p).as_matrix()
    Rz = Rotation.from_euler("z", y).as_matrix()
    np.testing.assert_allclose(se3.rpy_to_R(r, p, y), Rz @ Ry @ Rx, atol=1e-12)
    assert se3.yaw_of(se3.make_T(se3.rpy_to_R(0.0, 0.0, 2.5))) == pytest.approx(2.5, abs=1e-12)
    assert se3.rot_angle(se3.rpy_to_R(0.0, 0.0, 2.5)) == pytest.approx(2.5, abs=1e-9)


def test_transform_points_uses_T_a_b_convention() -> None:
    T_a_b = se3.make_T(_rz(np.pi / 2), [1.0, 0.0, 0.0])
    p_b = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 2.0]])
    np.testing.assert_allclose(se3.transform_points(T_a_b, p_b), [[1.0, 1.0, 0.0], [1.0, 0.0, 2.0]], atol=1e-12)


# --- interpolation --------------------------------------------------------------------------------


def test_interpolate_endpoints_and_midpoint() -> None:
    T0 = se3.make_T(_rz(0.2), [1.0, 2.0, 3.0])
    T1 = se3.make_T(_rz(1.2), [3.0, 0.0, 5.0])
    np.testing.assert_allclose(se3.interpolate(T0, T1, 0.0), T0, atol=1e-12)
    np.testing.assert_allclose(se3.interpolate(T0, T1, 1.0), T1, atol=1e-12)
    mid = se3.interpolate(T0, T1, 0.5)
    np.testing.assert_allclose(mid, se3.make_T(_rz(0.7), [2.0, 1.0, 4.0]), atol=1e-12)


def test_interpolate_slerp_about_a_general_axis() -> None:
    rng = np.random.default_rng(3)
    R0, R1 = Rotation.random(2, random_state=rng).as_matrix()
    mid = se3.interpolate(se3.make_T(R0), se3.make_T(R1), 0.25)[:3, :3]
    # slerp: a quarter of the relative rotation angle, about the same axis.
    rel = Rotation.from_matrix(R0.T @ R1).as_rotvec()
    np.testing.assert_allclose(mid, R0 @ Rotation.from_rotvec(0.25 * rel).as_matrix(), atol=1e-9)


# --- fit_yaw_translation --------------------------------------------------------------------------


def test_fit_yaw_translation_recovers_known_yaw_and_translation_with_noise() -> None:
    rng = np.random.default_rng(7)
    src = rng.uniform(-20.0, 20.0, (200, 3)) * [1.0, 1.0, 0.1]
    yaw, t = 0.7, np.array([3.0, -2.0, 0.5])
    T_true = se3.make_T(_rz(yaw), t)
    dst = se3.transform_points(T_true, src) + rng.normal(0.0, 0.01, src.shape)  # 1 cm noise
    T = se3.fit_yaw_translation(src, dst)
    se3.check_transform(T)
    assert float(se3.yaw_of(T)) == pytest.approx(yaw, abs=1e-3)  # rad
    np.testing.assert_allclose(T[:3, 3], t, atol=5e-3)  # m
    np.testing.assert_allclose(T[:3, :3] @ [0.0, 0.0, 1.0], [0.0, 0.0, 1.0], atol=1e-12)  # no roll/pitch


def test_fit_yaw_translation_zero_weight_ignores_outliers() -> None:
    rng = np.random.default_rng(8)
    src = rng.uniform(-10.0, 10.0, (50, 3))
    T_true = se3.make_T(_rz(-2.0), [10.0, 5.0, -1.0])
    dst = se3.transform_points(T_true, src)
    dst[:5] += 50.0  # gross outliers
    w = np.ones(50)
    w[:5] = 0.0
    np.testing.assert_allclose(se3.fit_yaw_translation(src, dst, w), T_true, atol=1e-9)


# --- gtsam.Pose3 -------------------------------------------------------------------------------------


@settings(max_examples=30, deadline=None)
@given(poses())
def test_pose3_round_trip_and_convention(T: np.ndarray) -> None:
    P = se3.to_pose3(T)
    np.testing.assert_allclose(se3.from_pose3(P), T, atol=1e-12)
    np.testing.assert_allclose(P.translation(), T[:3, 3], atol=1e-12)
    p = np.array([0.3, -1.0, 2.0])
    np.testing.assert_allclose(P.transformFrom(p), T[:3, :3] @ p + T[:3, 3], atol=1e-9)  # aTb = T_a_b


def test_pose2_to_T() -> None:
    T = se3.pose2_to_T(gtsam.Pose2(1.0, 2.0, 0.5))
    np.testing.assert_allclose(T, se3.make_T(_rz(0.5), [1.0, 2.0, 0.0]), atol=1e-12)
