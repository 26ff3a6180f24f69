"""``fieldgraph reconstruct`` end to end on the 3 m row of the Vinymap set-up (51 frames at 2 fps, 0.12 m/s).

The capture is ``eval.row_capture.capture_row(CaptureConfig(), seed)`` (640x480 RGB-D, the side
camera 0.95 m from a vineyard wall). The real code path (``fieldgraph.map_pipeline.MapPipeline``: load,
enhance, register, reconstruct, canopy, write) runs twice: on the ground-truth trajectory and on the
drifted ``trajectory.tum`` (0.5 % and 0.05 deg/m of drift, 5 mm jitter: what an optimized
trajectory hands over). Per stage wall seconds, process CPU seconds, and the distances of the map, the
mesh and the registered cameras to the truth (``evaluate_against_truth``). The paper's own figures
(Jetson Orin): its pipeline ~51 s, RTAB-Map ~30 s, ZED spatial mapping ~68 s for the same set-up.

    python bench/mapping_row.py [--out /tmp/fieldgraph_mapping_row] [--reuse] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from eval.row_capture import CaptureConfig, capture_row  # noqa: E402
from fieldgraph.map_pipeline import MapConfig, MapPipeline, evaluate_against_truth  # noqa: E402


def run(run_dir: Path, traj: Path, out: Path) -> dict[str, Any]:
    cfg = replace(MapConfig(), rerun=False, html=False)
    c0, t0 = time.process_time(), time.perf_counter()
    pipe = MapPipeline(run_dir, traj, cfg)
    result = pipe.run()
    pipe.write(out, result)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    ev = evaluate_against_truth(run_dir, result) or {}
    secs = dict(result.report["seconds"])
    recon = sum(secs[k] for k in ("load", "enhance", "register", "reconstruct", "write"))
    return {"seconds": secs, "reconstruction_s": recon, "wall_s": wall, "cpu_s": cpu, "evaluation": ev,
            "register": {k: result.report["register"][k] for k in ("n_scans", "n_accepted", "n_rejected", "rejections")},
            "triangles": result.report["reconstruct"]["triangles"], "cdi": result.report["canopy"]["cdi"]}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=Path("/tmp/fieldgraph_mapping_row"))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--reuse", action="store_true", help="keep a capture already rendered under --out")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    cap = args.out / "capture"
    if not (args.reuse and (cap / "capture.json").is_file()):
        capture_row(cap, CaptureConfig(), seed=args.seed)
    res = {name: run(cap, cap / f"{name}.tum", args.out / name) for name in ("groundtruth", "trajectory")}
    stages = ("load", "enhance", "register", "reconstruct", "write", "canopy")
    print("fieldgraph reconstruct, 3 m row, 51 frames 640x480 (wall seconds per stage)")
    print(f"{'poses':<13}" + "".join(f"{s:>12}" for s in stages) + f"{'recon total':>13}{'wall':>8}{'cpu':>8}")
    for name, r in res.items():
        print(f"{name:<13}" + "".join(f"{r['seconds'][s]:>12.2f}" for s in stages)
              + f"{r['reconstruction_s']:>13.2f}{r['wall_s']:>8.2f}{r['cpu_s']:>8.2f}")
    print("\naccuracy against the scene (m)")
    keys = ("map_rms_m", "mesh_rms_m", "mesh_median_m", "camera_seed_rms_m", "camera_registered_rms_m")
    print(f"{'poses':<13}" + "".join(f"{k:>25}" for k in keys) + f"{'ICP kept':>10}{'triangles':>11}{'CDI':>7}")
    for name, r in res.items():
        print(f"{name:<13}" + "".join(f"{r['evaluation'].get(k, float('nan')):>25.4f}" for k in keys)
              + f"{r['register']['n_accepted']:>6}/{r['register']['n_scans']:<3}{r['triangles']:>11}{r['cdi']:>7.3f}")
    if args.json:
        args.json.write_text(json.dumps(res, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
