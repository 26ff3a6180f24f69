"""Stereo VO throughput on ONE core at 640x480: frames/s and a per-stage timing table, ours beside a baseline.

Sequences:

- ``euroc``: the 12 rectified EuRoC V1_01 pairs (``../shared/data/euroc_v101_micro_stereo_imu``)
  centre-cropped from 752x480 to 640x480 (a crop keeps the rectified intrinsics, ``cx`` shifts), played
  forward and backward to ~200 frames. The MAV barely moves there, so the VO's own rules make almost
  every frame a tracking-only one; each configuration is therefore also timed with a keyframe at
  *every* frame (``kf_min_inliers`` out of reach: detection and stereo matching each frame, the
  worst case; a robot at 1 m/s and 10 Hz with ``kf_max_translation_m`` 0.5 m makes one per 5).
- ``vineyard``: a rendered vineyard corridor (``eval.scene.build_scene`` + ``eval.render.Renderer``,
  ``render_stereo``), 10 Hz at 1 m/s down one row, if the renderer is installed (``--no-render``
  skips it; rendering is done before the clock starts).

Single core: ``OMP_NUM_THREADS`` & co. are set to 1 before numpy is imported, ``cv2.setNumThreads(1)``
and the process is pinned to one CPU (``os.sched_setaffinity``). Every configuration is timed in
the same run: ``before`` is the VO as it was before issue 4 (KLT stereo from zero disparity, no
gain compensation, frame-to-frame KLT, no pre-smoothing, no photometric refinement:
``slam.vo.plain_klt_config()``), ``ours`` the current defaults, ``ours, PnP only``
the defaults without the photometric keyframe refinement (``photometric=False``), ``ours, stop 20's
settings`` the defaults with the temporal KLT started from the previous positions on the whole
pyramid (``klt_predicted_levels`` None) and the block matcher's uniqueness check on
(``PhotoConfig.uniqueness_ratio`` 10), as until stop 21; ``ours, full-pyramid check (stop 19)``
also with the forward-backward check's backward pass on the whole KLT pyramid (``fb_levels`` None,
as until stop 20), ``ours, translation from tracks (stop 18)`` the refinement as it was
before the translation-only alignment on refined depths (``refit_tracks`` forward,
``PhotoConfig.refine_iterations`` 0), ``ours, 1 keyframe aligned (stop 17)`` as it was before
``photo_window`` too (both with stop 19's tracking). Stops 20 and 21 also made the alignment's inner
loop and the stereo row search cheaper with the same results, so the older settings run faster
here than they did then. The stage times
are each step's ``VoStep.timings_ms``; a stage's median and p95 are over the frames where it ran
(detect, stereo and photo only run on keyframes).

    .venv/bin/python bench/vo.py [--no-render] [--repeats 3] [--json out/vo.json]
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

if sys.path and Path(sys.path[0]).resolve() == Path(__file__).resolve().parent:
    del sys.path[0]

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS"):
    os.environ[_var] = "1"  # before numpy is imported: its BLAS reads these once

import argparse  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402
from dataclasses import replace  # noqa: E402
from typing import Any  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402
import numpy.typing as npt  # noqa: E402

from slam.camera import CameraModel, StereoCamera  # noqa: E402
from slam.datasets import EurocStereo  # noqa: E402
from slam.photometric import PhotoConfig  # noqa: E402
from slam.trajectory import atomic_write_text  # noqa: E402
from slam.vo import StereoVO, VoConfig, plain_klt_config  # noqa: E402

Image = npt.NDArray[np.uint8]
EUROC = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "euroc_v101_micro_stereo_imu"
STAGES = ("check", "detect", "stereo", "track", "pnp", "photo", "total")
# Each older stop's settings: the next stop's with what that stop changed put back.
_STOP20 = VoConfig(klt_predicted_levels=None, photo=PhotoConfig(uniqueness_ratio=10))
_STOP19 = replace(_STOP20, fb_levels=None)
_STOP18 = replace(_STOP19, refit_tracks="forward", photo=replace(_STOP20.photo, refine_iterations=0))
CONFIGS = {
    "before": plain_klt_config(),
    "ours": VoConfig(),
    "ours, PnP only": VoConfig(photometric=False),
    "ours, stop 20's settings": _STOP20,
    "ours, full-pyramid check (stop 19)": _STOP19,
    "ours, translation from tracks (stop 18)": _STOP18,
    "ours, 1 keyframe aligned (stop 17)": replace(_STOP18, photo_window=1),
    "before, kf every frame": plain_klt_config(kf_min_inliers=10**6),
    "ours, kf every frame": replace(VoConfig(), kf_min_inliers=10**6),
}
W, H = 640, 480


def euroc_sequence(n_frames: int = 200) -> tuple[StereoCamera, list[tuple[Image, Image]]]:
    """EuRoC pairs cropped to 640x480 and played 0..11, 10..1, 0..11, ... (``n_frames`` of them)."""
    src = EurocStereo(EUROC)
    cam = src.camera.left
    x0 = (cam.width - W) // 2
    model = CameraModel(W, H, cam.fx, cam.fy, cam.cx - x0, cam.cy - (cam.height - H) // 2)
    y0 = (cam.height - H) // 2
    pairs = [(f.left[y0 : y0 + H, x0 : x0 + W].copy(), f.right[y0 : y0 + H, x0 : x0 + W].copy()) for f in src]
    n = len(pairs)
    order = list(range(n)) + list(range(n - 2, 0, -1))  # a ping-pong period of 2n - 2 frames
    return StereoCamera(model, model, src.camera.baseline_m), [pairs[order[i % len(order)]] for i in range(n_frames)]


def vineyard_sequence(n_frames: int = 100) -> tuple[StereoCamera, list[tuple[Image, Image]]]:
    """A rendered corridor: the front stereo camera driving 1 m/s down the middle of a row at 10 Hz."""
    from eval.render import Renderer, render_stereo
    from eval.scene import build_scene
    from eval.world import BlockConfig, build_world
    from slam import se3

    world = build_world(BlockConfig(n_rows=2, row_length_m=max(20.0, 0.1 * n_frames + 8.0), net_rows=None, qr_rows=()), seed=0)
    scene = build_scene(world, seed=0)
    renderer = Renderer(scene, "sunny", nthreads=0)
    model = CameraModel(W, H, 400.0, 400.0, 320.0, 240.0)
    camera = StereoCamera(model, model, 0.12)
    T_wb = world.T_world_block
    spacing = world.config.row_spacing_m
    # base_cam: camera 1.0 m up, looking along the block's x (optical z forward, x right, y down).
    R_base_cam = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    pairs = []
    rng = np.random.default_rng(0)
    for k in range(n_frames):
        xy_block = np.array([2.0 + 0.1 * k, 0.5 * spacing])
        xy = T_wb[:2, :2] @ xy_block + T_wb[:2, 3]
        z = float(world.terrain.height(xy[None])[0]) + 1.0
        T_world_base = se3.make_T(T_wb[:3, :3], [xy[0], xy[1], z])
        views = render_stereo(renderer, camera, T_world_base @ se3.make_T(R_base_cam), gray=True, noise=True, rng=rng)
        pairs.append((views[0].gray, views[1].gray))
    return camera, pairs


def time_vo(camera: StereoCamera, pairs: list[tuple[Image, Image]], config: VoConfig) -> dict[str, Any]:
    """Run the VO over ``pairs``; per-stage median / p95 ms and frames/s over the whole sequence."""
    vo = StereoVO(camera, config)
    times: dict[str, list[float]] = {s: [] for s in STAGES}
    n_kf = n_ok = 0
    inliers = []
    # Warm up OpenCV's lazy initialisation outside the clock.
    vo.process(-1.0, *pairs[0])
    vo.reset()
    for i, (left, right) in enumerate(pairs):
        step = vo.process(0.1 * i, left, right)
        n_kf += step.keyframe
        n_ok += step.ok
        if step.ok:
            inliers.append(step.n_inliers)
        for s in STAGES:
            v = step.timings_ms.get(s, 0.0)
            if v > 0.0 or s == "total":
                times[s].append(v)
    out: dict[str, Any] = {"frames": len(pairs), "keyframes": n_kf, "ok": n_ok,
                           "median_inliers": float(np.median(inliers)) if inliers else 0.0,
                           "fps": len(pairs) / (1e-3 * sum(times["total"]))}  # fmt: skip
    for s in STAGES:
        v = np.asarray(times[s]) if times[s] else np.zeros(1)
        out[s] = {"median_ms": float(np.median(v)), "p95_ms": float(np.percentile(v, 95)), "n": len(times[s])}
    return out


def _print(name: str, results: dict[str, dict[str, Any]]) -> None:
    print(f"\n{name}")
    head = f"{'config':<22} {'fps':>6} {'fps runs':>14} {'kf':>4} {'ok':>4} {'inl':>5}"
    for s in STAGES:
        head += f" {s + ' med':>11} {'p95':>6}"
    print(head)
    for cfg, r in results.items():
        runs = "/".join(f"{x:.0f}" for x in r.get("fps_runs", [r["fps"]]))
        line = f"{cfg:<22} {r['fps']:6.0f} {runs:>14} {r['keyframes']:4d} {r['ok']:4d} {r['median_inliers']:5.0f}"
        for s in STAGES:
            line += f" {r[s]['median_ms']:11.2f} {r[s]['p95_ms']:6.2f}"
        print(line)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=200, help="EuRoC frames (ping-pong)")
    ap.add_argument("--render-frames", type=int, default=60, help="rendered vineyard frames")
    ap.add_argument("--no-render", action="store_true", help="skip the rendered vineyard sequence")
    ap.add_argument("--json", type=Path, help="write every number to this JSON file")
    ap.add_argument("--repeats", type=int, default=3,
                    help="runs of every configuration, interleaved; the run with the median frames/s is reported")
    args = ap.parse_args(argv)

    cv2.setNumThreads(1)
    if hasattr(os, "sched_setaffinity"):  # Linux only; elsewhere the thread limits above still hold
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
    sequences = {"euroc": euroc_sequence(args.frames)}
    if not args.no_render:
        t = time.perf_counter()
        sequences["vineyard"] = vineyard_sequence(args.render_frames)
        print(f"(rendered {args.render_frames} vineyard frames in {time.perf_counter() - t:.0f} s, not timed)")
    print(f"stereo VO on one core (cv2 threads {cv2.getNumThreads()}, OMP_NUM_THREADS=1), 640x480, "
          f"stage times in ms (median over frames where it ran, p95)")  # fmt: skip
    report: dict[str, Any] = {}
    for seq, (camera, pairs) in sequences.items():
        # Interleaved repeats: a slow spell of this shared machine then hits every configuration alike.
        runs: dict[str, list[dict[str, Any]]] = {name: [] for name in CONFIGS}
        for _ in range(max(1, args.repeats)):
            for cfg_name, cfg in CONFIGS.items():
                runs[cfg_name].append(time_vo(camera, pairs, cfg))
        res = {}
        for cfg_name, rs in runs.items():
            fps = [r["fps"] for r in rs]
            res[cfg_name] = dict(rs[int(np.argsort(fps)[len(fps) // 2])], fps_runs=fps)
        _print(f"{seq}: {len(pairs)} frames, the median of {len(fps)} interleaved runs per configuration", res)
        report[seq] = res
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_text(args.json, json.dumps(report, indent=2) + "\n")
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
