"""Point-cloud quality enhancement (Vinymap's first stage), run on every frame or file cloud.

The steps, in the order they run (each switchable, each reporting the points it removed and its time):

1. ``invalid``: drop points with a non-finite coordinate, colour or normal, and points exactly at the
   origin (a depth camera's 'no return' written as 0).
2. ``crop``: keep a depth range (z of the optical frame), a frustum that leaves out a margin at the
   image border (where depth cameras are noisiest), and an optional axis-aligned box. The frustum is
   given as ranges of ``x/z`` and ``y/z`` (tangents), so it needs no camera model; :func:`crop_for_camera`
   makes them from one. Point-wise tests are done in numpy *before* voxelization: the result differs
   from crop-after-voxel only in the voxels cut by the crop border, whose centroids are then made of
   inside points only.
3. ``voxel``: one point per occupied voxel at the centroid of its points, colours and normals
   averaged (``open3d`` ``voxel_down_sample``).
4. ``radius``: remove points with fewer than ``min_neighbors`` other points within ``radius_m``.
5. ``cluster``: group points (DBSCAN-like, linkage distance ``eps_m``) and remove clusters of fewer than
   ``min_cluster_points`` points (small floating specks, fragments of the next row).
6. ``normals``: unit normals from the local covariance (eigenvector of the smallest eigenvalue),
   flipped toward the viewpoint (the camera origin for a camera-frame cloud); ball pivoting and
   texture mapping need them.

Steps 4-6 have two methods. ``open3d`` is the exact KD-tree algorithm (``remove_radius_outlier``,
``cluster_dbscan``, ``estimate_normals`` with a hybrid radius / max-nn search). ``grid`` (the default)
answers the same question on a hash grid of cells in about a fifth of the CPU time on a rendered
side frame (bench/enhance.py measures both), at the price of a cube-shaped neighbourhood:

* radius: a point's neighbours are the points in the 3x3x3 block of cells around its cell, the cells
  of edge ``0.537 radius_m`` so that the block has the volume of the ball (the same expected count on
  a uniform density; on a rendered frame both methods remove within a few % of the same points);
* cluster: clusters are the 26-connected components of occupied cells of edge ``eps_m``. Two points
  closer than ``eps_m`` always lie in the same or adjacent cells, so a grid cluster is a union of
  single-linkage ``eps_m`` clusters: the grid never removes a point that single linkage keeps;
* normals: the covariance of the points in that same block around the point's cell (points in one
  cell share a normal; ``max_nn`` is not used).

The defaults are for the 640x480 RGB-D side camera (f = 385 px) that sees a leaf wall at about 1 m
(docs/mapping.md, "Enhancement", says why each value). A cloud from a file (world or sensor frame)
takes :meth:`EnhanceConfig.file_cloud`: the same steps without the camera crop.
"""

from __future__ import annotations

import dataclasses
import logging
import time
import typing
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Literal, get_args

import numpy as np
import numpy.typing as npt

from mapping.cloud import Cloud
from slam.camera import CameraModel
from slam.dataconf import from_dict, to_dict
from slam.errors import ConfigError
from slam.o3d import open3d

logger = logging.getLogger(__name__)
NDArrayF = npt.NDArray[np.float64]
NDArrayI = npt.NDArray[np.int64]
NDArrayB = npt.NDArray[np.bool_]

STEPS = ("invalid", "crop", "voxel", "radius", "cluster", "normals")
"""The steps in the order they run; the keys of :class:`EnhanceReport`'s dicts."""

# The default frustum: the 640x480 side camera of eval.row_capture (fx = fy = 385 px, principal point
# (319.5, 239.5)) with a 4 % border cut on every side: crop_for_camera(side camera, 0.04) gives
# x/z = +-294.4/385 and y/z = +-220.8/385.
_SIDE_X_OVER_Z = 294.4 / 385.0
_SIDE_Y_OVER_Z = 220.8 / 385.0
# Grid methods of radius and normals: cells of this many radii, so that the 3x3x3 block of cells has
# the volume of the ball ((3 c)^3 = 4/3 pi r^3): the same expected count on a uniform density.
_BALL_CELL = float((4.0 * np.pi / 3.0) ** (1.0 / 3.0) / 3.0)


