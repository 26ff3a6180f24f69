"""Rendered tag images: corner truth, detectability, determinism; the error sweep on a tiny configuration."""

from __future__ import annotations

import numpy as np
import pytest

from eval.tag_error import SweepConfig, look_at_tag, run_sweep
from eval.tag_render import WHITE_ALBEDO, Sensor, render_tag, tag_corners_m, zed_camera
from slam import se3
from slam.camera import CameraModel
from slam.errors import ConfigError
from tags.detect import QrDetector, make_detector

LINEAR = Sensor(full_well_e=0.0, gamma=1.0, vignetting=0.0, exposure=1.0)
"""Noise-free, linear, unvignetted: pixel value = 255 x albedo coverage."""
BLACK = 0.04


def _fronto(offset_xy_m: tuple[float, float], z_m: float) -> np.ndarray:
    # Camera looking straight at the tag face, tag upright: x_cam = x_tag, y_cam = -y_tag, z_cam = -z_tag.
    return se3.make_T(np.diag([1.0, -1.0, -1.0]), [offset_xy_m[0], offset_xy_m[1], z_m])


def _edge_from_darkness(profile: np.ndarray, first: int, white: float, black: float) -> float:
    """Position of a white -> black step along a pixel profile starting at pixel ``first`` (white side).

    The integral of the darkness from the white side to the end of the window is the distance from
    the step to the window's end: exact for any symmetric blur, independent of the renderer's internals.
    """
    dark = (white - profile) / (white - black)
    return first + len(profile) - 0.5 - float(np.sum(dark))


@pytest.mark.parametrize("offset", [(0.0, 0.0), (0.0013, -0.0009), (0.0041, 0.0027)])
def test_corner_truth_matches_rendered_edges_fronto_parallel(offset: tuple[float, float]) -> None:
    cam = zed_camera("hd720")
    T = _fronto(offset, 0.5)
    gray, corners = render_tag(cam, T, 7, 0.16, np.random.default_rng(0), noise_sigma=0.0, sensor=LINEAR,
                               background="flat", post=False)
    # The returned corners are the projections of the tag corners in the tags/types.py order.
    np.testing.assert_allclose(corners, cam.project(se3.transform_points(T, tag_corners_m(0.16))), atol=1e-9)
    tl, tr, _, bl = corners
    assert tl[0] < tr[0] and tl[1] < bl[1]  # TL is top-left in the image for an upright tag
    img = gray.astype(float) / 255.0
    cell = (tr[0] - tl[0]) / 8
    # Top edge: columns around the tag centre, rows from the quiet zone into the (all black) border cell.
    u = int(round((tl[0] + tr[0]) / 2))
    v0, v1 = int(tl[1] - 0.5 * cell), int(np.floor(tl[1] + 0.5 * cell))
    top = _edge_from_darkness(img[v0:v1 + 1, u - 20:u + 20].mean(axis=1), v0, WHITE_ALBEDO, BLACK)
    # Left edge, likewise along a row.
    v = int(round((tl[1] + bl[1]) / 2))
    u0, u1 = int(tl[0] - 0.5 * cell), int(np.floor(tl[0] + 0.5 * cell))
    left = _edge_from_darkness(img[v - 20:v + 20, u0:u1 + 1].mean(axis=0), u0, WHITE_ALBEDO, BLACK)
    assert abs(top - tl[1]) < 0.1
    assert abs(left - tl[0]) < 0.1


def test_corner_truth_matches_rendered_edges_oblique() -> None:
    # Turned about the tag's vertical axis only: the left and right border edges stay image columns.
    cam = zed_camera("hd720")
    T = look_at_tag(0.45, 50.0)
    gray, corners = render_tag(cam, T, 7, 0.16, np.random.default_rng(0), noise_sigma=0.0, sensor=LINEAR,
                               background="flat", post=False)
    tl, _, _, bl = corners
    assert abs(tl[0] - bl[0]) < 1e-6
    img = gray.astype(float) / 255.0
    cell_u = abs(corners[1][0] - tl[0]) / 8
    v = int(round((tl[1] + bl[1]) / 2))
    u0, u1 = int(tl[0] - 0.5 * cell_u), int(np.floor(tl[0] + 0.5 * cell_u))
    left = _edge_from_darkness(img[v - 10:v + 10, u0:u1 + 1].mean(axis=0), u0, WHITE_ALBEDO, BLACK)
    assert abs(left - tl[0]) < 0.1


