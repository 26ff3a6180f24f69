"""Scan registration: tiered KISS-ICP against a voxel map, trajectory-seeded with an acceptance test.

Three methods share one tiered ICP (:func:`tiered_icp`): KISS-ICP's point-to-point ICP with a
Geman-McClure kernel (``kiss_icp.registration``) run against ``kiss_icp.mapping.VoxelHashMap`` maps
at a sequence of correspondence distances, coarse to fine (default 0.20 / 0.06 / 0.02 m). KISS-ICP
searches a point's nearest neighbour in the 27 voxels around it, so a correspondence distance ``d``
needs a map whose voxels are at least ``d`` wide: each tier has its own map (voxel = ``d``), all
fed with the same registered scans (:class:`TieredMap`). After the tiers, a few Gauss-Newton
iterations of point-to-plane ICP at the finest distance (``plane_iterations``, default 10; 0 turns
it off): KISS-ICP's point-to-point residual between two voxel samplings of the same leaves is biased
by the sampling, and on the rendered row its frame-to-map chain drifted 4.6 cm and 0.6 deg in 30
frames (7 m) where the polished chain drifted 5 mm (bench/register.py prints both).

- ``trajectory`` (ours, default): scan k starts at ``T_seed[k] = T_world_base(t_k) @ T_base_cam``
  from the optimized trajectory and is refined against the map built so far; the refinement is
  kept only if it passes the acceptance test, otherwise the seed is kept:

  1. fitness (fraction of scan points with a map point within ``gate_distance_m``) >= ``fitness_min``
     and the RMSE of those inliers <= ``rmse_max_m``. The distance is fixed and coarse (the middle
     tier's): the published gate measured the RMSE at the finest stage, where every correspondence is
     closer than the finest distance by construction, so the RMSE was always tiny and nothing was
     ever rejected.
  2. the correction (ICP pose vs seed) within ``max_correction_m`` and ``max_correction_deg``.
  3. degeneracy: the smallest eigenvalue of the (normalized) point-to-plane normal equations at the
     inliers, ``H = mean(J_i^T J_i)`` with ``J_i = [((p_i - c) x n_i) / L, n_i]`` (``c`` the inliers'
     centroid, ``L`` their RMS radius, so rotation and translation are both unitless; Zhang, Kaess &
     Singh, "On degeneracy of optimization-based state estimation problems", ICRA 2016). A planar
     patch of canopy has three zero eigenvalues (sliding in the plane, turning about its normal):
     ICP there follows noise, which is how the published frame-to-map chaining drifted up to 0.45 m
     and 41 deg on frames where the robot stood still. With ``degenerate="seed"`` (default) such a
     scan keeps its seed; with ``degenerate="project"`` the correction is kept along the
     well-conditioned eigen-directions only (Zhang et al.'s solution remapping) and the seed along
     the others.

- ``icp`` (the paper's): scans chained frame-to-map by ICP alone; the initial guess of scan k is the
  previous pose times the last relative motion (constant velocity); scan 0 sits at ``T_seed[0]``
  (or identity) so both methods share a frame, and scan 1 starts at the trajectory's first motion
  ``T_seed[0]^-1 T_seed[1]`` (zero motion without ``T_seed``: on a row that is self-similar along
  its length and a frame step longer than the coarsest distance, a chain started at zero velocity
  never starts moving, every scan lands on the first). Every result is kept (the published gate never
  fired); fitness / RMSE / degeneracy are still measured and reported.
  With ``seed_mode="relative"`` scan k starts instead at the previous final pose moved by the
  trajectory's own motion between the two scans (the trajectory as odometry prior, not as anchor).
- ``none``: the seeds as they are.

The fused map is every scan in its final pose, voxel-downsampled (colours and normals averaged).
Everything takes and returns arrays (:class:`mapping.cloud.Cloud`, ``(N,4,4)`` poses); files are the
app's.
"""

from __future__ import annotations

import logging
import time
import typing
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any, Literal

import numpy as np
import numpy.typing as npt
from scipy.spatial import cKDTree

from mapping.cloud import Cloud
from slam import se3
from slam.dataconf import from_dict
from slam.errors import ConfigError, DatasetError, FieldgraphError
from slam.o3d import open3d

logger = logging.getLogger(__name__)
NDArrayF = npt.NDArray[np.float64]
NDArrayB = npt.NDArray[np.bool_]
RegisterMethod = Literal["trajectory", "icp", "none"]
DegeneratePolicy = Literal["seed", "project"]
SeedMode = Literal["absolute", "relative"]
REGISTRATION_FORMAT = "fieldgraph.registration/1"


