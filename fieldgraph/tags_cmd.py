"""``fieldgraph tags detect IMAGE...``: every AprilTag and QR code in still images, with poses when it can.

Wiring (fieldgraph/cli.py and fieldgraph/commands.py)::

    from fieldgraph.tags_cmd import add_tags_parser      # cli.py, in _parser():  add_tags_parser(sub)
    from fieldgraph.tags_cmd import cmd_tags             # commands.py: main() calls cmd_<command>

Poses need intrinsics (``--rig rig.yaml [--camera NAME]`` or ``--intrinsics fx,fy,cx,cy``) and a size
per tag: ``--tags tags.yaml`` (by family and id), a geo QR payload's own ``size_m``, or ``--size-m S``
for everything else. Pose by ``tags.pose.estimate_pose`` (IPPE square, both solutions, limits); a
rejected pose is listed with its reason. Every image is read before anything is detected or written:
an unreadable image raises ``DatasetError`` naming the file, and no JSON is written.
"""

from __future__ import annotations

import argparse
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from slam.camera import CameraModel, Rig
from slam.errors import CalibrationError, ConfigError, DatasetError
from tags.detect import APRILTAG3_FAMILIES, QrDetector, TagDetector, detect_image, make_detector
from tags.map import TagMap, load_tag_map
from tags.pose import estimate_pose
from tags.qr import QrPayload, parse_payload
from tags.types import Detection, Rejected, TagPose

log = logging.getLogger(__name__)


def add_tags_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Add ``tags`` (with its ``detect`` subcommand) to the CLI's subparsers; returns the ``tags`` parser."""
    t = subparsers.add_parser("tags", help="AprilTag and QR tools (detect)")
    tsub = t.add_subparsers(dest="tags_command", required=True, metavar="SUBCOMMAND")
    d = tsub.add_parser(
        "detect", help="list every AprilTag and QR code in images (id or payload, corners in px) and their poses",
        description="List every AprilTag and QR code found per image; with intrinsics and tag sizes, their poses.",
    )
    d.add_argument("images", nargs="+", type=Path, metavar="IMAGE", help="image files (any format OpenCV reads)")
    d.add_argument("--family", default="tag36h11", choices=APRILTAG3_FAMILIES, help="AprilTag family (default tag36h11)")
    d.add_argument("--backend", choices=["apriltag3", "aruco"], default="apriltag3",
                   help="AprilTag detector: AprilTag 3 library (default) or OpenCV aruco")
    d.add_argument("--quad-decimate", type=float, default=1.0,
                   help="apriltag3: quad detection decimation (default 1: finds tags down to ~10 px; 2 is ~4x faster)")
    d.add_argument("--no-qr", action="store_true", help="do not look for QR codes")
    d.add_argument("--json", type=Path, default=None, help="write every detection (and pose) as JSON")
    d.add_argument("--rig", type=Path, default=None, help="rig.yaml with the camera's intrinsics")
    d.add_argument("--camera", default=None, help="camera name in rig.yaml (needed when it has several)")
    d.add_argument("--intrinsics", default=None, metavar="FX,FY,CX,CY", help="pinhole intrinsics in px (no distortion)")
    d.add_argument("--tags", type=Path, default=None, help="tags.yaml: size_m per family and id")
    d.add_argument("--size-m", type=float, default=None,
                   help="edge (AprilTag: black border; QR id code: the code) in metres of the tags not in --tags")
    d.set_defaults(tags_func=cmd_tags_detect)
    return t


def cmd_tags(args: argparse.Namespace) -> int:
    """Dispatch ``fieldgraph tags <subcommand>``."""
    return int(args.tags_func(args))


# ---------------------------------------------------------------------------------------------------


@dataclass
class _Setup:
    apriltag: TagDetector
    qr: QrDetector | None
    rig_camera: CameraModel | None
    """Intrinsics from rig.yaml (fixed image size), or None."""
    intrinsics: tuple[float, float, float, float] | None
    """--intrinsics (size taken from each image), or None."""
    tag_map: TagMap | None
    size_m: float | None


