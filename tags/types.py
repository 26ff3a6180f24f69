"""Shared records of the tags package: detections, tag poses, surveyed tags, sightings.

Corner order everywhere (detections, PnP object points): the OpenCV marker order of the tag seen
from the front, in the tag frame (x right, y up, z out of the face, origin at the centre):
``0 = top-left (-s/2, +s/2)``, ``1 = top-right (+s/2, +s/2)``, ``2 = bottom-right (+s/2, -s/2)``,
``3 = bottom-left (-s/2, -s/2)`` -- exactly the object points of ``cv2.SOLVEPNP_IPPE_SQUARE``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import numpy.typing as npt

NDArrayF = npt.NDArray[np.float64]
TagKind = Literal["apriltag", "qr"]


@dataclass
class Detection:
    """One tag or QR code found in an image."""

    kind: TagKind
    family: str
    """AprilTag family (``tag36h11``...) or ``qr``."""
    tag_id: int | None
    """AprilTag id; for a QR code the id its payload names (None for a geo payload without id)."""
    corners_px: NDArrayF
    """(4,2) pixel corners in the order of the module docstring, subpixel."""
    payload: str | None = None
    """QR text as decoded (None for AprilTags)."""
    score: float = 0.0
    """Backend confidence (AprilTag decision margin; 1.0 for a decoded QR)."""
    hamming: int = 0
    """Corrected bits (AprilTag)."""
    backend: str = ""


@dataclass
class TagPose:
    """``T_cam_tag`` from PnP with what the gate and the prior need."""

    T_cam_tag: NDArrayF
    """(4,4) tag in the camera optical frame."""
    cov: NDArrayF
    """(6,6) covariance of ``T_cam_tag`` in GTSAM order (rotation first, tangent of the tag pose)."""
    reproj_err_px: float
    """RMS reprojection error of the chosen IPPE solution."""
    ambiguity_ratio: float
    """Reprojection error of the chosen solution / that of the other (small = unambiguous)."""
    distance_m: float
    """Camera centre to tag centre."""
    view_angle_deg: float
    """Angle between the tag normal and the direction from the tag to the camera (0 = on the normal)."""
    area_px: float
    """Image area of the tag quad."""
    T_cam_tag_alt: NDArrayF | None = None
    """The other IPPE solution."""


@dataclass
class Rejected:
    """Why a detection or a sighting was not used."""

    reason: str
    detail: str = ""


@dataclass
class MapTag:
    """A surveyed tag: id, family, size and pose in ``world``."""

    tag_id: int
    family: str
    size_m: float
    T_world_tag: NDArrayF
    kind: TagKind = "apriltag"
    extra: dict[str, object] = field(default_factory=dict)
