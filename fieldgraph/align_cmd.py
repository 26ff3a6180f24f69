"""``fieldgraph align SRC [REF] [--pairs pairs.csv] [--scale] -o OUT``: align a cloud to a reference (docs/align.md).

Wiring (fieldgraph/cli.py and fieldgraph/commands.py)::

    from fieldgraph.align_cmd import add_align_parser     # cli.py, in _parser():  add_align_parser(sub)
    from fieldgraph.align_cmd import cmd_align            # commands.py: main() calls cmd_<command>

With a reference cloud: initial transform from the pairs (Umeyama) or, without pairs, FPFH + RANSAC
(``--init identity`` to start from identity), then ICP, then cloud-to-cloud distances. Without a
reference cloud (georeferencing): the pairs' targets are surveyed points (``ref_x,ref_y,ref_z`` world
ENU, ``lat,lon,alt`` WGS84 or ``easting,northing,alt`` UTM) and only the pair fit runs.

Outputs in ``OUT``: ``aligned.ply`` (the source in the reference / world frame), ``T_ref_src.txt`` (4x4),
``align.json`` (transform, scale, pair residuals, ICP fitness and RMSE, distance statistics) and
``align.png`` (histogram of the distances). Written atomically, only after the alignment succeeded.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from mapping.align import (
    AlignConfig,
    AlignResult,
    Georeference,
    IcpConfig,
    align_clouds,
    georeference,
    parse_pairs_csv,
    transform_cloud,
)
from mapping.cloud import CLOUD_SUFFIXES, Cloud, load_cloud, save_cloud
from slam.errors import ConfigError, DatasetError
from slam.geodesy import Datum
from slam.trajectory import atomic_write_text

ALIGN_FORMAT = "fieldgraph.align/1"


def add_align_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Add ``align`` to the CLI's subparsers; returns its parser."""
    a = subparsers.add_parser(
        "align", help="align a point cloud to a reference cloud or to surveyed points (pairs + ICP)",
        description="Rigid (or scaled) alignment of SRC to REF from >= 3 point pairs (Umeyama), refined by ICP; "
                    "without pairs FPFH+RANSAC then ICP; without REF, georeferencing from surveyed pairs. "
                    "Writes aligned.ply, T_ref_src.txt, align.json, align.png.",
    )
    a.add_argument("source", type=Path, help=f"cloud to move ({', '.join(CLOUD_SUFFIXES)})")
    a.add_argument("reference", type=Path, nargs="?", default=None,
                   help="reference cloud; leave out to georeference SRC from surveyed --pairs")
    a.add_argument("-o", "--out", type=Path, required=True, help="output folder")
    a.add_argument("--pairs", type=Path, default=None,
                   help="pairs.csv: header src_x,src_y,src_z,ref_x,ref_y,ref_z (or lat,lon,alt / easting,northing,alt "
                        "for surveyed targets), one pair per line")
    a.add_argument("--scale", action="store_true", help="also estimate a scale (Umeyama with scale)")
    a.add_argument("--init", choices=["auto", "pairs", "identity", "global"], default="auto",
                   help="initial transform (default: the pairs if given, else FPFH+RANSAC)")
    a.add_argument("--no-icp", action="store_true", help="pairs only: no ICP refinement")
    a.add_argument("--icp", choices=["point_to_plane", "point_to_point"], default="point_to_plane",
                   help="ICP variant (default point_to_plane)")
    a.add_argument("--max-dist", type=float, default=0.05, metavar="M",
                   help="ICP maximum correspondence distance, m (default 0.05)")
    a.add_argument("--voxel", type=float, default=0.0, metavar="M", help="ICP voxel downsampling, m (default 0: none)")
    a.add_argument("--kernel", choices=["none", "huber", "tukey", "cauchy"], default="none",
                   help="ICP robust kernel (default none)")
    a.add_argument("--kernel-k", type=float, default=0.02, metavar="M", help="robust kernel scale, m (default 0.02)")
    a.add_argument("--overlap-radius", type=float, default=0.1, metavar="M",
                   help="distance statistics also over source points within this radius of REF, m (default 0.1)")
    a.add_argument("--datum", default=None, metavar="LAT,LON,ALT",
                   help="surveyed pairs: the local ENU origin (WGS84; needed for UTM targets; default: the first "
                        "surveyed point for lat,lon,alt targets)")
    return a


def _config(args: argparse.Namespace) -> AlignConfig:
    icp = IcpConfig(method=args.icp, max_correspondence_m=args.max_dist, voxel_m=args.voxel,
                    robust_kernel=args.kernel, kernel_k_m=args.kernel_k)
    return AlignConfig(with_scale=args.scale, init=args.init, icp=not args.no_icp, icp_config=icp,
                       overlap_radius_m=args.overlap_radius)


def _write_png(path: Path, distances_m: np.ndarray, overlap_radius_m: float, title: str,
               xlabel: str = "nearest-reference distance (cm), clipped at the 99.5th percentile") -> None:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(7, 4.2))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    d_cm = 100.0 * distances_m
    if len(d_cm):
        hi = max(float(np.percentile(d_cm, 99.5)), 1e-3)
        ax.hist(np.clip(d_cm, 0, hi), bins=60, range=(0, hi), color="#1f77b4")
        if overlap_radius_m > 0:
            ax.axvline(100.0 * overlap_radius_m, color="#d62728", lw=1, ls="--", label=f"overlap radius {overlap_radius_m} m")
            ax.legend(fontsize=8)
    ax.set_xlabel(xlabel)
    ax.set_ylabel("source points")
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    from fieldgraph.report import save_png

    save_png(fig, path, dpi=110)