def _parse_intrinsics(text: str) -> tuple[float, float, float, float]:
    parts = text.split(",")
    try:
        fx, fy, cx, cy = (float(p) for p in parts)
    except ValueError:
        raise ConfigError(f"--intrinsics: expected four numbers fx,fy,cx,cy in pixels, got {text!r}") from None
    if not all(np.isfinite(v) for v in (fx, fy, cx, cy)) or fx <= 0 or fy <= 0:
        raise ConfigError(f"--intrinsics: fx and fy must be > 0 and all values finite, got {text!r}")
    return fx, fy, cx, cy


def _setup(args: argparse.Namespace) -> _Setup:
    if args.rig is not None and args.intrinsics is not None:
        raise ConfigError("give either --rig (with --camera) or --intrinsics, not both")
    if args.camera is not None and args.rig is None:
        raise ConfigError("--camera names a camera of --rig rig.yaml; give --rig too")
    if args.size_m is not None and not (np.isfinite(args.size_m) and args.size_m > 0):
        raise ConfigError(f"--size-m: expected a tag edge length > 0 metres, got {args.size_m}")
    rig_camera = None
    datum = None
    if args.rig is not None:
        rig = Rig.load(args.rig)
        datum = rig.datum
        if args.camera is None:
            if len(rig.cameras) != 1:
                names = ", ".join(rig.cameras) or "none"
                raise ConfigError(f"{args.rig}: has cameras {names}; choose one with --camera NAME")
            rig_camera = next(iter(rig.cameras.values())).model
        elif args.camera not in rig.cameras:
            names = ", ".join(rig.cameras) or "none"
            raise CalibrationError(f"{args.rig}: no camera {args.camera!r} (cameras: {names})")
        else:
            rig_camera = rig.cameras[args.camera].model
    intrinsics = _parse_intrinsics(args.intrinsics) if args.intrinsics is not None else None
    tag_map = load_tag_map(args.tags, datum) if args.tags is not None else None
    opts: dict[str, Any] = {"quad_decimate": args.quad_decimate} if args.backend == "apriltag3" else {}
    return _Setup(
        apriltag=make_detector(args.backend, args.family, **opts),
        qr=None if args.no_qr else QrDetector(),
        rig_camera=rig_camera, intrinsics=intrinsics, tag_map=tag_map, size_m=args.size_m,
    )


def _read_images(paths: list[Path]) -> list[np.ndarray]:
    out = []
    for p in paths:
        if not p.is_file():
            raise DatasetError(f"{p}: no such image file")
        img = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
        if img is None:
            raise DatasetError(f"{p}: cannot read the image (not an image, or a format OpenCV cannot decode)")
        out.append(img)
    return out


def _camera_for(setup: _Setup, path: Path, gray: np.ndarray) -> CameraModel | None:
    h, w = gray.shape
    if setup.rig_camera is not None:
        c = setup.rig_camera
        if (c.width, c.height) != (w, h):
            raise CalibrationError(
                f"{path}: image is {w}x{h} px but the rig camera is calibrated for {c.width}x{c.height}; "
                "give the camera's own images or --intrinsics for this size"
            )
        return c
    if setup.intrinsics is not None:
        fx, fy, cx, cy = setup.intrinsics
        return CameraModel(w, h, fx, fy, cx, cy)
    return None


def _size_for(setup: _Setup, d: Detection, payload: QrPayload | Rejected | None) -> tuple[float | None, str]:
    """Edge length (m) of a detection and where it came from."""
    if isinstance(payload, QrPayload) and payload.kind == "geo":
        return payload.size_m, "qr payload"
    if isinstance(payload, Rejected):
        return None, ""  # not a fieldgraph code: its size is unknown
    if setup.tag_map is not None and d.tag_id is not None:
        t = setup.tag_map.get(d.tag_id, d.family)
        if t is not None:
            return t.size_m, "tags.yaml"
    if setup.size_m is not None:
        return setup.size_m, "--size-m"
    return None, ""


