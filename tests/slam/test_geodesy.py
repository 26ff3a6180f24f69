"""slam.geodesy: WGS84 <-> ENU round trips, UTM zones with the Norway/Svalbard exceptions, UTM vs pyproj."""

from __future__ import annotations

import numpy as np
import pytest
from pyproj import Geod, Transformer

from slam.errors import ConfigError
from slam.geodesy import Datum, utm_epsg, utm_zone

BOLOGNA = Datum(44.5, 11.3, 50.0)


def _points(n: int = 50, seed: int = 0, span_m: float = 3000.0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.uniform(-span_m, span_m, (n, 3)) * [1.0, 1.0, 0.02]


@pytest.mark.parametrize("datum", [BOLOGNA, Datum(-33.87, 151.21, 20.0), Datum(78.2, 15.6, 0.0), Datum(0.0, -179.99, -30.0)],
                         ids=["bologna", "sydney", "svalbard", "antimeridian"])
def test_wgs84_enu_wgs84_round_trip(datum: Datum) -> None:
    rng = np.random.default_rng(1)
    lat = datum.lat + rng.uniform(-0.02, 0.02, 40)  # ~ +-2 km
    lon = datum.lon + rng.uniform(-0.02, 0.02, 40)
    lon = (lon + 180.0) % 360.0 - 180.0
    alt = datum.alt + rng.uniform(-20.0, 20.0, 40)
    enu = datum.wgs84_to_enu(lat, lon, alt)
    assert enu.shape == (40, 3)
    back = datum.enu_to_wgs84(enu)
    np.testing.assert_allclose(back[:, 0], lat, atol=1e-9)  # deg
    dlon = (back[:, 1] - lon + 180.0) % 360.0 - 180.0
    np.testing.assert_allclose(dlon, 0.0, atol=1e-9)  # deg
    np.testing.assert_allclose(back[:, 2], alt, atol=1e-6)  # m


def test_datum_origin_is_enu_zero() -> None:
    np.testing.assert_allclose(BOLOGNA.wgs84_to_enu(44.5, 11.3, 50.0), [[0.0, 0.0, 0.0]], atol=1e-6)  # m
    np.testing.assert_allclose(BOLOGNA.enu_to_wgs84([0.0, 0.0, 10.0]), [[44.5, 11.3, 60.0]], atol=1e-9)


def test_enu_axes_point_east_north_up() -> None:
    geod = Geod(ellps="WGS84")
    # 100 m along the ellipsoid from the datum at azimuth 0 (north) and 90 (east), same height.
    lon_n, lat_n, _ = geod.fwd(BOLOGNA.lon, BOLOGNA.lat, 0.0, 100.0)
    lon_e, lat_e, _ = geod.fwd(BOLOGNA.lon, BOLOGNA.lat, 90.0, 100.0)
    north = BOLOGNA.wgs84_to_enu(lat_n, lon_n, BOLOGNA.alt)[0]
    east = BOLOGNA.wgs84_to_enu(lat_e, lon_e, BOLOGNA.alt)[0]
    # Earth curvature drops the point by d^2 / 2R = 0.8 mm at 100 m: inside the 1 mm tolerance.
    np.testing.assert_allclose(north, [0.0, 100.0, 0.0], atol=1e-3)  # m
    np.testing.assert_allclose(east, [100.0, 0.0, 0.0], atol=1e-3)  # m
    up = BOLOGNA.wgs84_to_enu(BOLOGNA.lat, BOLOGNA.lon, BOLOGNA.alt + 7.0)[0]
    np.testing.assert_allclose(up, [0.0, 0.0, 7.0], atol=1e-6)


@pytest.mark.parametrize(
    ("lat", "lon", "zone", "epsg"),
    [
        (44.5, 11.3, 32, 32632),  # Bologna
        (-33.87, 151.21, 56, 32756),  # Sydney (south)
        (60.0, 5.0, 32, 32632),  # Norway exception: would be 31
        (56.0, 3.0, 32, 32632),  # Norway exception, inclusive lower corner
        (55.99, 5.0, 31, 32631),  # just south of the exception
        (64.0, 5.0, 31, 32631),  # just north of it
        (60.0, 12.0, 33, 32633),  # just east of it
        (78.0, 8.0, 31, 32631),  # Svalbard: would be 32
        (78.0, 10.0, 33, 32633),  # Svalbard: would be 32
        (78.0, 20.0, 33, 32633),  # Svalbard: would be 34
        (78.0, 25.0, 35, 32635),  # Svalbard
        (78.0, 35.0, 37, 32637),  # Svalbard: would be 36
        (71.9, 10.0, 32, 32632),  # south of the Svalbard band
        (78.0, -10.0, 29, 32629),  # Svalbard rule only east of Greenwich
        (0.0, 0.0, 31, 32631),  # equator counts as north
        (-0.001, 0.0, 31, 32731),
        (10.0, -180.0, 1, 32601),
        (10.0, 179.99, 60, 32660),
    ],
)
def test_utm_zone_and_epsg(lat: float, lon: float, zone: int, epsg: int) -> None:
    assert utm_zone(lat, lon) == zone
    assert utm_epsg(lat, lon) == epsg


@pytest.mark.parametrize("datum", [BOLOGNA, Datum(-33.87, 151.21, 20.0), Datum(60.0, 5.0, 100.0)],
                         ids=["bologna", "sydney", "norway"])
def test_enu_to_utm_matches_pyproj(datum: Datum) -> None:
    pts = _points()
    utm = datum.enu_to_utm(pts)
    g = datum.enu_to_wgs84(pts)
    ref = Transformer.from_crs("EPSG:4979", f"EPSG:{datum.utm_epsg}", always_xy=False)
    e, n = ref.transform(g[:, 0], g[:, 1])
    np.testing.assert_allclose(utm[:, 0], e, atol=1e-3)  # m
    np.testing.assert_allclose(utm[:, 1], n, atol=1e-3)  # m
    np.testing.assert_allclose(utm[:, 2], g[:, 2], atol=1e-9)  # ellipsoidal height passes through


def test_enu_to_utm_known_value() -> None:
    # The datum itself in UTM 32N (pyproj, independently): easting must be east of the 9E central meridian.
    e, n = Transformer.from_crs("EPSG:4326", "EPSG:32632", always_xy=True).transform(11.3, 44.5)
    utm = BOLOGNA.enu_to_utm([0.0, 0.0, 0.0])[0]
    np.testing.assert_allclose(utm, [e, n, 50.0], atol=1e-3)
    assert 500000.0 < utm[0] < 800000.0 and 4.9e6 < utm[1] < 5.0e6


def test_utm_to_enu_inverts_enu_to_utm() -> None:
    pts = _points()
    np.testing.assert_allclose(BOLOGNA.utm_to_enu(BOLOGNA.enu_to_utm(pts)), pts, atol=1e-3)  # m


@pytest.mark.parametrize(
    ("lat", "lon", "alt", "field"),
    [(91.0, 0.0, 0.0, "lat"), (0.0, 181.0, 0.0, "lon"), (np.nan, 0.0, 0.0, "lat"), (0.0, 0.0, np.inf, "alt")],
)
def test_datum_rejects_bad_values(lat: float, lon: float, alt: float, field: str) -> None:
    with pytest.raises(ConfigError, match=f"datum: {field} must be"):
        Datum(lat, lon, alt)
