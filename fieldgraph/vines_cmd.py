"""``fieldgraph vines RUN|DSM.tif|CLOUD -o OUT``: missing and affected vines from a DSM (docs/vines.md).

Wiring (fieldgraph/cli.py and fieldgraph/commands.py)::

    from fieldgraph.vines_cmd import add_vines_parser     # cli.py, in _parser():  add_vines_parser(sub)
    from fieldgraph.vines_cmd import cmd_vines            # commands.py: main() calls cmd_<command>

Inputs:

- a **run folder**: its ``map.ply`` (``fieldgraph reconstruct RUN -o RUN`` writes it) rasterized from
  above; or, for a simulated run (``world.json`` and no ``map.ply``), the synthetic DSM of its scene
  (``eval.dsm_sim``: the mesh ray cast from above). ``world.json`` also gives the planting layout
  (cells centred on the plants) and, with the simulation, the truth: ``vines.json`` then scores the
  classes. The datum comes from ``rig.yaml`` or ``world.json``.
- a **GeoTIFF** DSM (``.tif``/``.tiff``, a projected CRS in metres).
- a **point cloud** (PLY/PCD/LAS/LAZ/xyz text), rasterized to the highest point per cell.

Outputs in ``OUT``: ``vines.csv`` (one row per plant), ``vines.json`` (summary and config) and
``vines.png`` (the colour-coded map and the cover map). Every file is written atomically, and only
after the classification succeeded.
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import logging
import time
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

import numpy as np

from inspection.dsm import (
    CLASSES,
    NO_DATA,
    Dsm,
    DsmConfig,
    PlantingLayout,
    Positions,
    VineResult,
    classify_vines,
    dsm_config_from_dict,
    georeference,
    rasterize_cloud,
    read_geotiff,
)
from mapping.cloud import CLOUD_SUFFIXES, load_cloud
from slam.errors import ConfigError, DatasetError
from slam.geodesy import Datum
from slam.trajectory import atomic_write_text

log = logging.getLogger(__name__)

VINES_FORMAT = "fieldgraph.vines/1"
#: vines.csv columns, in order (docs/vines.md).
CSV_COLUMNS: tuple[str, ...] = ("row", "plant", "f_f", "class", "x_m", "y_m", "z_m", "lat_deg", "lon_deg",
                                "utm_e_m", "utm_n_m")
TIFF_SUFFIXES = (".tif", ".tiff")
_COLOURS = {"ok": "#2ca02c", "affected": "#ff9f1c", "missing": "#d62728", NO_DATA: "#7f7f7f"}


def add_vines_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Add ``vines`` to the CLI's subparsers; returns its parser."""
    v = subparsers.add_parser(
        "vines", help="missing and affected vines from a DSM (run folder, GeoTIFF or point cloud)",
        description="Per-plant canopy projective cover from a digital surface model, classified into ok, "
                    "affected (20-90 % below the mean cover) and missing; writes vines.csv, vines.json, vines.png.",
    )
    v.add_argument("input", type=Path, help="run folder (map.ply, or a simulated run's world.json), "
                                            "a GeoTIFF DSM (.tif), or a PLY/PCD/LAS/LAZ/xyz cloud")
    v.add_argument("-o", "--out", type=Path, required=True, help="output folder (vines.csv, vines.json, vines.png)")
    v.add_argument("--config", type=Path, default=None, help="YAML of DsmConfig fields (docs/vines.md); flags override it")
    v.add_argument("--plant-spacing", type=float, default=None, metavar="M",
                   help="plant spacing along a row, m (needed without a planting layout)")
    v.add_argument("--row-spacing", type=float, default=None, metavar="M", help="row spacing, m (default: estimated)")
    v.add_argument("--row-angle-deg", type=float, default=None, metavar="DEG",
                   help="row direction, ENU yaw in degrees from east (default: estimated)")
    v.add_argument("--ground", choices=["estimate", "zero"], default=None,
                   help="estimate a ground model (default) or take the heights as above ground (a CHM)")
    v.add_argument("--cell", type=float, default=0.05, metavar="M", help="cloud input: DSM cell size, m (default 0.05)")
    v.add_argument("--epsg", type=int, default=None, help="cloud input: EPSG code of the cloud's projected CRS")
    v.add_argument("--datum", default=None, metavar="LAT,LON,ALT",
                   help="cloud input in local ENU: the WGS84 datum, for lat/lon and UTM positions")
    return v