def _detection_record(setup: _Setup, d: Detection, camera: CameraModel | None) -> dict[str, Any]:
    rec: dict[str, Any] = {
        "kind": d.kind, "family": d.family, "tag_id": d.tag_id, "corners_px": d.corners_px.tolist(),
        "score": d.score, "hamming": d.hamming, "backend": d.backend,
    }
    payload = None
    if d.kind == "qr":
        payload = parse_payload(d.payload or "")
        rec["payload"] = d.payload
        if isinstance(payload, Rejected):
            rec["payload_rejected"] = {"reason": payload.reason, "detail": payload.detail}
        else:
            rec["payload_kind"] = payload.kind
            if payload.kind == "geo":
                rec["geo"] = {"lat": payload.lat, "lon": payload.lon, "h": payload.h,
                              "yaw_deg": payload.yaw_deg, "size_m": payload.size_m}
    size, size_source = _size_for(setup, d, payload)
    rec["size_m"] = size
    if size_source:
        rec["size_source"] = size_source
    if camera is not None and size is not None:
        pose = estimate_pose(d.corners_px, size, camera)
        if isinstance(pose, TagPose):
            rec["pose"] = {
                "T_cam_tag": pose.T_cam_tag.tolist(), "distance_m": pose.distance_m,
                "view_angle_deg": pose.view_angle_deg, "reproj_err_px": pose.reproj_err_px,
                "ambiguity_ratio": pose.ambiguity_ratio, "area_px": pose.area_px, "cov": pose.cov.tolist(),
            }
        else:
            rec["pose_rejected"] = {"reason": pose.reason, "detail": pose.detail}
    elif camera is not None:
        rec["pose_skipped"] = ("not a fieldgraph QR payload" if "payload_rejected" in rec
                               else "no size for this tag (give --tags tags.yaml or --size-m)")
    return rec


def _line(rec: dict[str, Any]) -> str:
    corners = " ".join(f"({x:.2f},{y:.2f})" for x, y in rec["corners_px"])
    if rec["kind"] == "apriltag":
        head = f"  apriltag {rec['family']} id {rec['tag_id']:<4d} hamming {rec['hamming']} margin {rec['score']:6.1f}"
    else:
        what = f"id {rec['tag_id']}" if rec["tag_id"] is not None else "no id"
        if "payload_rejected" in rec:
            what = f"payload rejected ({rec['payload_rejected']['reason']}: {rec['payload_rejected']['detail']})"
        head = f"  qr {what} payload {rec['payload']!r}"
    out = f"{head}\n      corners TL TR BR BL px: {corners}"
    if "pose" in rec:
        p = rec["pose"]
        t = np.asarray(p["T_cam_tag"])[:3, 3]
        out += (f"\n      pose: t_cam_tag [{t[0]:.3f} {t[1]:.3f} {t[2]:.3f}] m, distance {p['distance_m']:.3f} m, "
                f"view {p['view_angle_deg']:.1f} deg, reproj {p['reproj_err_px']:.2f} px (size {rec['size_m']} m "
                f"from {rec['size_source']})")
    elif "pose_rejected" in rec:
        out += f"\n      pose rejected: {rec['pose_rejected']['reason']}: {rec['pose_rejected']['detail']}"
    elif "pose_skipped" in rec:
        out += f"\n      no pose: {rec['pose_skipped']}"
    return out


def cmd_tags_detect(args: argparse.Namespace) -> int:
    """``fieldgraph tags detect``: print every detection per image; ``--json`` writes them all."""
    from fieldgraph.pipeline import write_json

    setup = _setup(args)
    paths: list[Path] = list(args.images)
    images = _read_images(paths)
    cameras = [_camera_for(setup, p, g) for p, g in zip(paths, images)]
    results = []
    for path, gray, camera in zip(paths, images, cameras):
        dets = detect_image(gray, setup.apriltag, setup.qr)
        recs = [_detection_record(setup, d, camera) for d in dets]
        n_tag = sum(r["kind"] == "apriltag" for r in recs)
        print(f"{path}: {gray.shape[1]}x{gray.shape[0]}, {n_tag} AprilTag(s), {len(recs) - n_tag} QR code(s)")
        for r in recs:
            print(_line(r))
        results.append({"image": str(path), "width": gray.shape[1], "height": gray.shape[0], "detections": recs})
    poses = any(c is not None for c in cameras)
    if not poses and (setup.tag_map is not None or setup.size_m is not None):
        log.warning("tag sizes given but no intrinsics (--rig or --intrinsics): no poses")
    if args.json is not None:
        write_json(args.json, {
            "settings": {"backend": args.backend, "family": args.family, "quad_decimate": args.quad_decimate,
                         "qr": not args.no_qr, "poses": poses},
            "images": results,
        })
        print(f"wrote {args.json}")
    return 0
