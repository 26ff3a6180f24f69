"""inspection.ndvi: safe NDVI, band layouts and unmixing, panel gains, sky / net masks on a drawn image,
per-point NDVI over posed views with the depth check, per-plant gates on a yawed layout."""

from __future__ import annotations

import numpy as np
import pytest

from inspection.ndvi import (
    BandLayout,
    NdviConfig,
    NdviView,
    assign_to_plants,
    bands,
    linearize,
    ndvi,
    ndvi_at_points,
    ndvi_config_from_dict,
    ndvi_image,
    panel_gains,
    plant_ndvi,
    voxel_downsample,
)
from slam import se3
from slam.camera import CameraModel
from slam.errors import ConfigError, DatasetError


def _encode(lin: np.ndarray, gamma: float = 2.2) -> np.ndarray:
    return np.asarray(np.clip(np.rint(255.0 * np.clip(lin, 0, 1) ** (1.0 / gamma)), 0, 255), dtype=np.uint8)


def test_ndvi_is_safe_where_both_bands_are_dark() -> None:
    out = ndvi(np.array([0.05, 0.0, 0.3, 0.2]), np.array([0.45, 0.0, 0.3, 0.0]))
    assert out[0] == pytest.approx(0.8)
    assert np.isnan(out[1])
    assert out[2] == 0.0 and out[3] == -1.0


def test_linearize_inverts_the_gamma_encoding() -> None:
    lin = np.linspace(0.01, 1.0, 50)
    assert np.allclose(linearize(_encode(lin)), lin, atol=0.01)
    assert np.allclose(linearize(lin), lin)  # float input is linear already


def test_layouts_pick_their_channels_and_unmix_removes_the_nir_leak() -> None:
    red, green, nir = 0.05, 0.10, 0.45
    # MAPIR RGN: red, green, nir in channels 0, 1, 2
    img = np.tile(np.array([red, green, nir]), (4, 4, 1))
    r, g, n = bands(img)
    assert np.allclose(r, red) and g is not None and np.allclose(g, green) and np.allclose(n, nir)
    # an NGB-like layout (nir, green, blue->unused as red here) is configured, not assumed
    lay = BandLayout(red=2, green=1, nir=0)
    r, g, n = bands(img[:, :, ::-1].copy(), NdviConfig(layout=lay))
    assert np.allclose(r, red) and np.allclose(n, nir)
    # NIR leaking into the red and green channels (mapir.camera: "Red+NIR, Green+NIR, NIR")
    leak = np.array([[1.0, 0.0, 0.3], [0.0, 1.0, 0.2], [0.0, 0.0, 1.0]])
    mixed = img @ leak.T
    unmix = tuple(tuple(x) for x in np.linalg.inv(leak).tolist())
    r, _, n = bands(mixed, NdviConfig(layout=BandLayout(unmix=unmix)))
    assert np.allclose(r, red) and np.allclose(n, nir)
    with pytest.raises(ConfigError, match="distinct channels"):
        BandLayout(red=0, green=1, nir=0)
    with pytest.raises(ConfigError, match="3x3"):
        BandLayout(unmix=((1.0, 0.0),))


def test_panel_gains_remove_a_band_dependent_sensor_response() -> None:
    gain = np.array([1.0, 0.95, 0.6])
    panel_rho = np.array([0.52, 0.51, 0.49])
    leaf_rho = np.array([0.05, 0.10, 0.45])
    img = np.zeros((60, 80, 3))
    img[:] = leaf_rho * gain * 0.8
    img[20:40, 30:50] = panel_rho * gain * 0.8
    u8 = _encode(img)
    g = panel_gains(u8, (30, 20, 50, 40), panel_rho)
    cal = ndvi_image(u8, gains=g)
    raw = ndvi_image(u8)
    true = (0.45 - 0.05) / 0.5
    assert abs(float(np.median(cal.ndvi[:10, :10])) - true) < 0.01
    assert abs(float(np.median(raw.ndvi[:10, :10])) - true) > 0.1  # the NIR response biases raw NDVI
    with pytest.raises(DatasetError, match="dark or saturated"):
        panel_gains(np.zeros_like(u8), (30, 20, 50, 40), panel_rho)
    with pytest.raises(DatasetError, match="outside"):
        panel_gains(u8, (70, 20, 90, 40), panel_rho)


def test_sky_and_hail_net_are_masked_by_colour() -> None:
    h, w = 80, 100
    img = np.zeros((h, w, 3))
    img[:40] = (0.55, 0.62, 0.30)  # sky: bright, far less NIR than red
    img[:40, ::10] = (0.03, 0.03, 0.035)  # black net threads against it
    img[:40, 5] = 0.15 * np.array([0.55, 0.62, 0.30]) + 0.85 * 0.035  # sky through a net seam: dim sky colour
    img[40:60] = (0.05, 0.10, 0.45)  # leaves
    img[60:] = (0.25, 0.24, 0.30)  # soil
    res = ndvi_image(_encode(img))
    assert res.sky[:40, 1:5].all() and not res.sky[40:].any()
    assert res.net[:40, ::10].all() and res.net[:40, 5].all()
    assert not res.net[40:].any()
    assert res.vegetation[40:60].all() and not res.vegetation[60:].any() and not res.vegetation[:40].any()
    assert not res.valid[:40].any() and res.valid[40:].all()


