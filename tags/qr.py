"""QR payloads: a tag id to look up in ``tags.yaml``, or a self-describing geo payload (docs/qr_payload.md).

Two forms are accepted, and nothing else (a URL, a vCard, a misspelt key are rejected, never guessed):

* **id**: ``17`` or ``tag:17`` -- a non-negative decimal integer without leading zeros; the code's pose
  comes from ``tags.yaml`` (``kind: qr``).
* **geo**: ``fgqr:1;id=17;lat=44.46212345;lon=11.26412345;h=186.204;yaw_deg=110.00;size_m=0.200`` --
  WGS84 latitude and longitude (degrees), ellipsoidal height of the code's centre (metres), ENU yaw of
  the code's outward normal (degrees counter-clockwise from east, as ``yaw_deg`` in tags.yaml: 0 = the
  face looks east, 90 = north), edge length of the code (metres, the symbol without its quiet zone);
  ``id`` optional. The code hangs vertically, upright.

:func:`parse_payload` returns a :class:`QrPayload` or a ``Rejected`` whose ``reason`` is one of
:data:`REJECT_REASONS`.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from typing import Literal

import numpy as np

from slam.geodesy import Datum
from tags.map import vertical_tag_R
from tags.types import NDArrayF, Rejected

PayloadKind = Literal["id", "geo"]

GEO_PREFIX = "fgqr:"
GEO_VERSIONS = ("1",)
GEO_REQUIRED = ("lat", "lon", "h", "yaw_deg", "size_m")
GEO_OPTIONAL = ("id",)
MAX_ID = 2**31 - 1
MAX_SIZE_M = 10.0
H_RANGE_M = (-1000.0, 10000.0)
"""Plausible ellipsoidal heights, metres (the Dead Sea shore is at about -400 m ellipsoidal, Everest +8850 m)."""

REJECT_REASONS = (
    "empty",            # no text
    "bad_character",    # whitespace, control or non-ASCII character anywhere
    "unknown_format",   # neither an id nor an fgqr: payload (a URL, free text, a capitalised prefix)
    "bad_id",           # an id that is not a non-negative decimal integer without leading zeros, or too large
    "bad_version",      # the fgqr: version is not a decimal integer
    "unknown_version",  # a version this parser does not know
    "bad_field",        # a field that is not key=value with a lower-case key
    "trailing_junk",    # an empty field, e.g. a trailing or doubled ';'
    "unknown_key",      # a key that version 1 does not define
    "duplicate_key",    # a key given twice
    "missing_key",      # a required key absent
    "not_a_number",     # a value that is not a plain decimal number (no exponent, inf, nan, '_')
    "out_of_range",     # lat, lon, h, yaw_deg or size_m outside its range
)

_INT = re.compile(r"(0|[1-9][0-9]*)")
_DECIMAL = re.compile(r"[+-]?[0-9]+(\.[0-9]+)?")
_KEY = re.compile(r"[a-z][a-z0-9_]*")
_ALLOWED = re.compile(r"[!-~]+")  # printable ASCII without space


@dataclass(frozen=True)
class QrPayload:
    """A parsed QR payload: an id to look up (``kind="id"``) or a surveyed geo pose (``kind="geo"``)."""

    kind: PayloadKind
    text: str
    """The payload as decoded."""
    tag_id: int | None = None
    """The id it names (None for a geo payload without ``id``)."""
    version: int | None = None
    """fgqr version (geo only)."""
    lat: float | None = None
    """WGS84 latitude of the code's centre, degrees (geo only)."""
    lon: float | None = None
    """WGS84 longitude of the code's centre, degrees (geo only)."""
    h: float | None = None
    """Ellipsoidal (WGS84) height of the code's centre, metres (geo only)."""
    yaw_deg: float | None = None
    """ENU yaw of the code's outward normal, degrees counter-clockwise from east (geo only; as in tags.yaml)."""
    size_m: float | None = None
    """Edge length of the code without its quiet zone, metres (geo only)."""

    def T_world_tag(self, datum: Datum) -> NDArrayF:
        """(4,4) pose of the code's ``tag`` frame in ``world`` (ENU at ``datum``).

        Tag frame (DESIGN.md): origin at the code's centre, z out of its face (horizontal, at ENU yaw
        ``yaw_deg``), y up (the local vertical at the code), x = y cross z (to the right of a viewer
        facing the code) -- ``tags.map.vertical_tag_R``, the convention of ``yaw_deg`` in tags.yaml.
        The local ENU axes at the code are carried into ``world`` through ``Datum`` (pyproj), so the
        meridian convergence and the tilt of the vertical between datum and code (~0.009 deg per km)
        are accounted for.
        """
        if self.kind != "geo" or self.lat is None or self.lon is None or self.h is None or self.yaw_deg is None:
            raise ValueError(f"QR payload {self.text!r}: an id payload has no pose; look its id up in tags.yaml")
        p_world = datum.wgs84_to_enu(self.lat, self.lon, self.h)[0]
        # Unit steps along the local east, north and up at the code (PROJ topocentric there), into world.
        steps = Datum(self.lat, self.lon, self.h).enu_to_wgs84(np.eye(3))
        axes = datum.wgs84_to_enu(steps[:, 0], steps[:, 1], steps[:, 2]) - p_world
        u, _, vt = np.linalg.svd(axes.T)  # chord vs tangent: ~1e-7 rad off orthonormal; project onto SO(3)
        R_world_enu = u @ vt
        T = np.eye(4)
        T[:3, :3] = R_world_enu @ vertical_tag_R(math.radians(self.yaw_deg))
        T[:3, 3] = p_world
        return T


