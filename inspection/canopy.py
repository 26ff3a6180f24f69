"""Canopy density assessment (CDA): canopy separation, full-canopy estimation, gaps, and the CDI.

The canopy density index of the Vinymap paper (section III): ``CDI = 1 - |gc| / |fc|``, where
``fc`` are samples of the *full* canopy (the canopy with its holes closed) and ``gc`` the samples of
``fc`` that lie in a gap; 1 is a closed canopy. The steps:

1. **CanopySeparation** (:func:`separate_canopy`): leaf points by colour — hue in a green band,
   chroma and green chromaticity above thresholds — so the test depends on the ratios of the colour
   channels, not on brightness (sunny and overcast light, light and dark leaves pass alike; the
   published method kept only HSV value < 0.5, i.e. dark greens). Then the points of one wall: a
   height band above the ground and a slab around the dominant vertical plane (through a gap one sees
   the next row, which is green too).
2. **FullCanopyEstimation** (:func:`full_canopy`): the wall is a sheet seen from one side, so the
   canopy points are projected onto the wall plane (principal axes, vertical kept vertical) and the
   full canopy is their 2D alpha shape with a large alpha (default 0.6 m: larger than the widest
   gap's radius, else a wide gap is cut out of the envelope and counted as outside — the published
   3D alpha of 0.11 m saw no gap wider than about 20 cm). It is sampled on a square grid of the
   voxel size.
3. **CanopyGapExtraction** (:func:`extract_gaps`): a full-canopy sample is a gap core when no canopy
   point lies within ``gap_distance_m`` of it; the gap is the set of samples within the same
   distance of a core (a morphological opening of the empty area). Holes narrower than
   ``2 * gap_distance_m`` — the spacing between points on a leaf — do not count; a round gap keeps
   its full area instead of shrinking by the distance.
4. **CDI**: both sets are samples of the same grid (the same voxel size), so ``|gc| / |fc|`` is an
   area ratio: over the whole input, per batch (``batch_m`` of row) and per plant (given the plant
   positions along the row).

Everything here takes and returns arrays (:class:`mapping.cloud.Cloud`); files are the app's.
"""

from __future__ import annotations

import logging
import time
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt
from scipy.ndimage import distance_transform_edt
from scipy.spatial import Delaunay, QhullError

from mapping.cloud import Cloud
from slam.dataconf import from_dict
from slam.errors import ConfigError, FieldgraphError

logger = logging.getLogger(__name__)
NDArrayF = npt.NDArray[np.float64]
NDArrayB = npt.NDArray[np.bool_]
CANOPY_FORMAT = "fieldgraph.canopy/1"


class CanopyError(FieldgraphError):
    """The input holds no canopy the assessment can work on (no green points, no wall)."""


# --------------------------------------------------------------------------------------------------
# configuration
# --------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class SeparationConfig:
    """Which points are canopy: colour thresholds (sRGB in [0, 1]) and the wall's extent."""

    hue_deg: tuple[float, float] = (40.0, 185.0)
    """Hue band of leaves, degrees (red 0, green 120, blue 240): sunlit leaves turn yellow-green (40-60)
    and sky reflections on a leaf cyan (170-185). Chosen on 6 of the 12 labelled real vineyard images
    of bench/canopy_real.py and checked on the other 6."""
    min_chroma: float = 0.02
    """Minimum ``max(rgb) - min(rgb)``: below it a pixel is grey and its hue is noise."""
    min_green_chromaticity: float = 0.34
    """Minimum ``g / (r + g + b)`` (0.333 for grey): green must dominate, whatever the brightness."""
    min_height_m: float | None = 0.3
    """Drop points lower than this above the ground (grass, weeds), metres; None: keep all."""
    max_height_m: float | None = None
    """Drop points higher than this above the ground, metres; None: keep all."""
    slab_m: float | None = 1.0
    """Keep canopy points within this full width around the wall's plane (across the row), metres;
    None: keep all (a single wall, already cropped)."""


