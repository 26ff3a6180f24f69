"""Monocular frame-to-frame relative motion for one camera: :class:`MonoVO` and :func:`run_mono_vo`.

Pipeline per frame (two views only, no map):

1. *Track*: corners of the previous image (GFTT or FAST, bucketed over a grid) are carried into the
   current one by pyramidal KLT with a forward-backward check.
2. *Essential matrix*: ``cv2.findEssentialMat`` (RANSAC, threshold ``ransac_threshold_px`` in pixels,
   probability ``ransac_prob``) on the tracks, then ``cv2.recoverPose`` (cheirality) gives the
   rotation and the translation *direction*: a single camera cannot see the scale.
3. *Refine*: the rotation and direction are refined on the inliers by Gauss-Newton on the Sampson
   distance (the first-order geometric error of the epipolar constraint, Hartley & Zisserman
   eq. 11.9), with the direction kept on the unit sphere.
4. *Checks*: too few tracks (``few_features``), too few inliers (``few_inliers``), or too little
   parallax once the rotation is taken out (``degenerate``: the direction is not observable when the
   camera turns on the spot or stands still).

Frames are camera optical frames (x right, y down, z forward). A step reports ``R_prev_curr`` and
the unit vector ``t_dir_prev_curr``: the current camera in the previous one is
``T_prev_curr = [R_prev_curr, s * t_dir_prev_curr]`` for an unknown scale ``s >= 0``.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from typing import Literal

import cv2
import numpy as np
import numpy.typing as npt

from slam.camera import CameraModel
from slam.datasets.base import MonoSource
from slam.errors import ConfigError

log = logging.getLogger(__name__)

NDArrayF = npt.NDArray[np.float64]
Image = npt.NDArray[np.uint8]
MonoReason = Literal["ok", "first_frame", "few_features", "few_inliers", "degenerate"]


@dataclass
class MonoVoConfig:
    """Monocular two-view settings; pixels refer to the (undistorted) input image."""

    max_features: int = 1000
    """Corners tracked from each frame after bucketing (count)."""
    detector: Literal["gftt", "fast"] = "gftt"
    """Corner detector: Shi-Tomasi ``cv2.goodFeaturesToTrack`` or ``cv2.FastFeatureDetector``."""
    gftt_quality: float = 0.01
    """GFTT quality level: fraction of the strongest corner's min eigenvalue (unitless)."""
    min_distance_px: float = 8.0
    """Minimum distance between corners (px)."""
    fast_threshold: int = 20
    """FAST intensity threshold (grey levels)."""
    grid_rows: int = 4
    """Bucketing grid rows: corners are spread over grid_rows x grid_cols cells."""
    grid_cols: int = 12
    """Bucketing grid columns."""
    klt_window_px: int = 21
    """KLT window side (px, odd)."""
    klt_levels: int = 3
    """KLT pyramid levels above the base image (count)."""
    klt_iterations: int = 30
    """KLT iterations per level (count)."""
    fb_max_px: float = 1.0
    """Forward-backward KLT check: max distance of a point tracked there and back (px)."""
    ransac_threshold_px: float = 1.0
    """Essential-matrix RANSAC inlier threshold: distance to the epipolar line (px)."""
    ransac_prob: float = 0.999
    """Essential-matrix RANSAC confidence (probability)."""
    refine_iterations: int = 10
    """Gauss-Newton iterations of the Sampson refinement on the inliers; 0 turns it off (count)."""
    min_tracked: int = 30
    """Fewer tracks than this gives ``reason='few_features'`` (count)."""
    min_inliers: int = 20
    """Fewer RANSAC/cheirality inliers than this gives ``reason='few_inliers'`` (count)."""
    min_parallax_px: float = 1.0
    """Median inlier parallax after removing the rotation below this gives ``'degenerate'`` (px)."""

    def __post_init__(self) -> None:
        if self.detector not in ("gftt", "fast"):
            raise ConfigError(f"MonoVoConfig.detector: must be gftt|fast, got {self.detector!r}")
        positive = {
            "max_features": self.max_features, "gftt_quality": self.gftt_quality,
            "min_distance_px": self.min_distance_px, "fast_threshold": self.fast_threshold,
            "grid_rows": self.grid_rows, "grid_cols": self.grid_cols, "klt_window_px": self.klt_window_px,
            "klt_iterations": self.klt_iterations, "fb_max_px": self.fb_max_px,
            "ransac_threshold_px": self.ransac_threshold_px, "min_parallax_px": self.min_parallax_px,
        }  # fmt: skip
        for name, value in positive.items():
            if not value > 0:
                raise ConfigError(f"MonoVoConfig.{name}: must be > 0, got {value}")
        if not 0 < self.ransac_prob < 1:
            raise ConfigError(f"MonoVoConfig.ransac_prob: must be in (0, 1), got {self.ransac_prob}")
        if self.min_inliers < 5:
            raise ConfigError(f"MonoVoConfig.min_inliers: the five-point solver needs >= 5, got {self.min_inliers}")
        if self.min_tracked < self.min_inliers:
            raise ConfigError(f"MonoVoConfig.min_tracked: must be >= min_inliers ({self.min_inliers}), got {self.min_tracked}")
        if self.klt_levels < 0 or self.klt_window_px % 2 == 0:
            raise ConfigError(f"MonoVoConfig.klt_window_px/klt_levels: need an odd window and levels >= 0, got "
                              f"{self.klt_window_px}/{self.klt_levels}")  # fmt: skip
        if self.refine_iterations < 0:
            raise ConfigError(f"MonoVoConfig.refine_iterations: must be >= 0, got {self.refine_iterations}")


