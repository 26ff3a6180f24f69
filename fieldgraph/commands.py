"""The CLI's commands: each parses nothing, calls a pipeline, prints a short summary, returns an exit code."""

from __future__ import annotations

import argparse
import shutil
import sys
import time
from pathlib import Path
from typing import Any

from fieldgraph.config import OptimizeConfig, load_config
from fieldgraph.pipeline import RunPipeline, write_json
from fieldgraph.tags_cmd import cmd_tags  # noqa: F401  (the `tags` command, dispatched by name from cli.main)
from slam.errors import ConfigError, DatasetError


def _sources(text: str | None) -> tuple[str, ...] | None:
    if text is None:
        return None
    out = tuple(s.strip() for s in text.split(",") if s.strip())
    if not out:
        raise ConfigError("--sources: give at least one source")
    return out


def _apply_flags(cfg: OptimizeConfig, args: argparse.Namespace) -> OptimizeConfig:
    from dataclasses import replace

    if args.smoother:
        cfg = replace(cfg, smoother=args.smoother)
    if args.robust:
        cfg = replace(cfg, batch=replace(cfg.batch, robust=args.robust))
    if args.init:
        cfg = replace(cfg, init=args.init)
    if args.lag is not None:
        if args.lag <= 0:
            raise ConfigError(f"--lag: must be > 0 seconds, got {args.lag}")
        cfg = replace(cfg, fixed_lag=replace(cfg.fixed_lag, lag_s=args.lag))
    if args.keyframe_dt is not None or args.sources is not None:
        g = cfg.graph
        cfg = replace(cfg, graph=replace(
            g,
            keyframe_dt_s=args.keyframe_dt if args.keyframe_dt is not None else g.keyframe_dt_s,
            sources=_sources(args.sources) if args.sources is not None else g.sources,
        ))
    if args.no_rerun:
        cfg = replace(cfg, rerun=False)
    if getattr(args, "vo", None):
        cfg = replace(cfg, vo=args.vo)
    return cfg


def cmd_simulate(args: argparse.Namespace) -> int:
    from eval.simulate import simulate_run

    run_dir: Path = args.run_dir
    if run_dir.exists() and any(run_dir.iterdir()):
        if not args.force:
            raise DatasetError(f"{run_dir}: exists and is not empty; pass --force to overwrite")
        shutil.rmtree(run_dir)
    sim = None
    report = None
    close = None
    if args.render:
        from eval.render_run import RenderConfig
        from eval.scene import SceneConfig
        from eval.simulate import SimConfig
        from fieldgraph.progress import callback

        if not args.render_rate > 0:
            raise ConfigError(f"--render-rate: must be > 0 Hz, got {args.render_rate}")
        sim = SimConfig(render=RenderConfig(rate_hz=args.render_rate, scene=SceneConfig(crop=args.crop)))
        step, close = callback("render", 1000)
        done = [0]

        def report(name: str, fraction: float) -> None:
            if name == "render":
                n = int(round(1000 * fraction))
                step(n - done[0])
                done[0] = n

    try:
        summary = simulate_run(run_dir, seed=args.seed, preset=args.preset, sim=sim, progress=report)
    finally:
        if close is not None:
            close()
    print(f"wrote {run_dir} ({args.preset}, seed {args.seed}): {_fmt_summary(summary)}")
    return 0


def _fmt_summary(summary: Any) -> str:
    d = summary.as_dict() if hasattr(summary, "as_dict") else dict(summary.__dict__)
    keys = [k for k in ("path_length_m", "duration_s", "n_gnss", "fixes_by_type", "n_outliers") if k in d]
    def fmt(v: Any) -> str:
        return f"{v:.1f}" if isinstance(v, float) else str(v)

    return ", ".join(f"{k}={fmt(d[k])}" for k in keys)


def cmd_optimize(args: argparse.Namespace) -> int:
    cfg = _apply_flags(load_config(args.config), args)
    inp: Path = args.input
    if inp.suffix == ".g2o":
        from fieldgraph.g2o_pipeline import optimize_g2o

        report = optimize_g2o(inp, args.out, cfg)
        v = report["result"]
        print(f"{inp.name}: error {v['error_initial']:.6g} -> {v['error_final']:.6g} in {v['iterations']} "
              f"iterations, {v['time_s']:.2f} s; wrote {args.out}")
        return 0
    smoothers = [cfg.smoother if cfg.batch.robust == "none" or cfg.smoother != "batch" else "batch_gnc"]
    pipe = RunPipeline(inp, cfg, smoothers=smoothers, baselines=args.baselines)
    report = pipe.run()
    pipe.write(args.out, report)
    _print_variants(report)
    if any(v.get("ate_alignment") == "se3" for v in report["variants"].values()):
        print("note: no GNSS or tag factor in the graph, so the trajectory is in the odometry frame, not "
              "georeferenced; its ATE is after SE(3) alignment")
    print(f"wrote {args.out}")
    return 0


def _print_variants(report: dict[str, Any]) -> None:
    rows = []
    for name, v in report["variants"].items():
        ate = v.get("ape_trans_m", {})
        rows.append((name, ate.get("rmse"), ate.get("max"), v.get("time_s")))
    if not rows:
        return
    def f(x: object) -> str:
        return f"{x:.4f}" if isinstance(x, float) else "-"

    print(f"{'variant':<18} {'ATE rmse m':>11} {'max m':>9} {'time s':>8}")
    for name, rmse, mx, t in rows:
        print(f"{name:<18} {f(rmse):>11} {f(mx):>9} {f(t):>8}")


def cmd_eval(args: argparse.Namespace) -> int:
    from eval import metrics
    from slam.trajectory import Trajectory

    gt = Trajectory.read(args.gt)
    est = Trajectory.read(args.est)
    lengths = None
    if args.drift_lengths:
        try:
            lengths = tuple(float(x) for x in args.drift_lengths.split(","))
        except ValueError:
            raise ConfigError(f"--drift-lengths: expected comma-separated metres, got {args.drift_lengths!r}") from None
    res = metrics.evaluate(gt, est, align=args.align, n_to_align=args.n_to_align, max_diff=args.max_diff,
                           offset=args.offset, rpe_delta=args.delta, rpe_delta_unit=args.delta_unit,
                           drift_lengths_m=lengths)
    print(metrics.format_table(res))
    if args.json:
        write_json(args.json, res)
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    from fieldgraph.demo import run_demo

    presets = [p.strip() for p in args.presets.split(",") if p.strip()]
    t0 = time.perf_counter()
    summary = run_demo(args.out, presets, seed=args.seed, log=lambda s: print(s, file=sys.stderr), tags=args.tags,
                       vo=args.vo)
    print(summary["table"])
    print(f"demo finished in {time.perf_counter() - t0:.1f} s; open {args.out / 'report.html'} "
          f"(rerun: rerun {args.out}/<preset>/recording.rrd)")
    return 0