@dataclass(frozen=True)
class CanopyConfig:
    """The canopy density assessment. Lengths in metres."""

    separation: SeparationConfig = field(default_factory=SeparationConfig)
    """Canopy separation (colour, height, slab)."""
    voxel_m: float = 0.004
    """Cell size of the wall grid that samples both the full canopy and the gaps, metres (the same
    for both). Give the cloud at least this density on the leaves (fuse frames at <= 5 mm)."""
    alpha_m: float = 0.6
    """Alpha of the full-canopy alpha shape (circumradius bound of its triangles), metres: larger than
    the widest gap's radius, smaller than the distance between walls."""
    gap_distance_m: float = 0.01
    """Opening radius, metres: an empty cell farther than this from every canopy cell is a gap core,
    and the gap is the empty cells within it of a core: a hole counts when it is wider than about
    twice this (2 cm), the empty cells between points on a leaf do not."""
    batch_m: float = 1.0
    """Length of a batch along the row, metres."""
    up: tuple[float, float, float] = (0.0, 0.0, 1.0)
    """The up direction of the cloud's frame (world ENU: z)."""

    def __post_init__(self) -> None:
        for name in ("voxel_m", "alpha_m", "gap_distance_m", "batch_m"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"canopy: {name} must be > 0 m, got {getattr(self, name)}")
        if self.gap_distance_m < self.voxel_m:
            raise ConfigError(f"canopy: gap_distance_m ({self.gap_distance_m}) must be >= voxel_m ({self.voxel_m})")
        s = self.separation
        lo, hi = s.hue_deg
        if not 0 <= lo < hi <= 360:
            raise ConfigError(f"canopy.separation: hue_deg must be 0 <= lo < hi <= 360, got {s.hue_deg}")
        if not 0 <= s.min_chroma < 1 or not 0 <= s.min_green_chromaticity < 1:
            raise ConfigError("canopy.separation: min_chroma and min_green_chromaticity must be in [0, 1)")
        if s.slab_m is not None and not s.slab_m > 0:
            raise ConfigError(f"canopy.separation: slab_m must be > 0 m or null, got {s.slab_m}")
        if not np.linalg.norm(self.up) > 0:
            raise ConfigError("canopy: up must be a non-zero vector")


def canopy_config_from_dict(doc: dict[str, Any], where: str = "canopy") -> CanopyConfig:
    """A :class:`CanopyConfig` from a YAML/JSON mapping (unknown keys raise, naming the field)."""
    return from_dict(CanopyConfig, doc, where)


# --------------------------------------------------------------------------------------------------
# 1. canopy separation
# --------------------------------------------------------------------------------------------------
def green_mask(colors: NDArrayF, cfg: SeparationConfig | None = None) -> NDArrayB:
    """(N,) True where an sRGB colour (N,3 in [0, 1]) is leaf green (see :class:`SeparationConfig`)."""
    cfg = cfg or SeparationConfig()
    c = np.asarray(colors, dtype=np.float64)
    r, g, b = c[:, 0], c[:, 1], c[:, 2]
    mx, mn = c.max(axis=1), c.min(axis=1)
    chroma = mx - mn
    safe = np.where(chroma > 0, chroma, 1.0)
    # hue as in HSV, degrees
    h = np.where(mx == r, ((g - b) / safe) % 6.0, np.where(mx == g, (b - r) / safe + 2.0, (r - g) / safe + 4.0)) * 60.0
    total = np.maximum(r + g + b, 1e-9)
    lo, hi = cfg.hue_deg
    return np.asarray((chroma >= cfg.min_chroma) & (h >= lo) & (h <= hi) & (g / total >= cfg.min_green_chromaticity))


@dataclass
class WallFrame:
    """Orthonormal axes of a canopy wall: ``along`` the row, ``up`` (vertical in the wall), ``normal``
    across; ``origin`` a point on the wall's centre plane. 2D wall coordinates are (along, up)."""

    origin: NDArrayF
    along: NDArrayF
    up: NDArrayF
    normal: NDArrayF

    def to_wall(self, points: NDArrayF) -> NDArrayF:
        """(N,3) points -> (N,3) (along, up, across) coordinates."""
        d = np.asarray(points, dtype=np.float64) - self.origin
        return np.column_stack([d @ self.along, d @ self.up, d @ self.normal])

    def from_wall(self, abc: NDArrayF) -> NDArrayF:
        """(N,2) or (N,3) wall coordinates -> (N,3) points (across 0 when not given)."""
        w = np.asarray(abc, dtype=np.float64)
        c = w[:, 2] if w.shape[1] > 2 else 0.0
        return self.origin + np.outer(w[:, 0], self.along) + np.outer(w[:, 1], self.up) + np.outer(c, self.normal)

    def as_dict(self) -> dict[str, list[float]]:
        return {k: getattr(self, k).tolist() for k in ("origin", "along", "up", "normal")}