# --------------------------------------------------------------------------------------------------
# configuration
# --------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class RegisterConfig:
    """Scan-to-map registration. Lengths in metres, angles in degrees where the name says so."""

    method: RegisterMethod = "trajectory"
    """``trajectory``: seeds from the trajectory refined by gated ICP (ours); ``icp``: ICP-only
    frame-to-map chaining (the paper's); ``none``: the seeds as they are."""
    distances_m: tuple[float, ...] = (0.20, 0.06, 0.02)
    """Maximum correspondence distance of each ICP tier, metres, strictly decreasing (coarse to fine)."""
    voxel_size_m: float = 0.01
    """Voxel of the input scans and of the fused map, metres (smallest map voxel of any tier)."""
    max_iterations: int = 100
    """Maximum ICP iterations per tier."""
    convergence: float = 1e-3
    """ICP stops when the update's norm (rad and m together) falls below this (KISS-ICP's default is
    1e-4; 1e-3, 1 mm / 0.06 deg, gives the same poses on the rendered rows in less time)."""
    max_points_per_voxel: int = 5
    """Points a voxel of a tier's map keeps (KISS-ICP's default is 20, for LiDAR; 1 cm RGB-D scans
    need fewer: 5 registers the 3 m row as well, 8.4 -> 5.8 s with plane_iterations 5)."""
    map_radius_m: float = 3.0
    """The map registered against keeps points within this distance of the current camera, metres
    (a local map, as KISS-ICP does; the fused output keeps everything)."""
    gate_distance_m: float = 0.06
    """Fixed correspondence distance at which fitness and RMSE are measured, metres (the middle tier)."""
    fitness_min: float = 0.5
    """Minimum fraction of scan points with a map point within ``gate_distance_m`` (0..1]."""
    rmse_max_m: float = 0.02
    """Maximum RMSE of those inlier distances, metres."""
    max_correction_m: float = 0.20
    """Largest accepted camera displacement of the ICP pose from the seed, metres."""
    max_correction_deg: float = 5.0
    """Largest accepted rotation of the ICP pose from the seed, degrees."""
    degeneracy_min_eig: float = 0.01
    """A scan is degenerate when the smallest eigenvalue of its normalized point-to-plane normal
    equations (unitless; 1/3 for evenly spread normals, 0 for a plane) is below this."""
    seed_mode: SeedMode = "absolute"
    """``trajectory`` method: scan k starts at ``T_seed[k]`` (``absolute``: the map stays anchored to the
    trajectory; a corrected scan is pulled back wherever ICP and trajectory disagree by more than
    the correction bound) or at ``T[k-1] @ inv(T_seed[k-1]) @ T_seed[k]`` (``relative``: the
    trajectory's motion since the previous scan, applied to its final pose; the map follows ICP
    and drifts as the chain does, a rejected scan costs one step of trajectory error)."""
    degenerate: DegeneratePolicy = "seed"
    """What a degenerate scan keeps: ``seed`` (all of it) or ``project`` (the ICP correction along the
    well-conditioned directions only)."""
    plane_iterations: int = 5
    """Gauss-Newton iterations of the point-to-plane polish after the KISS-ICP tiers, at the finest
    distance (0: KISS-ICP's point-to-point only)."""
    normal_neighbours: int = 20
    """Neighbours used to estimate normals of scans that come without them."""
    max_threads: int = 0
    """Threads of KISS-ICP's registration (0: all cores)."""

    def __post_init__(self) -> None:
        w = "register"
        if self.method not in typing.get_args(RegisterMethod):
            raise ConfigError(f"{w}: method must be one of {'|'.join(typing.get_args(RegisterMethod))}, "
                              f"got {self.method!r}")
        if self.seed_mode not in typing.get_args(SeedMode):
            raise ConfigError(f"{w}: seed_mode must be one of {'|'.join(typing.get_args(SeedMode))}, "
                              f"got {self.seed_mode!r}")
        if self.degenerate not in typing.get_args(DegeneratePolicy):
            raise ConfigError(f"{w}: degenerate must be one of {'|'.join(typing.get_args(DegeneratePolicy))}, "
                              f"got {self.degenerate!r}")
        d = tuple(self.distances_m)
        if not d or not all(np.isfinite(x) and x > 0 for x in d):
            raise ConfigError(f"{w}: distances_m must be one or more positive distances in metres, got {list(d)}")
        if any(b >= a for a, b in zip(d, d[1:])):
            raise ConfigError(f"{w}: distances_m must be strictly decreasing (coarse to fine), got {list(d)}")
        for name in ("voxel_size_m", "convergence", "map_radius_m", "gate_distance_m", "rmse_max_m",
                     "max_correction_m", "max_correction_deg"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ConfigError(f"{w}: {name} must be > 0, got {v}")
        for name in ("max_iterations", "max_points_per_voxel", "normal_neighbours"):
            if not getattr(self, name) >= 1:
                raise ConfigError(f"{w}: {name} must be >= 1, got {getattr(self, name)}")
        if self.plane_iterations < 0:
            raise ConfigError(f"{w}: plane_iterations must be >= 0 (0: no point-to-plane polish), "
                              f"got {self.plane_iterations}")
        if self.max_threads < 0:
            raise ConfigError(f"{w}: max_threads must be >= 0 (0: all cores), got {self.max_threads}")
        if not 0 < self.fitness_min <= 1:
            raise ConfigError(f"{w}: fitness_min must be in (0, 1], got {self.fitness_min}")
        if not 0 <= self.degeneracy_min_eig < 1:
            raise ConfigError(f"{w}: degeneracy_min_eig must be in [0, 1), got {self.degeneracy_min_eig}")
        if self.voxel_size_m > d[-1]:
            raise ConfigError(f"{w}: voxel_size_m ({self.voxel_size_m}) must not exceed the finest distance "
                              f"({d[-1]}): the finest tier could not resolve it")


def register_config_from_dict(doc: dict[str, Any], where: str = "register") -> RegisterConfig:
    """A :class:`RegisterConfig` from a YAML/JSON mapping; unknown keys and wrong types raise ConfigError."""
    d = dict(doc) if isinstance(doc, dict) else doc
    if isinstance(d, dict) and isinstance(d.get("distances_m"), int | float) and not isinstance(d["distances_m"], bool):
        d["distances_m"] = [d["distances_m"]]  # one distance may be given bare
    return from_dict(RegisterConfig, d, where)


# --------------------------------------------------------------------------------------------------
# the map: one KISS-ICP voxel map per tier
# --------------------------------------------------------------------------------------------------
class TieredMap:
    """World-frame points in one ``kiss_icp`` VoxelHashMap per correspondence distance.

    Tier ``i`` has voxels ``max(distances_m[i], voxel_size_m)`` wide, so KISS-ICP's 27-voxel
    neighbour search covers the tier's correspondence distance. Points farther than
    ``radius_m`` from the last ``origin`` handed to :meth:`add` are dropped (a local map).
    """

    def __init__(self, distances_m: Sequence[float], voxel_size_m: float, radius_m: float = 1e6,
                 max_points_per_voxel: int = 20) -> None:
        from kiss_icp.mapping import VoxelHashMap

        self.distances_m = tuple(float(d) for d in distances_m)
        self.voxels_m = tuple(max(d, voxel_size_m) for d in self.distances_m)
        self.maps = [VoxelHashMap(voxel_size=v, max_distance=radius_m, max_points_per_voxel=max_points_per_voxel)
                     for v in self.voxels_m]
        self._tree: cKDTree | None = None
        self._tree_points: NDArrayF | None = None

    def empty(self) -> bool:
        return bool(self.maps[-1].empty())

    def add(self, points_world: NDArrayF, origin_world: NDArrayF | None = None) -> None:
        """Add points (N,3, world) to every tier; drop points farther than the radius from ``origin_world``."""
        pts = np.ascontiguousarray(points_world, dtype=np.float64)
        for m in self.maps:
            m.add_points(pts)
            if origin_world is not None:
                m.remove_far_away_points(np.asarray(origin_world, dtype=np.float64))
        self._tree = None

    def points(self) -> NDArrayF:
        """The finest tier's points (M,3), world."""
        return np.asarray(self.maps[-1].point_cloud(), dtype=np.float64).reshape(-1, 3)

    def tree(self) -> tuple[cKDTree, NDArrayF]:
        """A KD-tree over :meth:`points` (built once per map change) and the points."""
        if self._tree is None:
            self._tree_points = self.points()
            self._tree = cKDTree(self._tree_points)
        assert self._tree_points is not None
        return self._tree, self._tree_points


# --------------------------------------------------------------------------------------------------
# one scan against a map
# --------------------------------------------------------------------------------------------------
@dataclass
class IcpResult:
    """Tiered ICP of one scan: the pose found and how well it fits, measured at ``gate_distance_m``."""

    T_map_source: NDArrayF
    """(4,4) the pose of the source in the map's frame."""
    fitness: float
    """Fraction of source points with a map point within the gate distance."""
    rmse_m: float
    """RMSE of those inlier distances, metres (NaN without inliers)."""
    n_inliers: int
    eigenvalues: NDArrayF
    """(6,) ascending eigenvalues of the normalized point-to-plane normal equations at the inliers
    (unitless; zeros without inliers)."""
    eigenvectors: NDArrayF
    """(6,6) columns: the eigen-directions in scaled twist coordinates ``[omega * L, v]``."""
    centroid: NDArrayF
    """(3,) inliers' centroid ``c`` (map frame) the twist is taken about."""
    radius_m: float
    """RMS distance ``L`` of the inliers from the centroid, metres (scales the rotation part)."""
    tier_poses: list[NDArrayF] = field(default_factory=list)
    """The pose after each tier, coarse to fine."""

    @property
    def min_eig(self) -> float:
        return float(self.eigenvalues[0])


def _voxel_down(points: NDArrayF, voxel_m: float) -> NDArrayF:
    from kiss_icp.voxelization import voxel_down_sample

    return np.asarray(voxel_down_sample(np.ascontiguousarray(points, dtype=np.float64), voxel_m), dtype=np.float64)


def estimate_normals(points: NDArrayF, neighbours: int = 20) -> NDArrayF:
    """Unit normals (N,3) of points (N,3) from their ``neighbours`` nearest neighbours (Open3D)."""
    o3d = open3d()
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.ascontiguousarray(points, dtype=np.float64)))
    pc.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(neighbours))
    return np.asarray(pc.normals, dtype=np.float64).copy()


