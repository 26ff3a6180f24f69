"""Classical apple detection in RGB-D frames: colour, shape and metric size from depth.

The built-in default detector (no network, no training data). For one frame
``rgb (H,W,3) uint8`` and ``depth_m (H,W)`` (metres along the optical axis, 0 = invalid; or None)
of a pinhole :class:`slam.camera.CameraModel`:

1. **Fruit colour** (:func:`fruit_mask`): HSV hue in a red-orange-yellow band, saturation and value
   above thresholds. Hue and saturation are ratios of the colour channels, so the test holds in sun
   and shade alike; green foliage, brown bark, grey wood and the blue or grey sky fall outside it.
2. **Clean-up**: a morphological opening (speckle) and closing (noise holes); components smaller
   than ``min_area_px`` are dropped.
3. **Depth cut**: a fruit pixel farther than a neighbour by more than ``depth_edge_m`` is removed,
   so fruit that overlap in the image at different distances fall apart.
4. **Silhouette points**: the midpoints between a fruit pixel and a 4-neighbour outside the fruit,
   kept only where the outline is the fruit's own silhouette: the outside pixel is sky or farther
   away. Where a nearer leaf (or fruit) hides the fruit the outline is the occluder's and is
   dropped, as are outlines on the image border. Without depth every outline against non-fruit
   pixels is kept.
5. **Circles by RANSAC**: fruit components near each other (within the largest fruit radius, at a
   similar depth) form a group; in each group circles are found one after another by RANSAC over
   the silhouette points (3-point circles, a radius range from the depth and ``diameter_range_m``,
   inliers within ``max(outline_tol_px, outline_tol_ratio r)`` whose outward normal points away from
   the centre). A circle needs ``min_arc`` of its circumference in inliers and ``min_fill`` of its
   disc in fruit pixels; it claims the group's fruit pixels inside it. So touching fruit come apart
   (each has its own arc) and fragments of one fruit cut apart by a leaf come together (they share
   one circle). Leftover fragments with too little silhouette are kept when their enclosing circle
   passes the gates (a lower bound of the size, so only the upper size gate applies).
6. **Size**: a sphere's silhouette is a cone, so the inliers are back-projected to unit rays and a
   small circle is fitted on the unit sphere (the best plane through the rays; exact anywhere in
   the image, where the image of a sphere off the axis is an ellipse). With the cone's half-angle
   ``a`` and the median ray distance ``rho`` of the fruit's pixels, the diameter is
   ``2 R = 2 rho sin(a) / (1 - 0.71 sin(a))`` (the median visible surface point of a sphere lies
   ``0.71 R`` in front of its centre). Fruit outside ``diameter_range_m`` or ``depth_range_m`` are
   dropped; without depth the size gates are off and sizes are nan.

Each :class:`Detection` carries ``attrs`` ``diameter_m``, ``depth_m`` (median depth of its pixels)
and ``distance_m`` (camera centre to fruit centre) when there is depth. Score (0..1): the share of
the circumference seen as silhouette (at least 0.2), times the square root of the disc's fill,
times the colour purity (mean saturation margin). Everything takes and returns arrays.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

from mapping.detections import Detection
from slam.camera import CameraModel
from slam.dataconf import from_dict
from slam.errors import ConfigError, DatasetError

logger = logging.getLogger(__name__)
NDArrayF = npt.NDArray[np.float64]
NDArrayB = npt.NDArray[np.bool_]
NDArrayI = npt.NDArray[np.int64]
NDArrayU8 = npt.NDArray[np.uint8]

#: median of ``sqrt(1 - s)`` for ``s`` uniform on [0, 1]: the median visible surface point of a
#: sphere seen from afar lies this many radii in front of its centre.
SPHERE_MEDIAN_DEPTH = math.sqrt(0.5)


@dataclass(frozen=True)
class AppleDetectorConfig:
    """The classical apple detector (:class:`AppleDetector`). Colours are sRGB, 0..1."""

    hue_deg: tuple[float, float] = (-25.0, 48.0)
    """Hue band of fruit, degrees (red 0, yellow 60, green 120; negative: the magenta side of red):
    red to orange-yellow apples. Sunlit leaves start at about 50."""
    min_saturation: float = 0.42
    """Minimum HSV saturation ``(max - min) / max``: bark and wood (about 0.25) and grey stay out."""
    min_value: float = 0.10
    """Minimum HSV value ``max(r, g, b)``: in deep shadow the hue is noise."""
    open_px: int = 1
    """Radius of the morphological opening, pixels (0: none)."""
    close_px: int = 1
    """Radius of the morphological closing, pixels (0: none)."""
    min_area_px: int = 30
    """Fewest pixels of a fruit (and of a fragment kept), pixels."""
    depth_edge_m: float = 0.03
    """Depth jump between neighbouring pixels that separates two fruit, metres."""
    occluder_margin_m: float = 0.01
    """An outside pixel nearer than the fruit pixel by more than this hides the fruit (no silhouette), metres."""
    diameter_range_m: tuple[float, float] = (0.04, 0.12)
    """Accepted fruit diameter, metres (with depth only)."""
    depth_range_m: tuple[float, float] = (0.1, 6.0)
    """Accepted fruit distance (median depth of its pixels), metres (with depth only)."""
    max_radius_px: float = 120.0
    """Largest fruit radius searched without depth, pixels."""
    outline_tol_px: float = 1.2
    """Inlier distance of a silhouette point from a circle, pixels (at least)."""
    outline_tol_ratio: float = 0.08
    """Inlier distance of a silhouette point from a circle, as a share of its radius (at least)."""
    min_arc: float = 0.25
    """Share of a circle's circumference that must be seen as silhouette inliers, 0..1."""
    min_fill: float = 0.25
    """Share of a circle's disc that its fruit pixels must cover, 0..1 (an occluded fruit: low)."""
    ransac_hypotheses: int = 256
    """Circle hypotheses per RANSAC round."""
    seed: int = 0
    """Seed of the RANSAC sampling (the detector is deterministic)."""
    label: str = "apple"
    """Label of the detections."""

    def __post_init__(self) -> None:
        lo, hi = self.hue_deg
        if not -180.0 <= lo < hi <= 180.0:
            raise ConfigError(f"apples: hue_deg must be -180 <= lo < hi <= 180 degrees, got {self.hue_deg}")
        for name in ("min_saturation", "min_value", "min_fill", "min_arc", "outline_tol_ratio"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ConfigError(f"apples: {name} must be in [0, 1], got {v}")
        for name in ("open_px", "close_px"):
            if getattr(self, name) < 0:
                raise ConfigError(f"apples: {name} must be >= 0 pixels, got {getattr(self, name)}")
        if self.min_area_px < 1:
            raise ConfigError(f"apples: min_area_px must be >= 1 pixel, got {self.min_area_px}")
        if self.ransac_hypotheses < 1:
            raise ConfigError(f"apples: ransac_hypotheses must be >= 1, got {self.ransac_hypotheses}")
        for name in ("depth_edge_m", "occluder_margin_m", "outline_tol_px", "max_radius_px"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"apples: {name} must be > 0, got {getattr(self, name)}")
        for name in ("diameter_range_m", "depth_range_m"):
            a, b = getattr(self, name)
            if not 0.0 < a < b:
                raise ConfigError(f"apples: {name} must be 0 < lo < hi metres, got {getattr(self, name)}")
        if not self.label:
            raise ConfigError("apples: label must be a non-empty string")


def apple_detector_config_from_dict(doc: dict[str, Any], where: str = "apples") -> AppleDetectorConfig:
    """An :class:`AppleDetectorConfig` from a YAML/JSON mapping (unknown keys raise, naming them)."""
    return from_dict(AppleDetectorConfig, doc, where)


# --------------------------------------------------------------------------------------------------
# results
# --------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class AppleFit:
    """The circle fitted to one fruit's silhouette and its metric size."""

    centre_px: NDArrayF
    """(2,) the image of the fruit's centre direction, pixels (OpenCV convention)."""
    radius_px: float
    """Radius of the fitted circle in the image, pixels."""
    half_angle_rad: float
    """Half-angle of the fruit's silhouette cone, radians."""
    direction: NDArrayF
    """(3,) unit ray to the fruit's centre in the optical frame."""
    depth_m: float
    """Median depth of the fruit's pixels along the optical axis, metres (nan: no depth)."""
    distance_m: float
    """Estimated distance from the camera centre to the fruit's centre, metres (nan: no depth)."""
    diameter_m: float
    """Estimated fruit diameter, metres (nan: no depth)."""
    arc: float
    """Share of the circumference seen as silhouette inliers, 0..1 (0: enclosing circle of a fragment)."""
    fill: float
    """Share of the fitted disc covered by the fruit's pixels, 0..1."""

    @property
    def centre_cam(self) -> NDArrayF:
        """(3,) the fruit's centre in the camera's optical frame, metres (nan without depth)."""
        return np.asarray(self.direction * self.distance_m, dtype=np.float64)


@dataclass(frozen=True)
class Apple:
    """One detected apple: the shared :class:`Detection` and its fitted circle and size."""

    detection: Detection
    fit: AppleFit


# --------------------------------------------------------------------------------------------------
# 1. colour
# --------------------------------------------------------------------------------------------------
def _hsv(rgb: NDArrayU8) -> tuple[NDArrayF, NDArrayF, NDArrayF]:
    """Hue (degrees in [-180, 180)), saturation and value (0..1) of an (H,W,3) uint8 sRGB image."""
    c = rgb.astype(np.float32) / 255.0
    r, g, b = c[..., 0], c[..., 1], c[..., 2]
    mx = c.max(axis=2)
    chroma = mx - c.min(axis=2)
    safe = np.where(chroma > 0, chroma, 1.0)
    h = np.where(mx == r, ((g - b) / safe) % 6.0, np.where(mx == g, (b - r) / safe + 2.0, (r - g) / safe + 4.0)) * 60.0
    h = (h + 180.0) % 360.0 - 180.0
    s = np.where(mx > 0, chroma / np.where(mx > 0, mx, 1.0), 0.0)
    return h.astype(np.float64), s.astype(np.float64), mx.astype(np.float64)


def fruit_mask(rgb: NDArrayU8, config: AppleDetectorConfig | None = None) -> NDArrayB:
    """(H,W) True where a pixel of ``rgb`` (H,W,3 uint8 sRGB) has fruit colour (step 1, no clean-up)."""
    cfg = config or AppleDetectorConfig()
    h, s, v = _hsv(rgb)
    lo, hi = cfg.hue_deg
    return np.asarray((h >= lo) & (h <= hi) & (s >= cfg.min_saturation) & (v >= cfg.min_value))


def _disc(radius: int) -> NDArrayU8:
    return np.asarray(cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1)), dtype=np.uint8)


