"""QR payload parsing (docs/qr_payload.md): accepted forms, every rejection reason, the geo pose."""

from __future__ import annotations

import numpy as np
import pytest

from slam.geodesy import Datum
from tags.map import tag_map_from_dict, vertical_tag_R
from tags.qr import REJECT_REASONS, QrPayload, format_geo_payload, parse_payload
from tags.types import Rejected

GEO = "fgqr:1;id=17;lat=44.46212345;lon=11.26412345;h=186.204;yaw_deg=110.00;size_m=0.200"


def _geo(**change: str | None) -> str:
    fields = {"id": "17", "lat": "44.46212345", "lon": "11.26412345", "h": "186.204", "yaw_deg": "110.00", "size_m": "0.200"}
    for k, v in change.items():
        if v is None:
            fields.pop(k)
        else:
            fields[k] = v
    return "fgqr:1;" + ";".join(f"{k}={v}" for k, v in fields.items())


@pytest.mark.parametrize("text, tag_id", [("17", 17), ("0", 0), ("tag:17", 17), ("tag:586", 586)])
def test_id_payloads(text: str, tag_id: int) -> None:
    p = parse_payload(text)
    assert isinstance(p, QrPayload) and p.kind == "id" and p.tag_id == tag_id and p.text == text
    with pytest.raises(ValueError, match="tags.yaml"):
        p.T_world_tag(Datum(44.0, 11.0, 0.0))


def test_geo_payload() -> None:
    p = parse_payload(GEO)
    assert isinstance(p, QrPayload)
    assert (p.kind, p.version, p.tag_id) == ("geo", 1, 17)
    assert (p.lat, p.lon, p.h, p.yaw_deg, p.size_m) == (44.46212345, 11.26412345, 186.204, 110.0, 0.2)
    # key order is free, id optional, signs allowed
    q = parse_payload("fgqr:1;size_m=0.15;yaw_deg=-90;h=-12.5;lon=-70.5;lat=-33.25")
    assert isinstance(q, QrPayload) and q.tag_id is None and (q.lat, q.lon, q.h, q.yaw_deg) == (-33.25, -70.5, -12.5, -90.0)


@pytest.mark.parametrize("text, reason", [
    ("", "empty"),
    ("http://example.org/17", "unknown_format"),
    ("MECARD:N:Google 411,;TEL:18665881077;;", "unknown_format"),
    ("FGQR:1;lat=1", "unknown_format"),
    ("17\n", "bad_character"),
    (" 17", "unknown_format"),
    ("tag: 17", "bad_character"),
    (GEO.replace("lat=", "lat=\u00a0"), "bad_character"),
    ("017", "bad_id"),
    ("-1", "bad_id"),
    ("+5", "bad_id"),
    ("17a", "bad_id"),
    ("tag:", "bad_id"),
    ("tag:x", "bad_id"),
    ("99999999999", "bad_id"),
    (_geo(id="01"), "bad_id"),
    (_geo(id="-3"), "bad_id"),
    (_geo(id="1.0"), "bad_id"),
    ("fgqr:x;lat=1", "bad_version"),
    ("fgqr:1.0;lat=1", "bad_version"),
    ("fgqr:;lat=1", "bad_version"),
    ("fgqr:01;lat=1", "bad_version"),
    (GEO.replace("fgqr:1;", "fgqr:2;"), "unknown_version"),
    (GEO + ";", "trailing_junk"),
    (GEO.replace(";h=", ";;h="), "trailing_junk"),
    ("fgqr:1", "missing_key"),
    (GEO + ";lat", "bad_field"),
    (GEO + ";=3", "bad_field"),
    (GEO.replace("lat=", "lat=="), "bad_field"),
    (GEO.replace("lat=", "LAT="), "bad_field"),
    (_geo(lat=""), "bad_field"),
    (GEO + ";pitch_deg=3", "unknown_key"),
    (GEO.replace("yaw_deg", "yaw"), "unknown_key"),
    (GEO + ";lat=44.1", "duplicate_key"),
    (GEO + ";id=18", "duplicate_key"),
    (_geo(lat=None), "missing_key"),
    (_geo(lon=None), "missing_key"),
    (_geo(h=None), "missing_key"),
    (_geo(yaw_deg=None), "missing_key"),
    (_geo(size_m=None), "missing_key"),
    (_geo(lat="abc"), "not_a_number"),
    (_geo(lat="4.4e1"), "not_a_number"),
    (_geo(lat="inf"), "not_a_number"),
    (_geo(lat="nan"), "not_a_number"),
    (_geo(lat="4_4.1"), "not_a_number"),
    (_geo(lat="44."), "not_a_number"),
    (_geo(lat=".5"), "not_a_number"),
    (_geo(size_m="0.2m"), "not_a_number"),
    (_geo(h="0x10"), "not_a_number"),
    (_geo(lat="90.0001"), "out_of_range"),
    (_geo(lat="-91"), "out_of_range"),
    (_geo(lon="180.5"), "out_of_range"),
    (_geo(h="20000"), "out_of_range"),
    (_geo(yaw_deg="360"), "out_of_range"),
    (_geo(yaw_deg="-360"), "out_of_range"),
    (_geo(size_m="0"), "out_of_range"),
    (_geo(size_m="-0.2"), "out_of_range"),
    (_geo(size_m="10.5"), "out_of_range"),
])
def test_malformed_payloads_are_rejected_with_a_reason(text: str, reason: str) -> None:
    r = parse_payload(text)
    assert isinstance(r, Rejected), r
    assert r.reason == reason, r
    assert r.reason in REJECT_REASONS and r.detail