def fit_quality(points_map: NDArrayF, normals_map: NDArrayF | None, map_: TieredMap,
                gate_distance_m: float) -> tuple[float, float, int, NDArrayF, NDArrayF, NDArrayF, float]:
    """Fitness, inlier RMSE, inlier count, and the normal-equation eigen-decomposition of a placed scan.

    ``points_map`` (N,3) and ``normals_map`` (N,3) are the scan already in the map's frame. Returns
    ``(fitness, rmse_m, n_inliers, eigenvalues (6,), eigenvectors (6,6), centroid (3,), radius_m)``.
    """
    tree, _ = map_.tree()
    dist, _ = tree.query(points_map, k=1, distance_upper_bound=gate_distance_m)
    inl = np.isfinite(dist)
    n_in = int(inl.sum())
    fitness = n_in / max(len(points_map), 1)
    rmse = float(np.sqrt(np.mean(dist[inl] ** 2))) if n_in else float("nan")
    evals, evecs = np.zeros(6), np.eye(6)
    c, L = np.zeros(3), 0.0
    if n_in >= 6 and normals_map is not None:
        p, n = points_map[inl], normals_map[inl]
        c = p.mean(axis=0)
        L = float(np.sqrt(np.mean(np.sum((p - c) ** 2, axis=1))))
        if L > 0:
            J = np.hstack([np.cross(p - c, n) / L, n])
            H = J.T @ J / n_in
            evals, evecs = np.linalg.eigh(H)
            evals = np.clip(evals, 0.0, None)
    return fitness, rmse, n_in, evals, evecs, c, L