def _matrix_text(T: np.ndarray) -> str:
    return "\n".join(" ".join(f"{v:.12g}" for v in row) for row in T) + "\n"


def _georef_doc(g: Georeference, lines: tuple[int, ...]) -> dict[str, Any]:
    doc: dict[str, Any] = {
        "T_world_src": g.T_world_cloud.tolist(),
        "scale": g.fit.scale,
        "pairs": {"n": int(len(g.fit.residuals_m)), "rmse_m": g.fit.rmse_m, "residuals_m": g.fit.residuals_m.tolist(),
                  "lines": list(lines)},
    }
    if g.datum is not None:
        doc["datum"] = {"lat": g.datum.lat, "lon": g.datum.lon, "alt": g.datum.alt}
        doc["utm_epsg"] = g.datum.utm_epsg
    return doc


def cmd_align(args: argparse.Namespace) -> int:
    """``fieldgraph align``: align, then write aligned.ply, T_ref_src.txt, align.json, align.png to ``args.out``."""
    from fieldgraph.pipeline import write_json

    cfg = _config(args)
    out: Path = args.out
    if out.exists() and not out.is_dir():
        raise DatasetError(f"{out}: the output path exists and is not a folder")
    datum = Datum.parse(args.datum) if args.datum else None
    pairs = None
    if args.pairs is not None:
        if not args.pairs.is_file():
            raise DatasetError(f"{args.pairs}: no such pairs file")
        pairs = parse_pairs_csv(args.pairs.read_text(), str(args.pairs))
    t0 = time.perf_counter()
    source = load_cloud(args.source)
    doc: dict[str, Any] = {"format": ALIGN_FORMAT, "source": str(args.source),
                           "reference": None if args.reference is None else str(args.reference),
                           "pairs_file": None if args.pairs is None else str(args.pairs)}
    if args.reference is None:
        if pairs is None:
            raise ConfigError("align: give a reference cloud, or surveyed --pairs to georeference the source")
        g = georeference(pairs.src, pairs.dst, pairs.kind, datum, args.scale, str(args.pairs))
        T = g.T_world_cloud
        doc.update({"mode": "georeference", "frame": "world (local ENU at the datum)" if g.datum else "pairs' frame",
                    "target_kind": pairs.kind, **_georef_doc(g, pairs.lines), "T_ref_src": T.tolist()})
        aligned = transform_cloud(source, T)
        dist = g.fit.residuals_m
        radius = 0.0  # no overlap radius: the histogram is of the surveyed points' residuals
        title = f"georeference: {len(dist)} surveyed points, residual RMSE {100 * g.fit.rmse_m:.2f} cm"
        xlabel = "surveyed-point residual (cm)"
        summary = f"georeferenced from {len(dist)} surveyed points: residual RMSE {100 * g.fit.rmse_m:.2f} cm"
    else:
        if pairs is not None and pairs.kind != "ref":
            raise ConfigError(f"{args.pairs}: with a reference cloud the pairs' targets are reference coordinates "
                              f"(header ref_x,ref_y,ref_z), got {pairs.kind} targets")
        reference = load_cloud(args.reference)
        res: AlignResult = align_clouds(Cloud(source.points, source.colors), reference,
                                        None if pairs is None else (pairs.src, pairs.dst), cfg)
        T = res.T_ref_src
        doc.update({"mode": "cloud", "frame": "reference", **res.to_dict()})
        if doc.get("pairs") is not None:
            doc["pairs"]["lines"] = list(pairs.lines) if pairs is not None else []
        aligned = transform_cloud(source, T)
        dist = res.distances.distances_m
        radius = res.distances.overlap_radius_m
        s = res.distances
        title = (f"{args.source.name} -> {args.reference.name}: C2C RMSE {100 * s.all.rmse_m:.2f} cm, "
                 f"within {radius} m {100 * s.overlap.rmse_m:.2f} cm ({100 * s.overlap_fraction:.0f} % of points)")
        xlabel = "nearest-reference distance (cm), clipped at the 99.5th percentile"
        summary = title + (f"; ICP fitness {res.icp.fitness:.3f}" if res.icp is not None else "")
    doc["seconds"] = time.perf_counter() - t0
    doc["config"] = {"with_scale": cfg.with_scale, "init": cfg.init, "icp": cfg.icp,
                     "icp_config": asdict(cfg.icp_config),
                     "overlap_radius_m": cfg.overlap_radius_m}
    save_cloud(out / "aligned.ply", aligned)
    atomic_write_text(out / "T_ref_src.txt", _matrix_text(T))
    write_json(out / "align.json", doc)
    _write_png(out / "align.png", dist, radius, title, xlabel)
    print(summary)
    print(f"wrote {out / 'aligned.ply'}, T_ref_src.txt, align.json, align.png")
    return 0