# --------------------------------------------------------------------------------------------------
# geometry
# --------------------------------------------------------------------------------------------------
def _rays(camera: CameraModel, uv: NDArrayF) -> NDArrayF:
    """(N,2) pixels -> (N,3) unit rays in the optical frame (pinhole, rectified)."""
    d = np.column_stack([(uv[:, 0] - camera.cx) / camera.fx, (uv[:, 1] - camera.cy) / camera.fy, np.ones(len(uv))])
    return np.asarray(d / np.linalg.norm(d, axis=1, keepdims=True))


def _fit_cone(rays: NDArrayF) -> tuple[NDArrayF, float] | None:
    """Small circle on the unit sphere through unit ``rays`` (N,3): its axis and half-angle (radians),
    or None when the points span no arc (a short, straight run: the plane is ill-conditioned)."""
    if len(rays) < 3:
        return None
    m = rays.mean(axis=0)
    w, V = np.linalg.eigh(np.cov((rays - m).T))
    if not w[1] > 0.02 * w[2]:
        return None
    n = V[:, 0] if V[:, 0] @ m >= 0 else -V[:, 0]
    alpha = math.acos(float(np.clip(n @ m, -1.0, 1.0)))
    return (n, alpha) if alpha > 0 else None


def _circle3(p: NDArrayF) -> tuple[NDArrayF, NDArrayF]:
    """Circles through point triples ``p`` (M,3,2): centres (M,2) and radii (M,) (inf: collinear)."""
    a, b, c = p[:, 0], p[:, 1], p[:, 2]
    d = 2.0 * (a[:, 0] * (b[:, 1] - c[:, 1]) + b[:, 0] * (c[:, 1] - a[:, 1]) + c[:, 0] * (a[:, 1] - b[:, 1]))
    sa, sb, sc = (a**2).sum(1), (b**2).sum(1), (c**2).sum(1)
    ok = np.abs(d) > 1e-9
    dd = np.where(ok, d, 1.0)
    ux = (sa * (b[:, 1] - c[:, 1]) + sb * (c[:, 1] - a[:, 1]) + sc * (a[:, 1] - b[:, 1])) / dd
    uy = (sa * (c[:, 0] - b[:, 0]) + sb * (a[:, 0] - c[:, 0]) + sc * (b[:, 0] - a[:, 0])) / dd
    centre = np.column_stack([ux, uy])
    r = np.where(ok, np.linalg.norm(a - centre, axis=1), np.inf)
    return centre, r