# ---------------------------------------------------------------------------------------------------
# inputs
# ---------------------------------------------------------------------------------------------------
def layout_from_world(world: Any) -> PlantingLayout:
    """The planting layout of an ``eval.world.World`` (plants in world ENU, index from the row start)."""
    cfg = world.config
    pb = world.to_block(world.plants)
    index = np.zeros(len(pb), np.int64)
    for r in np.unique(world.plant_row):
        m = np.flatnonzero(world.plant_row == r)
        index[m[np.argsort(pb[m, 0])]] = np.arange(len(m))
    return PlantingLayout(world.plants[:, :2], world.plant_row, index, cfg.yaw_rad, cfg.row_spacing_m,
                          cfg.plant_spacing_m)


def sim_to_dsm(sim: Any, source: str = "<simulated DSM>") -> Dsm:
    """The :class:`inspection.dsm.Dsm` of an ``eval.dsm_sim.SimDsm`` (local ENU at the world's datum)."""
    return Dsm(sim.heights, sim.origin_xy, sim.cell_m, None, sim.world.datum, source)


def _load_input(args: argparse.Namespace) -> tuple[Dsm, PlantingLayout | None, Any, str]:
    """The DSM, the planting layout (if known), the world for scoring (simulated runs) and a description."""
    p: Path = args.input
    if not p.exists():
        raise DatasetError(f"{p}: no such run folder, GeoTIFF or point-cloud file")
    if not (np.isfinite(args.cell) and args.cell > 0):
        raise ConfigError(f"--cell: the DSM cell size must be > 0 metres, got {args.cell}")
    datum = Datum.parse(args.datum) if args.datum else None
    if p.is_dir():
        return _load_run(p, args.cell)
    suffix = p.suffix.lower()
    if suffix in TIFF_SUFFIXES:
        return read_geotiff(p), None, None, "geotiff"
    if suffix in CLOUD_SUFFIXES:
        cloud = load_cloud(p)
        return rasterize_cloud(cloud.points, args.cell, args.epsg, datum, str(p)), None, None, "cloud"
    raise DatasetError(f"{p}: unknown input {suffix!r}; expected a run folder, a GeoTIFF ({', '.join(TIFF_SUFFIXES)}) "
                       f"or a point cloud ({', '.join(CLOUD_SUFFIXES)})")