def test_T_world_tag_at_the_datum_is_the_vertical_tag_rotation() -> None:
    p = parse_payload(GEO)
    assert isinstance(p, QrPayload)
    T = p.T_world_tag(Datum(44.46212345, 11.26412345, 186.204))
    assert np.allclose(T[:3, 3], 0.0, atol=1e-6)
    assert np.allclose(T[:3, :3], vertical_tag_R(np.radians(110.0)), atol=1e-8)  # 1 m chords vs tangents
    R = T[:3, :3]
    assert np.allclose(R.T @ R, np.eye(3), atol=1e-12) and np.linalg.det(R) == pytest.approx(1.0)
    # z (face normal) horizontal at ENU yaw 110 deg (counter-clockwise from east), y up, x = y cross z
    assert np.allclose(R[:, 2], [np.cos(np.radians(110)), np.sin(np.radians(110)), 0.0], atol=1e-8)
    assert np.allclose(R[:, 1], [0.0, 0.0, 1.0], atol=1e-8)


@pytest.mark.parametrize("yaw_deg", [0.0, 90.0, 225.5])
def test_T_world_tag_matches_tags_yaml_away_from_the_datum(yaw_deg: float) -> None:
    """The same code 1-2 km from the datum: the pose equals tags.yaml's (WGS84 position + yaw_deg)."""
    datum = Datum(44.45, 11.25, 150.0)
    text = format_geo_payload(44.462123456, 11.264123456, 186.2, yaw_deg, 0.2, tag_id=3)
    p = parse_payload(text)
    assert isinstance(p, QrPayload) and p.tag_id == 3 and p.yaw_deg == yaw_deg
    T = p.T_world_tag(datum)
    doc = {"crs": "EPSG:4979", "tags": [{"id": 3, "family": "qr", "size_m": 0.2,
                                         "position": [p.lat, p.lon, p.h], "yaw_deg": yaw_deg}]}
    T_map = tag_map_from_dict(doc, datum)[3].T_world_tag
    assert np.allclose(T, T_map, atol=1e-9)
    assert 1000.0 < np.linalg.norm(T[:2, 3]) < 2500.0
    # the local vertical at the code is tilted from world z by the arc angle (~1.6e-4 rad per km)
    tilt = np.arccos(T[2, 1])
    assert 1e-4 < tilt < 5e-4


def test_format_geo_payload_round_trip_and_refusal() -> None:
    text = format_geo_payload(-33.4, -70.6, 500.0, 12.0, 0.25)
    p = parse_payload(text)
    assert isinstance(p, QrPayload) and p.tag_id is None
    assert (p.lat, p.lon, p.h, p.yaw_deg, p.size_m) == (-33.4, -70.6, 500.0, 12.0, 0.25)
    with pytest.raises(ValueError, match="out_of_range"):
        format_geo_payload(95.0, 0.0, 0.0, 0.0, 0.2)
