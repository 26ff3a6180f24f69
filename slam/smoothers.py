"""Smoothers over one PoseGraph: ``batch`` (LM, optional GNC), ``isam2`` and ``fixed_lag``.

All three take the same factors. Absolute measurements of the gated sources (``gnss``, ``tag``,
``qr``) pass a chi-square gate against the current estimate before they count:

- online (``isam2``, ``fixed_lag``): each candidate is gated when it arrives, against the predicted
  pose, with the innovation covariance ``S = Sigma_meas + J P J^T`` (P = marginal of the keyframe it
  attaches to, grown by the odometry step for the newest keyframe);
- offline (``batch``): after a first robust solve, each candidate's residual is tested under its own
  noise, rejected ones are removed and the graph is solved again (``gate_rounds`` times).

Factors are fed to the online smoothers in time order: a factor enters at the first keyframe at or
after both its keys and its stamp, so nothing uses data from the future.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from typing import Any, Literal

import gtsam
import numpy as np
import numpy.typing as npt
from scipy.stats import chi2 as chi2_dist

from slam import se3
from slam.errors import ConfigError
from slam.graph import PoseGraph, Rejection, index_of, key

NDArrayF = npt.NDArray[np.float64]
GATED_SOURCES: tuple[str, ...] = ("gnss", "tag", "qr")
SmootherName = Literal["batch", "isam2", "fixed_lag"]

#: Online gate quantile (chi-square, about 6.8 sigma for 3 dof). GNSS errors under canopy are
#: time-correlated, so receiver sigmas are optimistic against a smoother that has been following
#: that error: a 99.9 % gate rejected 79 good fixes on the demo's ``net`` run and left iSAM2 13 cm
#: from batch; at this quantile it rejects 5 and still catches every 10-50 m multipath jump. The
#: robust kernel handles the moderate errors in between.
ONLINE_GATE_P = 1.0 - 1e-9


@dataclass
class BatchConfig:
    """Levenberg-Marquardt (or GNC over LM) on the whole graph."""

    robust: Literal["none", "gnc"] = "none"
    """'gnc': graduated non-convexity (truncated least squares) over the gated sources."""
    max_iterations: int = 100
    relative_error_tol: float = 1e-5
    absolute_error_tol: float = 1e-5
    lambda_initial: float = 1e-5
    gate_p: float = 0.999
    """Chi-square quantile of the post-solve gate; 1.0 disables it."""
    gate_rounds: int = 1
    """How many times rejected measurements are removed and the graph solved again."""


@dataclass
class Isam2Config:
    """iSAM2, one update per keyframe."""

    relinearize_threshold: float = 0.01
    relinearize_skip: int = 1
    gate_p: float = ONLINE_GATE_P
    """Chi-square quantile of the online gate (innovation with the pose marginal); 1.0 disables it."""
    gate_lockout_n: int = 4
    """After this many consecutive, mutually consistent rejections the estimate is presumed wrong and
    they are admitted (gate lock-out recovery); 0 disables."""
    final_updates: int = 2
    """Extra empty updates after the last keyframe (relinearization to convergence)."""


@dataclass
class FixedLagConfig:
    """Incremental fixed-lag smoother; each pose is reported as it leaves the window."""

    lag_s: float = 10.0
    """Window length (s)."""
    relinearize_threshold: float = 0.01
    relinearize_skip: int = 1
    gate_p: float = ONLINE_GATE_P
    """Chi-square quantile of the online gate; 1.0 disables it."""
    gate_lockout_n: int = 4
    """After this many consecutive, mutually consistent rejections the estimate is presumed wrong and
    they are admitted (gate lock-out recovery); 0 disables."""


@dataclass
class SmootherResult:
    """Output of a smoother: the estimate, what it used and rejected, and its timing."""

    name: str
    values: gtsam.Values
    poses: NDArrayF
    stamps: NDArrayF
    error_initial: float
    error_final: float
    iterations: int
    time_s: float
    used: list[int] = field(default_factory=list)
    rejected: list[Rejection] = field(default_factory=list)
    update_times_s: NDArrayF = field(default_factory=lambda: np.zeros(0))
    gate_recoveries: int = 0
    """Online gate lock-outs undone (runs of consistent rejected measurements re-admitted)."""


# --- helpers ------------------------------------------------------------------------------------------

def _lm_params(cfg: BatchConfig) -> gtsam.LevenbergMarquardtParams:
    p = gtsam.LevenbergMarquardtParams()
    p.setMaxIterations(cfg.max_iterations)
    p.setRelativeErrorTol(cfg.relative_error_tol)
    p.setAbsoluteErrorTol(cfg.absolute_error_tol)
    p.setlambdaInitial(cfg.lambda_initial)
    return p


def _threshold(p: float, dim: int) -> float:
    return float("inf") if p >= 1.0 else float(chi2_dist.ppf(p, dim))


def _rejection(pg: PoseGraph, n: int, chi2: float, how: str) -> Rejection:
    info = pg.factors[n]
    return Rejection(info.source, float(info.stamp or 0.0), "chi2", f"{how}: chi2 {chi2:.1f}")


def _poses(pg: PoseGraph, values: gtsam.Values) -> NDArrayF:
    return pg.poses(values)


def _enabled_indices(pg: PoseGraph, sources: Sequence[str] | None) -> list[int]:
    return pg.indices(sources)


# --- batch --------------------------------------------------------------------------------------------

def solve_batch(pg: PoseGraph, config: BatchConfig | None = None, initial: gtsam.Values | None = None,
                sources: Sequence[str] | None = None, indices: Sequence[int] | None = None) -> SmootherResult:
    """Solve the whole graph at once (LM, or GNC with ``robust='gnc'``), then gate and re-solve.

    ``sources`` restricts the factors by source; ``indices`` to an explicit set (e.g. the factors an
    online smoother admitted, to compare solvers on identical input).
    """
    cfg = config or BatchConfig()
    t0 = time.perf_counter()
    values0 = pg.initial if initial is None else initial
    if indices is not None:
        idx = list(indices)
    else:
        idx = list(range(len(pg))) if sources is None else _enabled_indices(pg, sources)
    gating = cfg.gate_rounds > 0 and cfg.gate_p < 1.0
    gated = [n for n in idx if pg.factors[n].source in GATED_SOURCES] if gating else []
    rejected: list[Rejection] = []
    excluded: set[int] = set()
    values = values0
    iterations = 0
    error_initial = float("nan")
    error_final = float("nan")
    for round_ in range(cfg.gate_rounds + 1):
        use = [n for n in idx if n not in excluded] if excluded else idx
        # GNC decides the outliers once; after the gate removed them, LM (robust kernels) polishes from
        # GNC's answer -- a second GNC would redo the whole continuation for the same result.
        rcfg = cfg if round_ == 0 else replace(cfg, robust="none")
        graph = pg.graph if (len(use) == len(pg) and rcfg.robust == "none") else _graph_for(pg, use, rcfg)
        if round_ == 0:
            error_initial = float(graph.error(values0))
        values, its, error_final = _optimize(pg, graph, use, values, rcfg)
        iterations += its
        if round_ == cfg.gate_rounds or not gated:
            break
        new = []
        for n in gated:
            if n in excluded:
                continue
            c = pg.whitened_chi2(n, values)
            if c > _threshold(cfg.gate_p, int(pg.graph.at(n).dim())):
                new.append(n)
                rejected.append(_rejection(pg, n, c, "post-solve"))
        if not new:
            break
        excluded.update(new)
    use = [n for n in idx if n not in excluded] if excluded else idx
    if cfg.robust == "gnc" and not np.isfinite(error_final):
        # Report the error under the graph's own noise models, not GNC's final weights.
        error_final = float(_graph_for(pg, use, BatchConfig()).error(values))
    return SmootherResult(
        name="batch" if cfg.robust == "none" else "batch_gnc",
        values=values, poses=_poses(pg, values), stamps=pg.stamps_array(),
        error_initial=error_initial, error_final=error_final,
        iterations=iterations, time_s=time.perf_counter() - t0, used=use, rejected=rejected,
    )


def _graph_for(pg: PoseGraph, use: Sequence[int], cfg: BatchConfig) -> gtsam.NonlinearFactorGraph:
    if cfg.robust != "gnc":
        return pg.subgraph(use)
    # GNC applies its own (truncated) loss: gated factors go in with their plain Gaussian noise.
    g = gtsam.NonlinearFactorGraph()
    for n in use:
        f: Any = pg.graph.at(n)
        info = pg.factors[n]
        if info.source in GATED_SOURCES and info.base_noise is not None:
            f = f.cloneWithNewNoiseModel(info.base_noise)
        g.add(f)
    return g


def _optimize(pg: PoseGraph, graph: gtsam.NonlinearFactorGraph, use: Sequence[int], values: gtsam.Values,
              cfg: BatchConfig) -> tuple[gtsam.Values, int, float]:
    """Solve ``graph`` from ``values``; returns (values, iterations, final error of ``graph``)."""
    if cfg.robust == "gnc":
        params = gtsam.GncLMParams(_lm_params(cfg))
        inliers = [m for m, n in enumerate(use) if pg.factors[n].source not in GATED_SOURCES]
        params.setKnownInliers(inliers)
        gnc: Any = gtsam.GncLMOptimizer(graph, values, params)
        # Inlier threshold per factor on gtsam's error (0.5 chi2), at the gate quantile of 3 dof.
        gnc.setInlierCostThresholds(0.5 * _threshold(min(cfg.gate_p, 0.9999), 3))
        out = gnc.optimize()
        # gtsam's GncLMOptimizer does not expose its iteration count: 0 means "not reported".
        return out, 0, float("nan")
    opt = gtsam.LevenbergMarquardtOptimizer(graph, values, _lm_params(cfg))
    out = opt.optimize()
    return out, int(opt.iterations()), float(opt.error())


# --- online -------------------------------------------------------------------------------------------

def _schedule(pg: PoseGraph, idx: Sequence[int]) -> dict[int, list[int]]:
    """Factor indices by the keyframe at which they become available (keys and stamp both known)."""
    st = pg.stamps_array()
    kf = pg.keyframe_indices()
    by: dict[int, list[int]] = {}
    for n in idx:
        info = pg.factors[n]
        k = max(index_of(k_) for k_ in info.keys)
        if info.stamp is not None:
            k = max(k, kf[min(int(np.searchsorted(st, info.stamp - 1e-9)), len(kf) - 1)])
        by.setdefault(k, []).append(n)
    return by


def _consistent(pg: PoseGraph, run: Sequence[tuple[int, NDArrayF, Rejection]]) -> bool:
    """Do the innovations of a run of rejected measurements agree with each other (a common offset,
    as after drift) rather than scatter (as independent multipath jumps do)?"""
    r = np.stack([x[1] for x in run])
    sig = max(float(np.max(pg.factors[n].base_noise.sigmas())) for n, _, _ in run)  # type: ignore[union-attr]
    return bool(np.max(np.linalg.norm(r - r.mean(axis=0), axis=1)) < 3.0 * sig + 0.5)


def _innovation_chi2(pg: PoseGraph, n: int, values: gtsam.Values, P: NDArrayF) -> tuple[float, NDArrayF]:
    """Chi-square of candidate ``n`` with the pose uncertainty ``P`` (6x6, GTSAM order) included."""
    f: Any = pg.graph.at(n)
    info = pg.factors[n]
    assert info.base_noise is not None  # gated factors always carry their plain noise
    r = np.asarray(f.unwhitenedError(values), dtype=np.float64)
    sig = np.asarray(info.base_noise.sigmas(), dtype=np.float64)
    R_meas = np.diag(sig**2)
    if "lever" in info.meta:
        # Antenna position h = t + R l; d h / d(xi_rot, xi_trans) = [-R [l]x, R].
        T = values.atPose3(info.keys[0]).matrix()
        R = T[:3, :3]
        lx = np.array([[0, -info.meta["lever"][2], info.meta["lever"][1]],
                       [info.meta["lever"][2], 0, -info.meta["lever"][0]],
                       [-info.meta["lever"][1], info.meta["lever"][0], 0]])
        J = np.hstack([-R @ lx, R])
    else:
        J = np.eye(len(r))
    S = R_meas + J @ P @ J.T
    return float(r @ np.linalg.solve(S, r)), r


def _step_motion(pg: PoseGraph, k: int) -> NDArrayF:
    T_prev = pg.initial.atPose3(key(k - 1)).matrix()
    T_k = pg.initial.atPose3(key(k)).matrix()
    return se3.inv(T_prev) @ T_k


def _step_cov(pg: PoseGraph, k: int, idx_set: set[int], by: dict[int, list[int]]) -> NDArrayF:
    """Covariance (6x6) of the odometry into keyframe ``k``, from its between factors."""
    info_sum = np.zeros((6, 6))
    for n in by.get(k, []):
        bn = pg.factors[n].base_noise
        if n in idx_set and len(pg.factors[n].keys) == 2 and bn is not None:
            s = np.asarray(bn.sigmas(), dtype=np.float64)
            if len(s) == 6:
                info_sum += np.diag(1.0 / s**2)
    if not info_sum.any():
        return np.eye(6) * 1.0
    return np.asarray(np.linalg.inv(info_sum), dtype=np.float64)


def _run_online(pg: PoseGraph, smoother: Any, gate_p: float,
                sources: Sequence[str] | None, lag_s: float | None,
                progress: Callable[[int], None] | None = None, lockout_n: int = 0,
                ) -> tuple[gtsam.Values, list[int], list[Rejection], NDArrayF, dict[int, NDArrayF], int]:
    idx = _enabled_indices(pg, sources)
    idx_set = set(idx)
    by = _schedule(pg, idx)
    kfs = pg.keyframe_indices()
    used: list[int] = []
    rejected: list[Rejection] = []
    times = np.zeros(len(kfs))
    left_window: dict[int, NDArrayF] = {}
    fixed_lag = lag_s is not None
    est: dict[int, NDArrayF] = {}
    window: list[int] = []
    window_set: set[int] = set()
    held: dict[str, list[tuple[int, NDArrayF, Rejection]]] = {}
    recoveries = 0
    for pos, k in enumerate(kfs):
        t_k = pg.stamps[k]
        new_values = gtsam.Values()
        if pos == 0:
            T_k = pg.initial.atPose3(key(k)).matrix()
        else:
            T_k = est[kfs[pos - 1]] @ _step_motion(pg, k)
        new_values.insert(key(k), se3.to_pose3(T_k))
        new_graph = gtsam.NonlinearFactorGraph()
        cands = by.get(k, [])
        gated = [n for n in cands if pg.factors[n].source in GATED_SOURCES]
        for n in cands:
            if pg.factors[n].source not in GATED_SOURCES:
                new_graph.add(pg.graph.at(n))
                used.append(n)
        if gated:
            P_prev = None
            if pos > 0:
                P_prev = np.asarray(smoother.marginalCovariance(key(kfs[pos - 1])), dtype=np.float64)
            for n in gated:
                keys = pg.factors[n].keys
                vals = gtsam.Values()
                for kk in keys:
                    i = index_of(kk)
                    vals.insert(kk, se3.to_pose3(T_k if i == k else est[i]))
                i_att = index_of(keys[0])
                if P_prev is None:
                    P = np.diag(np.concatenate([np.full(3, 0.5), np.full(3, 10.0)]) ** 2)
                elif i_att == k:
                    P = P_prev + _step_cov(pg, k, idx_set, by)
                elif pos > 0 and i_att == kfs[pos - 1]:
                    P = P_prev
                else:
                    P = np.asarray(smoother.marginalCovariance(kk), dtype=np.float64)
                c, r = _innovation_chi2(pg, n, vals, P)
                src = pg.factors[n].source
                if c <= _threshold(gate_p, int(pg.graph.at(n).dim())):
                    held[src] = []
                    new_graph.add(pg.graph.at(n))
                    used.append(n)
                    continue
                rej = _rejection(pg, n, c, "online")
                rejected.append(rej)
                run = held.setdefault(src, [])
                run.append((n, r, rej))
                alive = all(not fixed_lag or index_of(kk) in window_set or index_of(kk) == k
                            for m, _, _ in run for kk in pg.factors[m].keys)
                if lockout_n > 0 and len(run) >= lockout_n and alive and _consistent(pg, run):
                    # Gate lock-out: consecutive, mutually consistent measurements all disagree with the
                    # estimate, so the estimate is what is wrong (drift after an outage, not multipath).
                    undone = {id(x[2]) for x in run}
                    for m, _, _ in run:
                        new_graph.add(pg.graph.at(m))
                        used.append(m)
                    rejected = [x for x in rejected if id(x) not in undone]
                    recoveries += 1
                    held[src] = []
        t0 = time.perf_counter()
        if fixed_lag:
            assert lag_s is not None
            for j in window:
                if pg.stamps[j] < t_k - lag_s and j not in left_window:
                    left_window[j] = est[j]
            stamps_map = {key(k): t_k}
            smoother.update(new_graph, new_values, stamps_map)
        else:
            smoother.update(new_graph, new_values)
        times[pos] = time.perf_counter() - t0
        if progress is not None:
            progress(1)
        # The newest estimate of every pose still in the window (iSAM2: of the newest pose only,
        # the rest are fetched at the end).
        if fixed_lag:
            cur = smoother.calculateEstimate()
            window.append(k)
            window = [j for j in window if cur.exists(key(j))]
            window_set = set(window)
            for j in window:
                est[j] = cur.atPose3(key(j)).matrix()
        else:
            est[k] = smoother.calculateEstimatePose3(key(k)).matrix()
            if pos > 0:
                est[kfs[pos - 1]] = smoother.calculateEstimatePose3(key(kfs[pos - 1])).matrix()
    final = smoother.calculateEstimate()
    return final, used, rejected, times, left_window, recoveries


def _isam_params(threshold: float, skip: int) -> gtsam.ISAM2Params:
    p = gtsam.ISAM2Params()
    p.setRelinearizeThreshold(threshold)
    p.relinearizeSkip = skip
    return p


def solve_isam2(pg: PoseGraph, config: Isam2Config | None = None, sources: Sequence[str] | None = None,
                progress: Callable[[int], None] | None = None) -> SmootherResult:
    """iSAM2 with one update per keyframe; the result is the estimate after the last update."""
    cfg = config or Isam2Config()
    t0 = time.perf_counter()
    isam = gtsam.ISAM2(_isam_params(cfg.relinearize_threshold, cfg.relinearize_skip))
    final, used, rejected, times, _, rec = _run_online(pg, isam, cfg.gate_p, sources, None, progress, cfg.gate_lockout_n)
    for _ in range(cfg.final_updates):
        isam.update()
    final = isam.calculateEstimate()
    g = pg.subgraph(used)
    return SmootherResult(
        name="isam2", values=final, poses=_poses(pg, final), stamps=pg.stamps_array(),
        error_initial=float(g.error(pg.initial)), error_final=float(g.error(final)),
        iterations=len(times), time_s=time.perf_counter() - t0, used=used, rejected=rejected,
        update_times_s=times, gate_recoveries=rec,
    )


def solve_fixed_lag(pg: PoseGraph, config: FixedLagConfig | None = None, sources: Sequence[str] | None = None,
                    progress: Callable[[int], None] | None = None) -> SmootherResult:
    """Incremental fixed-lag smoother; ``poses`` are each keyframe's estimate as it left the window
    (what a robot running it live would have had), the last window's poses at their final value."""
    cfg = config or FixedLagConfig()
    if cfg.lag_s <= 0:
        raise ConfigError(f"fixed_lag.lag_s must be > 0 s, got {cfg.lag_s}")
    t0 = time.perf_counter()
    fl = gtsam.IncrementalFixedLagSmoother(cfg.lag_s, _isam_params(cfg.relinearize_threshold, cfg.relinearize_skip))
    final, used, rejected, times, left, rec = _run_online(pg, fl, cfg.gate_p, sources, cfg.lag_s, progress,
                                                          cfg.gate_lockout_n)
    kfs = pg.keyframe_indices()
    poses = np.stack([left[k] if k in left else final.atPose3(key(k)).matrix() for k in kfs])
    values = gtsam.Values()
    for k, T in zip(kfs, poses):
        values.insert(key(k), se3.to_pose3(T))
    g = pg.subgraph(used)
    return SmootherResult(
        name="fixed_lag", values=values, poses=poses, stamps=pg.stamps_array(),
        error_initial=float(g.error(pg.initial)), error_final=float(g.error(values)),
        iterations=len(times), time_s=time.perf_counter() - t0, used=used, rejected=rejected,
        update_times_s=times, gate_recoveries=rec,
    )


def solve(pg: PoseGraph, smoother: SmootherName, sources: Sequence[str] | None = None,
          batch: BatchConfig | None = None, isam2: Isam2Config | None = None,
          fixed_lag: FixedLagConfig | None = None, progress: Callable[[int], None] | None = None) -> SmootherResult:
    """Dispatch by name."""
    if smoother == "batch":
        return solve_batch(pg, batch, sources=sources)
    if smoother == "isam2":
        return solve_isam2(pg, isam2, sources, progress)
    if smoother == "fixed_lag":
        return solve_fixed_lag(pg, fixed_lag, sources, progress)
    raise ConfigError(f"unknown smoother {smoother!r}; expected batch|isam2|fixed_lag")
