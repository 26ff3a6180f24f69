"""iSAM2 update time per keyframe (median, p99) at the demo size and at ~20k keyframes.

The graph is the real one: the synthetic orchard simulated, read back from its run folder and built
by ``slam.build`` (VO front/rear, wheel, GNSS). The baseline beside it is the batch LM solve of the
same graph (its total time, and its time divided by the number of keyframes).

    .venv/bin/python bench/isam2_timing.py [--json PATH] [--large-rows 24] [--skip-large]
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np

from eval.simulate import simulate_run
from eval.world import BlockConfig
from slam.build import GraphConfig, build_graph
from slam.datasets import RunFolder
from slam.smoothers import solve_batch, solve_isam2


def measure(name: str, block: BlockConfig, keyframe_dt_s: float, preset: str = "net") -> dict[str, float]:
    with tempfile.TemporaryDirectory() as d:
        simulate_run(d, seed=0, preset=preset, block=block)
        pg, _ = build_graph(RunFolder(d).inputs(), GraphConfig(keyframe_dt_s=keyframe_dt_s))
    t0 = time.perf_counter()
    b = solve_batch(pg)
    t_batch = time.perf_counter() - t0
    i = solve_isam2(pg)
    ms = i.update_times_s * 1e3
    rms = float(np.sqrt(np.mean(np.sum((b.poses[:, :3, 3] - i.poses[:, :3, 3]) ** 2, axis=1))))
    return {
        "case": name, "keyframes": pg.n_keyframes, "factors": len(pg),
        "isam2_median_ms": float(np.median(ms)), "isam2_p99_ms": float(np.percentile(ms, 99)),
        "isam2_max_ms": float(ms.max()), "isam2_total_s": i.time_s,
        "batch_total_s": t_batch, "batch_per_keyframe_ms": 1e3 * t_batch / pg.n_keyframes,
        "isam2_vs_batch_rms_m": rms,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--json", type=Path)
    ap.add_argument("--large-rows", type=int, default=24)
    ap.add_argument("--large-length", type=float, default=150.0)
    ap.add_argument("--skip-large", action="store_true")
    args = ap.parse_args()
    rows = [measure("demo block (8 x 60 m)", BlockConfig(), 0.5)]
    if not args.skip_large:
        large = BlockConfig(n_rows=args.large_rows, row_length_m=args.large_length, net_rows=(4, 11))
        rows.append(measure(f"large block ({args.large_rows} x {args.large_length:.0f} m)", large, 0.39))
    hdr = f"{'case':<28} {'keyframes':>9} {'factors':>8} {'iSAM2 med ms':>12} {'p99 ms':>8} {'max ms':>8} " \
          f"{'iSAM2 tot s':>11} {'batch tot s':>11} {'batch ms/kf':>11} {'iSAM2-batch m':>13}"
    print(hdr)
    for r in rows:
        print(f"{r['case']:<28} {r['keyframes']:>9d} {r['factors']:>8d} {r['isam2_median_ms']:>12.3f} "
              f"{r['isam2_p99_ms']:>8.2f} {r['isam2_max_ms']:>8.2f} {r['isam2_total_s']:>11.2f} "
              f"{r['batch_total_s']:>11.2f} {r['batch_per_keyframe_ms']:>11.3f} {r['isam2_vs_batch_rms_m']:>13.4f}")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