def _point_to_plane(src: NDArrayF, normals: NDArrayF, map_: TieredMap, T: NDArrayF, distance_m: float,
                    iterations: int, convergence: float) -> NDArrayF:
    """Gauss-Newton point-to-plane polish of ``T`` against the finest tier's points.

    Residual ``n_i . (T p_i - q_i)`` with ``q_i`` the nearest map point within ``distance_m`` and
    ``n_i`` the source normal turned into the map frame; Geman-McClure weights of scale
    ``distance_m / 3``; the update ``[omega, v]`` is taken about the matched points' centroid ``c``
    (``p' = R (p - c) + c + v``). Point-to-point ICP between two voxel samplings of the same leaves
    is biased by the sampling (on the rendered row KISS-ICP's chain drifted 0.6 % and 0.6 deg over
    30 frames where point-to-plane did not, bench/register.py); the plane residual is not.
    """
    from scipy.spatial.transform import Rotation

    tree, pts = map_.tree()
    sigma2 = (distance_m / 3.0) ** 2
    for _ in range(iterations):
        p = se3.transform_points(T, src)
        n = normals @ T[:3, :3].T
        d, idx = tree.query(p, k=1, distance_upper_bound=distance_m)
        ok = np.isfinite(d)
        if int(ok.sum()) < 6:
            break
        p, n, q = p[ok], n[ok], pts[idx[ok]]
        r = np.einsum("ij,ij->i", n, p - q)
        w = 1.0 / (1.0 + r * r / sigma2) ** 2
        c = p.mean(axis=0)
        J = np.hstack([np.cross(p - c, n), n])
        H = (J * w[:, None]).T @ J
        g = (J * w[:, None]).T @ r
        # Levenberg damping (a planar scan leaves H singular) and a step no longer than the distance:
        # a polish must not leave the basin KISS-ICP found
        H[np.diag_indices(6)] += 1e-3 * max(float(np.trace(H)) / 6.0, 1e-12)
        try:
            delta = -np.linalg.solve(H, g)
        except np.linalg.LinAlgError:
            break
        radius = float(np.sqrt(np.mean(np.sum((p - c) ** 2, axis=1))))
        step = float(np.linalg.norm(delta[3:])) + float(np.linalg.norm(delta[:3])) * radius
        if step > distance_m:
            delta *= distance_m / step
        R = Rotation.from_rotvec(delta[:3]).as_matrix()
        T = se3.make_T(R, c - R @ c + delta[3:]) @ T
        if float(np.linalg.norm(delta)) < convergence:
            break
    return T


