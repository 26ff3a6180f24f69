"""Canopy density assessment on synthetic walls with known gaps (inspection.canopy)."""

from __future__ import annotations

import numpy as np
import pytest

from inspection.canopy import (
    CanopyConfig,
    CanopyError,
    SeparationConfig,
    assess_canopy,
    canopy_config_from_dict,
    green_mask,
)
from mapping.cloud import Cloud
from slam.errors import ConfigError

LEAF = np.array([0.20, 0.45, 0.10])


def wall(gaps: list[tuple[float, float, float]], length: float = 3.0, bottom: float = 0.5, top: float = 1.7,
         spacing: float = 0.0035, seed: int = 0, y: float = 1.0, color: np.ndarray = LEAF) -> tuple[Cloud, float]:
    """Points of a vertical leaf wall (x along, z up, at y) with round holes (x, z, r); its true gap fraction."""
    rng = np.random.default_rng(seed)
    x, z = np.meshgrid(np.arange(0, length, spacing), np.arange(bottom, top, spacing), indexing="ij")
    p = np.column_stack([x.ravel(), np.full(x.size, y), z.ravel()])
    p[:, [0, 2]] += rng.uniform(-spacing / 2, spacing / 2, (len(p), 2))
    p[:, 1] += rng.normal(0.0, 0.05, len(p))  # a wall with some thickness
    keep = np.ones(len(p), bool)
    for gx, gz, r in gaps:
        keep &= (p[:, 0] - gx) ** 2 + (p[:, 2] - gz) ** 2 > r * r
    p = p[keep]
    bright = rng.uniform(0.3, 1.0, (len(p), 1))
    colors = np.clip(color * bright * 1.8, 0, 1)
    area = sum(np.pi * r * r for _, _, r in gaps)
    return Cloud(p, colors), area / (length * (top - bottom))


def test_green_mask_accepts_leaves_at_any_brightness_and_rejects_other_materials() -> None:
    leaves = np.array([[0.05, 0.12, 0.03], [0.20, 0.45, 0.10], [0.45, 0.75, 0.20], [0.6, 0.9, 0.4], [0.02, 0.05, 0.015]])
    others = np.array([[0.5, 0.5, 0.5], [0.55, 0.7, 0.95], [0.4, 0.3, 0.2], [0.25, 0.15, 0.35], [0.0, 0.0, 0.0],
                       [0.9, 0.9, 0.9], [0.8, 0.35, 0.08]])
    assert green_mask(leaves).all()
    assert not green_mask(others).any()
    # the published rule (HSV value < 0.5) would lose the light leaves; ours does not depend on value
    assert green_mask(leaves[:4] * 0.5).all()


@pytest.mark.parametrize("radii", [(0.05,), (0.12,), (0.3,), (0.5,)])
def test_cdi_matches_the_true_density_for_gaps_of_5_to_50_cm(radii: tuple[float, ...]) -> None:
    rng = np.random.default_rng(1)
    gaps: list[tuple[float, float, float]] = []
    for r in radii * max(1, int(min(40, 0.15 * 3.6 / (np.pi * radii[0] ** 2)))):
        for _ in range(200):
            g = (rng.uniform(r + 0.05, 3.0 - r - 0.05), rng.uniform(0.5 + r + 0.05, 1.7 - r - 0.05), r)
            if all((g[0] - o[0]) ** 2 + (g[1] - o[1]) ** 2 > (g[2] + o[2] + 0.05) ** 2 for o in gaps):
                gaps.append(g)
                break
    cloud, truth = wall(gaps)
    res = assess_canopy(cloud)
    assert truth > 0.02
    assert res.total.cdi == pytest.approx(1.0 - truth, abs=0.02)
    assert res.total.n_full > 0 and res.total.n_gap + res.total.cdi * res.total.n_full == pytest.approx(res.total.n_full)


def test_a_small_alpha_cuts_wide_gaps_out_of_the_full_canopy() -> None:
    cloud, truth = wall([(1.5, 1.1, 0.45)])
    assert assess_canopy(cloud).total.gap_fraction == pytest.approx(truth, abs=0.02)
    # alpha 0.11 m (the published value) wraps the hole: the wide gap is not part of the full canopy
    assert assess_canopy(cloud, CanopyConfig(alpha_m=0.11)).total.gap_fraction < 0.3 * truth


def test_closed_wall_is_dense_and_leaf_point_spacing_is_not_a_gap() -> None:
    cloud, _ = wall([], spacing=0.006)
    res = assess_canopy(cloud, CanopyConfig(voxel_m=0.004))
    assert res.total.cdi > 0.99