def _positive(step: str, name: str, value: float, unit: str) -> None:
    if not (np.isfinite(value) and value > 0):
        raise ConfigError(f"{step}.{name} must be > 0 {unit}, got {value!r}".replace("  ", " "))


def _choice(step: str, name: str, value: object, cls: type[Any]) -> None:
    allowed = get_args(typing.get_type_hints(cls)[name])
    if value not in allowed:
        raise ConfigError(f"{step}.{name} must be one of {'|'.join(map(str, allowed))}, got {value!r}")


def _range(step: str, name: str, value: tuple[float, ...] | None, n: int) -> None:
    if value is None:
        return
    if len(value) != n or not all(np.isfinite(v) for v in value):
        raise ConfigError(f"{step}.{name} must be {n} finite numbers, got {value!r}")


@dataclass(frozen=True)
class InvalidConfig:
    """Drop points that carry no measurement."""

    enabled: bool = True
    """Run this step."""
    drop_origin: bool = True
    """Also drop points exactly at (0, 0, 0) m (a depth camera's 'no return' back-projected)."""


@dataclass(frozen=True)
class CropConfig:
    """Keep points inside a depth range, a frustum and a box, all in the cloud's own frame."""

    enabled: bool = True
    """Run this step."""
    depth_min_m: float | None = 0.2
    """Smallest z kept, metres (the optical axis of a camera-frame cloud); None: no lower bound."""
    depth_max_m: float | None = 3.0
    """Largest z kept, metres; None: no upper bound."""
    x_over_z: tuple[float, float] | None = (-_SIDE_X_OVER_Z, _SIDE_X_OVER_Z)
    """Range of x/z kept (tangent, unitless): the image columns kept; None: no frustum crop in x."""
    y_over_z: tuple[float, float] | None = (-_SIDE_Y_OVER_Z, _SIDE_Y_OVER_Z)
    """Range of y/z kept (tangent, unitless): the image rows kept; None: no frustum crop in y."""
    box_min_m: tuple[float, float, float] | None = None
    """Lower corner (x, y, z) of an axis-aligned box kept, metres; None: no box."""
    box_max_m: tuple[float, float, float] | None = None
    """Upper corner (x, y, z) of the box, metres; given together with ``box_min_m``."""

    def __post_init__(self) -> None:
        for name in ("depth_min_m", "depth_max_m"):
            v = getattr(self, name)
            if v is not None and not np.isfinite(v):
                raise ConfigError(f"crop.{name} must be a finite number of metres or null, got {v!r}")
        if self.depth_min_m is not None and self.depth_max_m is not None and not self.depth_min_m < self.depth_max_m:
            raise ConfigError(f"crop.depth_min_m must be < crop.depth_max_m, got {self.depth_min_m} and {self.depth_max_m}")
        for name in ("x_over_z", "y_over_z"):
            v = getattr(self, name)
            _range("crop", name, v, 2)
            if v is not None and not v[0] < v[1]:
                raise ConfigError(f"crop.{name} must be (low, high) with low < high, got {v!r}")
        _range("crop", "box_min_m", self.box_min_m, 3)
        _range("crop", "box_max_m", self.box_max_m, 3)
        if (self.box_min_m is None) != (self.box_max_m is None):
            raise ConfigError("crop.box_min_m and crop.box_max_m must be given together (or both null)")
        if self.box_min_m is not None and self.box_max_m is not None:
            if not all(a < b for a, b in zip(self.box_min_m, self.box_max_m)):
                raise ConfigError(f"crop.box_min_m must be below crop.box_max_m on every axis, got "
                                  f"{self.box_min_m} and {self.box_max_m}")

    @staticmethod
    def none() -> CropConfig:
        """A crop that keeps everything (no depth range, no frustum, no box): for world-frame clouds."""
        return CropConfig(depth_min_m=None, depth_max_m=None, x_over_z=None, y_over_z=None)