def tiered_icp(source_points: NDArrayF, map_: TieredMap | Cloud | NDArrayF, T_init: NDArrayF,
               distances_m: Sequence[float], *, voxel_size_m: float = 0.01, max_iterations: int = 100,
               convergence: float = 1e-4, gate_distance_m: float | None = None,
               source_normals: NDArrayF | None = None, max_points_per_voxel: int = 20,
               max_threads: int = 0, plane_iterations: int = 10) -> IcpResult:
    """Align ``source_points`` (N,3, source frame) to ``map_`` starting at ``T_init`` (4,4, map_T_source).

    One KISS-ICP run per distance in ``distances_m`` (coarse to fine, metres), each against the tier's
    voxel map with a Geman-McClure kernel of a third of the distance (KISS-ICP's ``3 sigma`` / ``sigma /
    3`` pairing), the source downsampled to half the tier's voxel. ``map_`` is a :class:`TieredMap`
    with the same distances, or points (a Cloud or (M,3) array) from which one is built. Fitness,
    RMSE and degeneracy are measured at ``gate_distance_m`` (default: the middle distance) with the
    source at ``voxel_size_m`` and its normals (``source_normals`` (N,3), estimated when None).
    ``plane_iterations`` > 0 adds a point-to-plane polish at the finest distance after the KISS-ICP
    tiers (:func:`_point_to_plane`).
    """
    from kiss_icp.registration import Registration as KissRegistration

    d = tuple(float(x) for x in distances_m)
    if not d or any(b >= a for a, b in zip(d, d[1:])) or d[-1] <= 0:
        raise ConfigError(f"tiered_icp: distances_m must be positive and strictly decreasing, got {list(d)}")
    src = np.asarray(source_points, dtype=np.float64)
    if src.ndim != 2 or src.shape[1] != 3 or len(src) == 0:
        raise DatasetError(f"tiered_icp: source_points must be (N,3) with N > 0, got shape {src.shape}")
    if source_normals is not None and np.shape(source_normals) != src.shape:
        raise DatasetError(f"tiered_icp: source_normals must match source_points {src.shape}, "
                           f"got {np.shape(source_normals)}")
    T = se3.check_transform(T_init, "tiered_icp T_init")
    if isinstance(map_, TieredMap):
        if map_.distances_m != d:
            raise ConfigError(f"tiered_icp: the map's tiers {list(map_.distances_m)} differ from distances_m {list(d)}")
        tmap = map_
    else:
        pts = map_.points if isinstance(map_, Cloud) else np.asarray(map_, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) == 0:
            raise DatasetError(f"tiered_icp: the map must hold (M,3) points with M > 0, got shape {pts.shape}")
        tmap = TieredMap(d, voxel_size_m, max_points_per_voxel=max_points_per_voxel)
        tmap.add(pts)
    if tmap.empty():
        raise DatasetError("tiered_icp: the map is empty; add a scan before registering against it")
    reg = KissRegistration(max_num_iterations=max_iterations, convergence_criterion=convergence,
                           max_num_threads=max_threads)
    tier_poses = []
    for dist, vox, m in zip(d, tmap.voxels_m, tmap.maps):
        src_t = _voxel_down(src, vox)
        T = np.asarray(reg.align_points_to_map(src_t, m, T, dist, dist / 3.0), dtype=np.float64)
        tier_poses.append(T.copy())
    gate = gate_distance_m if gate_distance_m is not None else d[len(d) // 2]
    normals = source_normals if source_normals is not None else estimate_normals(src)
    # the polish and the acceptance statistics on the fine tier's sampling (KISS-ICP's own fine-tier
    # source), each point with the normal of its nearest scan point: a quarter of the points of a
    # 1 cm scan, the same fitness / RMSE / conditioning to within sampling noise
    src_p = _voxel_down(src, tmap.voxels_m[-1])
    _, nn = cKDTree(src).query(src_p, k=1)
    nrm_p = normals[nn]
    if plane_iterations > 0:
        T = _point_to_plane(src_p, nrm_p, tmap, T, d[-1], plane_iterations, convergence)
        tier_poses.append(T.copy())
    fit, rmse, n_in, ev, evec, c, L = fit_quality(se3.transform_points(T, src_p), nrm_p @ T[:3, :3].T, tmap, gate)
    return IcpResult(T, fit, rmse, n_in, ev, evec, c, L, tier_poses)


def global_registration(source: Cloud, target: Cloud, voxel_m: float, seed: int = 0,
                        max_iterations: int = 200000) -> NDArrayF:
    """A coarse ``target_T_source`` (4,4) with no initial guess: Open3D FPFH features + RANSAC.

    Both clouds are downsampled to ``voxel_m``; normals from a ``4 * voxel_m`` ball, FPFH from a
    ``10 * voxel_m`` ball (Rusu et al. 2009, Open3D's global-registration recipe), correspondences
    within ``3 * voxel_m``. ``seed`` fixes Open3D's RANSAC sampling. Refine the result with
    :func:`tiered_icp`.
    """
    if not voxel_m > 0:
        raise ConfigError(f"global_registration: voxel_m must be > 0 m, got {voxel_m}")
    o3d = open3d()
    reg = o3d.pipelines.registration
    o3d.utility.random.seed(seed)
    pcs, feats = [], []
    for name, c in (("source", source), ("target", target)):
        pc = c.to_o3d().voxel_down_sample(voxel_m)
        if len(pc.points) < 3:
            raise DatasetError(f"global_registration: the {name} has {len(pc.points)} points at a {voxel_m} m voxel; "
                               "expected at least 3 (use a smaller voxel_m)")
        pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=4 * voxel_m, max_nn=30))
        feats.append(reg.compute_fpfh_feature(pc, o3d.geometry.KDTreeSearchParamHybrid(radius=10 * voxel_m,
                                                                                        max_nn=100)))
        pcs.append(pc)
    r = reg.registration_ransac_based_on_feature_matching(
        pcs[0], pcs[1], feats[0], feats[1], True, 3 * voxel_m, reg.TransformationEstimationPointToPoint(False), 3,
        [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9), reg.CorrespondenceCheckerBasedOnDistance(3 * voxel_m)],
        reg.RANSACConvergenceCriteria(max_iterations, 0.999))
    return np.asarray(r.transformation, dtype=np.float64).copy()


