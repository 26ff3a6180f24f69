"""Tag pose error vs distance and view angle (the paper's Fig. 5 experiment), and the fitted error model.

Renders the sweep of :mod:`eval.tag_error` (ZED HD720, 0.16 m tag36h11; rings 0.30 and 0.50 m in 12
sections of 15 deg, plus 0.4 / 0.7 / 1.0 / 1.5 m for the fit), detects with AprilTag 3, solves IPPE,
prints the per-cell table, fits :class:`tags.error_model.TagErrorModel`, prints its parameters, the fit
residuals, the default gate and the acceptance checks, and writes ``tags/data/error_model.json``.

    .venv/bin/python bench/tag_error_model.py [--trials 30] [--extra-trials 15] [--workers 2]
        [--seed 0] [--figure PATH] [--json PATH] [--out tags/data/error_model.json]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import time
from pathlib import Path

import numpy as np

from eval.tag_error import CellStats, SweepConfig, default_workers, look_at_tag, run_sweep
from eval.tag_render import render_tag, zed_camera
from slam.camera import CameraModel
from tags.error_model import D0_M, DEFAULT_PATH, TagErrorModel


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--trials", type=int, default=SweepConfig.trials_per_cell, help="trials per cell, 0.30/0.50 m rings")
    ap.add_argument("--extra-trials", type=int, default=SweepConfig.extra_trials_per_cell, help="trials per cell, extra rings")
    ap.add_argument("--workers", type=int, default=default_workers())
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--camera", choices=("hd720", "vga"), default="hd720")
    ap.add_argument("--figure", type=Path, help="write the Fig. 5-like PNG here")
    ap.add_argument("--json", type=Path, help="write the table and the model here as well")
    ap.add_argument("--out", type=Path, default=DEFAULT_PATH, help="where the fitted model goes")
    args = ap.parse_args()

    cfg = SweepConfig(trials_per_cell=args.trials, extra_trials_per_cell=args.extra_trials, workers=args.workers,
                      seed=args.seed, camera=args.camera)
    print(f"render timing (one core): {_render_timing(cfg)}")
    res = run_sweep(cfg)
    n_trials = sum(c.n for c in res.cells)
    print(f"sweep: {n_trials} trials in {res.wall_s:.1f} s on {cfg.workers} workers "
          f"({1e3 * res.wall_s * cfg.workers / n_trials:.1f} ms per trial per worker)")
    print()
    print(format_table(res.cells, cfg.distances_m))
    print()
    print(format_extra(res.cells, cfg.extra_distances_m))

    meta = {"sweep": dataclasses.asdict(cfg), "wall_s": res.wall_s, "cells": [c.to_dict() for c in res.cells]}
    model = TagErrorModel.fit(res.cells, meta=meta)
    print()
    print(format_model(model))
    gate = model.default_gate()
    print(f"default gate (ratio {gate.ratio:g} x the error at {D0_M:.2f} m on the normal): "
          f"max distance {gate.max_distance_m:.3f} m ({gate.limited_by['distance']}), "
          f"max view angle {gate.max_view_angle_deg:.1f} deg ({gate.limited_by['angle']}) -> "
          f"distance_tol {gate.distance_tol_m:.3f} m, lateral_tol {gate.lateral_tol_m:.3f} m, "
          f"angle_tol {gate.angle_tol_deg:.1f} deg")
    print()
    for line in acceptance(res.cells):
        print(line)

    model.save(args.out)
    # The measured cells beside the model, so reports can show the sweep (figure + table) it was fitted on.
    sweep_path = args.out.with_name("error_sweep.json")
    sweep_path.write_text(json.dumps({"cells": meta["cells"]}, indent=1, default=float) + "\n")
    print(f"\nwrote {args.out} and {sweep_path}")
    if args.figure:
        from fieldgraph.tag_figures import plot_error_sweep

        plot_error_sweep(res.cells, args.figure, cfg.distances_m, model)
        print(f"wrote {args.figure}")
    if args.json:
        args.json.write_text(json.dumps({"cells": meta["cells"], "model": json.loads(model.to_json()),
                                         "gate": dataclasses.asdict(gate)}, indent=1, default=float))


def format_table(cells: list[CellStats], rings: tuple[float, ...]) -> str:
    """Rows = angle sections, columns = the rings: detection rate, median translation (mm), angle (deg)."""
    by = {(round(c.distance_m, 6), round(c.angle_deg, 6)): c for c in cells}
    angles = sorted({round(c.angle_deg, 6) for c in cells})
    head = f"{'section (deg)':>14} | " + " | ".join(f"{d:.2f} m: det %   t mm  rot deg" for d in rings)
    lines = [head, "-" * len(head)]
    for a in angles:
        row = []
        for d in rings:
            c = by.get((round(d, 6), a))
            if c is None:
                row.append(" " * 29)
                continue
            row.append(f"{'':6} {100 * c.detect_rate:5.0f} {_f(c.median_trans_mm, 6, 3)} {_f(c.median_rot_deg, 8, 3)}")
        lo, hi = a - 7.5, a + 7.5
        lines.append(f"{f'{lo:+.0f}..{hi:+.0f}':>14} | " + " | ".join(row))
    return "\n".join(lines)


def format_extra(cells: list[CellStats], rings: tuple[float, ...]) -> str:
    """Extra rings, summarized: |angle| <= 30, 30-60, > 60 deg."""
    lines = [f"{'ring':>6} {'|angle|':>9} {'n':>4} {'det %':>6} {'med t mm':>9} {'rms t mm':>9} {'med rot deg':>12}"]
    for d in sorted({*rings}):
        for lo, hi in ((0, 30), (30, 60), (60, 90)):
            cs = [c for c in cells if abs(c.distance_m - d) < 1e-9 and lo <= abs(c.angle_deg) < hi]
            if not cs:
                continue
            n = sum(c.n for c in cs)
            det = sum(c.n_detected for c in cs) / max(n, 1)
            w = np.array([c.n_pose for c in cs], dtype=float)
            ok = w > 0
            mt = np.average([c.median_trans_mm for c, k in zip(cs, ok) if k], weights=w[ok]) if ok.any() else math.nan
            rt = math.sqrt(np.average([c.rms_trans_mm**2 for c, k in zip(cs, ok) if k], weights=w[ok])) if ok.any() else math.nan
            mr = np.average([c.median_rot_deg for c, k in zip(cs, ok) if k], weights=w[ok]) if ok.any() else math.nan
            lines.append(f"{d:6.2f} {f'{lo}-{hi}':>9} {n:4d} {100 * det:6.0f} {_f(mt, 9, 3)} {_f(rt, 9, 3)} {_f(mr, 12, 3)}")
    return "\n".join(lines)


def format_model(model: TagErrorModel) -> str:
    t, r = model.trans, model.rot
    fit = model.meta.get("fit", {})
    lines = [
        "fitted model: rms = sqrt((c^2 + a^2 (d/0.30)^(2p) / (1 + e (d/0.30)^2 sin^2 th)) (1 + b tan^2 th))",
        f"  translation: a = {1e3 * t.a:.3f} mm, b = {t.b:.4f}, e = {t.e:.3f}, c = {1e3 * t.c:.3f} mm, p = {t.p:.2f}",
        f"  rotation:    a = {math.degrees(r.a):.4f} deg, b = {r.b:.4f}, e = {r.e:.3f}, "
        f"c = {math.degrees(r.c):.4f} deg, p = {r.p:.2f}",
        f"  line-of-sight share of the translation error: {model.los_fraction:.3f}; "
        f"share of the rotation error about the normal: {model.normal_rot_fraction:.3f}",
    ]
    for q in ("trans", "rot"):
        if q in fit:
            f = fit[q]
            lines.append(f"  fit residual ({q}, {fit['n_cells']} cells): rms |log(model/data)| = {f['rms_log_residual']:.3f} "
                         f"(weighted {f['weighted_rms_log_residual']:.3f}, max {f['max_abs_log_residual']:.3f})")
    lines.append("  predicted rms translation (mm) / rotation (deg):")
    for d in (0.30, 0.50, 1.0):
        vals = "  ".join(f"{a:>2d} deg {1e3 * float(model.rms_trans_m(d, a)):6.2f} / "
                         f"{math.degrees(float(model.rms_rot_rad(d, a))):5.3f}" for a in (0, 30, 60, 75))
        lines.append(f"    {d:.2f} m: {vals}")
    return "\n".join(lines)


def acceptance(cells: list[CellStats]) -> list[str]:
    """Issue 3 acceptance of the synthetic sweep: <= 2 mm at 0.30 m on the normal; growth with angle and distance."""
    def ring(d: float) -> list[CellStats]:
        return [c for c in cells if abs(c.distance_m - d) < 1e-9 and c.n_pose > 0]

    def band(cs: list[CellStats], lo: float, hi: float, key: str) -> float:
        sel = [c for c in cs if lo <= abs(c.angle_deg) < hi]
        w = np.array([c.n_pose for c in sel], dtype=float)
        return float(np.average([getattr(c, key) for c in sel], weights=w)) if sel else math.nan

    r30, r50 = ring(0.30), ring(0.50)
    normal30 = band(r30, 0, 15, "median_trans_mm")
    out = [f"[{'PASS' if normal30 <= 2.0 else 'FAIL'}] 0.30 m on the normal (|angle| < 15 deg): "
           f"median translation error {normal30:.3f} mm <= 2 mm"]
    for key, unit in (("median_trans_mm", "mm"), ("median_rot_deg", "deg")):
        a30 = [band(r30, lo, lo + 30, key) for lo in (0, 30, 60)]
        a50 = [band(r50, lo, lo + 30, key) for lo in (0, 30, 60)]
        grows_d = all(b > a for a, b in zip(a30, a50))
        grows_a = a30[2] > a30[0] and a50[2] > a50[0]
        out.append(f"[{'PASS' if grows_d else 'FAIL'}] {key} grows with distance: 0.30 m "
                   + ", ".join(f"{v:.3f}" for v in a30) + " vs 0.50 m " + ", ".join(f"{v:.3f}" for v in a50)
                   + f" {unit} (|angle| 0-30, 30-60, 60-90)")
        out.append(f"[{'PASS' if grows_a else 'FAIL'}] {key} grows with angle (60-90 vs 0-30) at 0.30 m and 0.50 m")
    return out


def _render_timing(cfg: SweepConfig) -> str:
    rng = np.random.default_rng(0)
    out = []
    # The simulated rig's 640x480 camera (docs/run_folder.md) and the two ZED presets.
    for cam in (CameraModel(640, 480, 350.0, 350.0, 319.5, 239.5), zed_camera("vga"), zed_camera("hd720")):
        T = look_at_tag(0.40, 30.0)
        render_tag(cam, T, cfg.tag_id, cfg.tag_size_m, rng, blur_px=0.5)
        ts = []
        for _ in range(20):
            t0 = time.perf_counter()
            render_tag(cam, T, cfg.tag_id, cfg.tag_size_m, rng, blur_px=0.5)
            ts.append(time.perf_counter() - t0)
        out.append(f"{cam.width}x{cam.height} {1e3 * float(np.median(ts)):.1f} ms")
    return ", ".join(out) + " median per frame (0.40 m, 30 deg)"


def _f(v: float, width: int, prec: int) -> str:
    return f"{'-':>{width}}" if not math.isfinite(v) else f"{v:{width}.{prec}f}"


if __name__ == "__main__":
    main()