def _parse_id(text: str, where: str) -> int | Rejected:
    if not _INT.fullmatch(text):
        return Rejected("bad_id", f"{where}: expected a non-negative decimal integer without leading zeros, got {text!r}")
    value = int(text)
    if value > MAX_ID:
        return Rejected("bad_id", f"{where}: {value} is larger than {MAX_ID}")
    return value


def _parse_number(key: str, text: str) -> float | Rejected:
    if not _DECIMAL.fullmatch(text):
        return Rejected("not_a_number", f"{key}: expected a decimal number like 44.462 (no exponent), got {text!r}")
    return float(text)


def parse_payload(text: str) -> QrPayload | Rejected:
    """Parse a decoded QR text; see the module docstring and docs/qr_payload.md for the grammar."""
    if not text:
        return Rejected("empty", "the QR code decoded to an empty text")
    is_id = text[0] in "+-0123456789" or text.startswith("tag:")
    if not is_id and not text.startswith(GEO_PREFIX):
        return Rejected("unknown_format", f"expected '<id>', 'tag:<id>' or 'fgqr:<version>;key=value;...', got {text[:40]!r}")
    if not _ALLOWED.fullmatch(text):
        bad = next(c for c in text if not _ALLOWED.fullmatch(c))
        return Rejected("bad_character", f"payload contains {bad!r}; only printable ASCII without spaces is allowed")
    # id form
    if is_id:
        body = text[4:] if text.startswith("tag:") else text
        tag_id = _parse_id(body, "tag:" if text.startswith("tag:") else "id")
        return tag_id if isinstance(tag_id, Rejected) else QrPayload("id", text, tag_id=tag_id)
    # geo form
    head, *fields = text[len(GEO_PREFIX):].split(";")
    if not _INT.fullmatch(head):
        return Rejected("bad_version", f"fgqr version must be a decimal integer, got {head!r}")
    if head not in GEO_VERSIONS:
        return Rejected("unknown_version", f"fgqr version {head} is not supported (known: {', '.join(GEO_VERSIONS)})")
    values: dict[str, str] = {}
    for i, f in enumerate(fields):
        if f == "":
            where = "at the end" if i == len(fields) - 1 else f"after field {i}"
            return Rejected("trailing_junk", f"empty field {where} (a stray ';')")
        key, sep, value = f.partition("=")
        if not sep or not _KEY.fullmatch(key) or value == "" or "=" in value:
            return Rejected("bad_field", f"field {f!r}: expected key=value with a lower-case key")
        if key not in GEO_REQUIRED and key not in GEO_OPTIONAL:
            known = ", ".join(GEO_REQUIRED + GEO_OPTIONAL)
            return Rejected("unknown_key", f"key {key!r} is not defined in fgqr:{head} (keys: {known})")
        if key in values:
            return Rejected("duplicate_key", f"key {key!r} given twice")
        values[key] = value
    missing = [k for k in GEO_REQUIRED if k not in values]
    if missing:
        return Rejected("missing_key", f"fgqr:{head} needs {', '.join(missing)}")
    nums: dict[str, float] = {}
    for key in GEO_REQUIRED:
        v = _parse_number(key, values[key])
        if isinstance(v, Rejected):
            return v
        nums[key] = v
    checks = (
        ("lat", -90.0 <= nums["lat"] <= 90.0, "[-90, 90] degrees"),
        ("lon", -180.0 <= nums["lon"] <= 180.0, "[-180, 180] degrees"),
        ("h", H_RANGE_M[0] <= nums["h"] <= H_RANGE_M[1], f"[{H_RANGE_M[0]:g}, {H_RANGE_M[1]:g}] metres"),
        ("yaw_deg", -360.0 < nums["yaw_deg"] < 360.0, "(-360, 360) degrees counter-clockwise from east"),
        ("size_m", 0.0 < nums["size_m"] <= MAX_SIZE_M, f"(0, {MAX_SIZE_M:g}] metres"),
    )
    for key, ok, rng in checks:
        if not ok:
            return Rejected("out_of_range", f"{key}={values[key]} is outside {rng}")
    geo_id: int | None = None
    if "id" in values:
        parsed = _parse_id(values["id"], "id")
        if isinstance(parsed, Rejected):
            return parsed
        geo_id = parsed
    return QrPayload(
        "geo", text, tag_id=geo_id, version=int(head), lat=nums["lat"], lon=nums["lon"], h=nums["h"],
        yaw_deg=nums["yaw_deg"], size_m=nums["size_m"],
    )


def format_geo_payload(
    lat: float, lon: float, h: float, yaw_deg: float, size_m: float, tag_id: int | None = None
) -> str:
    """The fgqr:1 text for a surveyed code: lat/lon to 1e-8 deg (1.1 mm), h and size to 1 mm, yaw to 0.01 deg.

    82 characters with an id: a version-5 code (37 modules) at error correction L or M.
    """
    parts = [f"{GEO_PREFIX}1"]
    if tag_id is not None:
        parts.append(f"id={int(tag_id)}")
    parts += [f"lat={lat:.8f}", f"lon={lon:.8f}", f"h={h:.3f}", f"yaw_deg={yaw_deg:.2f}", f"size_m={size_m:.3f}"]
    text = ";".join(parts)
    parsed = parse_payload(text)
    if isinstance(parsed, Rejected):
        raise ValueError(f"cannot encode this pose: {parsed.reason}: {parsed.detail}")
    return text
