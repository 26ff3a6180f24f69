"""``fieldgraph optimize GRAPH.g2o``: a pose graph from any other system, initialized and solved."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import gtsam
import numpy as np

from fieldgraph.config import OptimizeConfig, save_config
from fieldgraph.pipeline import write_json
from slam.g2o import read_g2o, write_g2o
from slam.graph import PoseGraph, key
from slam.initialization import initialize
from slam.smoothers import solve, solve_batch
from slam.trajectory import Trajectory

# The gauge prior of GTSAM's own Pose3SLAMExample_g2o / Pose2SLAMExample_g2o examples (variances).
PRIOR_VARIANCES_3D = np.array([1e-6, 1e-6, 1e-6, 1e-4, 1e-4, 1e-4])
PRIOR_VARIANCES_2D = np.array([1e-6, 1e-6, 1e-8])


def add_gauge_prior(pg: PoseGraph, values: gtsam.Values | None = None) -> None:
    """Fix the gauge with a tight prior on the first keyframe, as GTSAM's g2o examples do."""
    vals = values if values is not None else pg.initial
    k0 = key(pg.keyframe_indices()[0])
    if pg.is3d:
        noise = gtsam.noiseModel.Diagonal.Variances(PRIOR_VARIANCES_3D)
        pg.add(gtsam.PriorFactorPose3(k0, vals.atPose3(k0), noise), "prior", base_noise=noise)
    else:
        noise = gtsam.noiseModel.Diagonal.Variances(PRIOR_VARIANCES_2D)
        pg.add(gtsam.PriorFactorPose2(k0, vals.atPose2(k0), noise), "prior", base_noise=noise)


def optimize_g2o(path: Path, out: Path, cfg: OptimizeConfig) -> dict[str, Any]:
    """Read, initialize (``cfg.init``), solve (``cfg.smoother``) and write trajectory, graph and report."""
    t0 = time.perf_counter()
    pg = read_g2o(path)
    t_read = time.perf_counter() - t0
    init = initialize(pg, cfg.init)
    add_gauge_prior(pg, init)
    if cfg.smoother == "batch":
        res = solve_batch(pg, cfg.batch, initial=init)
    else:
        pg.initial = init
        res = solve(pg, cfg.smoother, isam2=cfg.isam2, fixed_lag=cfg.fixed_lag)
    traj = Trajectory(pg.stamps_array(), pg.poses(res.values))
    report: dict[str, Any] = {
        "input": str(path),
        "dimension": 3 if pg.is3d else 2,
        "graph": {"n_keyframes": pg.n_keyframes, "n_factors": len(pg), "factors_by_source": pg.source_counts()},
        "init": cfg.init,
        "smoother": cfg.smoother,
        "result": {"error_initial": res.error_initial, "error_final": res.error_final, "iterations": res.iterations,
                   "time_s": res.time_s, "read_s": t_read},
        "residuals": pg.residual_report(res.values, res.used),
    }
    out.mkdir(parents=True, exist_ok=True)
    traj.write(out / "trajectory.tum")
    write_g2o(pg, res.values, out / "graph.g2o")
    save_config(cfg, out / "config.yaml")
    write_json(out / "report.json", report)
    artifacts = {"title": path.name, "report": {"graph": report["graph"], "variants": {
        f"{cfg.smoother}": {"residuals": report["residuals"], "time_s": res.time_s}}},
        "groundtruth": None, "trajectories": {cfg.smoother: traj}, "gnss_stamps": np.zeros(0),
        "gnss_enu": np.zeros((0, 3)), "gnss_fix": np.array([], dtype=str), "gnss_rejected": {},
        "world": None, "graph": pg, "values": res.values}
    if cfg.html:
        from fieldgraph import report as report_mod

        report_mod.write_html(out / "report.html", [artifacts])
    if cfg.rerun:
        from fieldgraph import viz

        viz.write_recording(out / "recording.rrd", artifacts)
    return report