@dataclass(frozen=True)
class VoxelConfig:
    """Voxel-grid downsampling."""

    enabled: bool = True
    """Run this step."""
    size_m: float = 0.01
    """Voxel edge, metres."""

    def __post_init__(self) -> None:
        _positive("voxel", "size_m", self.size_m, "m")


@dataclass(frozen=True)
class RadiusConfig:
    """Radius outlier removal."""

    enabled: bool = True
    """Run this step."""
    radius_m: float = 0.03
    """Neighbourhood radius, metres."""
    min_neighbors: int = 6
    """Fewest other points within ``radius_m`` for a point to be kept."""
    method: Literal["grid", "open3d"] = "grid"
    """grid (hash-grid block of the ball's volume, fast) | open3d (exact ball, KD-tree)."""

    def __post_init__(self) -> None:
        _positive("radius", "radius_m", self.radius_m, "m")
        if not self.min_neighbors >= 1:
            raise ConfigError(f"radius.min_neighbors must be >= 1, got {self.min_neighbors!r}")
        _choice("radius", "method", self.method, RadiusConfig)


@dataclass(frozen=True)
class ClusterConfig:
    """Clustering and removal of small clusters."""

    enabled: bool = True
    """Run this step."""
    eps_m: float = 0.05
    """Linkage distance, metres (DBSCAN's eps; the grid's cell edge)."""
    min_points: int = 10
    """DBSCAN core-point threshold, points within eps_m (method open3d only; its noise is removed)."""
    min_cluster_points: int = 40
    """Clusters with fewer points than this are removed."""
    method: Literal["grid", "open3d"] = "grid"
    """grid (26-connected occupied cells of edge eps_m, fast) | open3d (cluster_dbscan, exact)."""

    def __post_init__(self) -> None:
        _positive("cluster", "eps_m", self.eps_m, "m")
        if not self.min_points >= 1:
            raise ConfigError(f"cluster.min_points must be >= 1, got {self.min_points!r}")
        if not self.min_cluster_points >= 1:
            raise ConfigError(f"cluster.min_cluster_points must be >= 1, got {self.min_cluster_points!r}")
        _choice("cluster", "method", self.method, ClusterConfig)


@dataclass(frozen=True)
class NormalsConfig:
    """Normal estimation from the local covariance, oriented toward the viewpoint."""

    enabled: bool = True
    """Run this step."""
    radius_m: float = 0.03
    """Neighbourhood radius, metres."""
    max_nn: int = 30
    """Most neighbours used (method open3d only)."""
    method: Literal["grid", "open3d"] = "grid"
    """grid (hash-grid block covariance, fast) | open3d (estimate_normals, hybrid radius / max_nn)."""
    orient: Literal["viewpoint", "none"] = "viewpoint"
    """viewpoint: flip each normal to face the viewpoint | none: the sign the estimator gives."""

    def __post_init__(self) -> None:
        _positive("normals", "radius_m", self.radius_m, "m")
        if not self.max_nn >= 3:
            raise ConfigError(f"normals.max_nn must be >= 3, got {self.max_nn!r}")
        _choice("normals", "method", self.method, NormalsConfig)
        _choice("normals", "orient", self.orient, NormalsConfig)


@dataclass(frozen=True)
class EnhanceConfig:
    """Every step of :func:`enhance`; the defaults are for a camera-frame RGB-D side frame."""

    invalid: InvalidConfig = field(default_factory=InvalidConfig)
    """Drop non-finite / zero points."""
    crop: CropConfig = field(default_factory=CropConfig)
    """Depth range, frustum margin and box (camera frame by default)."""
    voxel: VoxelConfig = field(default_factory=VoxelConfig)
    """Voxel downsampling."""
    radius: RadiusConfig = field(default_factory=RadiusConfig)
    """Radius outlier removal."""
    cluster: ClusterConfig = field(default_factory=ClusterConfig)
    """Small-cluster removal."""
    normals: NormalsConfig = field(default_factory=NormalsConfig)
    """Normal estimation."""

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            want = typing.get_type_hints(EnhanceConfig)[f.name]
            if not isinstance(getattr(self, f.name), want):
                raise ConfigError(f"{f.name} must be a {want.__name__}, got {type(getattr(self, f.name)).__name__}")

    @staticmethod
    def file_cloud(**steps: Any) -> EnhanceConfig:
        """The defaults for a cloud read from a file (world / sensor frame): no camera crop.

        ``steps`` replace whole steps, e.g. ``file_cloud(voxel=VoxelConfig(size_m=0.02))``."""
        return EnhanceConfig(**{"crop": CropConfig.none(), **steps})