def _kasa(p: NDArrayF) -> tuple[NDArrayF, float]:
    """Least-squares (Kasa) circle through points (N,2): centre (2,), radius."""
    A = np.column_stack([2 * p[:, 0], 2 * p[:, 1], np.ones(len(p))])
    sol, *_ = np.linalg.lstsq(A, (p**2).sum(1), rcond=None)
    c = sol[:2]
    return c, float(math.sqrt(max(sol[2] + c @ c, 0.0)))


@dataclass
class _Outline:
    """Silhouette points of some fruit pixels: position (N,2) px, outward unit normal (N,2), the inner
    pixel's depth (N,) m (0: none) and the inner pixel's component label (N,)."""

    xy: NDArrayF
    normal: NDArrayF
    z: NDArrayF
    label: NDArrayI


def _silhouette(labels: NDArrayI, fruit: NDArrayB, depth: NDArrayF | None, margin_m: float) -> _Outline:
    """Silhouette points of the labelled pixels (``labels`` > 0, H,W) against non-fruit, farther or
    sky neighbours (see step 4 of the module docstring)."""
    H, W = labels.shape
    inside = labels > 0
    xy, nrm, zz, ll = [], [], [], []
    for dy, dx in ((0, 1), (0, -1), (1, 0), (-1, 0)):
        ys, xs = np.nonzero(inside)
        gy, gx = ys + dy, xs + dx
        ok = (gx >= 0) & (gx < W) & (gy >= 0) & (gy < H)
        ys, xs, gy, gx = ys[ok], xs[ok], gy[ok], gx[ok]
        lab_in = labels[ys, xs]
        keep = labels[gy, gx] != lab_in
        if depth is not None:
            z_in, z_out = depth[ys, xs], depth[gy, gx]
            nearer = (z_out > 0) & (z_in > 0) & (z_out < z_in - margin_m)
            # a farther fruit pixel (cut at a depth edge) is background for the nearer fruit
            keep &= ~nearer & (~fruit[gy, gx] | (labels[gy, gx] == 0) & (z_out > z_in))
        else:
            keep &= ~fruit[gy, gx]
        xy.append(np.column_stack([xs[keep] + 0.5 * dx, ys[keep] + 0.5 * dy]))
        nrm.append(np.tile([float(dx), float(dy)], (int(keep.sum()), 1)))
        zz.append(depth[ys[keep], xs[keep]] if depth is not None else np.zeros(int(keep.sum())))
        ll.append(lab_in[keep])
    return _Outline(np.concatenate(xy).astype(np.float64), np.concatenate(nrm), np.concatenate(zz).astype(np.float64),
                    np.concatenate(ll).astype(np.int64))