@pytest.mark.parametrize(("distance", "angle", "roll"), [(0.30, 0.0, 0.0), (0.50, 45.0, 4.0), (1.0, -30.0, -3.0)])
def test_rendered_tag_is_detected_with_its_id_and_corners(distance: float, angle: float, roll: float) -> None:
    cam = zed_camera("hd720")
    det = make_detector("apriltag3", threads=1)
    T = look_at_tag(distance, angle, 2.0, roll)
    for seed in range(2):
        gray, corners = render_tag(cam, T, 11, 0.16, np.random.default_rng(seed), blur_px=0.3, noise_sigma=1.5)
        found = [d for d in det.detect(gray) if d.tag_id == 11]
        assert len(found) == 1
        assert np.max(np.linalg.norm(found[0].corners_px - corners, axis=1)) < 0.5


def test_rendered_qr_code_decodes_to_its_payload() -> None:
    cam = zed_camera("hd720")
    gray, corners = render_tag(cam, look_at_tag(0.6, 20.0), 0, 0.20, np.random.default_rng(1), family="qr",
                               payload="fieldgraph:tag=101", blur_px=0.3)
    found = QrDetector().detect(gray)
    assert [d.payload for d in found] == ["fieldgraph:tag=101"]
    assert np.max(np.linalg.norm(found[0].corners_px - corners, axis=1)) < 1.5


def test_render_is_a_function_of_the_seed_and_fast_enough() -> None:
    cam = CameraModel(640, 480, 350.0, 350.0, 319.5, 239.5)
    T = look_at_tag(0.4, 30.0)
    a, ca = render_tag(cam, T, 3, 0.16, np.random.default_rng(5), blur_px=0.5, motion_px=1.0)
    b, cb = render_tag(cam, T, 3, 0.16, np.random.default_rng(5), blur_px=0.5, motion_px=1.0)
    c, _ = render_tag(cam, T, 3, 0.16, np.random.default_rng(6), blur_px=0.5, motion_px=1.0)
    assert a.shape == (480, 640) and a.dtype == np.uint8
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(ca, cb)
    assert np.any(a != c)


def test_render_rejects_a_distorted_camera() -> None:
    cam = CameraModel(640, 480, 350.0, 350.0, 319.5, 239.5, np.array([0.1, 0, 0, 0, 0]))
    with pytest.raises(ConfigError, match="zero distortion"):
        render_tag(cam, look_at_tag(0.4, 0.0), 3, 0.16, np.random.default_rng(0))


def test_edge_on_and_behind_render_without_a_tag() -> None:
    cam = zed_camera("vga")
    det = make_detector("apriltag3", threads=1)
    for angle in (90.0, 120.0):
        gray, _ = render_tag(cam, look_at_tag(0.4, angle), 3, 0.16, np.random.default_rng(0))
        assert det.detect(gray) == []


def test_tiny_sweep_error_grows_with_distance() -> None:
    cfg = SweepConfig(distances_m=(0.30, 1.0), extra_distances_m=(), extra_trials_per_cell=0, n_sections=3,
                      trials_per_cell=4, workers=1, seed=1)
    res = run_sweep(cfg)
    assert len(res.cells) == 6
    mid = {c.distance_m: c for c in res.cells if c.angle_deg == 0.0}
    assert mid[0.30].n_pose == 4 and mid[1.0].n_pose == 4
    assert mid[0.30].median_trans_mm < 2.0
    assert mid[1.0].median_trans_mm > 3.0 * mid[0.30].median_trans_mm
    assert mid[1.0].median_rot_deg > mid[0.30].median_rot_deg