def crop_for_camera(camera: CameraModel, border_fraction: float = 0.04, depth_min_m: float | None = 0.2,
                    depth_max_m: float | None = 3.0) -> CropConfig:
    """A crop that keeps the pixels of ``camera`` more than ``border_fraction`` of the image width
    (columns) and height (rows) away from the border, and depths in ``[depth_min_m, depth_max_m]``."""
    if not 0 <= border_fraction < 0.5:
        raise ConfigError(f"crop: border_fraction must be in [0, 0.5), got {border_fraction!r}")
    bu, bv = border_fraction * camera.width, border_fraction * camera.height
    # pixel centres are integers: the image spans [-0.5, width - 0.5]
    u0, u1 = bu - 0.5, camera.width - bu - 0.5
    v0, v1 = bv - 0.5, camera.height - bv - 0.5
    return CropConfig(depth_min_m=depth_min_m, depth_max_m=depth_max_m,
                      x_over_z=((u0 - camera.cx) / camera.fx, (u1 - camera.cx) / camera.fx),
                      y_over_z=((v0 - camera.cy) / camera.fy, (v1 - camera.cy) / camera.fy))


# --------------------------------------------------------------------------------------------------
# config from / to plain dicts (YAML, JSON)
# --------------------------------------------------------------------------------------------------
def enhance_config_from_dict(doc: dict[str, Any], where: str = "enhance") -> EnhanceConfig:
    """An :class:`EnhanceConfig` from a YAML / JSON mapping; every key optional.

    ``preset: camera`` (default) starts from :class:`EnhanceConfig` (camera-frame RGB-D frame),
    ``preset: file`` from :meth:`EnhanceConfig.file_cloud`; the step mappings (``invalid``, ``crop``,
    ``voxel``, ``radius``, ``cluster``, ``normals``) override single fields. Unknown keys, wrong
    types and invalid values raise ConfigError naming the field (``enhance.radius.radius_m ...``)."""
    if not isinstance(doc, dict):
        raise ConfigError(f"{where} must be a mapping, got {doc!r}")
    d = dict(doc)
    preset = d.pop("preset", "camera")
    if preset not in ("camera", "file"):
        raise ConfigError(f"{where}.preset must be one of camera|file, got {preset!r}")
    base = EnhanceConfig() if preset == "camera" else EnhanceConfig.file_cloud()
    return from_dict(EnhanceConfig, d, where, base=base)


def enhance_config_to_dict(cfg: EnhanceConfig) -> dict[str, Any]:
    """The resolved config as a plain mapping (every field; tuples as lists), to save beside outputs."""
    result: dict[str, Any] = to_dict(cfg)
    return result


# --------------------------------------------------------------------------------------------------
# the report
# --------------------------------------------------------------------------------------------------
@dataclass
class EnhanceReport:
    """Points in and out of :func:`enhance`, and per step the points removed and the seconds taken."""

    n_in: int
    n_out: int
    removed: dict[str, int]
    """Points removed per step (keys :data:`STEPS`; for ``voxel`` the points merged away, points in
    minus voxels out; 0 for a disabled step and for ``normals``)."""
    seconds: dict[str, float]
    """Wall time per step, seconds (0 for a disabled step)."""

    def as_dict(self) -> dict[str, Any]:
        """A JSON-able dict: ``n_in``, ``n_out``, ``removed``, ``seconds``, ``total_s``."""
        return {"n_in": self.n_in, "n_out": self.n_out, "removed": dict(self.removed),
                "seconds": dict(self.seconds), "total_s": float(sum(self.seconds.values()))}