def correction(T_seed: NDArrayF, T_new: NDArrayF) -> tuple[float, float]:
    """Camera displacement (m) and rotation (deg) of pose ``T_new`` from ``T_seed`` (both world_T_cam)."""
    moved_m = float(np.linalg.norm(T_new[:3, 3] - T_seed[:3, 3]))
    moved_deg = float(np.rad2deg(se3.rot_angle(T_seed[:3, :3].T @ T_new[:3, :3])))
    return moved_m, moved_deg


def project_correction(T_seed: NDArrayF, T_icp: NDArrayF, res: IcpResult, min_eig: float) -> tuple[NDArrayF, int]:
    """``T_icp`` with its correction from ``T_seed`` kept only along well-conditioned directions.

    The world-frame correction ``T_corr = T_icp @ inv(T_seed)`` is written about the inliers'
    centroid as ``[omega * L, v]`` (``p' = R (p - c) + c + v``, the linearization of the normal
    equations), projected onto the eigenvectors whose eigenvalue is at least ``min_eig``, and
    rebuilt. Returns the pose and the number of directions kept (0..6).
    """
    from scipy.spatial.transform import Rotation

    T_corr = T_icp @ se3.inv(T_seed)
    R, t, c, L = T_corr[:3, :3], T_corr[:3, 3], res.centroid, max(res.radius_m, 1e-9)
    omega = Rotation.from_matrix(R).as_rotvec()
    v = t - c + R @ c
    xi = np.concatenate([omega * L, v])
    keep = res.eigenvalues >= min_eig
    V = res.eigenvectors[:, keep]
    xi_p = V @ (V.T @ xi)
    R_p = Rotation.from_rotvec(xi_p[:3] / L).as_matrix()
    T_p = se3.make_T(R_p, c - R_p @ c + xi_p[3:])
    return T_p @ T_seed, int(keep.sum())