def test_batches_and_plants_localize_the_gaps() -> None:
    cloud, _ = wall([(0.5, 1.1, 0.3)])
    plants = np.array([[0.5, 1.0, 0.0], [1.5, 1.0, 0.0], [2.5, 1.0, 0.0]])
    res = assess_canopy(cloud, plants_xyz=plants, plant_ids=[10, 11, 12], along_hint=(1.0, 0.0, 0.0))
    assert len(res.batches) == 3
    cdis = [b["cdi"] for b in res.batches]
    expected = 1.0 - np.pi * 0.09 / 1.2
    assert cdis[0] == pytest.approx(expected, abs=0.03) and min(cdis[1:]) > 0.97
    assert [p["plant"] for p in res.plants] == [10, 11, 12]
    assert res.plants[0]["cdi"] == pytest.approx(expected, abs=0.03)
    assert min(p["cdi"] for p in res.plants[1:]) > 0.97
    # the gap cells sit on the wall plane, inside the hole
    g = res.gap_points()
    assert np.all(np.hypot(g[:, 0] - 0.5, g[:, 2] - 1.1) < 0.31)
    assert np.abs(g[:, 1] - 1.0).max() < 0.05


def test_the_next_row_seen_through_a_gap_does_not_close_it() -> None:
    front, truth = wall([(1.5, 1.1, 0.3)], y=1.0)
    back, _ = wall([], y=3.5, seed=2)
    both = Cloud.concat([front, back.select(np.arange(0, len(back), 3))])
    res = assess_canopy(both)
    assert res.total.gap_fraction == pytest.approx(truth, abs=0.02)
    assert res.removed["slab"] > 0
    # without the slab the back wall fills the hole
    no_slab = assess_canopy(both, CanopyConfig(separation=SeparationConfig(slab_m=None)))
    assert no_slab.total.gap_fraction < 0.5 * truth


def test_height_band_above_the_ground() -> None:
    cloud, _ = wall([])
    grass = Cloud(np.column_stack([np.random.default_rng(3).uniform(0, 3, 5000), np.full(5000, 1.0),
                                   np.random.default_rng(4).uniform(0.0, 0.2, 5000)]), np.tile(LEAF, (5000, 1)))
    res = assess_canopy(Cloud.concat([cloud, grass]), ground_z=0.0)
    assert res.removed["height"] == 5000


def test_bad_input_raises() -> None:
    cloud, _ = wall([])
    with pytest.raises(CanopyError, match="colours"):
        assess_canopy(Cloud(cloud.points))
    with pytest.raises(CanopyError, match="canopy points"):
        assess_canopy(Cloud(cloud.points, np.full_like(cloud.points, 0.5)))
    with pytest.raises(ConfigError, match="voxel_m"):
        CanopyConfig(voxel_m=0.0)
    with pytest.raises(ConfigError, match="hue_deg"):
        CanopyConfig(separation=SeparationConfig(hue_deg=(200.0, 100.0)))
    with pytest.raises(ConfigError, match="unknown"):
        canopy_config_from_dict({"alpha": 0.5})
    cfg = canopy_config_from_dict({"alpha_m": 0.5, "separation": {"hue_deg": [60, 160], "slab_m": None}})
    assert cfg.alpha_m == 0.5 and cfg.separation.hue_deg == (60.0, 160.0) and cfg.separation.slab_m is None


def test_separation_on_real_vineyard_images_matches_the_labels(data_dir) -> None:  # type: ignore[no-untyped-def]
    import cv2

    root = data_dir / "ecsd_vineyard_rgbd"
    ious = []
    for img_p in sorted((root / "Images").glob("*.png"))[1::2]:  # the held-out half (thresholds chosen on the other)
        rgb = cv2.cvtColor(cv2.imread(str(img_p)), cv2.COLOR_BGR2RGB)[::4, ::4].astype(np.float64) / 255.0
        lab = cv2.imread(str(root / "Labels" / img_p.name))[::4, ::4]
        truth = (lab[..., 1] > 200) & (lab[..., 0] < 50) & (lab[..., 2] < 50)
        ours = green_mask(rgb.reshape(-1, 3)).reshape(truth.shape)
        ious.append((ours & truth).sum() / (ours | truth).sum())
    assert len(ious) == 6
    assert np.mean(ious) > 0.7 and min(ious) > 0.4