# --------------------------------------------------------------------------------------------------
# the hash grid shared by the grid methods
# --------------------------------------------------------------------------------------------------
@dataclass
class _Grid:
    """Occupied cells of edge ``cell_m``: ``cell_of`` (N,) the cell of each point and ``block`` the
    (M,M) sparse 0/1 matrix of the 3x3x3 block around each cell (itself included).

    A grid stays valid for any subset of its points (select ``cell_of`` with them): a cell left empty
    just counts zero points, so the radius step's grid serves the normals step too."""

    cell_m: float
    cell_of: NDArrayI
    block: Any
    """scipy.sparse.csr_matrix (M,M)."""

    @property
    def n_cells(self) -> int:
        return int(self.block.shape[0])

    def select(self, index: npt.NDArray[Any]) -> _Grid:
        return _Grid(self.cell_m, self.cell_of[index], self.block)

    def block_sum(self, per_cell: NDArrayF) -> NDArrayF:
        """Sum of ``per_cell`` (M,) or (M,K) over each cell's 3x3x3 block (a sparse product)."""
        return np.asarray(self.block @ per_cell)

    def point_counts(self) -> NDArrayF:
        """Points per cell, (M,) float."""
        return np.bincount(self.cell_of, minlength=self.n_cells).astype(np.float64)


def _grid(points: NDArrayF, cell_m: float) -> _Grid:
    from scipy.sparse import csr_matrix

    ijk = np.floor(points / cell_m).astype(np.int64)
    ijk -= ijk.min(axis=0) - 1  # a free layer on every side: neighbour keys never wrap to another row
    dims = ijk.max(axis=0) + 2
    key = (ijk[:, 0] * dims[1] + ijk[:, 1]) * dims[2] + ijk[:, 2]
    cells, cell_of = np.unique(key, return_inverse=True)
    m = len(cells)
    # column 13 is the cell itself; the block is symmetric, so search the 13 offsets after it and
    # fill the mirrored column (26 - j) of every cell found. Offsets ascend, so each row's columns do.
    neighbors = np.full((m, 27), -1, dtype=np.int64)
    neighbors[:, 13] = np.arange(m)
    offsets = [(dx * dims[1] + dy) * dims[2] + dz for dx in (-1, 0, 1) for dy in (-1, 0, 1) for dz in (-1, 0, 1)]
    cells_ext = np.append(cells, -1)
    for j in range(14, 27):
        want = cells + offsets[j]  # sorted, as cells: a cache-friendly search
        pos = np.searchsorted(cells, want)
        found = np.flatnonzero(cells_ext[pos] == want)
        neighbors[found, j] = pos[found]
        neighbors[pos[found], 26 - j] = found
    ok = neighbors >= 0
    indptr = np.concatenate([[0], np.cumsum(ok.sum(axis=1))])
    block = csr_matrix((np.ones(int(indptr[-1])), neighbors[ok], indptr), shape=(m, m))
    return _Grid(cell_m, cell_of.reshape(-1).astype(np.int64), block)


# --------------------------------------------------------------------------------------------------
# the steps
# --------------------------------------------------------------------------------------------------
@dataclass
class _Work:
    """The cloud between steps, with a pending keep mask (invalid and crop only mask; one copy after
    both) and the fine grid of the radius step (reused by the normals step when the cell fits)."""

    cloud: Cloud
    keep: NDArrayB | None = None
    grid: _Grid | None = None

    def __len__(self) -> int:
        return len(self.cloud) if self.keep is None else int(self.keep.sum())

    def mask(self, keep: NDArrayB) -> None:
        self.keep = keep if self.keep is None else self.keep & keep

    def apply(self) -> None:
        """Materialize the pending mask."""
        if self.keep is not None:
            if not self.keep.all():
                self.cloud = self.cloud.select(self.keep)
            self.keep = None

    def select(self, keep: npt.NDArray[Any]) -> None:
        if keep.dtype == bool and keep.all():
            return
        self.cloud = self.cloud.select(keep)
        if self.grid is not None:
            self.grid = self.grid.select(keep)


