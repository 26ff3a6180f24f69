"""The ``fieldgraph`` command line: parses arguments and calls the pipelines (the one error boundary)."""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Sequence
from pathlib import Path

from slam.errors import FieldgraphError

log = logging.getLogger("fieldgraph")

SOURCES_HELP = "comma-separated sources to use (vo_front,vo_rear,wheel,gnss,prior,motion,tag,qr); default all"


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="fieldgraph",
        description="Factor-graph localization and mapping for vineyard and orchard robots.",
    )
    p.add_argument("-v", "--verbose", action="store_true", help="log progress details")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bars")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    s = sub.add_parser("simulate", help="write a synthetic orchard run folder (ground truth included)")
    s.add_argument("run_dir", type=Path, help="output run folder")
    s.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    s.add_argument("--preset", choices=["open", "net", "net-multipath"], default="net",
                   help="GNSS conditions: open sky, a hail net over part of the block, or the net with multipath")
    s.add_argument("--force", action="store_true", help="overwrite an existing run folder")
    s.add_argument("--render", action="store_true",
                   help="also render camera images of the mesh scene (stereo front/rear, RGB-D side; see docs/render.md)")
    s.add_argument("--render-rate", type=float, default=10.0, metavar="HZ",
                   help="frame rate of the rendered images, Hz (default 10: the odometry rate)")
    s.add_argument("--crop", choices=["vineyard", "orchard"], default="vineyard",
                   help="what grows in the rendered rows (default vineyard)")

    o = sub.add_parser("optimize", help="optimize a run folder or a .g2o pose graph")
    o.add_argument("input", type=Path, help="run folder (rig.yaml, gnss.csv, odometry/...) or a .g2o file")
    o.add_argument("-o", "--out", type=Path, required=True, help="output folder")
    o.add_argument("--smoother", choices=["batch", "isam2", "fixed_lag"], default=None, help="default batch")
    o.add_argument("--robust", choices=["none", "gnc"], default=None, help="batch only: GNC over the gated sources")
    o.add_argument("--sources", default=None, help=SOURCES_HELP)
    o.add_argument("--init", choices=["given", "odometry", "chordal", "lago"], default=None,
                   help="initialization for .g2o input (default given)")
    o.add_argument("--lag", type=float, default=None, help="fixed_lag window in seconds (default 10)")
    o.add_argument("--keyframe-dt", type=float, default=None, help="keyframe period in seconds (default 0.5)")
    o.add_argument("--config", type=Path, default=None, help="YAML config (docs/cli.md, \"Config file\"); flags override it")
    o.add_argument("--vo", choices=["auto", "file", "images"], default=None,
                   help="camera odometry: odometry/vo_*.tum (file), stereo VO on cameras/*/left|right (images), "
                        "or the files when present else the images (auto, the default)")
    o.add_argument("--baselines", action="store_true", help="also run the EKF, GNSS-only and odometry-only baselines")
    o.add_argument("--no-rerun", action="store_true", help="do not write recording.rrd")

    e = sub.add_parser("eval", help="compare an estimated trajectory with ground truth (ATE, RPE, drift)")
    e.add_argument("gt", type=Path, help="reference trajectory (TUM, KITTI or EuRoC; recognized by content)")
    e.add_argument("est", type=Path, help="estimated trajectory (TUM, KITTI or EuRoC)")
    e.add_argument("--align", choices=["none", "se3", "sim3"], default="se3", help="alignment (default se3)")
    e.add_argument("--n-to-align", type=int, default=-1, help="align on the first N poses only (default all)")
    e.add_argument("--max-diff", type=float, default=0.01, help="max stamp difference for association, s")
    e.add_argument("--offset", type=float, default=0.0, help="stamp offset added to the estimate, s")
    e.add_argument("--delta", type=float, default=1.0, help="RPE delta (default 1)")
    e.add_argument("--delta-unit", choices=["frames", "meters"], default="frames", help="RPE delta unit")
    e.add_argument("--drift-lengths", default=None,
                   help="KITTI drift segment lengths in m, comma-separated (default 100..800, or 10..80 on short runs)")
    e.add_argument("--json", type=Path, default=None, help="write the results as JSON")

    r = sub.add_parser("reconstruct", help="3D map, textured mesh and canopy density of a run's side-camera frames")
    r.add_argument("run_dir", type=Path, help="run folder with cameras/<cam>/rgb|depth (docs/run_folder.md)")
    r.add_argument("-o", "--out", type=Path, required=True, help="output folder")
    r.add_argument("--trajectory", type=Path, default=None,
                   help="T_world_base trajectory (TUM/KITTI/EuRoC): fieldgraph optimize's trajectory.tum "
                        "(default RUN/trajectory.tum)")
    r.add_argument("--register", choices=["trajectory", "icp", "none"], default=None,
                   help="trajectory-seeded ICP with fallback (default), ICP-only chaining, or the trajectory as is")
    r.add_argument("--camera", default=None, help="RGB-D camera (default cam_side)")
    r.add_argument("--every", type=int, default=None, help="use every n-th frame (default 1)")
    r.add_argument("--config", type=Path, default=None, help="YAML mapping config (docs/mapping.md); flags override it")
    r.add_argument("--no-rerun", action="store_true", help="do not write recording.rrd")

    c = sub.add_parser("canopy", help="canopy density index (CDI) of a run or of one coloured cloud")
    c.add_argument("input", type=Path, help="run folder (as reconstruct, without meshing) or a coloured "
                                            "PLY/PCD/LAS/LAZ cloud of one canopy wall, already registered")
    c.add_argument("-o", "--out", type=Path, required=True, help="output folder (canopy.json, canopy.png, ...)")
    c.add_argument("--trajectory", type=Path, default=None, help="run input: as for reconstruct")
    c.add_argument("--ground-z", type=float, default=None,
                   help="cloud input: ground height (m, the cloud's z) for the canopy's height band (default none)")
    c.add_argument("--config", type=Path, default=None, help="YAML mapping config (its canopy: section is used)")
    c.add_argument("--no-rerun", action="store_true", help="do not write recording.rrd (run input)")

    from fieldgraph.tags_cmd import add_tags_parser

    add_tags_parser(sub)
    from fieldgraph.vines_cmd import add_vines_parser

    add_vines_parser(sub)
    from fieldgraph.fruit_cmd import add_fruit_parsers

    add_fruit_parsers(sub)
    from fieldgraph.ndvi_cmd import add_ndvi_parser

    add_ndvi_parser(sub)
    from fieldgraph.align_cmd import add_align_parser
    from fieldgraph.plan_cmd import add_plan_parser

    add_align_parser(sub)
    add_plan_parser(sub)
    from fieldgraph.sfm_cmd import add_sfm_parser

    add_sfm_parser(sub)

    d = sub.add_parser("demo", help="simulate the synthetic orchard, optimize, evaluate and report")
    d.add_argument("-o", "--out", type=Path, default=Path("demo_out"), help="output folder (default ./demo_out)")
    d.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    d.add_argument("--presets", default="open,net,net-multipath", help="comma-separated presets to run")
    d.add_argument("--tags", choices=["none", "ungated", "gated"], default="gated",
                   help="how the fused graph uses tag sightings (default gated); the net preset reports all three")
    d.add_argument("--vo", choices=["sim", "images"], default="sim",
                   help="camera odometry: simulated (sim, the default block) or stereo VO on rendered images "
                        "(images: a smaller block, rendered once and cached; see docs/cli.md)")
    d.add_argument("--no-mapping", action="store_true",
                   help="skip the mapping stage (side camera rendered over 6 m of the first corridor, then reconstruct)")
    d.add_argument("--workers", type=int, default=2,
                   help="processes the presets and stages run in, side by side (default 2; 1: one after the other)")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    from fieldgraph import progress

    progress.set_enabled(not args.quiet)
    try:
        from fieldgraph import commands

        return int(getattr(commands, f"cmd_{args.command}")(args))
    except FieldgraphError as e:
        print(f"fieldgraph: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("fieldgraph: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
