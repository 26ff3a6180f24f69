"""``fieldgraph plan speed|footprint``: capture planning (docs/plan.md).

Wiring (fieldgraph/cli.py and fieldgraph/commands.py)::

    from fieldgraph.plan_cmd import add_plan_parser     # cli.py, in _parser():  add_plan_parser(sub)
    from fieldgraph.plan_cmd import cmd_plan            # commands.py: main() calls cmd_<command>

- ``plan speed --fps 2 --fov-m 0.9 --overlap 0.4`` (or ``--hfov-deg H --distance-m D`` instead of
  ``--fov-m``): the maximum speed ``fps * fov * (1 - overlap)``; with ``--speed`` also the lowest fps.
- ``plan footprint --layout layout.yaml [-o OUT]``: each camera's ground footprint area and every pair's
  overlap (m^2 and % of each); with ``-o``, ``OUT/footprints.json`` and ``OUT/footprints.png``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from mapping.plan import (
    FootprintReport,
    footprint_report,
    layout_from_dict,
    max_speed_mps,
    min_fps,
    visible_length_m,
)
from slam.errors import ConfigError

PLAN_FORMAT = "fieldgraph.footprints/1"


def add_plan_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Add ``plan`` (with ``speed`` and ``footprint``) to the CLI's subparsers; returns its parser."""
    p = subparsers.add_parser("plan", help="capture planning: maximum speed for an overlap, camera footprints",
                              description="Capture planning (docs/plan.md).")
    sub = p.add_subparsers(dest="plan_command", required=True, metavar="WHAT")
    s = sub.add_parser("speed", help="maximum speed for a required overlap: fps * fov * (1 - overlap)")
    s.add_argument("--fps", type=float, required=True, help="frames per second")
    s.add_argument("--overlap", type=float, required=True, help="required overlap between frames, 0..1 (0.4 = 40 %%)")
    s.add_argument("--fov-m", type=float, default=None, metavar="M", help="visible canopy length along the travel, m")
    s.add_argument("--hfov-deg", type=float, default=None, metavar="DEG",
                   help="horizontal field of view, degrees (with --distance-m, instead of --fov-m)")
    s.add_argument("--distance-m", type=float, default=None, metavar="M", help="camera-to-canopy distance, m")
    s.add_argument("--speed", type=float, default=None, metavar="MPS", help="also: the lowest fps at this speed, m/s")
    f = sub.add_parser("footprint", help="camera footprints on the ground and their overlaps (layout YAML)")
    f.add_argument("--layout", type=Path, required=True, help="layout YAML (docs/plan.md)")
    f.add_argument("-o", "--out", type=Path, default=None, help="output folder (footprints.json, footprints.png)")
    return p


def _fov_m(args: argparse.Namespace) -> float:
    if args.fov_m is not None:
        if args.hfov_deg is not None or args.distance_m is not None:
            raise ConfigError("plan speed: give either --fov-m or --hfov-deg with --distance-m, not both")
        return float(args.fov_m)
    if args.hfov_deg is None or args.distance_m is None:
        raise ConfigError("plan speed: give --fov-m (visible canopy length, m) or both --hfov-deg and --distance-m")
    return visible_length_m(args.hfov_deg, args.distance_m)


def _write_png(path: Path, rep: FootprintReport) -> None:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6.5, 6))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    for i, (n, poly, a) in enumerate(zip(rep.names, rep.polygons, rep.areas_m2, strict=True)):
        colour = f"C{i % 10}"
        ax.fill(poly[:, 0], poly[:, 1], alpha=0.25, color=colour, label=f"{n}: {a:.2f} m²")
        ax.plot(*poly[[*range(len(poly)), 0]].T, color=colour, lw=1)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.legend(fontsize=8)
    ax.set_title("ground footprints; " + "; ".join(f"{o.a}∩{o.b} {o.area_m2:.2f} m²" for o in rep.overlaps)[:110],
                 fontsize=8)
    fig.tight_layout()
    from fieldgraph.report import save_png

    save_png(fig, path, dpi=110)


def cmd_plan(args: argparse.Namespace) -> int:
    """``fieldgraph plan speed`` / ``fieldgraph plan footprint``."""
    if args.plan_command == "speed":
        fov = _fov_m(args)
        s = max_speed_mps(args.fps, fov, args.overlap)
        print(f"visible canopy length {fov:.3f} m, {args.fps:g} fps, overlap {100 * args.overlap:g} %: "
              f"maximum speed {s:.3f} m/s ({3.6 * s:.2f} km/h)")
        if args.speed is not None:
            print(f"at {args.speed:g} m/s: at least {min_fps(args.speed, fov, args.overlap):.3f} fps")
        return 0
    from fieldgraph.config import read_yaml

    cams, plane_z = layout_from_dict(read_yaml(args.layout, "layout"), str(args.layout))
    rep = footprint_report(cams, plane_z)
    for n, a in zip(rep.names, rep.areas_m2, strict=True):
        print(f"{n:>12s}: footprint {a:8.2f} m²")
    for o in rep.overlaps:
        print(f"{o.a:>12s} ∩ {o.b}: {o.area_m2:.2f} m² = {o.percent_of_a:.2f} % of {o.a}, {o.percent_of_b:.2f} % of {o.b}")
    if args.out is not None:
        from fieldgraph.pipeline import write_json

        if args.out.exists() and not args.out.is_dir():
            raise ConfigError(f"{args.out}: the output path exists and is not a folder")
        doc = {"format": PLAN_FORMAT, "layout": str(args.layout), "plane_z_m": plane_z, **rep.to_dict()}
        json.dumps(doc)  # fail before writing anything
        write_json(args.out / "footprints.json", doc)
        _write_png(args.out / "footprints.png", rep)
        print(f"wrote {args.out / 'footprints.json'}, footprints.png")
    return 0