def _finite_rows(a: NDArrayF) -> NDArrayB:
    # column by column: a reduction along the short axis of an (N,3) array is ~5x slower
    return np.asarray(np.isfinite(a[:, 0]) & np.isfinite(a[:, 1]) & np.isfinite(a[:, 2]))


def _invalid(w: _Work, cfg: InvalidConfig) -> None:
    c = w.cloud
    keep = _finite_rows(c.points)
    if c.colors is not None:
        keep &= _finite_rows(c.colors)
    if c.normals is not None:
        keep &= _finite_rows(c.normals)
    if cfg.drop_origin:
        p = c.points
        keep &= (p[:, 0] != 0.0) | (p[:, 1] != 0.0) | (p[:, 2] != 0.0)
    w.mask(keep)


def _crop(w: _Work, cfg: CropConfig) -> None:
    p = w.cloud.points
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    keep = np.ones(len(p), dtype=bool)
    if cfg.depth_min_m is not None:
        keep &= z >= cfg.depth_min_m
    if cfg.depth_max_m is not None:
        keep &= z <= cfg.depth_max_m
    # x/z in [a, b] tested as a z <= x <= b z (no division), only in front of the camera (z > 0)
    if cfg.x_over_z is not None:
        keep &= (z > 0) & (x >= cfg.x_over_z[0] * z) & (x <= cfg.x_over_z[1] * z)
    if cfg.y_over_z is not None:
        keep &= (z > 0) & (y >= cfg.y_over_z[0] * z) & (y <= cfg.y_over_z[1] * z)
    if cfg.box_min_m is not None and cfg.box_max_m is not None:
        keep &= ((p >= np.asarray(cfg.box_min_m)) & (p <= np.asarray(cfg.box_max_m))).all(axis=1)
    w.mask(keep)


def _voxel(w: _Work, cfg: VoxelConfig) -> None:
    out = Cloud.from_o3d(w.cloud.to_o3d().voxel_down_sample(cfg.size_m))
    if out.normals is not None:  # averaged normals are shorter than 1
        norm = np.linalg.norm(out.normals, axis=1, keepdims=True)
        out.normals = np.divide(out.normals, norm, out=np.zeros_like(out.normals), where=norm > 0)
    w.cloud, w.grid = out, None


def _radius(w: _Work, cfg: RadiusConfig) -> None:
    if cfg.method == "open3d":
        # open3d counts the point itself among the points within the radius
        _, index = w.cloud.to_o3d().remove_radius_outlier(nb_points=cfg.min_neighbors + 1, radius=cfg.radius_m)
        w.select(np.asarray(index, dtype=np.int64))
        return
    w.grid = _grid(w.cloud.points, _BALL_CELL * cfg.radius_m)
    in_block = w.grid.block_sum(w.grid.point_counts())
    w.select(in_block[w.grid.cell_of] - 1 >= cfg.min_neighbors)


def _cluster(w: _Work, cfg: ClusterConfig) -> None:
    if cfg.method == "open3d":
        labels = np.asarray(w.cloud.to_o3d().cluster_dbscan(eps=cfg.eps_m, min_points=cfg.min_points), dtype=np.int64)
    else:
        from scipy.sparse.csgraph import connected_components

        grid = _grid(w.cloud.points, cfg.eps_m)
        _, cell_label = connected_components(grid.block, directed=False)
        labels = cell_label.astype(np.int64)[grid.cell_of]
    keep = labels >= 0  # open3d's DBSCAN noise is -1
    if keep.any():
        sizes = np.bincount(labels[keep])
        keep[keep] = sizes[labels[keep]] >= cfg.min_cluster_points
    w.select(keep)


