"""Mesh renderer timing: per-stage cost of one 640x480 view, and a corridor drive rendered on 2 workers.

(a) Scene: build time and triangle counts of the default 8-row x 60 m block (vineyard and orchard).
(b) One cam_front view (640x480, 1 ray-casting thread) in a corridor, median of N runs per stage:
    Embree BVH build, ray cast, shading + texture (+ net layer; RGB, and the one-channel gray path
    of the stereo cameras), noise, gamma/8-bit, PNG write (level 1). Beside it: the budget of the
    task (<= ~60 ms per view) and ``eval.tag_render`` (a tag-only warp renderer, 3.5 ms, no geometry).
(c) ``render_run`` of one 60 m corridor pass at 10 Hz (cam_front and cam_rear stereo, cam_side
    RGB-D: 5 images per frame) on 2 worker processes: frames/s and total seconds; then the same
    again from the content cache.

    .venv/bin/python bench/render.py [--runs 5] [--seconds S (limit the drive)] [--json PATH]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from eval.render import _GRAY_W, Renderer
from eval.render_run import RenderConfig, render_run
from eval.scene import SceneConfig, build_scene
from eval.simulate import SimConfig, build_rig
from eval.tag_render import Sensor, _add_noise, _encode
from eval.world import build_world, plan_path
from slam.trajectory import Trajectory


def _median_ms(fn, runs: int) -> float:  # type: ignore[no-untyped-def]
    out = []
    for _ in range(runs):
        t = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t)
    return 1e3 * float(np.median(out))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--seconds", type=float, default=None, help="render only this many seconds of the pass")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    res: dict[str, object] = {"machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cpus"}

    # (a) scene
    world = build_world()
    print("== (a) scene (default block, 8 rows x 60 m)")
    print(f"{'crop':<10} {'build s':>8} {'triangles':>10}  per material")
    scenes = {}
    for crop in ("vineyard", "orchard"):
        t = time.perf_counter()
        scenes[crop] = build_scene(world, SceneConfig(crop=crop), seed=0)
        dt = time.perf_counter() - t
        c = scenes[crop].triangle_counts()
        res[f"scene_{crop}"] = {"build_s": dt, "triangles": c}
        detail = ", ".join(f"{k} {v}" for k, v in c.items() if k != "total" and v)
        print(f"{crop:<10} {dt:8.2f} {c['total']:10d}  {detail}")
    scene = scenes["vineyard"]

    # (b) one view
    rig = build_rig(SimConfig(), world)
    plan = plan_path(world)
    cam = rig.cameras["cam_front"]
    p = plan.passes[2]
    T = plan.sample(np.array([0.5 * (p.t_start + p.t_end)]))[0] @ cam.T_base_cam
    t = time.perf_counter()
    r = Renderer(scene, "sunny", nthreads=1)
    bvh_s = time.perf_counter() - t
    r.render(cam.model, T)  # warm-up (Embree builds lazily on the first cast)
    hits = r.cast(cam.model, T)
    rad, _, _ = r._shade(cam.model, hits, _GRAY_W)
    img = rad.reshape(480, -1)
    rng = np.random.default_rng(0)
    stages = {
        "ray cast": _median_ms(lambda: r.cast(cam.model, T), args.runs),
        "shading + texture (RGB)": _median_ms(lambda: r._shade(cam.model, hits), args.runs),
        "shading + texture (gray)": _median_ms(lambda: r._shade(cam.model, hits, _GRAY_W), args.runs),
        "noise (gray)": _median_ms(lambda: _add_noise(img.copy(), 1 / 255, Sensor().full_well_e, rng), args.runs),
        "gamma + 8 bit (gray)": _median_ms(lambda: _encode(img.copy(), 2.2), args.runs),
    }
    view = r.render(cam.model, T, gray=True, noise=True, rng=rng)
    with tempfile.TemporaryDirectory() as d:
        path = str(Path(d) / "x.png")
        stages["png write (gray)"] = _median_ms(
            lambda: cv2.imwrite(path, view.image, [cv2.IMWRITE_PNG_COMPRESSION, 1]), args.runs)
    stages["render() total, gray + noise"] = _median_ms(
        lambda: r.render(cam.model, T, gray=True, noise=True, rng=rng), args.runs)
    res["view_ms"] = stages
    res["bvh_build_s"] = bvh_s
    print(f"\n== (b) one cam_front view, 640x480, corridor 2, 1 thread (median of {args.runs}); BVH build {bvh_s:.2f} s")
    print(f"{'stage':<30} {'ours ms':>8}")
    for k, v in stages.items():
        print(f"{k:<30} {v:8.1f}")
    print(f"{'task budget per view':<30} {60.0:8.1f}")
    print(f"{'eval.tag_render (tag only)':<30} {3.5:8.1f}")

    # (c) a corridor drive
    t1 = p.t_end if args.seconds is None else min(p.t_end, p.t_start + args.seconds)
    tt = np.arange(p.t_start, t1 + 1e-9, 0.02)
    gt = Trajectory(1_700_000_000.0 + tt, plan.sample(tt))
    with tempfile.TemporaryDirectory() as d:
        cfg = RenderConfig(n_workers=args.workers, cache_dir=str(Path(d) / "cache"))
        s = render_run(Path(d) / "run", world, scene, rig, gt, {}, cfg, seed=0)
        s2 = render_run(Path(d) / "run2", world, scene, rig, gt, {}, cfg, seed=0)
    res["drive"] = {"seconds": float(t1 - p.t_start), "frames": s.n_frames, "wall_s": s.wall_s,
                    "frames_per_s": s.n_frames / s.wall_s, "cached_wall_s": s2.wall_s, "workers": args.workers}
    print(f"\n== (c) render_run of corridor 2 ({t1 - p.t_start:.0f} s, 10 Hz, 5 images per frame, {args.workers} workers)")
    print(f"{'frames':>7} {'total s':>8} {'frames/s':>9} {'images/s':>9} {'from cache s':>13}")
    print(f"{s.n_frames:7d} {s.wall_s:8.1f} {s.n_frames / s.wall_s:9.2f} {5 * s.n_frames / s.wall_s:9.2f} {s2.wall_s:13.2f}")
    if args.json:
        args.json.write_text(json.dumps(res, indent=1) + "\n")


if __name__ == "__main__":
    main()
