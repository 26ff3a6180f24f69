"""VO on real images: monocular two-view motion on KITTI vs its ground truth, stereo VO on EuRoC vs the gyro.

KITTI (``../shared/data/kitti_odometry_mono_snippets/KITTI_sequence_1``, 51 left frames, 1226x370,
10 Hz): per frame pair, ``slam.mono_vo.MonoVO`` gives a rotation and a translation direction; the
errors are the angle of ``R_gt^T R_est`` and the angle between the unit translations (deg). Baseline
beside it: the same tracks through OpenCV's reference calls alone (``findEssentialMat`` RANSAC +
``recoverPose``, no Sampson refinement).

EuRoC (``../shared/data/euroc_v101_micro_stereo_imu``, 12 stereo frames of V1_01, 20 Hz, rectified on
read): ``slam.vo.run_vo`` against the gyro integrated between the frame stamps (midpoint rate,
``R <- R Exp(w dt)``), rotated into the rectified left camera with ``T_body_left``. The MAV sits on
the ground here (accelerometer norm 9.78 m/s^2 throughout, rotors spinning up: the gyro's spread grows
but its mean does not move), so the true rotation is ~0 and the raw gyro integral is its bias: about
0.08 rad/s on z, 2.5 deg over the 0.55 s snippet. The bias is therefore taken as the mean rate over
the static second *after* the last frame (the snippet holds no IMU before its first) and reported
beside the raw comparison. Baseline beside ours: the stereo matcher before issue 4's change (KLT from
zero disparity, no gain compensation), for the keyframe's stereo point count.

    .venv/bin/python bench/vo_real.py [--json out/vo_real.json]
"""

from __future__ import annotations

import sys
from pathlib import Path

if sys.path and Path(sys.path[0]).resolve() == Path(__file__).resolve().parent:
    del sys.path[0]

import argparse
import json
import time
from typing import Any

import numpy as np
import numpy.typing as npt

from slam import se3
from slam.datasets import EurocStereo, KittiMono
from slam.imu import integrate_gyro
from slam.mono_vo import MonoVoConfig, direction_error_deg, rotation_error_deg, run_mono_vo
from slam.trajectory import atomic_write_text
from slam.vo import VoConfig, plain_klt_config, run_vo

NDArrayF = npt.NDArray[np.float64]
DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
KITTI = DATA / "kitti_odometry_mono_snippets" / "KITTI_sequence_1"
EUROC = DATA / "euroc_v101_micro_stereo_imu"


def _stats(x: list[float]) -> dict[str, float]:
    a = np.asarray(x)
    return {"mean": float(a.mean()), "median": float(np.median(a)), "max": float(a.max())}


def kitti() -> dict[str, Any]:
    src = KittiMono(KITTI)
    gt = src.groundtruth()
    assert gt is not None
    out: dict[str, Any] = {}
    for name, cfg in (("opencv E+recoverPose", MonoVoConfig(refine_iterations=0)), ("ours (+ Sampson refine)", MonoVoConfig())):
        t = time.perf_counter()
        steps = run_mono_vo(src, cfg)
        ms = (time.perf_counter() - t) * 1e3 / len(steps)
        rot, dirs, failed = [], [], []
        for i, s in enumerate(steps[1:], 1):
            if not s.ok:
                failed.append(f"{i}:{s.reason}")
                continue
            T_gt = se3.inv(gt.poses[i - 1]) @ gt.poses[i]
            rot.append(rotation_error_deg(s.R_prev_curr, T_gt[:3, :3]))
            dirs.append(direction_error_deg(s.t_dir_prev_curr, T_gt[:3, 3]))
        out[name] = {"rot_err_deg": _stats(rot), "dir_err_deg": _stats(dirs), "failed": failed, "ms_per_frame": ms,
                     "min_inliers": min(s.n_inliers for s in steps[1:]), "n_pairs": len(steps) - 1}  # fmt: skip
    return out