def _smallest_eigenvectors(cov: NDArrayF) -> NDArrayF:
    """Unit eigenvectors (M,3) of the smallest eigenvalue of symmetric positive semi-definite 3x3
    matrices (M,3,3).

    Closed form (eigenvalues from the trigonometric solution of the characteristic cubic, O. K. Smith,
    CACM 4(4) 1961; the eigenvector as the longest cross product of two rows of ``A - l I``), about
    twice as fast as a batched ``numpy.linalg.eigh``; matrices where that cross product is ill-conditioned
    (a repeated smallest eigenvalue: no points, a line) go to ``eigh``."""
    a = cov
    q = (a[:, 0, 0] + a[:, 1, 1] + a[:, 2, 2]) / 3.0
    off = a[:, 0, 1] ** 2 + a[:, 0, 2] ** 2 + a[:, 1, 2] ** 2
    d0, d1, d2 = a[:, 0, 0] - q, a[:, 1, 1] - q, a[:, 2, 2] - q
    p = np.sqrt((d0 * d0 + d1 * d1 + d2 * d2 + 2.0 * off) / 6.0)
    ps = np.where(p > 0, p, 1.0)
    b00, b11, b22 = d0 / ps, d1 / ps, d2 / ps
    b01, b02, b12 = a[:, 0, 1] / ps, a[:, 0, 2] / ps, a[:, 1, 2] / ps
    det_b = b00 * (b11 * b22 - b12 * b12) - b01 * (b01 * b22 - b12 * b02) + b02 * (b01 * b12 - b11 * b02)
    phi = np.arccos(np.clip(det_b / 2.0, -1.0, 1.0)) / 3.0
    lam = q + 2.0 * p * np.cos(phi + 2.0 * np.pi / 3.0)  # the smallest of the three
    r0 = np.column_stack([a[:, 0, 0] - lam, a[:, 0, 1], a[:, 0, 2]])
    r1 = np.column_stack([a[:, 0, 1], a[:, 1, 1] - lam, a[:, 1, 2]])
    r2 = np.column_stack([a[:, 0, 2], a[:, 1, 2], a[:, 2, 2] - lam])
    cands = np.stack([np.cross(r0, r1), np.cross(r0, r2), np.cross(r1, r2)], axis=1)  # (M,3,3)
    norms = np.einsum("mij,mij->mi", cands, cands)
    best = np.argmax(norms, axis=1)
    rows = np.arange(len(a))
    vec = cands[rows, best]
    n2 = norms[rows, best]
    # ill-conditioned: the cross product is tiny against the matrix scale (p^2 squared)
    bad = ~(n2 > 1e-12 * np.maximum(p, 1e-300) ** 4)
    vec = vec / np.sqrt(np.where(bad, 1.0, n2))[:, None]
    if np.any(bad):
        vec[bad] = np.linalg.eigh(a[bad])[1][:, :, 0]
    return np.asarray(vec)


def _normals(w: _Work, cfg: NormalsConfig, viewpoint: NDArrayF) -> None:
    p = w.cloud.points
    if cfg.method == "open3d":
        o3d = open3d()
        pc = w.cloud.to_o3d()
        pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=cfg.radius_m, max_nn=cfg.max_nn))
        normals = np.asarray(pc.normals, dtype=np.float64).copy()
    else:
        cell = _BALL_CELL * cfg.radius_m
        grid = w.grid if w.grid is not None and w.grid.cell_m == cell else _grid(p, cell)
        m = grid.n_cells
        q = p - p.mean(axis=0)  # centred: the second moments of a far-away cloud keep their digits
        pairs = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))
        cols = [np.ones(len(p)), q[:, 0], q[:, 1], q[:, 2]] + [q[:, a] * q[:, b] for a, b in pairs]
        per_cell = np.column_stack([np.bincount(grid.cell_of, v, minlength=m) for v in cols]).astype(np.float64)
        block = grid.block_sum(per_cell)
        n = np.maximum(block[:, 0], 1.0)
        mean = block[:, 1:4] / n[:, None]
        cov = np.empty((m, 3, 3))
        for k, (a, b) in enumerate(pairs):
            cov[:, a, b] = cov[:, b, a] = block[:, 4 + k] / n - mean[:, a] * mean[:, b]
        normals = _smallest_eigenvectors(cov)[grid.cell_of]
        # fewer than 3 points in the block: no plane; take the view ray (open3d leaves such normals unset)
        few = (block[:, 0] < 3)[grid.cell_of]
        if np.any(few):
            ray = viewpoint - p[few]
            normals[few] = ray / np.maximum(np.linalg.norm(ray, axis=1, keepdims=True), 1e-12)
    if cfg.orient == "viewpoint":
        flip = np.einsum("ij,ij->i", normals, viewpoint - p) < 0
        normals[flip] *= -1.0
    w.cloud = Cloud(p, w.cloud.colors, normals)


