"""Grape bunches on synthetic depth images of known ellipsoids (inspection.grapes)."""

from __future__ import annotations

import numpy as np
import pytest

from inspection.grapes import (
    ECSD_D435_MASK,
    GrapeConfig,
    GrapeMaskConfig,
    alpha_shape_volume,
    bunch_volume,
    convex_hull_volume,
    detect_bunches,
    grape_config_from_dict,
    grape_mask,
    mirror_points,
    row_profile,
    silhouette_volume,
)
from mapping.detections import Detection
from slam.camera import CameraModel
from slam.errors import ConfigError, DatasetError

CAM = CameraModel(640, 480, 385.0, 385.0, 319.5, 239.5)
Ellipsoid = tuple[tuple[float, float, float], tuple[float, float, float]]


def ellipsoid_depth(ells: list[Ellipsoid], cam: CameraModel = CAM) -> tuple[np.ndarray, np.ndarray]:
    """Analytic front-surface depth (H,W) m along z of axis-aligned ellipsoids (centre, semi-axes) in
    the camera frame, and the (H,W) label of the nearest one (0 = none)."""
    v, u = np.mgrid[0:cam.height, 0:cam.width].astype(np.float64)
    ray = np.stack([(u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, np.ones_like(u)], axis=-1)  # z = 1
    depth = np.zeros(u.shape)
    label = np.zeros(u.shape, np.int64)
    for k, (c, ax) in enumerate(ells, start=1):
        d = ray / np.asarray(ax)
        o = -np.asarray(c) / np.asarray(ax)
        a, b, cc = (d * d).sum(-1), 2 * (d * o).sum(-1), float(o @ o) - 1.0
        disc = b * b - 4 * a * cc
        t = np.where(disc >= 0, (-b - np.sqrt(np.maximum(disc, 0.0))) / (2 * a), np.inf)  # t = depth (ray z = 1)
        hit = np.isfinite(t) & ((label == 0) | (t < depth))
        depth[hit], label[hit] = t[hit], k
    return depth, label


def volume(ax: tuple[float, float, float]) -> float:
    return 4.0 / 3.0 * np.pi * float(np.prod(ax))


# three separate bunches (one 20 cm behind the others' plane) and a pair where one hangs partly in
# front of the other (5 cm nearer): the depth step must split them
SEPARATE: list[Ellipsoid] = [((-0.35, 0.0, 0.95), (0.05, 0.08, 0.05)), ((0.0, 0.05, 0.9), (0.04, 0.09, 0.04)),
                             ((0.4, -0.05, 1.15), (0.06, 0.09, 0.06))]
OVERLAP: list[Ellipsoid] = [((-0.05, 0.0, 0.88), (0.045, 0.08, 0.045)), ((0.04, 0.02, 0.96), (0.05, 0.08, 0.05))]


def match(bunches: list, label: np.ndarray) -> dict[int, object]:
    return {int(np.bincount(label[b.mask]).argmax()): b for b in bunches}


def test_separate_bunches_count_and_volume_within_12_percent() -> None:
    depth, label = ellipsoid_depth(SEPARATE)
    bunches = detect_bunches(None, depth, CAM, mask=label > 0)
    assert len(bunches) == 3
    for k, b in match(bunches, label).items():
        c, ax = SEPARATE[k - 1]
        assert b.volume_m3 == pytest.approx(volume(ax), rel=0.12)
        assert b.weight_g == pytest.approx(1.005 * b.volume_m3 * 1e6)
        # the visible cap of an off-axis bunch faces the camera, not +z: its mirror leans toward the
        # optical axis (1.3 cm at 40 cm off axis)
        np.testing.assert_allclose(b.centroid_cam, c, atol=0.02)  # metres
        assert b.points_cam.shape == (b.area_px, 3)


def test_overlapping_bunches_are_split_by_the_depth_edge() -> None:
    depth, label = ellipsoid_depth(OVERLAP)
    mask = label > 0
    from scipy import ndimage

    assert ndimage.label(mask, structure=np.ones((3, 3)))[1] == 1  # one blob in the mask
    bunches = detect_bunches(None, depth, CAM, mask=mask)
    assert len(bunches) == 2
    front = match(bunches, label)[1]
    # the front one is whole: its volume within 12 %
    assert front.volume_m3 == pytest.approx(volume(OVERLAP[0][1]), rel=0.12)


def test_study_rule_plane_is_the_75th_percentile_and_underestimates_an_ellipsoid() -> None:
    depth, label = ellipsoid_depth(SEPARATE[:1])
    study_cfg = GrapeConfig(mirror_plane="percentile", volume_method="alpha")
    study = detect_bunches(None, depth, CAM, mask=label > 0, cfg=study_cfg)[0]
    assert study.plane_z_m == pytest.approx(np.percentile(study.points_cam[:, 2], 75))
    # the 75th percentile of an ellipsoid's front depths lies about halfway to its centre
    c, ax = SEPARATE[0]
    assert study.plane_z_m == pytest.approx(c[2] - ax[2] / 2, abs=0.006)
    assert 0.45 < study.volume_m3 / volume(ax) < 0.75
    ours = detect_bunches(None, depth, CAM, mask=label > 0)[0]
    assert ours.plane_z_m == pytest.approx(c[2], abs=0.006)
    # the study's alpha shape across our axis plane is within 12 % too
    alpha = detect_bunches(None, depth, CAM, mask=label > 0, cfg=GrapeConfig(volume_method="alpha"))[0]
    assert alpha.volume_m3 == pytest.approx(volume(ax), rel=0.12)


def test_touching_bunches_at_one_depth_are_split_at_the_crease() -> None:
    """Side by side, 7 cm apart (their outlines overlap by 3 cm), at the same depth: no depth step,
    but a concave crease where the two fronts meet."""
    pair: list[Ellipsoid] = [((-0.035, 0.0, 0.9), (0.05, 0.08, 0.05)), ((0.035, 0.01, 0.9), (0.05, 0.08, 0.05))]
    depth, label = ellipsoid_depth(pair)
    v1 = detect_bunches(None, depth, CAM, mask=label > 0,
                        cfg=GrapeConfig(split="none", crease_per_m=float("inf"), volume_method="alpha"))
    assert len(v1) == 1  # what the depth edges alone give
    bunches = detect_bunches(None, depth, CAM, mask=label > 0)
    assert len(bunches) == 2
    for k, b in match(bunches, label).items():
        # each keeps at least 80 % of its visible pixels; the hidden sliver of the right one is lost
        assert (label[b.mask] == k).mean() > 0.95
        assert 0.75 * volume(pair[k - 1][1]) < b.volume_m3 < 1.1 * volume(pair[k - 1][1])


def occlude(depth: np.ndarray, label: np.ndarray, band: tuple[slice, slice], z_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Draw an occluder (a leaf band, a post) at depth ``z_m`` over ``band`` (rows, columns): its
    pixels leave the grape mask and take its depth."""
    d, lab = depth.copy(), label.copy()
    d[band], lab[band] = z_m, 0
    return d, lab


BUNCH: Ellipsoid = ((0.0, 0.0, 0.95), (0.05, 0.08, 0.05))


def test_a_bunch_cut_by_a_leaf_band_is_one_bunch() -> None:
    """A leaf 4 cm tall, 10 cm in front of a bunch, across its middle: two pieces, one above the
    other at one axis depth, with nearer pixels between them, are merged; the volume is that of the
    whole outline (the leaf rows bridged), not of the two pieces."""
    depth, label = ellipsoid_depth([BUNCH])
    rows = slice(int(CAM.cy - 0.02 * CAM.fy / 0.95), int(CAM.cy + 0.02 * CAM.fy / 0.95))
    depth, label = occlude(depth, label, (rows, slice(None)), 0.85)
    apart = detect_bunches(None, depth, CAM, mask=label > 0, cfg=GrapeConfig(merge_gap_m=0.0))
    assert len(apart) == 2  # what the cut gives without merging
    bunches = detect_bunches(None, depth, CAM, mask=label > 0)
    assert len(bunches) == 1
    b = bunches[0]
    assert b.area_px == int((label > 0).sum())  # the mask is the visible pixels only
    assert b.volume_m3 == pytest.approx(volume(BUNCH[1]), rel=0.15)
    assert sum(x.volume_m3 for x in apart) < 0.8 * volume(BUNCH[1])
    np.testing.assert_allclose(b.centroid_cam, BUNCH[0], atol=0.02)  # metres


def test_a_bunch_behind_a_post_is_one_bunch() -> None:
    """A post 3 cm wide, 8 cm in front, down the middle of a bunch: the slivers each side fit one
    round bunch together and are merged."""
    depth, label = ellipsoid_depth([BUNCH])
    cols = slice(int(CAM.cx - 0.015 * CAM.fx / 0.95), int(CAM.cx + 0.015 * CAM.fx / 0.95))
    depth, label = occlude(depth, label, (slice(None), cols), 0.87)
    assert len(detect_bunches(None, depth, CAM, mask=label > 0, cfg=GrapeConfig(merge_gap_m=0.0))) == 2
    bunches = detect_bunches(None, depth, CAM, mask=label > 0)
    assert len(bunches) == 1
    assert bunches[0].volume_m3 == pytest.approx(volume(BUNCH[1]), rel=0.2)


@pytest.mark.parametrize("post", [False, True])
def test_two_bunches_side_by_side_stay_two(post: bool) -> None:
    """Two bunches at one depth, 12 cm apart between centres (2 cm of background between them), with
    or without a post in front of the gap: the union would be wider than tall."""
    pair: list[Ellipsoid] = [((-0.06, 0.0, 0.95), (0.05, 0.08, 0.05)), ((0.06, 0.0, 0.95), (0.05, 0.08, 0.05))]
    depth, label = ellipsoid_depth(pair)
    if post:
        cols = slice(int(CAM.cx - 0.02 * CAM.fx / 0.95), int(CAM.cx + 0.02 * CAM.fx / 0.95))
        depth, label = occlude(depth, label, (slice(None), cols), 0.87)
    bunches = detect_bunches(None, depth, CAM, mask=label > 0)
    assert len(bunches) == 2
    assert sorted(match(bunches, label)) == [1, 2]


def test_two_bunches_one_above_the_other_across_background_stay_two() -> None:
    """Stacked at one depth with 3 cm of background (far: the next row) between them: no occluder."""
    pair: list[Ellipsoid] = [((0.0, -0.11, 0.95), (0.04, 0.07, 0.04)), ((0.0, 0.1, 0.95), (0.04, 0.07, 0.04))]
    depth, label = ellipsoid_depth(pair)
    depth = np.where(label > 0, depth, 3.0)
    assert len(detect_bunches(None, depth, CAM, mask=label > 0)) == 2


def test_far_pixels_of_a_neighbour_are_dropped() -> None:
    """A bunch with a strip of a bunch 15 cm behind along its side in the same cluster (as a mask
    from a segmenter gives it): the strip is no part of its volume."""
    depth, label = ellipsoid_depth(SEPARATE[1:2])
    mask = label > 0
    ys, xs = np.nonzero(mask)
    strip = np.zeros_like(mask)
    strip[ys.min() + 20:ys.max() - 20, xs.max() + 1:xs.max() + 4] = True  # 3 px wide, touching
    depth = np.where(strip, 1.05, depth)
    b = detect_bunches(None, depth, CAM, mask=mask | strip,
                       cfg=GrapeConfig(canny_low=1e3, canny_high=1e3))  # no depth edges: the gates alone
    assert len(b) == 1
    assert not (b[0].mask & strip).any()
    assert b[0].volume_m3 == pytest.approx(volume(SEPARATE[1][1]), rel=0.12)


def test_revolution_volume_off_axis_uses_the_bearing() -> None:
    """A round bunch 30 degrees off the optical axis: its image is stretched by 1 / cos 30 across;
    the bearing-based radii undo it, the pixel width times z / f would not (+33 % in volume)."""
    c, ax = (0.52, 0.0, 0.9), (0.05, 0.08, 0.05)
    depth, label = ellipsoid_depth([(c, ax)])
    mask = label > 0
    prof = row_profile(mask, depth, CAM)
    assert prof.axis_depth_m() == pytest.approx(c[2], abs=0.004)
    v = silhouette_volume(mask, CAM, c[2], "revolution")
    assert v == pytest.approx(volume(ax), rel=0.04)
    naive = np.pi * np.sum((0.5 * prof.width_px * c[2] / CAM.fx) ** 2) * c[2] / CAM.fy
    assert naive > 1.25 * volume(ax)
    assert silhouette_volume(mask, CAM, c[2], "ellipsoid") == pytest.approx(volume(ax), rel=0.06)
    # a leaf across the middle: the missing rows are interpolated
    leaf = mask.copy()
    leaf[235:245] = False
    assert silhouette_volume(leaf, CAM, c[2], "revolution") == pytest.approx(v, rel=0.02)
    with pytest.raises(ConfigError, match="silhouette_volume"):
        bunch_volume(np.zeros((10, 3)), 1.0, GrapeConfig())


def test_mirroring_reflects_depth_across_the_plane_and_keeps_x_y() -> None:
    rng = np.random.default_rng(0)
    p = rng.uniform(-0.1, 0.1, (50, 3)) + [0.0, 0.0, 1.0]
    q = mirror_points(p, 1.05)
    np.testing.assert_array_equal(q[:, :2], p[:, :2])
    np.testing.assert_allclose(q[:, 2], 2.1 - p[:, 2])
    np.testing.assert_allclose(mirror_points(q, 1.05), p)
    # a hemisphere's front half mirrored across its equator is the ball
    u = rng.normal(size=(4000, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    front = u[u[:, 2] < 0] * 0.05 + [0.0, 0.0, 1.0]
    v, mirrored = bunch_volume(front, 1.0, GrapeConfig(volume_method="hull"))
    assert np.all(mirrored[:, 2] >= 1.0)
    assert v == pytest.approx(volume((0.05, 0.05, 0.05)), rel=0.03)


def test_alpha_shape_volume_of_a_filled_cube_and_a_concave_l() -> None:
    g = np.stack(np.meshgrid(*[np.linspace(0, 0.1, 11)] * 3, indexing="ij"), -1).reshape(-1, 3)
    assert alpha_shape_volume(g, 0.03) == pytest.approx(1e-3, rel=1e-6)
    assert convex_hull_volume(g) == pytest.approx(1e-3, rel=1e-6)
    ell = g[~((g[:, 0] > 0.05 + 1e-9) & (g[:, 1] > 0.05 + 1e-9))]  # an L: 3/4 of the cube
    # alpha just above the grid cell's circumradius (8.7 mm): only a fillet of half a cell along the notch's edge
    assert alpha_shape_volume(ell, 0.009) == pytest.approx(0.75e-3, rel=0.01)
    assert convex_hull_volume(ell) > 0.85e-3  # the hull fills the notch
    assert alpha_shape_volume(g[:3], 0.1) == 0.0


def test_refinement_drops_far_pixels_and_fills_holes() -> None:
    depth, label = ellipsoid_depth(SEPARATE[:1])
    mask = label > 0
    holed = depth.copy()
    ys, xs = np.nonzero(mask)
    rng = np.random.default_rng(1)
    holed[ys[rng.choice(len(ys), len(ys) // 10, replace=False)], xs[rng.choice(len(xs), len(xs) // 10)]] = 0.0
    far = mask.copy()
    far[10:60, 10:60] = True  # background through a gap, 3 m away
    holed[10:60, 10:60] = 3.0
    whole = detect_bunches(None, depth, CAM, mask=mask)[0]
    b = detect_bunches(None, holed, CAM, mask=far)
    assert len(b) == 1
    assert b[0].area_px == whole.area_px
    assert b[0].volume_m3 == pytest.approx(whole.volume_m3, rel=0.03)


def test_to_detection() -> None:
    depth, label = ellipsoid_depth(SEPARATE[:1])
    b = detect_bunches(None, depth, CAM, mask=label > 0)[0]
    d = b.to_detection()
    assert isinstance(d, Detection) and d.label == "grape"
    ys, xs = np.nonzero(label > 0)
    np.testing.assert_array_equal(d.box_xyxy, [xs.min(), ys.min(), xs.max(), ys.max()])
    assert d.mask is not None and d.mask.sum() == b.area_px
    assert d.attrs["weight_g"] == b.weight_g and d.attrs["volume_m3"] == b.volume_m3


def test_grape_mask_on_a_drawn_image() -> None:
    """Sky (bright, smooth blue), leaves (green), wood (brown), and two textured purple bunches."""
    rng = np.random.default_rng(0)
    h, w = 240, 320
    img = np.zeros((h, w, 3))
    img[:80] = [0.45, 0.65, 0.95]  # sky
    img[80:] = [0.15, 0.40, 0.08] * rng.uniform(0.5, 1.3, (h - 80, w, 1))  # leaves, textured
    img[80:, 150:170] = [0.35, 0.25, 0.15] * rng.uniform(0.7, 1.2, (h - 80, 20, 1))  # a post
    yy, xx = np.mgrid[0:h, 0:w]
    truth = np.zeros((h, w), bool)
    for cy, cx, a, b in ((150, 70, 35, 22), (160, 240, 40, 25)):
        truth |= ((yy - cy) / a) ** 2 + ((xx - cx) / b) ** 2 <= 1
    berries = 0.5 + 0.5 * np.sin(xx * 1.3) * np.sin(yy * 1.3)  # berry-sized bumps
    img[truth] = (np.array([0.18, 0.08, 0.26]) * (0.5 + berries[truth])[:, None])
    img = np.clip(img + rng.normal(0, 0.005, img.shape), 0, 1)
    m = grape_mask((img * 255).astype(np.uint8))
    iou = (m & truth).sum() / (m | truth).sum()
    assert iou > 0.85
    # brightness does not matter (ratios), up to the clip
    m2 = grape_mask(np.clip(img * 0.5, 0, 1))
    assert (m2 & truth).sum() / (m2 | truth).sum() > 0.85
    # a smooth purple patch is not a bunch
    # the real-image thresholds take saturated dark blue, not this purple
    assert not grape_mask((img * 255).astype(np.uint8), ECSD_D435_MASK)[truth].mean() > 0.2
    flat = np.full((h, w, 3), [0.18, 0.08, 0.26])
    flat[: h // 2] = [0.15, 0.40, 0.08]
    assert not grape_mask(flat)[h // 2 + 8:].any()  # (the texture window straddling the edge sees contrast)


def test_config_validation_and_from_dict() -> None:
    with pytest.raises(ConfigError, match="density_g_per_ml"):
        GrapeConfig(density_g_per_ml=0.0)
    with pytest.raises(ConfigError, match="max_distance_m"):
        GrapeConfig(min_distance_m=2.0, max_distance_m=1.0)
    with pytest.raises(ConfigError, match="canny_low"):
        GrapeConfig(canny_low=5.0, canny_high=2.0)
    with pytest.raises(ConfigError, match="mirror_percentile"):
        GrapeConfig(mirror_percentile=0.0)
    with pytest.raises(ConfigError, match="volume_method"):
        GrapeConfig(volume_method="mesh")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="split"):
        GrapeConfig(split="watershed")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="split_neck_ratio"):
        GrapeConfig(split_neck_ratio=1.0)
    with pytest.raises(ConfigError, match="crease_per_m"):
        GrapeConfig(crease_per_m=0.0)
    with pytest.raises(ConfigError, match="merge_gap_m"):
        GrapeConfig(merge_gap_m=-0.1)
    with pytest.raises(ConfigError, match="merge_bridge_frac"):
        GrapeConfig(merge_bridge_frac=0.0)
    with pytest.raises(ConfigError, match="merge_fit_ratio"):
        GrapeConfig(merge_fit_ratio=0.0)
    with pytest.raises(ConfigError, match="texture_px"):
        GrapeMaskConfig(texture_px=4)
    with pytest.raises(ConfigError, match="hue_deg"):
        GrapeMaskConfig(hue_deg=(300.0, 200.0))
    cfg = grape_config_from_dict({"density_g_per_ml": 1.1, "mask": {"hue_deg": [200, 330]}})
    assert cfg.density_g_per_ml == 1.1 and cfg.mask.hue_deg == (200.0, 330.0)
    with pytest.raises(ConfigError, match="unknown key.*densty"):
        grape_config_from_dict({"densty": 1.0})
    # the weight follows the density
    depth, label = ellipsoid_depth(SEPARATE[:1])
    b1 = detect_bunches(None, depth, CAM, mask=label > 0)[0]
    b2 = detect_bunches(None, depth, CAM, mask=label > 0, cfg=GrapeConfig(density_g_per_ml=2.01))[0]
    assert b2.weight_g == pytest.approx(2 * b1.weight_g)


def test_bad_input_names_the_field() -> None:
    depth, label = ellipsoid_depth(SEPARATE[:1])
    with pytest.raises(DatasetError, match="depth_m"):
        detect_bunches(None, depth[:100], CAM, mask=label > 0)
    with pytest.raises(DatasetError, match="mask"):
        detect_bunches(None, depth, CAM, mask=(label > 0)[:, :10])
    with pytest.raises(DatasetError, match="rgb"):
        detect_bunches(np.zeros((480, 640)), depth, CAM)
    with pytest.raises(DatasetError, match="rgb image or a mask"):
        detect_bunches(None, depth, CAM)