def _size(camera: CameraModel, inliers_xy: NDArrayF, centre: NDArrayF, r_px: float, mask_xy: NDArrayF,
          mask_z: NDArrayF | None) -> tuple[NDArrayF, float, float, float, float]:
    """Fruit direction (3,), cone half-angle, median depth, centre distance and diameter (nan without
    depth) from silhouette inliers (or the circle ``centre``, ``r_px`` when they span no arc)."""
    axis = _rays(camera, centre[None])[0]
    # the half-angle across the tangential direction: the minor axis of an off-axis sphere's ellipse
    radial = centre - np.array([camera.cx, camera.cy])
    nr = float(np.linalg.norm(radial))
    t = np.array([-radial[1], radial[0]]) / nr if nr > 1.0 else np.array([1.0, 0.0])
    edge = _rays(camera, (centre + r_px * t)[None])[0]
    alpha = float(np.arccos(np.clip(edge @ axis, -1.0, 1.0)))
    cone = _fit_cone(_rays(camera, inliers_xy)) if len(inliers_xy) >= 3 else None
    # the cone is exact for a sphere off the axis, but ill-conditioned on a short arc: take it where it
    # agrees with the image circle (within 20 %; off-axis ellipses differ from a circle by less)
    if cone is not None and abs(cone[1] - alpha) <= 0.2 * alpha:
        axis, alpha = cone
    z_med = rho = math.nan
    if mask_z is not None:
        good = mask_z > 0
        if good.sum() >= max(3, 0.2 * len(mask_z)):
            z_med = float(np.median(mask_z[good]))
            rho = float(np.median(mask_z[good] / _rays(camera, mask_xy[good])[:, 2]))
    if not np.isfinite(rho):
        return axis, alpha, z_med, math.nan, math.nan
    s = math.sin(alpha)
    radius_m = rho * s / max(1.0 - SPHERE_MEDIAN_DEPTH * s, 1e-6)
    return axis, alpha, z_med, rho + SPHERE_MEDIAN_DEPTH * radius_m, 2.0 * radius_m