def euroc() -> dict[str, Any]:
    src = EurocStereo(EUROC)
    imu = src.imu()
    t_last = float(src.stamps[-1])
    bias = imu.gyro[imu.stamps > t_last].mean(axis=0)
    R_body_left = src.T_body_left[:3, :3]

    def gyro_cam(t0: float, t1: float, gyro: NDArrayF) -> NDArrayF:
        R_b0_b1 = integrate_gyro(imu.stamps, gyro, t0, t1)
        return R_body_left.T @ R_b0_b1 @ R_body_left  # the same rotation, in the rectified left camera

    out: dict[str, Any] = {"gyro_bias_rad_s": bias.tolist()}
    for name, cfg in (("before (klt, no gain)", plain_klt_config()), ("ours", VoConfig())):
        traj, steps = run_vo(src, cfg)
        per_step = []
        for k in range(1, len(steps)):
            t0, t1 = float(src.stamps[k - 1]), float(src.stamps[k])
            R_vo = steps[k].T_prev_curr[:3, :3]
            R_raw, R_corr = gyro_cam(t0, t1, imu.gyro), gyro_cam(t0, t1, imu.gyro - bias)
            per_step.append({
                "vo_deg": rotation_error_deg(R_vo, np.eye(3)), "gyro_raw_deg": rotation_error_deg(R_raw, np.eye(3)),
                "gyro_deg": rotation_error_deg(R_corr, np.eye(3)), "diff_raw_deg": rotation_error_deg(R_vo, R_raw),
                "diff_deg": rotation_error_deg(R_vo, R_corr), "ok": steps[k].ok, "inliers": steps[k].n_inliers,
            })  # fmt: skip
        t0, t1 = float(src.stamps[0]), t_last
        R_vo = traj.poses[-1][:3, :3]
        R_raw, R_corr = gyro_cam(t0, t1, imu.gyro), gyro_cam(t0, t1, imu.gyro - bias)
        out[name] = {
            "keyframe_stereo_points": steps[0].n_stereo,
            "min_inliers": min(s.n_inliers for s in steps[1:]),
            "total": {
                "vo_deg": rotation_error_deg(R_vo, np.eye(3)),
                "gyro_raw_deg": rotation_error_deg(R_raw, np.eye(3)),
                "gyro_deg": rotation_error_deg(R_corr, np.eye(3)),
                "diff_raw_deg": rotation_error_deg(R_vo, R_raw),
                "diff_deg": rotation_error_deg(R_vo, R_corr),
            },  # fmt: skip
            "max_step_diff_deg": max(p["diff_deg"] for p in per_step),
            "max_step_diff_raw_deg": max(p["diff_raw_deg"] for p in per_step),
            "per_step": per_step,
        }
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", type=Path, help="write every number to this JSON file")
    args = ap.parse_args(argv)

    k = kitti()
    print("KITTI odometry snippet (51 frames, 50 pairs): frame-to-frame motion vs ground truth, deg")
    print(f"{'method':<26} {'rot mean':>9} {'rot med':>8} {'rot max':>8} {'dir mean':>9} {'dir med':>8} {'dir max':>8}"
          f" {'min inl':>8} {'ms/frame':>9} failed")  # fmt: skip
    for name, r in k.items():
        re, de = r["rot_err_deg"], r["dir_err_deg"]
        print(f"{name:<26} {re['mean']:9.4f} {re['median']:8.4f} {re['max']:8.4f} {de['mean']:9.3f} {de['median']:8.3f}"
              f" {de['max']:8.3f} {r['min_inliers']:8d} {r['ms_per_frame']:9.1f} {','.join(r['failed']) or '-'}")  # fmt: skip

    e = euroc()
    b = e["gyro_bias_rad_s"]
    print()
    print(f"EuRoC V1_01 snippet (12 stereo frames, 0.55 s): stereo VO rotation vs integrated gyro, deg "
          f"(gyro bias from the static second after: {b[0]:+.4f} {b[1]:+.4f} {b[2]:+.4f} rad/s)")  # fmt: skip
    print(f"{'matcher':<22} {'kf pts':>7} {'min inl':>8} {'VO total':>9} {'gyro raw':>9} {'gyro-bias':>10}"
          f" {'diff raw':>9} {'diff':>7} {'max step diff':>14} {'(raw)':>7}")  # fmt: skip
    for name in ("before (klt, no gain)", "ours"):
        r = e[name]
        t = r["total"]
        print(f"{name:<22} {r['keyframe_stereo_points']:7d} {r['min_inliers']:8d} {t['vo_deg']:9.3f} {t['gyro_raw_deg']:9.3f}"
              f" {t['gyro_deg']:10.3f} {t['diff_raw_deg']:9.3f} {t['diff_deg']:7.3f} {r['max_step_diff_deg']:14.3f}"
              f" {r['max_step_diff_raw_deg']:7.3f}")  # fmt: skip
    print()
    print("ours per step: " + "  ".join(f"{p['vo_deg']:.3f}/{p['gyro_deg']:.3f}" for p in e["ours"]["per_step"])
          + "  (VO/gyro-bias deg)")  # fmt: skip
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_text(args.json, json.dumps({"kitti": k, "euroc": e}, indent=2) + "\n")
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