def _load_run(run: Path, cell_m: float) -> tuple[Dsm, PlantingLayout | None, Any, str]:
    world = None
    wp = run / "world.json"
    if wp.is_file():
        from eval.world import World

        world = World.load_json(wp)
    datum = world.datum if world is not None else None
    rig = run / "rig.yaml"
    if rig.is_file():
        from slam.camera import Rig

        datum = Rig.load(rig).datum or datum
    layout = layout_from_world(world) if world is not None else None
    mp = run / "map.ply"
    if mp.is_file():
        cloud = load_cloud(mp)
        return rasterize_cloud(cloud.points, cell_m, None, datum, str(mp)), layout, None, "run map.ply"
    if world is not None:
        from eval.dsm_sim import DsmSimConfig, simulate_dsm
        from eval.scene import SceneConfig, scene_config_from_dict

        sp = run / "scene.json"
        scfg, seed = SceneConfig(), world.seed
        if sp.is_file():
            try:
                doc = json.loads(sp.read_text())
                scfg, seed = scene_config_from_dict(doc["config"], f"{sp} field config"), int(doc["seed"])
            except (json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
                raise DatasetError(f"{sp} field config/seed: missing or malformed ({e})") from None
        scfg = replace(scfg, texture_px=16)  # textures do not change the geometry; keep the build small
        sim = simulate_dsm(world, DsmSimConfig(cell_m=cell_m), scfg, seed=seed)
        return sim_to_dsm(sim, f"{wp} (simulated DSM)"), layout, world, "simulated run"
    raise DatasetError(f"{run}: a run folder for `vines` needs map.ply (run `fieldgraph reconstruct {run} -o {run}`) "
                       "or, for a simulated run, world.json; or give a DSM GeoTIFF or a point cloud")


def _config(args: argparse.Namespace) -> DsmConfig:
    from fieldgraph.config import read_yaml_section

    doc = read_yaml_section(args.config, "vines")
    cfg = dsm_config_from_dict(doc, str(args.config) if args.config is not None else "vines")
    flags = {"plant_spacing_m": args.plant_spacing, "row_spacing_m": args.row_spacing,
             "row_angle_deg": args.row_angle_deg, "ground": args.ground}
    return replace(cfg, **{k: v for k, v in flags.items() if v is not None})


# ---------------------------------------------------------------------------------------------------
# outputs
# ---------------------------------------------------------------------------------------------------
def _fmt(v: float, digits: int) -> str:
    return "" if not np.isfinite(v) else f"{v:.{digits}f}"


def vines_csv_text(res: VineResult, pos: Positions) -> str:
    """``vines.csv``: header :data:`CSV_COLUMNS`, one line per plant (row, then plant order)."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(CSV_COLUMNS)
    for i in range(len(res.cls)):
        w.writerow([int(res.row[i]), int(res.plant[i]), f"{res.f_f[i]:.5f}", str(res.cls[i]),
                    _fmt(pos.xy[i, 0], 3), _fmt(pos.xy[i, 1], 3), _fmt(pos.z[i], 3),
                    _fmt(pos.lat_lon[i, 0], 8), _fmt(pos.lat_lon[i, 1], 8),
                    _fmt(pos.utm[i, 0], 3), _fmt(pos.utm[i, 1], 3)])
    return buf.getvalue()


def vines_summary(res: VineResult, dsm: Dsm, cfg: DsmConfig, pos: Positions, input_desc: str, input_path: Path,
                  seconds: float, evaluation: dict[str, Any] | None) -> dict[str, Any]:
    """The ``vines.json`` document (keys in docs/vines.md)."""
    return {
        "format": VINES_FORMAT,
        "input": str(input_path),
        "input_kind": input_desc,
        "frame": dsm.crs_name,
        "utm_epsg": pos.utm_epsg,
        "raster": {"width": dsm.shape[1], "height": dsm.shape[0], "cell_m": dsm.cell_m,
                   "origin_xy": list(dsm.origin_xy)},
        "n_plants": int(len(res.cls)),
        "n_rows": int(len(np.unique(res.row))),
        "counts": res.counts(),
        "percent": res.percentages(),
        "mean_cover": res.mean_cover,
        "row_angle_deg": float(np.degrees(res.row_angle_rad)),
        "row_angle_source": res.row_angle_source,
        "row_spacing_m": res.row_spacing_m,
        "plant_spacing_m": res.plant_spacing_m,
        "seconds": seconds,
        "config": asdict(cfg),
        "evaluation": evaluation,
    }


def _write_png(path: Path, res: VineResult, dsm: Dsm) -> None:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.lines import Line2D

    fig = Figure(figsize=(13, 5.5))
    FigureCanvasAgg(fig)
    ax0 = fig.add_subplot(1, 2, 1)
    xs, ys = dsm.cell_centres()
    extent = (xs[0] - 0.5 * dsm.cell_m, xs[-1] + 0.5 * dsm.cell_m, ys[-1] - 0.5 * dsm.cell_m, ys[0] + 0.5 * dsm.cell_m)
    im0 = ax0.imshow(np.clip(res.height_agl, 0, None), cmap="gray", extent=extent, origin="upper", interpolation="nearest")
    fig.colorbar(im0, ax=ax0, label="height above ground (m)", shrink=0.8)
    # each plant's cell as a coloured rectangle outline (rotated with the rows)
    half_u = 0.5 * res.plant_spacing_m
    half_v = 0.25 * res.row_spacing_m
    corners = np.array([[-half_u, -half_v], [half_u, -half_v], [half_u, half_v], [-half_u, half_v], [-half_u, -half_v]])
    R = np.array([[np.cos(res.row_angle_rad), -np.sin(res.row_angle_rad)],
                  [np.sin(res.row_angle_rad), np.cos(res.row_angle_rad)]])
    for c in (*CLASSES, NO_DATA):
        sel = np.flatnonzero(res.cls == c)
        if c == "ok":
            ax0.plot(res.xy[sel, 0], res.xy[sel, 1], ".", ms=2, color=_COLOURS[c])
            continue
        for i in sel:
            q = corners @ R.T + res.xy[i]
            ax0.plot(q[:, 0], q[:, 1], "-", lw=1.2, color=_COLOURS[c])
    pct = res.percentages()
    labels = [Line2D([], [], color=_COLOURS[c], lw=2, label=f"{c} {pct[c]:.1f} %") for c in CLASSES]
    n_nd = res.counts()[NO_DATA]
    if n_nd:
        labels.append(Line2D([], [], color=_COLOURS[NO_DATA], lw=2, label=f"{NO_DATA} ({n_nd} plants)"))
    ax0.legend(handles=labels, loc="upper right", fontsize=8)
    ax0.set_title(f"vines: {len(res.cls)} plants, row angle {np.degrees(res.row_angle_rad):.2f} deg ({res.row_angle_source})")
    ax0.set_xlabel(f"x (m, {dsm.crs_name})")
    ax0.set_ylabel("y (m)")
    ax0.set_aspect("equal")
    ax1 = fig.add_subplot(1, 2, 2)
    if res.cover_map.size:
        pad_u = 0.5 * res.plant_spacing_m if res.cover_u[-1] <= res.cover_u[0] else 0.0  # one plant / one row:
        pad_v = 0.5 * res.row_spacing_m if res.cover_v[-1] <= res.cover_v[0] else 0.0  # draw its cell's extent
        ext = (res.cover_u[0] - pad_u, res.cover_u[-1] + pad_u, res.cover_v[0] - pad_v, res.cover_v[-1] + pad_v)
        im1 = ax1.imshow(res.cover_map, origin="lower", extent=ext, cmap="YlGn", vmin=0.0,
                         vmax=max(float(np.nanmax(res.cover_map)), 1e-6), aspect="auto", interpolation="bilinear")
        fig.colorbar(im1, ax=ax1, label="canopy projective cover f_f", shrink=0.8)
    ax1.set_title("cover map (bicubic spline), rows horizontal")
    ax1.set_xlabel("along the rows u (m)")
    ax1.set_ylabel("across the rows v (m)")
    fig.tight_layout()
    from fieldgraph.report import save_png

    save_png(fig, path, dpi=110)


def cmd_vines(args: argparse.Namespace) -> int:
    """``fieldgraph vines``: classify, then write vines.csv, vines.json and vines.png to ``args.out``."""
    from fieldgraph.pipeline import write_json

    cfg = _config(args)
    t0 = time.perf_counter()
    dsm, layout, world, desc = _load_input(args)
    res = classify_vines(dsm, cfg, layout)
    seconds = time.perf_counter() - t0
    pos = georeference(dsm, res.xy, res.z)
    evaluation = None
    if world is not None:
        from eval.dsm_sim import score_classes

        evaluation = score_classes(res.xy, res.cls, world)
    out: Path = args.out
    if out.exists() and not out.is_dir():
        raise DatasetError(f"{out}: the output path exists and is not a folder")
    summary = vines_summary(res, dsm, cfg, pos, desc, args.input, seconds, evaluation)
    atomic_write_text(out / "vines.csv", vines_csv_text(res, pos))
    write_json(out / "vines.json", summary)
    _write_png(out / "vines.png", res, dsm)
    pct = res.percentages()
    print(f"{args.input}: {summary['n_plants']} plants in {summary['n_rows']} rows: "
          f"{pct['affected']:.1f} % affected, {pct['missing']:.1f} % missing (mean cover {res.mean_cover:.3f})")
    if evaluation is not None:
        print("  against the simulation's truth: " + ", ".join(
            f"{c} precision {evaluation[c]['precision']:.3f} recall {evaluation[c]['recall']:.3f}"
            for c in ("missing", "affected")))
    print(f"wrote {out / 'vines.csv'}, vines.json, vines.png")
    return 0
