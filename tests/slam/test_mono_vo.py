"""slam.mono_vo: two-view relative motion on a rendered corridor (known motion) and on real KITTI frames."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import numpy.typing as npt
import pytest
from scipy.spatial.transform import Rotation

from slam import se3
from slam.camera import CameraModel
from slam.errors import ConfigError
from slam.mono_vo import MonoVO, MonoVoConfig, direction_error_deg, rotation_error_deg, run_mono_vo

NDArrayF = npt.NDArray[np.float64]
KITTI = "kitti_odometry_mono_snippets/KITTI_sequence_1"

W, H = 640, 480
CAMERA = CameraModel(W, H, 450.0, 450.0, 320.0, 240.0)


def _texture(rng: np.random.Generator, h: int, w: int) -> npt.NDArray[np.uint8]:
    """Multi-octave blurred noise: corners at many scales, smooth enough not to alias (fixed seed)."""
    out = np.zeros((h, w), np.float32)
    for cells, amp in ((16, 1.0), (64, 0.7), (256, 0.5)):
        small = rng.uniform(-1, 1, (max(2, h * cells // w), cells)).astype(np.float32)
        out += amp * cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)
    out = cv2.GaussianBlur(out, (0, 0), 1.0)
    out = (out - out.min()) / (out.max() - out.min())
    return np.asarray(np.clip(40 + 180 * out, 0, 255), np.uint8)


class Corridor:
    """A vine-row corridor in the first camera's optical frame: canopy walls at x = -/+1.4 m, ground
    at y = +1.0 m (y is down) and an end wall at z = 25 m; each plane warped exactly by its homography."""

    texel_m = 0.02

    def __init__(self, seed: int = 11) -> None:
        rng = np.random.default_rng(seed)
        ex, ey, ez = np.eye(3)
        # (origin, axis s, axis t, normal n, offset c with n . X = c, texture): pixel (j, i) -> o + j s + i t.
        spec = [
            (np.array([-1.4, -2.0, -1.0]), ez, ey, ex, -1.4, (3.0, 30.0)),
            (np.array([1.4, -2.0, -1.0]), ez, ey, ex, 1.4, (3.0, 30.0)),
            (np.array([-1.4, 1.0, -1.0]), ex, ez, ey, 1.0, (30.0, 2.8)),
            (np.array([-1.4, -2.0, 25.0]), ex, ey, ez, 25.0, (3.0, 2.8)),
        ]
        self.planes = [(o, s, t, n, c, _texture(rng, int(hw[0] / self.texel_m), int(hw[1] / self.texel_m)))
                       for o, s, t, n, c, hw in spec]  # fmt: skip
        u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
        self.rays_cam = np.stack([(u - CAMERA.cx) / CAMERA.fx, (v - CAMERA.cy) / CAMERA.fy, np.ones_like(u)], axis=-1)

    def render(self, T_world_cam: NDArrayF) -> npt.NDArray[np.uint8]:
        T_cam_world = se3.inv(T_world_cam)
        R, t = T_cam_world[:3, :3], T_cam_world[:3, 3]
        rays_world = self.rays_cam @ T_world_cam[:3, :3].T
        best_z = np.full((H, W), np.inf)
        image = np.zeros((H, W), np.uint8)
        for o, a, b, n, c, tex in self.planes:
            with np.errstate(divide="ignore", invalid="ignore"):
                z = (c - n @ T_world_cam[:3, 3]) / (rays_world @ n)
            z[~np.isfinite(z) | (z <= 0.1)] = np.inf
            Hmg = CAMERA.K @ np.column_stack([R @ a * self.texel_m, R @ b * self.texel_m, R @ o + t])
            warped = cv2.warpPerspective(tex, Hmg, (W, H), flags=cv2.INTER_LINEAR, borderValue=0)
            closer = z < best_z
            image[closer] = warped[closer]
            best_z = np.minimum(best_z, z)
        return image


@pytest.fixture(scope="module")
def corridor() -> Corridor:
    return Corridor()


def test_two_view_motion_recovered(corridor: Corridor) -> None:
    T_world_c0 = np.eye(4)
    # Down the row 0.25 m with a little sideways drift and bounce, turning 1.5 deg and pitching.
    T_c0_c1 = se3.make_T(Rotation.from_euler("yxz", [1.5, -0.4, 0.3], degrees=True).as_matrix(), [0.03, -0.01, 0.25])
    vo = MonoVO(CAMERA)
    assert vo.process(0.0, corridor.render(T_world_c0)).reason == "first_frame"
    step = vo.process(0.1, corridor.render(T_world_c0 @ T_c0_c1))
    assert step.ok, step.reason
    assert step.n_inliers >= 200  # measured 270 of 346 tracks
    rot_err = rotation_error_deg(step.R_prev_curr, T_c0_c1[:3, :3])
    dir_err = direction_error_deg(step.t_dir_prev_curr, T_c0_c1[:3, 3])
    assert abs(np.linalg.norm(step.t_dir_prev_curr) - 1.0) < 1e-9
    # Measured 0.015 deg and 0.39 deg (0.14 deg and 2.7 deg without the Sampson refinement); asked: < 0.1 deg, < 1 deg.
    assert rot_err < 0.1, f"rotation error {rot_err:.3f} deg"
    assert dir_err < 1.0, f"direction error {dir_err:.3f} deg"
    assert set(step.timings_ms) >= {"detect", "track", "essential", "refine", "total"}


def test_turn_on_the_spot_is_degenerate(corridor: Corridor) -> None:
    """Pure rotation: no parallax, so no translation direction; the step says so."""
    T_c0_c1 = se3.make_T(Rotation.from_euler("y", 2.0, degrees=True).as_matrix(), [0.0, 0.0, 0.0])
    vo = MonoVO(CAMERA)
    vo.process(0.0, corridor.render(np.eye(4)))
    step = vo.process(0.1, corridor.render(T_c0_c1))
    assert not step.ok and step.reason == "degenerate"
    assert step.parallax_px < MonoVoConfig().min_parallax_px
    np.testing.assert_array_equal(step.t_dir_prev_curr, np.zeros(3))


def test_blank_frame_has_few_features(corridor: Corridor) -> None:
    vo = MonoVO(CAMERA)
    vo.process(0.0, np.full((H, W), 90, np.uint8))
    step = vo.process(0.1, corridor.render(np.eye(4)))
    assert not step.ok and step.reason == "few_features"


def test_config_validation() -> None:
    with pytest.raises(ConfigError, match="ransac_threshold_px"):
        MonoVoConfig(ransac_threshold_px=0.0)
    with pytest.raises(ConfigError, match="min_inliers"):
        MonoVoConfig(min_inliers=4)
    with pytest.raises(ConfigError, match="ransac_prob"):
        MonoVoConfig(ransac_prob=1.0)
    with pytest.raises(ConfigError, match="process"):
        MonoVO(CAMERA).process(0.0, np.zeros((10, 10), np.uint8))


# --- real images: KITTI odometry, 51 frames, against the ground truth -----------------------------------
def test_kitti_frame_to_frame_against_groundtruth(data_dir: Path) -> None:
    from slam.datasets import KittiMono

    src = KittiMono(data_dir / KITTI)
    gt = src.groundtruth()
    assert gt is not None and len(src) == len(gt) == 51
    # 600 corners instead of 1000 keeps the test quick; errors are about the same.
    steps = run_mono_vo(src, MonoVoConfig(max_features=600))
    assert steps[0].reason == "first_frame"
    assert all(s.ok for s in steps[1:]), [s.reason for s in steps]
    rot_err, dir_err = [], []
    for i, s in enumerate(steps[1:], 1):
        T_prev_curr_gt = se3.inv(gt.poses[i - 1]) @ gt.poses[i]
        rot_err.append(rotation_error_deg(s.R_prev_curr, T_prev_curr_gt[:3, :3]))
        dir_err.append(direction_error_deg(s.t_dir_prev_curr, T_prev_curr_gt[:3, 3]))
    # Measured with 600 corners (bench/vo_real.py uses 1000): rotation median 0.03 deg, max 0.16 deg;
    # direction median 0.4 deg, max 1.1 deg. Bounds with about 2x margin.
    assert np.median(rot_err) < 0.07, f"median rotation error {np.median(rot_err):.3f} deg"
    assert max(rot_err) < 0.35, f"max rotation error {max(rot_err):.3f} deg"
    assert np.median(dir_err) < 1.0, f"median direction error {np.median(dir_err):.3f} deg"
    assert max(dir_err) < 2.5, f"max direction error {max(dir_err):.3f} deg"
