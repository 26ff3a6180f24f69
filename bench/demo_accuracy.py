"""Accuracy of the fused smoother against its baselines on the demo block, every GNSS preset.

Runs exactly what ``fieldgraph demo`` runs (simulate -> build -> batch / GNC / iSAM2 / fixed-lag ->
EKF, GNSS-only and odometry-only baselines -> evaluate), prints the ATE table with the baselines
beside the smoother, per-zone errors, smoother agreement and the acceptance checks.

    .venv/bin/python bench/demo_accuracy.py [--seeds 0,1,2] [--vo sim|images] [--json PATH]

``--vo images`` runs ``fieldgraph demo --vo images``: the smaller rendered block, stereo VO on the
images instead of the simulated odometry (renders cached under ``$XDG_CACHE_HOME/fieldgraph``).
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np

from fieldgraph.config import OptimizeConfig
from fieldgraph.demo import acceptance, format_table, run_demo


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--seeds", default="0")
    ap.add_argument("--vo", choices=["sim", "images"], default="sim")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    seeds = [int(s) for s in args.seeds.split(",")]
    allres = {}
    for seed in seeds:
        with tempfile.TemporaryDirectory() as d:
            t0 = time.perf_counter()
            cfg = OptimizeConfig(html=False, rerun=False)
            summary = run_demo(Path(d), ["open", "net", "net-multipath"], seed=seed, config=cfg, vo=args.vo)
            dt = time.perf_counter() - t0
        reports = summary["reports"]
        print(f"== seed {seed} ({dt:.1f} s)")
        print(format_table(reports, acceptance(reports)))
        print("per-zone ATE RMSE (m), fused_batch / ekf / gnss_only:")
        for preset, r in reports.items():
            z = {v: r["variants"][v].get("per_zone_rmse_m", {}) for v in ("fused_batch", "ekf", "gnss_only")}
            zones = sorted(z["fused_batch"])
            print(f"  {preset:<14} " + "  ".join(
                f"{zn}: {z['fused_batch'][zn]:.3f} / {z['ekf'].get(zn, np.nan):.3f} / {z['gnss_only'].get(zn, np.nan):.3f}"
                for zn in zones))
        print("agreement (m):")
        for preset, r in reports.items():
            print(f"  {preset:<14} " + ", ".join(f"{k} {v:.4f}" for k, v in r.get("agreement", {}).items()))
        allres[seed] = {p: {"variants": {k: {kk: vv for kk, vv in v.items() if kk in ("ape_trans_m", "per_zone_rmse_m")}
                                         for k, v in r["variants"].items()},
                            "agreement": r.get("agreement")} for p, r in reports.items()}
        allres[seed]["acceptance"] = acceptance(reports)
        allres[seed]["time_s"] = dt
        allres[seed]["vo"] = {p: r.get("vo") for p, r in reports.items()}
    if args.json:
        args.json.write_text(json.dumps(allres, indent=2, default=float))


if __name__ == "__main__":
    main()