# --------------------------------------------------------------------------------------------------
# the pipeline
# --------------------------------------------------------------------------------------------------
def enhance(cloud: Cloud, config: EnhanceConfig | None = None,
            viewpoint: npt.ArrayLike | None = None) -> tuple[Cloud, EnhanceReport]:
    """Run the enhancement steps of ``config`` (default :class:`EnhanceConfig`) on ``cloud``.

    ``cloud``: points (N,3) metres, in the camera's optical frame for an RGB-D frame (the crop's
    depth range and frustum apply there) or in any frame for a file cloud with
    :meth:`EnhanceConfig.file_cloud`. ``viewpoint`` (3,) metres, in the cloud's frame, is where the
    normals are turned to (default: the origin, the camera centre of a camera-frame cloud).
    Returns the enhanced cloud (normals set when that step ran) and the per-step report; the input is
    not modified.
    """
    cfg = config or EnhanceConfig()
    vp = np.zeros(3) if viewpoint is None else np.asarray(viewpoint, dtype=np.float64).reshape(-1)
    if vp.shape != (3,) or not np.all(np.isfinite(vp)):
        raise ConfigError(f"enhance: viewpoint must be 3 finite numbers (metres), got {viewpoint!r}")
    if cloud.points.ndim != 2 or cloud.points.shape[1] != 3:
        raise ConfigError(f"enhance: points must be (N,3), got {cloud.points.shape}")
    steps: list[tuple[str, bool, Callable[[_Work], None]]] = [
        ("invalid", cfg.invalid.enabled, lambda w: _invalid(w, cfg.invalid)),
        ("crop", cfg.crop.enabled, lambda w: _crop(w, cfg.crop)),
        ("voxel", cfg.voxel.enabled, lambda w: _voxel(w, cfg.voxel)),
        ("radius", cfg.radius.enabled, lambda w: _radius(w, cfg.radius)),
        ("cluster", cfg.cluster.enabled, lambda w: _cluster(w, cfg.cluster)),
        ("normals", cfg.normals.enabled, lambda w: _normals(w, cfg.normals, vp)),
    ]
    masking = ("invalid", "crop")
    last_mask = max((k for k, (name, on, _) in enumerate(steps) if on and name in masking), default=-1)
    n_in = len(cloud)
    removed = dict.fromkeys(STEPS, 0)
    seconds = dict.fromkeys(STEPS, 0.0)
    w = _Work(cloud)
    for k, (name, enabled, run) in enumerate(steps):
        if not enabled or len(w) == 0:
            continue
        t0 = time.perf_counter()
        n0 = len(w)
        run(w)
        if k == last_mask:  # the masks of invalid and crop make one copy, after the last of them
            w.apply()
        seconds[name] = time.perf_counter() - t0
        removed[name] = n0 - len(w)
    w.apply()
    cur = w.cloud
    if cur is cloud:  # nothing ran or nothing changed: never hand back the caller's arrays
        cur = cloud.select(np.arange(len(cloud)))
    report = EnhanceReport(n_in, len(cur), removed, seconds)
    logger.debug("enhance: %d -> %d points (%s) in %.1f ms", n_in, len(cur),
                 ", ".join(f"{k} -{v}" for k, v in removed.items() if v), 1e3 * sum(seconds.values()))
    return cur, report