def fit_wall(points: NDArrayF, up: npt.ArrayLike = (0.0, 0.0, 1.0), along_hint: npt.ArrayLike | None = None,
             band_m: float = 0.25) -> WallFrame:
    """The wall plane of canopy points: vertical (contains ``up``), along ``along_hint`` (e.g. the
    robot's heading) or else the horizontal line with the most points within ``band_m`` (RANSAC on
    the points seen from above: another wall seen through the gaps, or a long headland, is not the
    principal direction), through the median across coordinate of the points near that line."""
    p = np.asarray(points, dtype=np.float64)
    u = np.asarray(up, dtype=np.float64)
    u = u / np.linalg.norm(u)
    # horizontal basis (e1, e2) perpendicular to up
    e1 = np.cross(u, [1.0, 0.0, 0.0] if abs(u[0]) < 0.9 else [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(u, e1)
    xy = np.column_stack([p @ e1, p @ e2])
    if along_hint is not None:
        h = np.asarray(along_hint, dtype=np.float64)
        d2 = np.array([h @ e1, h @ e2])
        if not np.linalg.norm(d2) > 1e-9:
            raise CanopyError("along_hint is vertical: cannot fit a wall")
        d2 /= np.linalg.norm(d2)
        n2 = np.array([-d2[1], d2[0]])
        c = xy @ n2
        hist, edges = np.histogram(c, bins=max(int(np.ptp(c) / (0.5 * band_m)), 1))
        k = int(np.argmax(hist))
        c0 = 0.5 * (edges[k] + edges[k + 1])
    else:
        rng = np.random.default_rng(0)
        sub = xy[rng.choice(len(xy), min(len(xy), 3000), replace=False)]
        best, d2, c0 = -1, np.array([1.0, 0.0]), 0.0
        for _ in range(300):
            i, j = rng.choice(len(sub), 2, replace=False)
            d = sub[j] - sub[i]
            if np.linalg.norm(d) < 4 * band_m:
                continue
            d = d / np.linalg.norm(d)
            n2_try = np.array([-d[1], d[0]])
            n_in = int(np.count_nonzero(np.abs((sub - sub[i]) @ n2_try) < band_m))
            if n_in > best:
                best, d2, c0 = n_in, d, float(sub[i] @ n2_try)
        n2 = np.array([-d2[1], d2[0]])
        if best < 0:  # all points within a few band widths: principal direction of what there is
            w, V = np.linalg.eigh(np.cov((xy - xy.mean(axis=0)).T))
            d2 = V[:, -1]
            n2 = np.array([-d2[1], d2[0]])
            c0 = float(np.median(xy @ n2))
    near = np.abs(xy @ n2 - c0) < band_m
    if near.sum() >= 3:
        # refine the direction on the points of the wall (principal axis of their horizontal spread)
        q = xy[near]
        w, V = np.linalg.eigh(np.cov((q - q.mean(axis=0)).T))
        if along_hint is None:
            d2 = V[:, -1] * np.sign(V[:, -1] @ d2 or 1.0)
            n2 = np.array([-d2[1], d2[0]])
        c0 = float(np.median(q @ n2))
    along = d2[0] * e1 + d2[1] * e2
    normal = n2[0] * e1 + n2[1] * e2
    centre = np.median(p[near] if near.any() else p, axis=0)
    origin = centre - (centre @ normal - c0) * normal  # on the wall's centre line
    return WallFrame(origin, along, u, normal)


def separate_canopy(cloud: Cloud, cfg: CanopyConfig | None = None, ground_z: float | None = None,
                    along_hint: npt.ArrayLike | None = None) -> tuple[NDArrayB, WallFrame, dict[str, int]]:
    """CanopySeparation: the mask of ``cloud``'s points that belong to the canopy wall, the wall's
    frame, and how many points each test removed. ``ground_z``: ground height (m, along ``up``) for
    the height band (None: the 2nd percentile of the points' height)."""
    cfg = cfg or CanopyConfig()
    s = cfg.separation
    if cloud.colors is None:
        raise CanopyError("canopy separation needs colours: the cloud has none")
    up = np.asarray(cfg.up, dtype=np.float64) / np.linalg.norm(cfg.up)
    removed: dict[str, int] = {}
    mask = green_mask(cloud.colors, s)
    removed["not_green"] = int(len(mask) - mask.sum())
    band = np.ones(len(mask), bool)
    if ground_z is not None:
        height = cloud.points @ up - float(ground_z)
        if s.min_height_m is not None:
            band &= height >= s.min_height_m
        if s.max_height_m is not None:
            band &= height <= s.max_height_m
    removed["height"] = int(np.count_nonzero(mask & ~band))
    mask &= band
    if mask.sum() < 10:
        raise CanopyError(f"only {int(mask.sum())} canopy points (of {len(mask)}): nothing green in the height band")
    wall = fit_wall(cloud.points[mask], up, along_hint)
    if s.slab_m is not None:
        # the densest slab across the row (the wall facing the camera), then the plane refitted in it
        across = wall.to_wall(cloud.points[mask])[:, 2]
        hist, edges = np.histogram(across, bins=max(int(np.ptp(across) / 0.05), 1))
        peak = 0.5 * (edges[np.argmax(hist)] + edges[np.argmax(hist) + 1])
        idx = np.flatnonzero(mask)
        inside = np.abs(across - peak) <= 0.5 * s.slab_m
        removed["slab"] = int(np.count_nonzero(~inside))
        mask[idx[~inside]] = False
        wall = fit_wall(cloud.points[mask], up, along_hint)
    return mask, wall, removed


# --------------------------------------------------------------------------------------------------
# 2. full canopy, 3. gaps
# --------------------------------------------------------------------------------------------------
@dataclass
class WallRaster:
    """The wall plane as a grid of ``step`` cells: which are canopy, full canopy, gap."""

    origin_ab: NDArrayF
    """(2,) wall coordinates of cell (0, 0)'s centre, metres."""
    step: float
    occupied: NDArrayB
    """(I,J) a canopy point falls in the cell."""
    full: NDArrayB
    """(I,J) the cell centre is inside the full canopy (the alpha shape)."""
    gap: NDArrayB
    """(I,J) the cell is a gap (inside the full canopy)."""
    n_triangles: int

    def centres(self, mask: NDArrayB) -> NDArrayF:
        """(K,2) wall coordinates of the centres of the cells in ``mask``."""
        ij = np.argwhere(mask)
        return self.origin_ab + ij * self.step


def _cells(ab: NDArrayF, origin: NDArrayF, step: float) -> npt.NDArray[np.int64]:
    return np.asarray(np.floor((ab - origin) / step + 0.5), dtype=np.int64)


def _coarse_points(ab: NDArrayF, step: float) -> NDArrayF:
    """One point per ``step`` cell (the mean of the cell's points)."""
    key = np.floor(ab / step).astype(np.int64)
    _, inv, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    out = np.zeros((len(counts), 2))
    np.add.at(out, inv.ravel(), ab)
    return out / counts[:, None]


def full_canopy(canopy_ab: NDArrayF, alpha_m: float, step_m: float, margin_cells: int = 2) -> WallRaster:
    """FullCanopyEstimation: a ``step_m`` grid over the canopy's wall coordinates ``canopy_ab``
    (N,2): the cells a canopy point falls in, and the cells inside the 2D alpha shape of the points
    (the triangles of their Delaunay triangulation with a circumradius below ``alpha_m``). The
    triangulation is built on the points thinned to one per ``alpha_m / 24`` cell (the alpha shape's
    own resolution) and filled into the grid."""
    import cv2

    ab = np.asarray(canopy_ab, dtype=np.float64)
    empty = np.zeros((0, 0), bool)
    if len(ab) == 0:
        return WallRaster(np.zeros(2), step_m, empty, empty.copy(), empty.copy(), 0)
    origin = np.floor(ab.min(axis=0) / step_m) * step_m - margin_cells * step_m
    ij = _cells(ab, origin, step_m)
    shape = (int(ij[:, 0].max()) + 1 + margin_cells, int(ij[:, 1].max()) + 1 + margin_cells)
    occupied = np.zeros(shape, bool)
    occupied[ij[:, 0], ij[:, 1]] = True
    raster = WallRaster(origin, step_m, occupied, np.zeros(shape, bool), np.zeros(shape, bool), 0)
    pts = _coarse_points(ab, max(step_m, alpha_m / 24.0))
    if len(pts) < 3:
        return raster
    try:
        tri = Delaunay(pts)
    except QhullError:
        return raster  # collinear / degenerate: no area
    P = pts[tri.simplices]  # (T,3,2)
    a = np.linalg.norm(P[:, 1] - P[:, 2], axis=1)
    b = np.linalg.norm(P[:, 0] - P[:, 2], axis=1)
    c = np.linalg.norm(P[:, 0] - P[:, 1], axis=1)
    area2 = np.abs((P[:, 1, 0] - P[:, 0, 0]) * (P[:, 2, 1] - P[:, 0, 1]) - (P[:, 2, 0] - P[:, 0, 0]) * (P[:, 1, 1] - P[:, 0, 1]))
    circum_r = a * b * c / np.maximum(2.0 * area2, 1e-18)
    keep = (circum_r < alpha_m) & (area2 > 0)
    raster.n_triangles = int(keep.sum())
    if not keep.any():
        return raster
    # fill the kept triangles into the grid: cv2 wants (x = column j, y = row i), 4 fractional bits
    frac = (P[keep] - origin) / step_m
    poly = np.round(frac[:, :, ::-1] * 16.0).astype(np.int32)
    img = np.zeros(shape, np.uint8)
    cv2.fillPoly(img, list(poly), 1, lineType=cv2.LINE_8, shift=4)
    full = img.astype(bool)
    # occupied cells just outside the filled triangles (the thinned points sit inside the extent)
    full |= occupied & _dilate_by(full, alpha_m / 24.0 + step_m, step_m)
    raster.full = full
    return raster


def _dilate_by(mask: NDArrayB, radius_m: float, step_m: float) -> NDArrayB:
    """Cells within ``radius_m`` (centre to centre) of a cell of ``mask``."""
    if not mask.any():
        return np.zeros_like(mask)
    return np.asarray(distance_transform_edt(~mask) * step_m <= radius_m + 1e-9)


def extract_gaps(raster: WallRaster, distance_m: float) -> NDArrayB:
    """CanopyGapExtraction: mark (and return) the gap cells of ``raster`` (see the module docstring):
    empty full-canopy cells farther than ``distance_m`` from every canopy cell are gap cores; the gap
    is the empty cells within ``distance_m`` of a core (a morphological opening of the empty area)."""
    empty = raster.full & ~raster.occupied
    if not empty.any():
        raster.gap = np.zeros_like(empty)
        return raster.gap
    far = distance_transform_edt(~raster.occupied) * raster.step > distance_m + 1e-9
    core = empty & far
    raster.gap = empty & _dilate_by(core, distance_m, raster.step)
    return raster.gap


# --------------------------------------------------------------------------------------------------
# 4. the index
# --------------------------------------------------------------------------------------------------
@dataclass
class CanopyStats:
    """CDI of one stretch of canopy: ``cdi = 1 - n_gap / n_full``; ``gap_fraction = n_gap / n_full``."""

    cdi: float
    gap_fraction: float
    n_canopy: int
    n_full: int
    n_gap: int

    @staticmethod
    def of(n_canopy: int, n_full: int, n_gap: int) -> CanopyStats:
        g = n_gap / n_full if n_full else float("nan")
        return CanopyStats(1.0 - g, g, int(n_canopy), int(n_full), int(n_gap))


@dataclass
class CanopyResult:
    """The assessment of one canopy wall."""

    total: CanopyStats
    batches: list[dict[str, Any]]
    """Equal stretches of about ``batch_m`` of row: ``along_m`` [from, to) in wall coordinates,
    ``centre_xyz`` (on the wall's centre line at height 0 of the wall frame), plus :class:`CanopyStats`."""
    plants: list[dict[str, Any]]
    """Per plant (when plant positions were given): ``plant``, ``xyz``, ``along_m``, plus :class:`CanopyStats`."""
    wall: WallFrame
    canopy_mask: NDArrayB
    """(N,) the input points that are canopy."""
    raster: WallRaster
    removed: dict[str, int]
    seconds: dict[str, float]
    config: CanopyConfig

    def full_points(self) -> NDArrayF:
        """(M,3) centres of the full-canopy cells on the wall plane, in the cloud's frame."""
        return self.wall.from_wall(self.raster.centres(self.raster.full))

    def gap_points(self) -> NDArrayF:
        """(G,3) centres of the gap cells on the wall plane, in the cloud's frame."""
        return self.wall.from_wall(self.raster.centres(self.raster.gap))

    def to_dict(self) -> dict[str, Any]:
        """One wall's entry of ``canopy.json`` (docs/canopy.md)."""
        return {**asdict(self.total), "batches": self.batches, "plants": self.plants, "wall": self.wall.as_dict(),
                "along_m": self.along_range(), "alpha_triangles": self.raster.n_triangles,
                "removed": self.removed, "seconds": self.seconds}

    def along_range(self) -> list[float]:
        a = self.raster.centres(self.raster.full)[:, 0]
        return [float(a.min()), float(a.max())] if len(a) else [0.0, 0.0]


def assess_canopy(cloud: Cloud, config: CanopyConfig | None = None, ground_z: float | None = None,
                  plants_xyz: NDArrayF | None = None, plant_ids: npt.ArrayLike | None = None,
                  along_hint: npt.ArrayLike | None = None) -> CanopyResult:
    """The CDI of a coloured cloud of one canopy wall (any frame with ``config.up`` up).

    ``plants_xyz`` (P,3): plant positions (the planting layout) for per-plant values; a cell belongs
    to the plant nearest along the row, within half the median spacing. Raises CanopyError when there
    is no canopy to assess."""
    cfg = config or CanopyConfig()
    t = {"start": time.perf_counter()}
    mask, wall, removed = separate_canopy(cloud, cfg, ground_z, along_hint)
    t["separate"] = time.perf_counter()
    ab = wall.to_wall(cloud.points[mask])[:, :2]
    raster = full_canopy(ab, cfg.alpha_m, cfg.voxel_m)
    t["full_canopy"] = time.perf_counter()
    if not raster.full.any():
        raise CanopyError(f"the {int(mask.sum())} canopy points span no area (alpha {cfg.alpha_m} m)")
    extract_gaps(raster, cfg.gap_distance_m)
    t["gaps"] = time.perf_counter()
    a_cells = raster.origin_ab[0] + np.arange(raster.full.shape[0]) * raster.step  # along coordinate per column i

    def stats(col: NDArrayB) -> dict[str, Any]:
        f, g, o = raster.full[col], raster.gap[col], raster.occupied[col] & raster.full[col]
        return asdict(CanopyStats.of(int(o.sum()), int(f.sum()), int(g.sum())))

    batches = []
    cols = np.flatnonzero(raster.full.any(axis=1))
    a0, a1 = float(a_cells[cols[0]]) - 0.5 * raster.step, float(a_cells[cols[-1]]) + 0.5 * raster.step
    n_batches = max(1, int(round((a1 - a0) / cfg.batch_m)))  # equal batches of about batch_m
    edges = np.linspace(a0, a1, n_batches + 1)
    for lo, hi in zip(edges[:-1], edges[1:]):
        col = (a_cells >= lo) & (a_cells < hi)
        if raster.full[col].any():
            mid = wall.from_wall(np.array([[0.5 * (lo + hi), 0.0]]))[0]
            batches.append({"along_m": [float(lo), float(hi)], "centre_xyz": [float(x) for x in mid], **stats(col)})
    plants: list[dict[str, Any]] = []
    if plants_xyz is not None and len(plants_xyz):
        pxyz = np.asarray(plants_xyz, dtype=np.float64)
        pa = wall.to_wall(pxyz)[:, 0]
        ids = np.arange(len(pa)) if plant_ids is None else np.asarray(plant_ids)
        order = np.argsort(pa)
        half = 0.5 * (float(np.median(np.diff(pa[order]))) if len(pa) > 1 else cfg.batch_m)
        for k in order:
            col = np.abs(a_cells - pa[k]) < half
            if raster.full[col].any():
                plants.append({"plant": int(ids[k]), "xyz": [float(x) for x in pxyz[k]], "along_m": float(pa[k]),
                               **stats(col)})
    everything = np.ones(len(a_cells), bool)
    total = CanopyStats(**stats(everything))
    keys = list(t)
    seconds = {k: t[k] - t[p] for p, k in zip(keys[:-1], keys[1:])}
    logger.info("canopy: %d full-canopy cells, %d gap: CDI %.3f", total.n_full, total.n_gap, total.cdi)
    return CanopyResult(total, batches, plants, wall, mask, raster, removed, seconds, cfg)