def _plane_view(z_m: float, cam: CameraModel, T_world_cam: np.ndarray, left: float, right: float) -> NdviView:
    nd = np.full((cam.height, cam.width), left)
    nd[:, cam.width // 2:] = right
    return NdviView(nd, cam, T_world_cam, None, np.full((cam.height, cam.width), z_m))


def test_ndvi_at_points_projects_checks_depth_and_takes_the_median() -> None:
    cam = CameraModel(80, 60, 60.0, 60.0, 39.5, 29.5)
    T0 = np.eye(4)
    T1 = se3.make_T(t=[0.05, 0.0, 0.0])
    views = [_plane_view(2.0, cam, T0, 0.3, 0.8), _plane_view(2.0, cam, T1, 0.3, 0.8)]
    pts = np.array([[-0.5, 0.0, 2.0],   # left half: 0.3
                    [0.5, 0.0, 2.0],    # right half: 0.8
                    [0.5, 0.0, 1.0],    # in front of the plane: the depth says it is not what the pixel saw
                    [0.0, 0.0, -1.0],   # behind the camera
                    [5.0, 0.0, 2.0]])   # outside the image
    med, n = ndvi_at_points(pts, views)
    assert med[0] == pytest.approx(0.3) and med[1] == pytest.approx(0.8)
    assert n[0] == 2 and n[1] == 2
    assert np.isnan(med[2:]).all() and (n[2:] == 0).all()
    # a third view with another value: the median of three
    v3 = _plane_view(2.0, cam, T0, 0.5, 0.5)
    med, n = ndvi_at_points(pts[:1], views + [v3, v3])
    assert n[0] == 4 and med[0] == pytest.approx(0.4)
    # masked pixels are skipped
    masked = NdviView(views[0].ndvi, cam, T0, np.zeros((60, 80), bool), None)
    med, n = ndvi_at_points(pts[:2], [masked])
    assert (n == 0).all()


def _layout(yaw: float, n_rows: int = 2, n_per_row: int = 6) -> tuple[np.ndarray, np.ndarray]:
    R = np.array([[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]])
    uv = np.array([[0.5 + k, 2.5 * r] for r in range(n_rows) for k in range(n_per_row)])
    xy = uv @ R.T + [10.0, -3.0]
    z = 0.1 * uv[:, 0]  # a slope along the rows: heights are above each plant's base
    return np.column_stack([xy, z]), np.repeat(np.arange(n_rows), n_per_row)


def test_plants_get_the_points_inside_their_gates_on_a_yawed_layout() -> None:
    yaw = np.radians(33.0)
    plants, rows = _layout(yaw)
    R = np.array([[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]])
    rng = np.random.default_rng(0)
    true = rng.uniform(0.5, 0.85, len(plants))
    pts, vals = [], []
    for i, p in enumerate(plants):
        n = 200
        local = np.column_stack([rng.uniform(-0.45, 0.45, n), rng.uniform(-0.2, 0.2, n)])
        xy = p[:2] + local @ R.T
        z = p[2] + rng.uniform(1.0, 1.9, n)
        pts.append(np.column_stack([xy, z]))
        vals.append(true[i] + rng.normal(0, 0.03, n))
    # clutter: ground (too low), posts between plants (low NDVI), a point far across the row
    base = plants[0]
    pts.append(np.array([[*base[:2], base[2] + 0.1], [*(base[:2] + R @ [0.0, 0.6]), base[2] + 1.5]]))
    vals.append(np.array([0.9, 0.9]))
    pts.append(np.column_stack([np.tile(plants[1, :2], (50, 1)), np.full(50, plants[1, 2] + 1.5)]))
    vals.append(np.full(50, 0.2))  # wood: below veg_min_ndvi
    P, V = np.concatenate(pts), np.concatenate(vals)
    owner = assign_to_plants(P, plants, rows)
    assert (owner[:200] == 0).all() and (owner[200:400] == 1).all()
    assert owner[len(plants) * 200] == -1 and owner[len(plants) * 200 + 1] == -1
    table, used = plant_ndvi(P, V, plants, rows)
    assert np.allclose(table.median, true, atol=0.01)
    assert (table.n_points == 200).all()  # the wood points were not vegetation
    assert table.plant.tolist() == list(range(6)) * 2 and table.row.tolist() == [0] * 6 + [1] * 6
    # unmasked, the wood pulls plant 1's mean down
    raw, _ = plant_ndvi(P, V, plants, rows, vegetation_only=False)
    assert raw.mean[1] < table.mean[1] - 0.05
    # too few points: no NDVI
    few, _ = plant_ndvi(P[:20], V[:20], plants, rows)
    assert np.isnan(few.median).all()


def test_config_from_dict_and_voxels() -> None:
    cfg = ndvi_config_from_dict({"layout": {"red": 2, "green": 1, "nir": 0}, "veg_min_ndvi": 0.3,
                                 "height_range_m": [0.5, 2.5]})
    assert cfg.layout.nir == 0 and cfg.height_range_m == (0.5, 2.5)
    with pytest.raises(ConfigError, match="unknown key.*veg_ndvi"):
        ndvi_config_from_dict({"veg_ndvi": 0.3})
    with pytest.raises(ConfigError):
        NdviConfig(height_range_m=(2.0, 1.0))
    pts = np.array([[0.001, 0.001, 0.001], [0.009, 0.009, 0.009], [0.5, 0.5, 0.5]])
    v = voxel_downsample(pts, 0.02)
    assert len(v) == 2 and np.allclose(np.sort(v[:, 0]), [0.005, 0.5])