# --------------------------------------------------------------------------------------------------
# the detector
# --------------------------------------------------------------------------------------------------
class AppleDetector:
    """Classical apple detector (see the module docstring); one instance serves any number of frames."""

    def __init__(self, config: AppleDetectorConfig | None = None) -> None:
        self.config = config or AppleDetectorConfig()

    def detect(self, rgb: NDArrayU8, depth_m: npt.ArrayLike | None, camera: CameraModel) -> list[Detection]:
        """Apples in one frame: boxes, full-image masks, scores, label ``config.label``, best first."""
        return [a.detection for a in self.measure(rgb, depth_m, camera)]

    def measure(self, rgb: NDArrayU8, depth_m: npt.ArrayLike | None, camera: CameraModel) -> list[Apple]:
        """Apples in one frame with their fitted circles and sizes (:class:`Apple`), best first.

        ``rgb`` (H,W,3) uint8 sRGB; ``depth_m`` (H,W) metres along the optical axis, 0 or nan =
        invalid, or None (no depth: no size gates, nan sizes); ``camera`` the frame's intrinsics.
        """
        img, depth = self._check(rgb, depth_m, camera)
        cfg = self.config
        fruit = self._clean(fruit_mask(img, cfg))
        if depth is not None:
            # fruit far beyond the accepted range (the rows behind, seen through the canopy) cannot be
            # accepted: dropped before the circle search, which is most of the time on an open canopy
            fruit &= ~(depth > 1.1 * cfg.depth_range_m[1])
        cut = fruit & ~self._depth_edges(depth) if depth is not None else fruit
        n, lab, st, _ = cv2.connectedComponentsWithStats(cut.astype(np.uint8), connectivity=4)
        labels: NDArrayI = np.asarray(lab, dtype=np.int64)
        stats: npt.NDArray[np.int32] = np.asarray(st, dtype=np.int32)
        small = np.flatnonzero(stats[:, cv2.CC_STAT_AREA] < max(3, cfg.min_area_px // 4))
        labels[np.isin(labels, small)] = 0
        outline = _silhouette(labels, fruit, depth, cfg.occluder_margin_m)
        rng = np.random.default_rng(cfg.seed)
        _, sat, _ = _hsv(img)
        out: list[Apple] = []
        for group in self._groups(labels, stats, depth, camera):
            out.extend(self._detect_group(group, labels, outline, depth, camera, sat, rng))
        out.sort(key=lambda a: -a.detection.score)
        logger.debug("apples: %d fruit pixels, %d components, %d detections", int(fruit.sum()), n - 1, len(out))
        return out

    # --- steps ---------------------------------------------------------------------------------------
    @staticmethod
    def _check(rgb: Any, depth_m: Any, camera: CameraModel) -> tuple[NDArrayU8, NDArrayF | None]:
        img = np.asarray(rgb)
        if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
            raise DatasetError(f"apples: rgb must be (H,W,3) uint8, got shape {img.shape} dtype {img.dtype}")
        if (img.shape[1], img.shape[0]) != (camera.width, camera.height):
            raise DatasetError(f"apples: rgb is {img.shape[1]}x{img.shape[0]} px, the camera model "
                               f"{camera.width}x{camera.height}")
        if depth_m is None:
            return img, None
        d = np.asarray(depth_m, dtype=np.float64)
        if d.shape != img.shape[:2]:
            raise DatasetError(f"apples: depth must be (H,W) = {img.shape[:2]} like the rgb image, got {d.shape}")
        return img, np.where(np.isfinite(d) & (d > 0), d, 0.0)

    def _clean(self, mask: NDArrayB) -> NDArrayB:
        cfg = self.config
        m = mask.astype(np.uint8)
        if cfg.open_px > 0:
            m = np.asarray(cv2.morphologyEx(m, cv2.MORPH_OPEN, _disc(cfg.open_px)), dtype=np.uint8)
        if cfg.close_px > 0:
            m = np.asarray(cv2.morphologyEx(m, cv2.MORPH_CLOSE, _disc(cfg.close_px)), dtype=np.uint8)
        return m.astype(bool)

    def _depth_edges(self, depth: NDArrayF) -> NDArrayB:
        """(H,W) True at the farther pixel of a 4-neighbour pair whose depths differ by more than depth_edge_m."""
        e = np.zeros(depth.shape, bool)
        thr = self.config.depth_edge_m
        for a, b in (((slice(None), slice(1, None)), (slice(None), slice(None, -1))),
                     ((slice(1, None), slice(None)), (slice(None, -1), slice(None)))):
            da, db = depth[a], depth[b]
            jump = (da > 0) & (db > 0) & (np.abs(da - db) > thr)
            e[a] |= jump & (da > db)
            e[b] |= jump & (db > da)
        return e

    def _r_max_px(self, z: float, camera: CameraModel) -> float:
        f = math.sqrt(camera.fx * camera.fy)
        return self.config.max_radius_px if not z > 0 else 1.2 * f * 0.5 * self.config.diameter_range_m[1] / z

    def _groups(self, labels: NDArrayI, stats: npt.NDArray[np.int32], depth: NDArrayF | None,
                camera: CameraModel) -> list[list[int]]:
        """Components that may hold pieces of one fruit: boxes within the largest fruit radius of each
        other and median depths within the largest diameter (union-find)."""
        ids = [int(k) for k in np.unique(labels) if k > 0]
        if not ids:
            return []
        z = {}
        for k in ids:
            if depth is None:
                z[k] = 0.0
                continue
            x, y, w, h = (int(v) for v in stats[k, :4])
            zz = depth[y:y + h, x:x + w][labels[y:y + h, x:x + w] == k]
            zz = zz[zz > 0]
            z[k] = float(np.median(zz)) if len(zz) else 0.0
        parent = {k: k for k in ids}

        def find(k: int) -> int:
            while parent[k] != k:
                parent[k] = parent[parent[k]]
                k = parent[k]
            return k

        box = {k: stats[k, :4].astype(np.float64) for k in ids}
        d_hi = self.config.diameter_range_m[1]
        for i, a in enumerate(ids):
            ra = self._r_max_px(z[a], camera)
            xa, ya, wa, ha = box[a]
            for b in ids[i + 1:]:
                if depth is not None and z[a] > 0 and z[b] > 0 and abs(z[a] - z[b]) > d_hi:
                    continue
                xb, yb, wb, hb = box[b]
                gap_x = max(xb - (xa + wa), xa - (xb + wb), 0.0)
                gap_y = max(yb - (ya + ha), ya - (yb + hb), 0.0)
                if math.hypot(gap_x, gap_y) <= ra:
                    parent[find(a)] = find(b)
        groups: dict[int, list[int]] = {}
        for k in ids:
            groups.setdefault(find(k), []).append(k)
        return list(groups.values())

    def _detect_group(self, group: list[int], labels: NDArrayI, outline: _Outline, depth: NDArrayF | None,
                      camera: CameraModel, sat: NDArrayF, rng: np.random.Generator) -> list[Apple]:
        cfg = self.config
        H, W = labels.shape
        sel = np.isin(labels, group)
        ys, xs = np.nonzero(sel)
        pix = np.column_stack([xs, ys]).astype(np.float64)
        pz = depth[ys, xs] if depth is not None else None
        claimed = np.zeros(len(xs), bool)
        on = np.isin(outline.label, group)
        pts, nrm = outline.xy[on], outline.normal[on]
        pts_z = outline.z[on]
        free = np.ones(len(pts), bool)
        f = math.sqrt(camera.fx * camera.fy)
        d_lo, d_hi = cfg.diameter_range_m
        out: list[Apple] = []
        for _ in range(8 * len(group) + 16):  # rounds per group; each removes >= 3 points
            idx = np.flatnonzero(free)
            if len(idx) < 3:
                break
            best = self._ransac(pts[idx], nrm[idx], pts_z[idx] if depth is not None else None, f, rng)
            if best is None:
                break
            c, r, inl = best
            inl_idx = idx[inl]
            # refine: least squares on the inliers, then the inliers of the refined circle
            c, r = _kasa(pts[inl_idx])
            dist = np.linalg.norm(pts[idx] - c, axis=1)
            tol = max(cfg.outline_tol_px, cfg.outline_tol_ratio * r)
            outward = np.einsum("ij,ij->i", pts[idx] - c, nrm[idx]) > 0
            inl = (np.abs(dist - r) <= tol) & outward
            inl_idx = idx[inl]
            arc = min(1.0, len(inl_idx) / max(8.0 * r, 1e-9))  # 4-neighbour edges: about 8 r per circle
            inside = ~claimed & (np.linalg.norm(pix - c, axis=1) <= 1.08 * r + 1.0)  # facets, noise
            fill = float(min(1.0, inside.sum() / max(math.pi * r * r, 1e-9)))
            if len(inl_idx) < 3 or arc < cfg.min_arc or fill < cfg.min_fill or inside.sum() < cfg.min_area_px:
                free[inl_idx] = False  # not a fruit: its inliers go, the rest may still make one
                continue
            # a fruit: the points on and inside it are used up
            free[idx[dist <= r + tol]] = False
            claimed |= inside
            apple = self._apple(pix[inside], pz[inside] if pz is not None else None, pts[inl_idx], c, r, arc, fill,
                                camera, sat, (H, W))
            if apple is not None and self._accept(apple.fit, depth is not None, fragment=False):
                out.append(apple)
        # fragments no circle claimed: their enclosing circle (a lower bound of the size)
        rest = np.zeros((H, W), np.uint8)
        rest[ys[~claimed], xs[~claimed]] = 1
        nn, ll, st, _ = cv2.connectedComponentsWithStats(rest, connectivity=8)
        for k in range(1, nn):
            if st[k, cv2.CC_STAT_AREA] < cfg.min_area_px:
                continue
            fy, fx = np.nonzero(ll == k)
            fxy = np.column_stack([fx, fy]).astype(np.float64)
            (cx, cy), r = cv2.minEnclosingCircle(fxy.astype(np.float32))
            r = float(r) + 0.5
            fill = float(min(1.0, len(fx) / (math.pi * r * r)))
            if fill < cfg.min_fill:
                continue
            apple = self._apple(fxy, depth[fy, fx] if depth is not None else None, np.zeros((0, 2)),
                                np.array([cx, cy]), r, 0.0, fill, camera, sat, (H, W))
            if apple is not None and self._accept(apple.fit, depth is not None, fragment=True):
                out.append(apple)
        return out

    def _ransac(self, pts: NDArrayF, nrm: NDArrayF, z: NDArrayF | None, f: float, rng: np.random.Generator
                ) -> tuple[NDArrayF, float, NDArrayB] | None:
        """The circle with the most silhouette inliers (centre, radius, inlier flags) or None."""
        cfg = self.config
        n = len(pts)
        M = cfg.ransac_hypotheses
        d_lo, d_hi = cfg.diameter_range_m
        i = rng.integers(0, n, M)
        if z is not None and z[i].max() > 0:
            zi = np.where(z[i] > 0, z[i], np.inf)
            reach = np.minimum(2.6 * f * 0.5 * d_hi / zi, 2.0 * cfg.max_radius_px)
        else:
            reach = np.full(M, 2.0 * cfg.max_radius_px)
        # the two partners are drawn among the points within one fruit diameter of the first (a fruit's
        # outline is local; a group may hold many fruit)
        near = np.linalg.norm(pts[None, :, :] - pts[i][:, None, :], axis=2) <= reach[:, None]
        near[np.arange(M), i] = False
        keys = np.where(near, rng.random((M, n)), -1.0)
        j = np.argpartition(-keys, 1, axis=1)[:, :2] if n > 2 else np.zeros((M, 2), np.int64)
        valid = np.take_along_axis(keys, j, axis=1).min(axis=1) >= 0
        i, j = i[valid], j[valid]
        if len(i) == 0:
            return None
        M = len(i)
        tri = np.stack([pts[i], pts[j[:, 0]], pts[j[:, 1]]], axis=1)
        centre, r = _circle3(tri)
        if z is not None:
            zt = np.median(np.stack([z[i], z[j[:, 0]], z[j[:, 1]]], axis=1), axis=1)
            has = zt > 0
            r_lo = np.where(has, 0.7 * f * 0.5 * d_lo / np.where(has, zt, 1.0), 2.0)
            r_hi = np.where(has, 1.3 * f * 0.5 * d_hi / np.where(has, zt, 1.0), cfg.max_radius_px)
        else:
            r_lo, r_hi = np.full(M, 2.0), np.full(M, cfg.max_radius_px)
        ok = np.isfinite(r) & (r >= r_lo) & (r <= r_hi)
        if not ok.any():
            return None
        centre, r = centre[ok], r[ok]
        tol = np.maximum(cfg.outline_tol_px, cfg.outline_tol_ratio * r)
        dvec = pts[None, :, :] - centre[:, None, :]
        dist = np.linalg.norm(dvec, axis=2)
        outward = np.einsum("mnk,nk->mn", dvec, nrm) > 0
        inl = (np.abs(dist - r[:, None]) <= tol[:, None]) & outward
        count = inl.sum(axis=1)
        b = int(np.argmax(count))
        if count[b] < 3:
            return None
        return centre[b], float(r[b]), inl[b]

    def _apple(self, mask_xy: NDArrayF, mask_z: NDArrayF | None, inliers: NDArrayF, centre: NDArrayF, r_px: float,
               arc: float, fill: float, camera: CameraModel, sat: NDArrayF, shape: tuple[int, int]) -> Apple | None:
        cfg = self.config
        axis, alpha, z_med, distance, diameter = _size(camera, inliers, centre, r_px, mask_xy, mask_z)
        xs, ys = mask_xy[:, 0].astype(np.int64), mask_xy[:, 1].astype(np.int64)
        mask = np.zeros(shape, bool)
        mask[ys, xs] = True
        box = np.array([xs.min(), ys.min(), max(xs.max(), xs.min() + 1), max(ys.max(), ys.min() + 1)], dtype=np.float64)
        purity = float(np.clip(0.5 + (np.mean(sat[ys, xs]) - cfg.min_saturation) / max(1.0 - cfg.min_saturation, 1e-6),
                               0.0, 1.0))
        score = float(np.clip(max(arc, 0.2) * math.sqrt(fill) * purity, 0.0, 1.0))
        fit = AppleFit(centre_px=np.asarray(centre, dtype=np.float64), radius_px=float(r_px), half_angle_rad=float(alpha),
                       direction=np.asarray(axis, dtype=np.float64), depth_m=z_med, distance_m=distance,
                       diameter_m=diameter, arc=float(arc), fill=fill)
        attrs = {k: float(v) for k, v in (("diameter_m", diameter), ("depth_m", z_med), ("distance_m", distance))
                 if np.isfinite(v)}
        return Apple(Detection(box, score=score, label=cfg.label, mask=mask, attrs=attrs), fit)

    def _accept(self, fit: AppleFit, with_depth: bool, fragment: bool) -> bool:
        cfg = self.config
        if not (with_depth and np.isfinite(fit.diameter_m)):
            return True
        lo, hi = cfg.diameter_range_m
        zlo, zhi = cfg.depth_range_m
        if not zlo <= fit.depth_m <= zhi or fit.diameter_m > hi:
            return False
        return fragment or fit.diameter_m >= lo


def fit_apple(mask: NDArrayB, depth_m: npt.ArrayLike | None, camera: CameraModel,
              config: AppleDetectorConfig | None = None) -> AppleFit | None:
    """Fit the fruit circle to one fruit's pixel ``mask`` (H,W bool) and size it from ``depth_m``
    (H,W metres, 0 = invalid, or None): sizes the masks of external detections (YOLO, Mask R-CNN).

    The silhouette is the mask's outline where the outside is farther or invalid (occluders are
    left out); the circle is the RANSAC circle of those points, or the mask's enclosing circle when
    they span no arc. None when the mask has fewer than 3 pixels.
    """
    cfg = config or AppleDetectorConfig()
    m = np.asarray(mask, dtype=bool)
    if m.ndim != 2 or (m.shape[1], m.shape[0]) != (camera.width, camera.height):
        raise DatasetError(f"apples: mask must be (H,W) = {(camera.height, camera.width)}, got {m.shape}")
    depth = None
    if depth_m is not None:
        d = np.asarray(depth_m, dtype=np.float64)
        if d.shape != m.shape:
            raise DatasetError(f"apples: depth must be (H,W) = {m.shape} like the mask, got {d.shape}")
        depth = np.where(np.isfinite(d) & (d > 0), d, 0.0)
    ys, xs = np.nonzero(m)
    if len(xs) < 3:
        return None
    det = AppleDetector(cfg)
    labels = m.astype(np.int64)
    outline = _silhouette(labels, m, depth, cfg.occluder_margin_m)
    pix = np.column_stack([xs, ys]).astype(np.float64)
    pz = depth[ys, xs] if depth is not None else None
    f = math.sqrt(camera.fx * camera.fy)
    best = None
    if len(outline.xy) >= 3:
        best = det._ransac(outline.xy, outline.normal, outline.z if depth is not None else None, f,
                           np.random.default_rng(cfg.seed))
    if best is not None:
        c, r = _kasa(outline.xy[best[2]])
        inliers = outline.xy[best[2]]
        arc = min(1.0, len(inliers) / max(8.0 * r, 1e-9))
    else:
        (cx, cy), r0 = cv2.minEnclosingCircle(pix.astype(np.float32))
        c, r, inliers, arc = np.array([cx, cy]), float(r0) + 0.5, np.zeros((0, 2)), 0.0
    axis, alpha, z_med, distance, diameter = _size(camera, inliers, c, r, pix, pz)
    fill = float(min(1.0, len(xs) / max(math.pi * r * r, 1e-9)))
    return AppleFit(np.asarray(c, dtype=np.float64), float(r), float(alpha), np.asarray(axis, dtype=np.float64), z_med,
                    distance, diameter, float(arc), fill)


def detect_apples(rgb: NDArrayU8, depth_m: npt.ArrayLike | None, camera: CameraModel,
                  config: AppleDetectorConfig | None = None) -> list[Detection]:
    """Apples in one RGB-D frame (``rgb`` (H,W,3) uint8, ``depth_m`` (H,W) metres or None): see
    :class:`AppleDetector`."""
    return AppleDetector(config).detect(rgb, depth_m, camera)
