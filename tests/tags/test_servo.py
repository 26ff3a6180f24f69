"""PBVS controller, alignment gate and the simulated closed loop (tags/servo.py, eval/servo_sim.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from eval.servo_sim import IDEAL_DYNAMICS, run_servo, sample_first_sighting
from eval.simulate import R_BASE_CAM_FORWARD
from slam import se3
from slam.camera import CameraModel
from slam.errors import ConfigError
from tags.servo import (
    AlignmentGate,
    PbvsController,
    ServoConfig,
    T_tag_cam_goal,
    alignment_error,
    planar_error,
)
from tags.types import Rejected, TagPose

# cam_front of eval.simulate.build_rig
CAMERA = CameraModel(640, 480, 350.0, 350.0, 320.0, 240.0)
T_BASE_CAM = se3.make_T(R_BASE_CAM_FORWARD, [0.45, 0.06, 0.65])
SIZE_M = 0.16


def _tag_pose(T_cam_tag: np.ndarray) -> TagPose:
    e = alignment_error(T_cam_tag)
    return TagPose(T_cam_tag, np.eye(6) * 1e-6, 0.0, 0.0, e.distance_m, e.view_angle_deg, 1e4)


def _T_world_tag_for_goal(x: float, y: float, yaw: float, dz: float = 0.0) -> np.ndarray:
    """The upright tag whose stand-off base pose is (x, y, yaw) on z = 0 (tag centre dz above the camera)."""
    T_world_base_goal = se3.make_T(se3.rpy_to_R(0.0, 0.0, yaw), [x, y, 0.0])
    T = T_world_base_goal @ T_BASE_CAM @ se3.inv(T_tag_cam_goal())
    return se3.make_T(T[:3, :3], T[:3, 3] + [0.0, 0.0, dz])


class _TrueSensor:
    """Noise-free measurements: the true tag pose whenever the tag is in front of the camera."""

    def observe(self, T_cam_tag_true: np.ndarray) -> TagPose | Rejected:
        return _tag_pose(T_cam_tag_true) if T_cam_tag_true[2, 3] > 0 else Rejected("not_visible")


def _kinematic_run(T_world_base: np.ndarray, T_world_tag: np.ndarray, cfg: ServoConfig, steps: int = 300,
                   dt: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
    """Exact holonomic kinematics: apply each command for dt. Returns final pose and commands (steps,3)."""
    ctl = PbvsController(T_BASE_CAM, cfg)
    cmds = []
    for _ in range(steps):
        T_cam_tag = se3.inv(T_world_base @ T_BASE_CAM) @ T_world_tag
        c = ctl.step(T_cam_tag, dt).as_array()
        cmds.append(c)
        T_world_base = T_world_base @ se3.exp_se3([0.0, 0.0, c[2] * dt, c[0] * dt, c[1] * dt, 0.0])
    return T_world_base, np.array(cmds)


def test_goal_pose_geometry() -> None:
    T = T_tag_cam_goal(0.30)
    assert np.allclose(T[:3, 3], [0.0, 0.0, 0.30])
    assert np.allclose(T[:3, 2], [0.0, 0.0, -1.0])  # optical axis along -normal
    assert np.allclose(T[:3, 0], [1.0, 0.0, 0.0])  # camera x parallel to tag x
    assert abs(np.linalg.det(T[:3, :3]) - 1.0) < 1e-12
    e = alignment_error(se3.inv(T))
    assert abs(e.distance_err_m) < 1e-12 and abs(e.lateral_m) < 1e-12 and e.view_angle_deg < 1e-6 and e.facing_deg < 1e-6


def test_planar_error_is_the_goal_base_pose() -> None:
    # base at the world origin; the goal base pose is (0.8, -0.3, 25 deg): the error reads it back
    # (to 1e-9 m / rad), also with the tag 4 cm above the camera (height is not a base error).
    for dz in (0.0, 0.04):
        T_world_tag = _T_world_tag_for_goal(0.8, -0.3, math.radians(25.0), dz)
        err = planar_error(se3.inv(T_BASE_CAM) @ T_world_tag, T_BASE_CAM)
        assert err.ex_m == pytest.approx(0.8, abs=1e-9)
        assert err.ey_m == pytest.approx(-0.3, abs=1e-9)
        assert err.eyaw_rad == pytest.approx(math.radians(25.0), abs=1e-9)


@pytest.mark.parametrize("goal", [(1.0, 0.0, 0.0), (0.9, 0.5, math.radians(40.0)), (0.6, -0.6, math.radians(-55.0)),
                                  (1.3, 0.2, math.radians(-20.0))])
def test_controller_drives_kinematic_base_to_goal(goal: tuple[float, float, float]) -> None:
    cfg = ServoConfig()
    T_world_tag = _T_world_tag_for_goal(*goal)
    T_final, _ = _kinematic_run(np.eye(4), T_world_tag, cfg)
    # within the deadbands (4 mm, 0.5 deg) plus a margin, far inside the gate
    assert np.hypot(T_final[0, 3] - goal[0], T_final[1, 3] - goal[1]) < 0.006
    assert abs(float(se3.yaw_of(T_final)) - goal[2]) < math.radians(0.8)
    ok, reason = AlignmentGate()(_tag_pose(se3.inv(T_final @ T_BASE_CAM) @ T_world_tag))
    assert ok, reason


def test_saturation_and_acceleration_limits() -> None:
    cfg = ServoConfig(max_lin_mps=0.3, max_ang_radps=0.5, max_lin_acc_mps2=0.6, max_ang_acc_radps2=1.5)
    dt = 0.1
    _, cmds = _kinematic_run(np.eye(4), _T_world_tag_for_goal(1.4, 0.6, math.radians(50.0)), cfg, steps=150, dt=dt)
    lin = np.linalg.norm(cmds[:, :2], axis=1)
    assert np.all(lin <= cfg.max_lin_mps + 1e-9)
    assert np.all(np.abs(cmds[:, 2]) <= cfg.max_ang_radps + 1e-9)
    assert lin.max() > 0.99 * cfg.max_lin_mps  # the far start does saturate
    prev = np.vstack([np.zeros(3), cmds[:-1]])
    assert np.all(np.linalg.norm(cmds[:, :2] - prev[:, :2], axis=1) <= cfg.max_lin_acc_mps2 * dt + 1e-9)
    assert np.all(np.abs(cmds[:, 2] - prev[:, 2]) <= cfg.max_ang_acc_radps2 * dt + 1e-9)


def test_large_bearing_turns_before_driving() -> None:
    # the tag 1 m ahead but 35 deg off the optical axis (beyond bearing_stop_deg): no translation of the
    # camera point, turn towards the tag (left, positive yaw rate)
    cfg = ServoConfig(max_lin_acc_mps2=100.0, max_ang_acc_radps2=100.0)
    ctl = PbvsController(T_BASE_CAM, cfg)
    b = math.radians(35.0)
    p_cam = [-math.sin(b), 0.0, math.cos(b)]  # tag to the camera's left (x right in the optical frame)
    T_cam_tag = se3.make_T(np.diag([1.0, -1.0, -1.0]), p_cam)  # facing the camera
    c = ctl.step(T_cam_tag, 0.1)
    assert c.wz_radps > 0.4
    # the base translation only carries the camera point round the rotation: v = -w x c
    c_xy = T_BASE_CAM[:2, 3]
    assert np.allclose([c.vx_mps, c.vy_mps], -c.wz_radps * np.array([-c_xy[1], c_xy[0]]), atol=1e-9)


def test_lost_tag_stops_and_turns_towards_last_bearing() -> None:
    ctl = PbvsController(T_BASE_CAM, ServoConfig())
    T_cam_tag = se3.make_T(np.diag([1.0, -1.0, -1.0]), [-0.2, 0.0, 1.0])  # tag left of the optical axis
    for _ in range(10):
        ctl.step(T_cam_tag, 0.1)
    for _ in range(30):
        c = ctl.step(None, 0.1)
    assert np.hypot(c.vx_mps, c.vy_mps) < 1e-9
    assert c.wz_radps == pytest.approx(ServoConfig().search_ang_radps)
    for _ in range(100):  # the search turn is bounded (search_max_deg), then the base stands still
        c = ctl.step(None, 0.1)
    assert c.as_array() == pytest.approx(np.zeros(3))


def test_gate_accepts_goal_and_names_rejections() -> None:
    gate = AlignmentGate()
    T_goal = T_tag_cam_goal()

    def check(T_tag_cam: np.ndarray) -> tuple[bool, str]:
        return gate.check(_tag_pose(se3.inv(T_tag_cam)))

    def moved(dx: float = 0.0, dy: float = 0.0, dz: float = 0.0, yaw_deg: float = 0.0) -> np.ndarray:
        # camera moved in the tag frame and turned about its own y axis (a yaw for a level camera)
        R = se3.rpy_to_R(0.0, math.radians(yaw_deg), 0.0)
        return se3.make_T(t=[dx, dy, dz]) @ T_goal @ se3.make_T(R)

    assert check(T_goal) == (True, "ok")
    assert check(moved(dx=0.01, dz=0.02, yaw_deg=2.0))[0]  # inside every tolerance
    assert check(moved(dz=0.20)) == (False, "too_far")
    assert check(moved(dz=-0.10)) == (False, "too_close")
    assert check(moved(dx=0.05)) == (False, "off_normal")
    assert check(moved(dy=0.04)) == (False, "oblique")  # above the normal: 7.6 deg viewing angle
    assert check(moved(yaw_deg=10.0)) == (False, "not_facing")
    # seen from behind the tag
    assert check(se3.make_T(t=[0.0, 0.0, -0.6]) @ T_goal) == (False, "behind")
    assert AlignmentGate(vertical_tol_m=0.01).check(_tag_pose(se3.inv(moved(dy=0.02)))) == (False, "off_normal")


def test_gate_from_error_model() -> None:
    from tags.error_model import ErrorCurve, TagErrorModel

    # translation grows as d^2 and with tan^2 of the angle; rotation flat: the translation sets both
    model = TagErrorModel(trans=ErrorCurve(a=1e-3, b=1.0, e=0.0, c=0.0, p=2.0),
                          rot=ErrorCurve(a=1e-2, b=0.0, e=0.0, c=0.0, p=0.1))
    loose = AlignmentGate(distance_tol_m=1.0, lateral_tol_m=1.0, angle_tol_deg=80.0)
    gate = AlignmentGate.from_error_model(model, ratio=1.2, servo_gate=loose)
    # rms_t(d) = 1.2 rms_t(0.3)  <=>  d = 0.3 sqrt(1.2);  1 + tan^2 = 1.44  <=>  angle = acos(1/1.2)
    assert gate.distance_tol_m == pytest.approx(0.3 * math.sqrt(1.2) - 0.3, abs=2e-3)
    assert gate.angle_tol_deg == pytest.approx(math.degrees(math.acos(1 / 1.2)), abs=0.05)
    assert gate.lateral_tol_m == pytest.approx(0.3 * math.sin(math.radians(gate.angle_tol_deg)), abs=1e-9)
    assert gate.check(_tag_pose(se3.inv(T_tag_cam_goal()))) == (True, "ok")
    # never looser than the servo's stand-off tolerances (the defaults)
    wide = AlignmentGate.from_error_model(model, ratio=4.0)
    assert (wide.distance_tol_m, wide.lateral_tol_m, wide.angle_tol_deg) == (0.03, 0.02, 5.0)


def test_approach_from_position_only_and_hold_through_missed_frames() -> None:
    cfg = ServoConfig(max_lin_acc_mps2=100.0, max_ang_acc_radps2=100.0)
    ctl = PbvsController(T_BASE_CAM, cfg)
    # tag 2.5 m straight ahead of the camera: drive forward (base x), no turn
    c = ctl.step_approach(np.array([0.0, 0.0, 2.5]), 0.1)
    assert c.vx_mps == pytest.approx(cfg.max_lin_mps) and abs(c.vy_mps) < 1e-9 and abs(c.wz_radps) < 1e-9
    # closer than approach_m: stand still (wait for a full pose)
    ctl.reset()
    c = ctl.step_approach(np.array([0.0, 0.0, 0.6]), 0.1)
    assert c.as_array() == pytest.approx(np.zeros(3))
    # a full pose 1 m ahead, then two missed frames: the base keeps driving on the dead-reckoned goal
    ctl.reset()
    T_cam_tag = se3.make_T(np.diag([1.0, -1.0, -1.0]), [0.0, 0.0, 1.0])
    c0 = ctl.step(T_cam_tag, 0.1)
    c1 = ctl.step(None, 0.1)
    assert c0.vx_mps > 0.2 and c1.vx_mps == pytest.approx(c0.vx_mps, rel=0.05)


def test_gate_and_config_validation() -> None:
    with pytest.raises(ConfigError, match="lateral_tol_m"):
        AlignmentGate(lateral_tol_m=-0.01)
    with pytest.raises(ConfigError, match="bearing_slow_deg"):
        ServoConfig(bearing_slow_deg=40.0, bearing_stop_deg=30.0)
    with pytest.raises(ConfigError, match="goal_filter_gain"):
        ServoConfig(goal_filter_gain=0.0)


def test_closed_loop_ideal_sensor_converges_from_random_starts() -> None:
    gate = AlignmentGate()
    for i in range(10):
        rng = np.random.default_rng(np.random.SeedSequence([7, i]))
        T0, T_world_tag, _ = sample_first_sighting(rng, CAMERA, T_BASE_CAM, SIZE_M)
        res = run_servo(T0, T_world_tag, 3, SIZE_M, CAMERA, T_BASE_CAM, rng, sensor="ideal", gate=gate)
        assert res.converged, (i, res.reason, res.gate_reasons)
        assert res.time_s < 15.0
        assert res.final_error_gt is not None and gate.check_error(res.final_error_gt)[0]  # truly aligned
        n = len(res.stamps)
        assert res.T_world_base.shape == (n, 4, 4) and res.commands.shape == (n, 3)
        assert np.allclose(np.diff(res.stamps), 0.1)
        assert np.allclose(res.T_world_base[0], T0)
        assert np.allclose(res.T_world_base[:, 2, 3], 0.0)  # planar motion


def test_closed_loop_exact_dynamics_and_true_sensor_reaches_goal_tightly() -> None:
    rng = np.random.default_rng(1)
    T_world_tag = _T_world_tag_for_goal(1.0, 0.4, math.radians(30.0))
    tight = AlignmentGate(distance_tol_m=0.006, lateral_tol_m=0.006, angle_tol_deg=1.0)
    res = run_servo(np.eye(4), T_world_tag, 3, SIZE_M, CAMERA, T_BASE_CAM, rng, sensor=_TrueSensor(), gate=tight,
                    dynamics=IDEAL_DYNAMICS)
    assert res.converged and res.reason == "ok"
    assert res.final_error_gt is not None and abs(res.final_error_gt.lateral_m) < 0.006


def test_closed_loop_unreachable_goal_stalls_with_reason() -> None:
    # tag 6 cm above the camera: at the stand-off the viewing angle is 11 deg, which the base cannot fix
    rng = np.random.default_rng(3)
    T_world_tag = _T_world_tag_for_goal(0.8, 0.2, math.radians(10.0), dz=0.06)
    res = run_servo(np.eye(4), T_world_tag, 3, SIZE_M, CAMERA, T_BASE_CAM, rng, sensor=_TrueSensor(), timeout_s=30.0)
    assert not res.converged and res.reason == "stalled" and res.last_gate_reason == "oblique"
    assert res.time_s < 15.0
    assert res.final_error_gt is not None and abs(res.final_error_gt.lateral_m) < 0.006  # it did servo


def test_closed_loop_lost_tag_times_out() -> None:
    class _Blind:
        def observe(self, T_cam_tag_true: np.ndarray) -> TagPose | Rejected:
            return Rejected("not_detected")

    rng = np.random.default_rng(2)
    res = run_servo(np.eye(4), _T_world_tag_for_goal(1.0, 0.0, 0.0), 3, SIZE_M, CAMERA, T_BASE_CAM, rng,
                    sensor=_Blind(), timeout_s=2.0)
    assert not res.converged and res.reason == "lost" and res.n_lost == len(res.stamps)
    assert np.allclose(res.T_world_base[-1], np.eye(4), atol=1e-9)  # never moved


def test_closed_loop_rendered_images_converges() -> None:
    # one run through the whole perception chain: render -> AprilTag 3 -> PnP -> controller
    rng = np.random.default_rng(np.random.SeedSequence([11, 0]))
    T0, T_world_tag, _ = sample_first_sighting(rng, CAMERA, T_BASE_CAM, SIZE_M)
    res = run_servo(T0, T_world_tag, 3, SIZE_M, CAMERA, T_BASE_CAM, rng, sensor="render")
    assert res.converged, (res.reason, res.gate_reasons)
    assert res.final_tag_pose is not None