# --------------------------------------------------------------------------------------------------
# a sequence of scans
# --------------------------------------------------------------------------------------------------
@dataclass
class Registration:
    """Per-scan result of :func:`register_scans` (N scans)."""

    method: str
    T_world_cam: NDArrayF
    """(N,4,4) final poses."""
    T_seed: NDArrayF
    """(N,4,4) initial guesses: the trajectory poses (``seed_mode="relative"``: the trajectory's motion
    applied to the previous final pose; ``icp``: the constant-velocity predictions)."""
    accepted: NDArrayB
    """(N,) the ICP result was kept (wholly, or along some directions for a projected degenerate scan)."""
    moved_m: NDArrayF
    """(N,) camera displacement of the final pose from the seed, metres."""
    moved_deg: NDArrayF
    """(N,) rotation of the final pose from the seed, degrees."""
    fitness: NDArrayF
    """(N,) ICP fitness at the gate distance (NaN where ICP did not run)."""
    rmse: NDArrayF
    """(N,) ICP inlier RMSE at the gate distance, metres (NaN where ICP did not run)."""
    min_eig: NDArrayF
    """(N,) smallest normalized eigenvalue of the point-to-plane normal equations (NaN: not run)."""
    reasons: list[str]
    """Why the ICP result was not (wholly) kept; '' where it was."""
    seconds: float = 0.0
    config: dict[str, Any] = field(default_factory=dict)

    def __len__(self) -> int:
        return int(len(self.T_world_cam))

    def as_dict(self) -> dict[str, Any]:
        """JSON-able summary and per-frame table."""
        def num(x: float) -> float | None:
            return None if not np.isfinite(x) else round(float(x), 6)

        ran = np.isfinite(self.fitness)
        moved = self.accepted & (self.moved_m > 0)
        counts: dict[str, int] = {}
        for r, did in zip(self.reasons, ran):
            if r and did:  # a rejected (or projected) ICP result; not "first scan" / "method none"
                key = r.split(":")[0].split(" (")[0]
                counts[key] = counts.get(key, 0) + 1
        frames = [{"index": k, "accepted": bool(self.accepted[k]), "moved_m": num(self.moved_m[k]),
                   "moved_deg": num(self.moved_deg[k]), "fitness": num(self.fitness[k]),
                   "rmse_m": num(self.rmse[k]), "min_eig": num(self.min_eig[k]), "reason": self.reasons[k]}
                  for k in range(len(self))]
        mm = self.moved_m[moved]
        return {
            "format": REGISTRATION_FORMAT, "method": self.method, "n_scans": len(self),
            "n_icp": int(ran.sum()), "n_accepted": int(self.accepted.sum()),
            "n_rejected": int((ran & ~self.accepted).sum()) if self.method == "trajectory" else 0,
            "rejections": counts, "moved_frames": [int(k) for k in np.flatnonzero(moved)],
            "moved_m_max": num(float(mm.max())) if len(mm) else 0.0,
            "moved_m_mean": num(float(mm.mean())) if len(mm) else 0.0,
            "moved_deg_max": num(float(self.moved_deg[moved].max())) if len(mm) else 0.0,
            "seconds": round(self.seconds, 3), "config": self.config, "frames": frames,
        }


def _check_scans(scans_cam: list[Cloud]) -> None:
    if not scans_cam:
        raise DatasetError("register_scans: no scans given (expected a list of camera-frame Clouds)")
    for k, s in enumerate(scans_cam):
        if not isinstance(s, Cloud):
            raise DatasetError(f"register_scans: scan {k} is a {type(s).__name__}, expected mapping.cloud.Cloud")
        if s.points.ndim != 2 or s.points.shape[1] != 3 or len(s) == 0:
            raise DatasetError(f"register_scans: scan {k} must hold (N,3) points with N > 0, got {s.points.shape}")
        if not np.all(np.isfinite(s.points)):
            raise DatasetError(f"register_scans: scan {k} has NaN or inf points")


def fuse(scans_cam: list[Cloud], T_world_cam: NDArrayF, voxel_m: float) -> Cloud:
    """Every scan in its pose (world), voxel-downsampled to ``voxel_m`` (colours / normals averaged)."""
    world = Cloud.concat([s.transformed(T_world_cam[k]) for k, s in enumerate(scans_cam)])
    if len(world) == 0:
        return world
    out = Cloud.from_o3d(world.to_o3d().voxel_down_sample(voxel_m))
    if out.normals is not None:
        nrm = np.linalg.norm(out.normals, axis=1, keepdims=True)
        out.normals = np.divide(out.normals, nrm, out=np.zeros_like(out.normals), where=nrm > 0)
    return out


