"""Canopy separation on real vineyard images: IoU with the hand-labelled canopy masks.

The 12 RGB images of ``../shared/data/ecsd_vineyard_rgbd`` (RealSense D435, cv. Negroamaro, at fruit
set (Jul), before harvest (Sep) and at the start of leaf fall (Oct)) with their per-pixel labels
(canopy / grapes / background). Each pixel's colour goes through the same test the 3D pipeline applies
to points (``inspection.canopy.green_mask``); the published rule (HSV hue in (85, 200) deg and value
< 0.5) and the excess-green index with Otsu's threshold (Woebbecke et al. 1995; a common baseline)
are measured on the same pixels.

    python bench/canopy_real.py [--data ../shared/data/ecsd_vineyard_rgbd] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from inspection.canopy import green_mask  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
STAGES = {"16264": "Jul (fruit set)", "16312": "Sep (pre-harvest)", "16349": "Oct (leaf fall)"}


def canopy_label(path: Path) -> np.ndarray:
    """(H,W) bool: the label image's canopy class (pure green)."""
    lab = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if lab is None:
        raise OSError(f"{path}: cannot read")
    b, g, r = lab[..., 0], lab[..., 1], lab[..., 2]
    return np.asarray((g > 200) & (r < 50) & (b < 50))


def published(rgb01: np.ndarray) -> np.ndarray:
    hsv = cv2.cvtColor((rgb01 * 255).astype(np.uint8), cv2.COLOR_RGB2HSV_FULL).astype(np.float64) / 255.0
    return np.asarray((hsv[..., 0] > 85 / 360) & (hsv[..., 0] < 200 / 360) & (hsv[..., 2] < 0.5))


def exg_otsu(rgb01: np.ndarray) -> np.ndarray:
    s = rgb01.sum(axis=2) + 1e-9
    r, g, b = (rgb01[..., i] / s for i in range(3))
    exg = 2 * g - r - b
    u8 = np.clip((exg + 1) * 127.5, 0, 255).astype(np.uint8)
    _, m = cv2.threshold(u8, 0, 255, cv2.THRESH_BINARY + cv2.THRESH_OTSU)
    return m > 0


def iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max((a | b).sum(), 1))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", type=Path, default=ROOT.parent / "shared" / "data" / "ecsd_vineyard_rgbd")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    rows = []
    print(f"{'image':<38}{'stage':<19}{'canopy %':>9}{'ours':>7}{'published':>10}{'ExG+Otsu':>10}")
    for img_p in sorted((args.data / "Images").glob("*.png")):
        bgr = cv2.imread(str(img_p), cv2.IMREAD_COLOR)
        rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB).astype(np.float64) / 255.0
        truth = canopy_label(args.data / "Labels" / img_p.name)
        ours = green_mask(rgb.reshape(-1, 3)).reshape(truth.shape)
        res = {"image": img_p.stem, "stage": STAGES.get(img_p.stem.split("TimeStamp")[1][:5], "?"),
               "canopy_fraction": float(truth.mean()), "ours": iou(ours, truth),
               "published": iou(published(rgb), truth), "exg_otsu": iou(exg_otsu(rgb), truth)}
        rows.append(res)
        print(f"{res['image']:<38}{res['stage']:<19}{100 * res['canopy_fraction']:>9.1f}{res['ours']:>7.3f}"
              f"{res['published']:>10.3f}{res['exg_otsu']:>10.3f}")
    # the separation thresholds were chosen on the even-numbered files (sorted) and checked on the odd ones
    for key in ("ours", "published", "exg_otsu"):
        by = {s: np.mean([r[key] for r in rows if r["stage"] == s]) for s in STAGES.values()}
        print(f"mean IoU {key:<10} {np.mean([r[key] for r in rows]):.3f}  (tuning half "
              f"{np.mean([r[key] for r in rows[0::2]]):.3f}, held-out half {np.mean([r[key] for r in rows[1::2]]):.3f}; " +
              ", ".join(f"{s}: {v:.3f}" for s, v in by.items()) + ")")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