@dataclass
class MonoStep:
    """Relative motion from the previous frame to this one, up to scale.

    ``R_prev_curr`` (3,3) rotates current-camera vectors into the previous camera; ``t_dir_prev_curr``
    (3,) is the unit direction from the previous camera centre to the current one, in the previous
    camera. Both are identity / zero when ``ok`` is False. ``parallax_px`` is the median inlier
    displacement left after removing the rotation. ``timings_ms`` per stage (detect, track, essential,
    refine, total).
    """

    stamp: float
    R_prev_curr: NDArrayF
    t_dir_prev_curr: NDArrayF
    ok: bool
    reason: MonoReason
    n_tracked: int = 0
    n_inliers: int = 0
    parallax_px: float = 0.0
    timings_ms: dict[str, float] = field(default_factory=dict)


def _skew(v: NDArrayF) -> NDArrayF:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def bucketed_corners(
    img: Image, n_wanted: int, *, detector: str, gftt_quality: float, min_distance_px: float, grid_rows: int,
    grid_cols: int, fast: cv2.FastFeatureDetector | None = None, mask: Image | None = None,
) -> npt.NDArray[np.float32]:  # fmt: skip
    """Up to ``n_wanted`` corners (N,2) px spread over a grid_rows x grid_cols grid (round robin by strength).

    Every cell gets its strongest corner first, then its second, ... so texture-poor cells still get
    theirs and rich cells fill the rest of the budget.
    """
    if n_wanted <= 0:
        return np.zeros((0, 2), np.float32)
    if detector == "gftt":
        # Ask for more than needed: bucketing below thins dense cells. Sorted strongest first.
        found = cv2.goodFeaturesToTrack(img, 4 * n_wanted, gftt_quality, min_distance_px, mask=mask, blockSize=5)
        pts = np.zeros((0, 2), np.float32) if found is None else found.reshape(-1, 2).astype(np.float32)
    else:
        if fast is None:
            raise ConfigError("bucketed_corners: detector='fast' needs a cv2.FastFeatureDetector")
        kps = sorted(fast.detect(img, mask), key=lambda k: -k.response)
        pts = np.array([k.pt for k in kps], np.float32).reshape(-1, 2)
    if len(pts) == 0:
        return pts
    h, w = img.shape
    cell = (np.minimum((pts[:, 1] * grid_rows / h).astype(int), grid_rows - 1) * grid_cols
            + np.minimum((pts[:, 0] * grid_cols / w).astype(int), grid_cols - 1))  # fmt: skip
    order = np.argsort(cell, kind="stable")  # stable keeps the strength order inside a cell
    sorted_cells = cell[order]
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order)) - np.searchsorted(sorted_cells, sorted_cells, side="left")
    keep = np.lexsort((np.arange(len(pts)), rank))[:n_wanted]  # by rank in cell, then by strength
    return pts[keep]