def register_scans(scans_cam: list[Cloud], T_seed: NDArrayF | None, config: RegisterConfig | None = None,
                   progress: Callable[[int, int], None] | None = None) -> tuple[Registration, Cloud]:
    """Register camera-frame scans into one world map (see the module docstring for the methods).

    ``scans_cam``: N clouds in their camera frames (voxelized about ``voxel_size_m``, normals where
    available; estimated otherwise). ``T_seed``: (N,4,4) ``T_world_cam`` from the trajectory; required
    for ``trajectory`` and ``none``; ``icp`` uses only its first two poses (the start and the first
    motion; identity and zero motion when None).
    ``progress(k, n)`` is called after each scan. Returns the per-scan result and the fused map (world).
    """
    cfg = config or RegisterConfig()
    _check_scans(scans_cam)
    n = len(scans_cam)
    if T_seed is None:
        if cfg.method != "icp":
            raise ConfigError(f"register_scans: method {cfg.method!r} needs T_seed (N,4,4) from the trajectory; "
                              "only method 'icp' runs without one")
        seeds: NDArrayF | None = None
    else:
        try:
            seeds = se3.check_transforms(T_seed, "register_scans T_seed")
        except FieldgraphError as e:
            raise DatasetError(str(e)) from None
        if len(seeds) != n:
            raise DatasetError(f"register_scans: T_seed holds {len(seeds)} poses for {n} scans; expected one per scan")
    t_start = time.perf_counter()
    T_out = np.zeros((n, 4, 4))
    T_guess = np.zeros((n, 4, 4))
    accepted = np.zeros(n, dtype=bool)
    fitness, rmse, min_eig = np.full(n, np.nan), np.full(n, np.nan), np.full(n, np.nan)
    reasons = [""] * n
    if cfg.method == "none":
        assert seeds is not None
        T_out[:] = seeds
        T_guess[:] = seeds
        reasons = ["method none"] * n
        if progress is not None:
            progress(n, n)
    else:
        tmap = TieredMap(cfg.distances_m, cfg.voxel_size_m, cfg.map_radius_m, cfg.max_points_per_voxel)
        for k, scan in enumerate(scans_cam):
            normals = scan.normals if scan.normals is not None else estimate_normals(scan.points, cfg.normal_neighbours)
            if cfg.method == "trajectory":
                assert seeds is not None
                if cfg.seed_mode == "relative" and k > 0:
                    guess = T_out[k - 1] @ se3.inv(seeds[k - 1]) @ seeds[k]
                else:
                    guess = seeds[k]
            elif k == 0:
                guess = seeds[0] if seeds is not None else np.eye(4)
            elif k == 1:  # no velocity yet: the trajectory's first motion, or none
                guess = T_out[0] @ se3.inv(seeds[0]) @ seeds[1] if seeds is not None else T_out[0]
            else:  # constant velocity: the last relative motion again
                guess = T_out[k - 1] @ se3.inv(T_out[k - 2]) @ T_out[k - 1]
            T_guess[k] = guess
            final = guess
            if k == 0:
                reasons[k] = "first scan (empty map)"
            else:
                res = tiered_icp(scan.points, tmap, guess, cfg.distances_m, voxel_size_m=cfg.voxel_size_m,
                                 max_iterations=cfg.max_iterations, convergence=cfg.convergence,
                                 gate_distance_m=cfg.gate_distance_m, source_normals=normals,
                                 max_points_per_voxel=cfg.max_points_per_voxel, max_threads=cfg.max_threads,
                                 plane_iterations=cfg.plane_iterations)
                fitness[k], rmse[k], min_eig[k] = res.fitness, res.rmse_m, res.min_eig
                if cfg.method == "icp":
                    final, accepted[k] = res.T_map_source, True
                else:
                    final, accepted[k], reasons[k] = _accept(guess, res, cfg)
            T_out[k] = final
            tmap.add(se3.transform_points(final, scan.points), final[:3, 3])
            if progress is not None:
                progress(k + 1, n)
    moved = [correction(T_guess[k], T_out[k]) for k in range(n)]
    reg = Registration(cfg.method, T_out, T_guess, accepted, np.array([m for m, _ in moved]),
                       np.array([a for _, a in moved]), fitness, rmse, min_eig, reasons,
                       time.perf_counter() - t_start, _config_doc(cfg))
    fused = fuse(scans_cam, T_out, cfg.voxel_size_m)
    reg.seconds = time.perf_counter() - t_start
    logger.info("register (%s): %d scans, %d ICP results kept, %.1f s", cfg.method, n, int(accepted.sum()),
                reg.seconds)
    return reg, fused


def _accept(T_seed: NDArrayF, res: IcpResult, cfg: RegisterConfig) -> tuple[NDArrayF, bool, str]:
    """The acceptance test of the module docstring: (pose to use, ICP kept, reason if not)."""
    if not res.fitness >= cfg.fitness_min:
        return T_seed, False, f"fitness: {res.fitness:.2f} < {cfg.fitness_min:.2f} at {cfg.gate_distance_m} m"
    if not res.rmse_m <= cfg.rmse_max_m:
        return T_seed, False, f"rmse: {res.rmse_m:.4f} m > {cfg.rmse_max_m} m at {cfg.gate_distance_m} m"
    moved_m, moved_deg = correction(T_seed, res.T_map_source)
    if moved_m > cfg.max_correction_m or moved_deg > cfg.max_correction_deg:
        return T_seed, False, (f"correction: {moved_m:.3f} m / {moved_deg:.2f} deg exceeds "
                               f"{cfg.max_correction_m} m / {cfg.max_correction_deg} deg")
    if res.min_eig < cfg.degeneracy_min_eig:
        why = f"degenerate: min eig {res.min_eig:.4f} < {cfg.degeneracy_min_eig}"
        if cfg.degenerate == "seed":
            return T_seed, False, why
        T_p, kept = project_correction(T_seed, res.T_map_source, res, cfg.degeneracy_min_eig)
        return T_p, kept > 0, f"{why} (kept {kept} of 6 directions)"
    return res.T_map_source, True, ""


def _config_doc(cfg: RegisterConfig) -> dict[str, Any]:
    d = asdict(cfg)
    d["distances_m"] = list(cfg.distances_m)
    return d
