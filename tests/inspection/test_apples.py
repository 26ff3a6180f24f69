"""The classical apple detector on synthetic RGB-D frames with known fruit (inspection.apples)."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from inspection.apples import (
    AppleDetector,
    AppleDetectorConfig,
    apple_detector_config_from_dict,
    detect_apples,
    fit_apple,
    fruit_mask,
)
from slam.camera import CameraModel
from slam.errors import ConfigError, DatasetError

CAM = CameraModel(320, 240, 300.0, 300.0, 159.5, 119.5)
RED = (200, 40, 25)
ORANGE = (225, 120, 30)
LEAF = (50, 120, 30)


def scene(apples: list[tuple[float, float, float, float, tuple[int, int, int]]],
          leaves: list[tuple[np.ndarray, float]] = (), seed: int = 0, background_m: float = 2.0
          ) -> tuple[np.ndarray, np.ndarray]:
    """Ray-cast spheres ``(x, y, z, diameter, rgb)`` (camera frame, metres) in front of a noisy green
    wall at ``background_m``, then flat leaves ``(polygon px (N,2), depth m)`` in front. RGB, depth."""
    rng = np.random.default_rng(seed)
    u, v = np.meshgrid(np.arange(CAM.width, dtype=np.float64), np.arange(CAM.height, dtype=np.float64))
    d = np.dstack([(u - CAM.cx) / CAM.fx, (v - CAM.cy) / CAM.fy, np.ones_like(u)])
    d /= np.linalg.norm(d, axis=2, keepdims=True)
    img = np.empty((CAM.height, CAM.width, 3))
    img[:] = LEAF
    img *= rng.uniform(0.6, 1.3, (CAM.height, CAM.width, 1))  # foliage texture, brightness only
    depth = np.full((CAM.height, CAM.width), background_m / d[..., 2])  # a plane z = background_m
    depth = depth * d[..., 2]
    light = np.array([-0.4, -0.5, -0.77])
    light /= np.linalg.norm(light)
    for x, y, z, dia, rgb in apples:
        c = np.array([x, y, z])
        b = d @ c
        disc = b * b - (c @ c - (dia / 2) ** 2)
        hit = disc > 0
        t = b - np.sqrt(np.where(hit, disc, 0.0))
        zz = t * d[..., 2]
        sel = hit & (zz < depth)
        n = (d * t[..., None] - c) / (dia / 2)
        shade = 0.45 + 0.55 * np.clip(n @ light, 0.0, 1.0)
        img[sel] = np.array(rgb)[None] * shade[sel][:, None]
        depth[sel] = zz[sel]
    for poly, z in leaves:
        m = np.zeros(depth.shape, np.uint8)
        cv2.fillPoly(m, [np.asarray(poly, np.int32).reshape(-1, 1, 2)], 1)
        img[m > 0] = np.array(LEAF) * 0.8
        depth[m > 0] = z
    img += rng.normal(0.0, 3.0, img.shape)
    return np.clip(img, 0, 255).astype(np.uint8), depth.astype(np.float32)


def px(x: float, y: float, z: float) -> tuple[float, float]:
    return CAM.fx * x / z + CAM.cx, CAM.fy * y / z + CAM.cy


def test_finds_separate_apples_with_their_diameters() -> None:
    truth = [(-0.25, -0.10, 1.0, 0.075, RED), (0.05, 0.05, 1.2, 0.060, ORANGE), (0.30, -0.05, 0.8, 0.090, RED),
             (-0.10, 0.20, 1.5, 0.080, ORANGE)]
    rgb, depth = scene(truth)
    apples = AppleDetector().measure(rgb, depth, CAM)
    assert len(apples) == len(truth)
    for x, y, z, dia, _ in truth:
        u, v = px(x, y, z)
        a = min(apples, key=lambda a: float(np.hypot(*(a.fit.centre_px - [u, v]))))
        assert np.hypot(*(a.fit.centre_px - [u, v])) < 1.0  # pixels
        assert abs(a.fit.diameter_m - dia) < 0.004  # 4 mm
        np.testing.assert_allclose(a.fit.centre_cam, [x, y, z], atol=0.01)  # 1 cm
        det = a.detection
        assert det.label == "apple" and 0 < det.score <= 1 and det.mask is not None and det.mask.shape == (240, 320)
        assert det.attrs["diameter_m"] == pytest.approx(a.fit.diameter_m) and det.attrs["depth_m"] > 0
        x0, y0, x1, y1 = det.box_xyxy
        assert x0 <= u <= x1 and y0 <= v <= y1


def test_splits_touching_apples() -> None:
    # two apples side by side at one depth (touching in the image) and a pair overlapping by a third
    truth = [(-0.20, 0.0, 1.0, 0.08, RED), (-0.12, 0.0, 1.0, 0.08, RED),
             (0.15, 0.0, 1.0, 0.08, ORANGE), (0.205, 0.01, 1.02, 0.08, ORANGE)]
    rgb, depth = scene(truth)
    apples = AppleDetector().measure(rgb, depth, CAM)
    assert len(apples) == 4
    got = sorted(a.fit.centre_px[0] for a in apples)
    want = sorted(px(x, y, z)[0] for x, y, z, _, _ in truth)
    np.testing.assert_allclose(got, want, atol=2.0)  # pixels
    for a in apples:
        assert abs(a.fit.diameter_m - 0.08) < 0.008


def test_apple_partly_hidden_by_a_leaf_keeps_its_size() -> None:
    # a leaf 10 cm in front covers the right 40 % of a 7.5 cm apple; a strip cuts another in two
    u, v = px(0.0, 0.0, 1.0)
    r = CAM.fx * 0.0375 / 1.0
    leaf = np.array([[u + 0.2 * r, v - 2 * r], [u + 3 * r, v - 2 * r], [u + 3 * r, v + 2 * r], [u + 0.2 * r, v + 2 * r]])
    u2, v2 = px(-0.25, 0.05, 1.1)
    strip = np.array([[u2 - 30, v2 - 3], [u2 + 30, v2 - 3], [u2 + 30, v2 + 3], [u2 - 30, v2 + 3]])
    rgb, depth = scene([(0.0, 0.0, 1.0, 0.075, RED), (-0.25, 0.05, 1.1, 0.07, RED)], leaves=[(leaf, 0.9), (strip, 1.0)])
    apples = AppleDetector().measure(rgb, depth, CAM)
    assert len(apples) == 2  # the two halves of the cut apple are one fruit
    a = min(apples, key=lambda a: float(np.hypot(*(a.fit.centre_px - [u, v]))))
    assert abs(a.fit.diameter_m - 0.075) < 0.006
    assert np.hypot(*(a.fit.centre_px - [u, v])) < 2.0
    b = min(apples, key=lambda a: float(np.hypot(*(a.fit.centre_px - [u2, v2]))))
    assert abs(b.fit.diameter_m - 0.07) < 0.006


def test_size_gate_and_colour() -> None:
    truth = [(-0.25, 0.0, 1.0, 0.25, RED),  # a red ball far too big for an apple
             (0.0, 0.0, 1.0, 0.02, RED),  # a cherry
             (0.2, 0.0, 1.0, 0.08, (110, 90, 75)),  # brown: bark, not fruit
             (0.2, 0.2, 1.0, 0.08, (60, 170, 40)),  # a green ball
             (0.3, -0.2, 1.0, 0.08, ORANGE)]
    rgb, depth = scene(truth)
    apples = AppleDetector().measure(rgb, depth, CAM)
    assert len(apples) == 1 and abs(apples[0].fit.diameter_m - 0.08) < 0.005
    # without depth the size gate is off: the big ball and the cherry come back, with no size
    nodepth = AppleDetector().measure(rgb, None, CAM)
    assert len(nodepth) == 3 and all(math.isnan(a.fit.diameter_m) for a in nodepth)
    # invalid depth (0) is like no depth for the fruit it covers
    assert len(detect_apples(rgb, np.zeros_like(depth), CAM)) == 3


def test_colour_test_is_brightness_invariant() -> None:
    rgb, depth = scene([(-0.2, 0.0, 1.0, 0.08, RED), (0.15, 0.05, 1.2, 0.07, ORANGE)], seed=4)
    dim = (rgb.astype(np.float64) * 0.35).astype(np.uint8)
    a = AppleDetector().measure(rgb, depth, CAM)
    b = AppleDetector().measure(dim, depth, CAM)
    assert len(a) == len(b) == 2
    for x, y in zip(sorted(a, key=lambda a: a.fit.centre_px[0]), sorted(b, key=lambda a: a.fit.centre_px[0])):
        assert abs(x.fit.diameter_m - y.fit.diameter_m) < 0.003
    assert fruit_mask(rgb).sum() > 0


def test_fit_apple_sizes_an_external_mask() -> None:
    rgb, depth = scene([(0.1, 0.0, 1.1, 0.07, RED)])
    u, v = px(0.1, 0.0, 1.1)
    r = CAM.fx * 0.035 / 1.1
    mask = np.zeros(depth.shape, np.uint8)
    cv2.circle(mask, (int(round(u)), int(round(v))), int(round(r)), 1, -1)  # a network's mask
    fit = fit_apple(mask.astype(bool), depth, CAM)
    assert fit is not None and abs(fit.diameter_m - 0.07) < 0.008
    assert fit_apple(np.zeros(depth.shape, bool), depth, CAM) is None


def test_bad_input_and_config() -> None:
    with pytest.raises(DatasetError, match=r"rgb must be \(H,W,3\) uint8"):
        detect_apples(np.zeros((240, 320), np.uint8), None, CAM)
    with pytest.raises(DatasetError, match="camera model 320x240"):
        detect_apples(np.zeros((100, 100, 3), np.uint8), None, CAM)
    with pytest.raises(DatasetError, match="depth must be"):
        detect_apples(np.zeros((240, 320, 3), np.uint8), np.zeros((10, 10)), CAM)
    with pytest.raises(ConfigError, match="hue_deg"):
        AppleDetectorConfig(hue_deg=(50.0, 10.0))
    with pytest.raises(ConfigError, match="diameter_range_m"):
        AppleDetectorConfig(diameter_range_m=(0.1, 0.05))
    with pytest.raises(ConfigError, match="min_fill"):
        AppleDetectorConfig(min_fill=1.5)
    with pytest.raises(ConfigError, match="unknown key.*hue"):
        apple_detector_config_from_dict({"hue": [0, 40]})
    cfg = apple_detector_config_from_dict({"hue_deg": [-10, 40], "diameter_range_m": [0.05, 0.1]})
    assert cfg.hue_deg == (-10.0, 40.0) and cfg.diameter_range_m == (0.05, 0.1)
    assert detect_apples(np.zeros((240, 320, 3), np.uint8), None, CAM) == []


def test_rendered_orchard_frame() -> None:
    """A rendered side-camera frame of the synthetic orchard (leaves hide many apples)."""
    from eval.render import Renderer
    from eval.row_capture import CaptureConfig, capture_poses, side_rig
    from eval.scene import SceneConfig, build_scene
    from eval.world import build_world

    cfg = CaptureConfig(scene=SceneConfig(crop="orchard", surround_m=0.0, hedge_height_m=0.0))
    world = build_world(cfg.block, 0)
    sc = build_scene(world, cfg.scene, 0)
    cam = side_rig(cfg).cameras["cam_side"]
    gt = capture_poses(world, cfg)
    renderer = Renderer(sc, "sunny")
    tp = fp = n_vis = tp_vis = 0
    errs: list[float] = []
    for k in (40, 180):
        T_world_cam = gt.poses[k] @ cam.T_base_cam
        view = renderer.render(cam.model, T_world_cam, noise=True, rng=np.random.default_rng(k))
        obj = view.object_id
        is_apple = np.append(sc.object_kind == "apple", False)[obj]
        ids, counts = np.unique(obj[is_apple], return_counts=True)
        T_cam_world = np.linalg.inv(T_world_cam)
        truth = {}
        for oid, c in zip(ids, counts):
            a = int(sc.object_index[oid])
            p = T_cam_world[:3, :3] @ sc.truth.apple_centre[a] + T_cam_world[:3, 3]
            r_px = cam.model.fx * sc.truth.apple_diameter_m[a] / 2 / np.linalg.norm(p)
            cos3 = (p[2] / np.linalg.norm(p)) ** 3  # off the axis a solid angle covers 1/cos^3 more pixels
            truth[int(oid)] = (c * cos3 / (np.pi * r_px**2), sc.truth.apple_diameter_m[a])
        apples = AppleDetector().measure(view.rgb, view.depth, cam.model)
        seen = set()
        for ap in apples:
            o, n = np.unique(obj[ap.detection.mask], return_counts=True)
            best = int(o[np.argmax(n)])
            if best in truth and n.max() > 0.8 * n.sum() and best not in seen:
                tp += 1
                seen.add(best)
                if truth[best][0] >= 0.5:  # at least half visible (not clipped by the border, not mostly hidden)
                    errs.append(abs(ap.fit.diameter_m - truth[best][1]))
            else:
                fp += 1
        vis = [o for o, (share, _) in truth.items() if share >= 0.5]
        n_vis += len(vis)
        tp_vis += sum(1 for o in vis if o in seen)
    assert tp / (tp + fp) >= 0.85
    assert tp_vis / n_vis >= 0.85
    # the mesh apples are faceted (about 5 % smaller than their truth sphere), and a fruit cut by the
    # image border and a leaf at once is sized from a short arc: bounds on the median and the tail
    assert np.median(errs) < 0.008  # metres
    assert np.mean(np.asarray(errs) < 0.02) >= 0.85