class MonoVO:
    """Two-view monocular relative motion of one pinhole camera (see the module docstring)."""

    def __init__(self, camera: CameraModel, config: MonoVoConfig | None = None) -> None:
        self.camera = camera
        self.config = config or MonoVoConfig()
        self.K = camera.K
        self._K_inv = np.linalg.inv(self.K)
        c = self.config
        self._klt = dict(
            winSize=(c.klt_window_px, c.klt_window_px),
            maxLevel=c.klt_levels,
            criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, c.klt_iterations, 0.01),
        )
        self._fast = cv2.FastFeatureDetector.create(threshold=c.fast_threshold, nonmaxSuppression=True)
        self.reset()

    def reset(self) -> None:
        """Forget the previous frame; the next one is treated as the first."""
        self._prev: Image | None = None
        self._pts_prev = np.zeros((0, 2), np.float32)

    # --- public --------------------------------------------------------------------------------------
    def process(self, stamp: float, image: Image) -> MonoStep:
        """Relative motion from the previous image to ``image`` (H,W uint8, undistorted)."""
        if image.ndim != 2 or image.shape != (self.camera.height, self.camera.width):
            raise ConfigError(
                f"MonoVO.process: need a {self.camera.height}x{self.camera.width} grayscale image, got {image.shape}"
            )
        t0 = time.perf_counter()
        times = {"detect": 0.0, "track": 0.0, "essential": 0.0, "refine": 0.0}
        prev, pts_prev = self._prev, self._pts_prev

        def finish(step: MonoStep) -> MonoStep:
            # Corners for the next step come from this frame (frame to frame: no track survives two steps).
            ts = time.perf_counter()
            self._prev, self._pts_prev = image, self._detect(image)
            times["detect"] = (time.perf_counter() - ts) * 1e3
            times["total"] = (time.perf_counter() - t0) * 1e3
            step.timings_ms = times
            return step

        def failed(reason: MonoReason, n_tracked: int = 0, n_inliers: int = 0, parallax: float = 0.0) -> MonoStep:
            return finish(MonoStep(stamp, np.eye(3), np.zeros(3), False, reason, n_tracked, n_inliers, parallax))

        if prev is None:
            return failed("first_frame")
        c = self.config
        # 1. Track.
        ts = time.perf_counter()
        pts_curr, good = self._track(prev, image, pts_prev)
        times["track"] = (time.perf_counter() - ts) * 1e3
        n_tracked = int(good.sum())
        if n_tracked < c.min_tracked:
            return failed("few_features", n_tracked)
        p0, p1 = pts_prev[good].astype(np.float64), pts_curr[good].astype(np.float64)

        # 1b. Degenerate motion first (cheap, and RANSAC on E has no answer there): if one rotation
        # explains the tracks to within min_parallax_px, the translation direction is not observable
        # (turning on the spot, standing still, or moving too little for the scene's depth).
        x0_all, x1_all = self._normalized(p0), self._normalized(p1)
        rot_parallax = self._rotation_only_parallax(x0_all, x1_all)
        if rot_parallax < c.min_parallax_px:
            return failed("degenerate", n_tracked, 0, rot_parallax)

        # 2. Essential matrix and cheirality. OpenCV's (R, t) map previous-camera points into the
        # current camera: x_curr = R x_prev + t, i.e. R_curr_prev and t_curr_prev (unit).
        ts = time.perf_counter()
        E, mask = cv2.findEssentialMat(p0, p1, self.K, method=cv2.RANSAC, prob=c.ransac_prob,
                                       threshold=c.ransac_threshold_px)  # fmt: skip
        if E is None or E.shape != (3, 3) or mask is None:
            times["essential"] = (time.perf_counter() - ts) * 1e3
            return failed("few_inliers", n_tracked)
        n_good, R_cp, t_cp, mask = cv2.recoverPose(E, p0, p1, self.K, mask=mask.copy())
        times["essential"] = (time.perf_counter() - ts) * 1e3
        inl = mask.reshape(-1) > 0
        if int(n_good) < c.min_inliers or int(inl.sum()) < c.min_inliers:
            return failed("few_inliers", n_tracked, int(inl.sum()))

        # 3. Refine on the inliers.
        ts = time.perf_counter()
        x0, x1 = self._normalized(p0[inl]), self._normalized(p1[inl])
        R_c_p: NDArrayF = np.asarray(R_cp, np.float64)
        t_c_p: NDArrayF = np.asarray(t_cp, np.float64).reshape(3)
        if c.refine_iterations:
            R_c_p, t_c_p = self._refine(R_c_p, t_c_p, x0, x1)
        times["refine"] = (time.perf_counter() - ts) * 1e3

        # 4. Parallax once the estimated rotation is taken out, over the inliers.
        parallax = self._parallax_px(R_c_p, x0, x1)
        if parallax < c.min_parallax_px:
            return failed("degenerate", n_tracked, int(inl.sum()), parallax)
        R_prev_curr = R_c_p.T
        t_dir = -R_c_p.T @ t_c_p
        t_dir /= np.linalg.norm(t_dir)
        return finish(MonoStep(stamp, R_prev_curr, t_dir, True, "ok", n_tracked, int(inl.sum()), parallax))

    # --- stages --------------------------------------------------------------------------------------
    def _detect(self, img: Image) -> npt.NDArray[np.float32]:
        c = self.config
        return bucketed_corners(img, c.max_features, detector=c.detector, gftt_quality=c.gftt_quality,
                                min_distance_px=c.min_distance_px, grid_rows=c.grid_rows, grid_cols=c.grid_cols,
                                fast=self._fast)  # fmt: skip

    def _track(
        self, img0: Image, img1: Image, pts0: npt.NDArray[np.float32]
    ) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.bool_]]:
        """KLT ``pts0`` (N,2) from img0 to img1 with a forward-backward check: positions and a mask."""
        if len(pts0) == 0:
            return pts0.copy(), np.zeros(0, bool)
        p0 = pts0.reshape(-1, 1, 2)
        p1, st1, _ = cv2.calcOpticalFlowPyrLK(img0, img1, p0, None, **self._klt)  # type: ignore[call-overload]
        p0b, st2, _ = cv2.calcOpticalFlowPyrLK(img1, img0, p1, None, **self._klt)  # type: ignore[call-overload]
        p1 = p1.reshape(-1, 2)
        fb = np.linalg.norm(p0b.reshape(-1, 2) - pts0, axis=1)
        h, w = img1.shape
        inside = (p1[:, 0] >= 0) & (p1[:, 0] <= w - 1) & (p1[:, 1] >= 0) & (p1[:, 1] <= h - 1)
        good = (st1.reshape(-1) == 1) & (st2.reshape(-1) == 1) & (fb < self.config.fb_max_px) & inside
        return p1.astype(np.float32), good

    def _normalized(self, pts: NDArrayF) -> NDArrayF:
        """Pixels (N,2) to homogeneous normalized image coordinates (N,3), z = 1."""
        return np.column_stack([pts, np.ones(len(pts))]) @ self._K_inv.T

    def _parallax_px(self, R_c_p: NDArrayF, x0: NDArrayF, x1: NDArrayF) -> float:
        """Median distance (px) between where the previous points (N,3) would be under the pure
        rotation ``R_c_p`` (the infinite homography K R K^-1) and where they were tracked (N,3)."""
        rotated = x0 @ R_c_p.T
        rotated = rotated[:, :2] / rotated[:, 2:3]
        return float(np.median(np.linalg.norm((rotated - x1[:, :2]) * [self.camera.fx, self.camera.fy], axis=1)))

    def _rotation_only_parallax(self, x0: NDArrayF, x1: NDArrayF) -> float:
        """Parallax (px) left by the best rotation-only model of the tracks (normalized, (N,3) each).

        The rotation is the Kabsch/Procrustes fit of the bearing vectors, refitted once without the
        tracks more than 3x the median residual away, so a few bad tracks do not hide a rotation.
        """
        b0 = x0 / np.linalg.norm(x0, axis=1, keepdims=True)
        b1 = x1 / np.linalg.norm(x1, axis=1, keepdims=True)
        keep = np.ones(len(b0), bool)
        parallax = np.inf
        for _ in range(2):
            U, _s, Vt = np.linalg.svd(b1[keep].T @ b0[keep])  # R = argmin sum |b1 - R b0|^2
            D = np.diag([1.0, 1.0, float(np.sign(np.linalg.det(U @ Vt)))])
            R = U @ D @ Vt
            rotated = x0 @ R.T
            res = np.linalg.norm((rotated[:, :2] / rotated[:, 2:3] - x1[:, :2]) * [self.camera.fx, self.camera.fy], axis=1)
            parallax = float(np.median(res[keep]))
            keep = res <= 3.0 * max(parallax, 1e-3)
            if keep.sum() < 5:
                break
        return parallax

    def _refine(self, R: NDArrayF, t: NDArrayF, x0: NDArrayF, x1: NDArrayF) -> tuple[NDArrayF, NDArrayF]:
        """Gauss-Newton on the Sampson distance (px) of ``x1^T [t]x R x0 = 0`` over the inliers.

        ``R``, ``t`` map previous into current (x1 ~ R x0 + t). Updates ``R <- Exp(w) R`` and
        ``t <- t + B @ a`` with B (3,2) a basis of the tangent plane of the unit sphere at t; the
        Jacobian is numerical (5 central differences: cheap beside the tracking). Keeps a step only if
        it lowers the cost, so it can never make the RANSAC solution worse.
        """
        f = 0.5 * (self.camera.fx + self.camera.fy)

        def residuals(R_: NDArrayF, t_: NDArrayF) -> NDArrayF:
            E = _skew(t_) @ R_
            Ex0 = x0 @ E.T  # rows E x0
            Etx1 = x1 @ E  # rows E^T x1
            num = np.einsum("ij,ij->i", x1, Ex0)
            den = Ex0[:, 0] ** 2 + Ex0[:, 1] ** 2 + Etx1[:, 0] ** 2 + Etx1[:, 1] ** 2
            # Sampson distance in pixels (normalized coordinates times the focal length).
            return np.asarray(f * num / np.sqrt(np.maximum(den, 1e-30)), np.float64)

        def apply(R_: NDArrayF, t_: NDArrayF, B: NDArrayF, d: NDArrayF) -> tuple[NDArrayF, NDArrayF]:
            dR, _ = cv2.Rodrigues(d[:3].reshape(3, 1))
            t_new = t_ + B @ d[3:]
            return np.asarray(dR, np.float64) @ R_, t_new / np.linalg.norm(t_new)

        r = residuals(R, t)
        cost = float(r @ r)
        eps = 1e-6
        for _ in range(self.config.refine_iterations):
            # Tangent basis at t: two unit vectors orthogonal to t.
            a = np.eye(3)[int(np.argmin(np.abs(t)))]
            b1 = np.cross(t, a)
            b1 /= np.linalg.norm(b1)
            B = np.column_stack([b1, np.cross(t, b1)])
            J = np.empty((len(r), 5))
            for k in range(5):
                d = np.zeros(5)
                d[k] = eps
                J[:, k] = (residuals(*apply(R, t, B, d)) - residuals(*apply(R, t, B, -d))) / (2 * eps)
            try:
                delta = np.asarray(-np.linalg.solve(J.T @ J + 1e-9 * np.eye(5), J.T @ r), np.float64)
            except np.linalg.LinAlgError:
                break
            R_new, t_new = apply(R, t, B, delta)
            r_new = residuals(R_new, t_new)
            cost_new = float(r_new @ r_new)
            if cost_new >= cost:
                break
            converged = cost - cost_new < 1e-10 * max(cost, 1e-30)
            R, t, r, cost = R_new, t_new, r_new, cost_new
            if converged:
                break
        return R, t


def rotation_error_deg(R_est: NDArrayF, R_gt: NDArrayF) -> float:
    """Angle of ``R_gt^T R_est`` (deg)."""
    cos = (np.trace(R_gt.T @ R_est) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))


def direction_error_deg(t_est: NDArrayF, t_gt: NDArrayF) -> float:
    """Angle between two translation directions (3,) (deg); neither needs to be unit length."""
    a, b = t_est / np.linalg.norm(t_est), t_gt / np.linalg.norm(t_gt)
    return float(np.degrees(np.arccos(np.clip(float(a @ b), -1.0, 1.0))))


def run_mono_vo(source: MonoSource, config: MonoVoConfig | None = None) -> list[MonoStep]:
    """Chain :class:`MonoVO` over every frame of ``source``: N steps, the first ``first_frame``."""
    vo = MonoVO(source.camera, config)
    steps = [vo.process(frame.stamp, frame.image) for frame in source]
    n_bad = sum(not s.ok for s in steps[1:])
    if n_bad:
        log.info("run_mono_vo: %d of %d steps failed (%s)", n_bad, len(steps) - 1,
                 ", ".join(sorted({s.reason for s in steps[1:] if not s.ok})))  # fmt: skip
    return steps
