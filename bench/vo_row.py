"""Stereo VO on a rendered 60 m vineyard row, both directions (issue 4's drift acceptance).

The synthetic block is one corridor between two 60 m rows (open sky); the robot drives up, turns in
the headland and comes back. The front and rear cameras are rendered at 10 Hz (640x480) from the
mesh scene and the stereo VO (``slam.vo``) runs on each. Drift is KITTI-style (``eval.metrics
.kitti_drift``) over windows of 10-50 m inside each pass (up, back) and over both: per camera, and
for the dual-camera estimate (both VO sources fused in the pose graph, no GNSS, no wheels). A second
run blinds the front camera with sun glare for 20 % of the row (12 s of the up pass) and reports
how much the dual estimate degrades. It also prints the per-keyframe-step errors of each camera,
and how well the graph's sigmas for the VO steps fit their errors (``eval.metrics.step_nees`` over
the graph's 0.5 s steps inside the passes: each camera alone and both).

    python bench/vo_row.py [--seed 0] [--out /tmp/vo_row] [--reuse] [--json out.json] [--vo-config JSON]
                           [--supersample K]

``--reuse`` keeps run folders already rendered under ``--out`` (same seed) and only reruns the VO:
rendering the two runs takes ~15-30 min on 2 cores, the VO ~30 s.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from eval import metrics  # noqa: E402
from eval.render_run import RenderConfig  # noqa: E402
from eval.simulate import BlackoutConfig, SimConfig, TagSimConfig, simulate_run  # noqa: E402
from eval.world import BlockConfig  # noqa: E402
from fieldgraph import image_vo  # noqa: E402
from slam import dataconf, se3  # noqa: E402
from slam.build import GraphConfig, GraphInputs, build_graph  # noqa: E402
from slam.datasets import RunFolder  # noqa: E402
from slam.trajectory import Trajectory  # noqa: E402
from slam.vo import VoConfig  # noqa: E402

ROW_M = 60.0
LENGTHS = (10.0, 20.0, 30.0, 40.0, 50.0)
BLIND_FRACTION = 0.2
OLD_VO_COV_INFLATION = 3.0  # GraphConfig.vo_cov_inflation until stop 15, the NEES table's baseline


def _setup(blind_front: bool, supersample: int = 1) -> tuple[BlockConfig, SimConfig]:
    block = BlockConfig(n_rows=2, row_length_m=ROW_M, net_rows=None, qr_rows=())
    # Front camera blinded for 20 % of the row (12 s at 1 m/s), centred in the up pass.
    blackout = BlackoutConfig(front_s=BLIND_FRACTION * ROW_M if blind_front else 0.0, rear_s=0.0, corridor=0)
    sim = SimConfig(tags=TagSimConfig(stops=False, render=False), blackout=blackout,
                    render=RenderConfig(rate_hz=10.0, cameras=("cam_front", "cam_rear"), supersample=supersample))
    return block, sim


def _passes(run_dir: Path, gt: Trajectory) -> list[tuple[str, float, float]]:
    """(name, t0, t1) of the up and back passes: the straight drives along / against the row, the
    headland turn between them left out (``both`` in the tables runs from the start of up to the end
    of back, the turn included)."""
    world = json.loads((run_dir / "world.json").read_text())
    T_wb = np.asarray(world["T_world_block"])
    along = T_wb[:3, 0]
    out = []
    for name, sign in (("up", 1.0), ("back", -1.0)):
        # within arccos 0.999 = 2.56 deg: the longest straight run, not the first to the last such pose
        a, b = metrics.straight_pass(gt, sign * along, float(np.degrees(np.arccos(0.999))))
        out.append((name, float(gt.stamps[a]), float(gt.stamps[b - 1])))
    return out


def _drift(est: Trajectory, gt: Trajectory, t0: float, t1: float) -> dict[str, float]:
    m = (est.stamps >= t0) & (est.stamps <= t1)
    e = est[m]
    ref = gt.interpolate(e.stamps)
    lengths = [L for L in LENGTHS if L < ref.distances()[-1]]
    d = metrics.kitti_drift(ref, e, lengths, step_frames=1)
    return {"trans_pct": d["trans_pct"], "rot_deg_per_m": d["rot_deg_per_m"], "n": d["n_segments"]}


def keyframe_step_errors(v: Any, gt: Trajectory, T_base_cam: Any, t0: float, t1: float) -> dict[str, Any]:
    """The VO's motion from each keyframe to the next against the truth, inside ``[t0, t1]``.

    Per step: the rotation error as a rotation vector in the camera's axes (deg; x right, y down,
    z forward: pitch, yaw, roll) and the translation error (mm). A bias shows as a mean that the
    scatter does not explain: ``|sum|`` of n steps against ``std * sqrt(n)`` for a random walk."""
    cam_T = gt.interpolate(v.stamps).poses @ T_base_cam
    errs = []
    last, T_acc = None, np.eye(4)
    for i in range(len(v.stamps)):
        if not (t0 <= v.stamps[i] <= t1):
            last, T_acc = None, np.eye(4)
            continue
        if last is not None:
            T_acc = T_acc @ v.T_prev_curr[i]
        if not v.ok[i] and last is not None:
            last, T_acc = None, np.eye(4)  # a failed step: no motion across it
            continue
        if v.keyframe[i]:
            if last is not None:
                T_true = se3.inv(cam_T[last]) @ cam_T[i]
                E = se3.inv(T_true) @ T_acc
                errs.append(np.r_[np.degrees(se3.log_se3(E)[:3]), E[:3, 3] * 1e3, np.linalg.norm(T_true[:3, 3])])
            last, T_acc = i, np.eye(4)
    e = np.array(errs).reshape(-1, 7)
    n = len(e)
    return {"n": n, "step_m": float(e[:, 6].mean()) if n else float("nan"),
            "rot_mean_deg": e[:, :3].mean(0).tolist(), "rot_std_deg": e[:, :3].std(0).tolist(),
            "rot_sum_deg": e[:, :3].sum(0).tolist(), "rot_random_walk_deg": (e[:, :3].std(0) * np.sqrt(n)).tolist(),
            "trans_mean_mm": e[:, 3:6].mean(0).tolist(), "trans_std_mm": e[:, 3:6].std(0).tolist()}


def _seg(d: dict[str, Any]) -> dict[str, float]:
    return {"trans_pct": d["trans_pct"], "rot_deg_per_m": d["rot_deg_per_m"], "n": d["n_segments"]}


def _dual(odoms: list[Any], gt: Trajectory) -> tuple[Trajectory, Any]:
    """Both VO sources fused in the graph (odometry only), anchored at the true first pose."""
    inputs = GraphInputs(odometry=odoms)
    cfg = GraphConfig(sources=("vo_front", "vo_rear", "motion", "prior"))
    stamps0 = max(o.trajectory.stamps[0] for o in odoms)
    pg, rep = build_graph(inputs, cfg, T_world_base0=gt.interpolate([stamps0]).poses[0])
    # The builder's keyframes start at the earliest source; re-anchor at the true first keyframe pose.
    traj = Trajectory(pg.stamps_array(), pg.poses(pg.initial))
    T_fix = gt.interpolate(traj.stamps[:1]).poses[0] @ se3.inv(traj.poses[0])
    return Trajectory(traj.stamps, np.einsum("ij,njk->nik", T_fix, traj.poses)), rep


def _step_nees(rep: Any, stamps: Any, gt: Trajectory, passes: list[tuple[str, float, float]]) -> dict[str, Any]:
    """``eval.metrics.step_nees`` of a built graph's odometry steps inside the passes, and the sigmas' median."""
    inside = [s for s in rep.steps if s.sources != ("motion",)
              and any(a <= stamps[s.i] and stamps[s.i + 1] <= b for _, a, b in passes)]  # fmt: skip
    G = gt.interpolate(stamps).poses
    covs = np.array([s.cov for s in inside])
    r = metrics.step_nees(np.array([se3.inv(G[s.i]) @ G[s.i + 1] for s in inside]), np.array([s.T_i_j for s in inside]), covs)
    return {**r, "sigma_median": np.median(np.sqrt(np.einsum("nkk->nk", covs)), axis=0).tolist()}


def graph_step_nees(odoms: list[Any], gt: Trajectory, passes: list[tuple[str, float, float]],
                    dual_stamps: Any, dual_rep: Any) -> dict[str, Any]:
    """The graph's VO steps (0.5 s keyframe steps, base frame) against the truth inside the passes:
    each camera alone (a graph of its own), then both (the dual graph already built: ``dual_*``)."""
    out: dict[str, Any] = {}
    T0 = gt.interpolate([odoms[0].trajectory.stamps[0]]).poses[0]
    for source in ("vo_front", "vo_rear"):
        pg, rep = build_graph(GraphInputs(odometry=odoms), GraphConfig(sources=(source, "motion", "prior")), T_world_base0=T0)
        out[source] = _step_nees(rep, pg.stamps_array(), gt, passes)
    out["dual"] = _step_nees(dual_rep, dual_stamps, gt, passes)
    # the baseline: the factor as it was until stop 15
    for label, sources in (("vo_front", ("vo_front",)), ("vo_rear", ("vo_rear",)), ("dual", ("vo_front", "vo_rear"))):
        cfg = GraphConfig(sources=sources + ("motion", "prior"), vo_cov_inflation=OLD_VO_COV_INFLATION)
        pg, rep = build_graph(GraphInputs(odometry=odoms), cfg, T_world_base0=T0)
        out[label]["old_factor"] = _step_nees(rep, pg.stamps_array(), gt, passes)
    return out


def run_case(out: Path, seed: int, blind_front: bool, reuse: bool = False, config: VoConfig | None = None,
             supersample: int = 1) -> dict[str, Any]:
    block, sim = _setup(blind_front, supersample)
    run_dir = out / (("blind_front" if blind_front else "clear") + (f"_ss{supersample}" if supersample > 1 else ""))
    t0 = time.perf_counter()
    done = run_dir / "sim.json"
    reused = reuse and done.is_file() and json.loads(done.read_text()).get("seed") == seed
    if not reused:
        simulate_run(run_dir, seed=seed, preset="open", block=block, sim=sim)
    t_render = float("nan") if reused else time.perf_counter() - t0
    run = RunFolder(run_dir)
    gt = run.groundtruth()
    t0 = time.perf_counter()
    vos = image_vo.run_image_vo(run, config=config)
    t_vo = time.perf_counter() - t0
    odoms = [v.odometry(run.rig.cameras[v.camera].T_base_cam) for v in vos]
    dual, rep = _dual(odoms, gt)
    passes = _passes(run_dir, gt)
    res: dict[str, Any] = {"render_s": t_render, "vo_s": t_vo, "cameras": {}, "dual": {},
                           "bridged_steps": rep.bridged_steps}
    for v, o in zip(vos, odoms):
        s = v.summary()
        res["cameras"][v.camera] = {
            "fps": s["fps"], "failed": s["n_steps_failed"], "failures": s["failures_by_reason"],
            **{name: _seg(image_vo.vo_drift(o, gt, LENGTHS, (a, b))) for name, a, b in passes},
            "both": _seg(image_vo.vo_drift(o, gt, LENGTHS, (passes[0][1], passes[1][2]))),
            "keyframe_steps": {name: keyframe_step_errors(v, gt, run.rig.cameras[v.camera].T_base_cam, a, b)
                               for name, a, b in passes},
        }
    res["graph_nees"] = graph_step_nees(odoms, gt, passes, dual.stamps, rep)
    res["dual"] = {name: _drift(dual, gt, a, b) for name, a, b in passes}
    res["dual"]["both"] = _drift(dual, gt, passes[0][1], passes[1][2])
    return res


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=Path("/tmp/fieldgraph_vo_row"))
    ap.add_argument("--reuse", action="store_true", help="keep run folders already rendered under --out")
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--no-blind", action="store_true", help="skip the run with the front camera blinded (its render)")
    ap.add_argument("--vo-config", default=None, metavar="JSON",
                    help="VoConfig fields for the main runs, as JSON (a partial section keeps the other defaults), "
                         "e.g. '{\"photo\": {\"interpolation\": \"cubic\"}}'")
    ap.add_argument("--supersample", type=int, default=1, metavar="K",
                    help="render K x K rays per pixel (RenderConfig.supersample; K^2 times the render), into "
                         "clear_ssK / blind_front_ssK under --out")
    ap.add_argument("--no-compare", action="store_true",
                    help="skip the comparison runs on the same images: PnP only (photometric False), and one KLT "
                         "window for every motion (klt_window_contracting_px None)")
    args = ap.parse_args()
    vo_config = dataconf.from_dict(VoConfig, json.loads(args.vo_config), where="--vo-config") if args.vo_config else None
    ss = args.supersample
    clear = run_case(args.out, args.seed, blind_front=False, reuse=args.reuse, config=vo_config, supersample=ss)
    blind = None if args.no_blind else run_case(args.out, args.seed, blind_front=True, reuse=args.reuse,
                                                config=vo_config, supersample=ss)
    compare = {} if args.no_compare else {
        "PnP only, no photometric refinement (photometric False)": run_case(
            args.out, args.seed, blind_front=False, reuse=True, config=VoConfig(photometric=False), supersample=ss),
        "PnP only and one KLT window for every motion (klt_window_contracting_px None)": run_case(
            args.out, args.seed, blind_front=False, reuse=True,
            config=VoConfig(photometric=False, klt_window_contracting_px=None), supersample=ss),
    }  # fmt: skip
    print(f"Stereo VO on a rendered {ROW_M:.0f} m row, up and back, 640x480 at 10 Hz, seed {args.seed}")
    if args.vo_config:
        print(f"VoConfig from --vo-config: {args.vo_config}")
    if ss > 1:
        print(f"rendered with {ss}x{ss} rays per pixel (--supersample {ss})")
    rendered = "reused" if clear["render_s"] != clear["render_s"] else f"{clear['render_s']:.0f} s"
    print(f"render {rendered}, VO {clear['vo_s']:.0f} s (2 cameras, 2 processes)\n")
    print(f"{'estimate':<22}{'pass':<7}{'drift %':>9}{'deg/m':>9}{'target':>22}")
    for cam, c in clear["cameras"].items():
        for p in ("up", "back", "both"):
            d = c[p]
            print(f"{cam:<22}{p:<7}{d['trans_pct']:>9.3f}{d['rot_deg_per_m']:>9.4f}{'<= 1 %, <= 0.01 deg/m':>22}")
    for p in ("up", "back", "both"):
        d = clear["dual"][p]
        print(f"{'dual (graph)':<22}{p:<7}{d['trans_pct']:>9.3f}{d['rot_deg_per_m']:>9.4f}{'<= 0.7 %':>22}")
    deg = None
    if blind is not None:
        for p in ("up", "back", "both"):
            d = blind["dual"][p]
            print(f"{'dual, front blinded':<22}{p:<7}{d['trans_pct']:>9.3f}{d['rot_deg_per_m']:>9.4f}")
        deg = blind["dual"]["both"]["trans_pct"] / clear["dual"]["both"]["trans_pct"] - 1.0
        cam = blind["cameras"]["cam_front"]
        print(f"\nfront camera blinded for {BLIND_FRACTION:.0%} of the row ({cam['failed']} failed steps: "
              f"{cam['failures']}): dual drift {deg:+.1%} (target <= +20 %)")
    print("(up, back: the straight passes; both: from the start of up to the end of back, the headland turn included)")
    speeds = ", ".join(f"{k} {c['fps']:.1f} fps" for k, c in clear["cameras"].items())
    print(f"VO speed: {speeds}")
    print("\nper keyframe step against the truth (camera axes x right, y down, z forward; rotation deg, translation mm):")
    print(f"{'camera':<11}{'pass':<6}{'steps':>6}{'m/step':>7}  {'rot mean x y z':<26}{'rot std':<24}"
          f"{'|sum| / random walk':<26}{'trans mean z':>12}")
    for cam, c in clear["cameras"].items():
        for p, k in c["keyframe_steps"].items():
            ratio = np.abs(k["rot_sum_deg"]) / np.maximum(k["rot_random_walk_deg"], 1e-12)
            print(f"{cam:<11}{p:<6}{k['n']:>6}{k['step_m']:>7.2f}  {' '.join(f'{x:+.4f}' for x in k['rot_mean_deg']):<26}"
                  f"{' '.join(f'{x:.4f}' for x in k['rot_std_deg']):<24}{' '.join(f'{x:.1f}' for x in ratio):<26}"
                  f"{k['trans_mean_mm'][2]:>+12.2f}")
    gn = clear["graph_nees"]
    print(f"\nthe VO's weight in the graph (GraphConfig defaults: vo_cov_inflation {GraphConfig().vo_cov_inflation}): "
          "0.5 s keyframe steps inside the passes, base frame (x forward, y left, z up)")
    print(f"{'source':<10}{'steps':>6}  {'error std rot deg x y z':<25}{'sigma rot deg':<23}{'error std mm x y z':<20}"
          f"{'sigma mm':<17}{'NEES per axis rx ry rz tx ty tz':<33}{'per dof':>8}")
    for label, g in gn.items():
        e, sg = np.asarray(g["err_std"]), np.asarray(g["sigma_median"])
        print(f"{label:<10}{g['n']:>6}  {' '.join(f'{x:.4f}' for x in np.degrees(e[:3])):<25}"
              f"{' '.join(f'{x:.4f}' for x in np.degrees(sg[:3])):<23}{' '.join(f'{x:.2f}' for x in 1e3 * e[3:]):<20}"
              f"{' '.join(f'{x:.2f}' for x in 1e3 * sg[3:]):<17}{' '.join(f'{x:.2f}' for x in g['per_axis']):<33}"
              f"{g['nees_per_dof']:>8.2f}")
    for label, g in gn.items():
        o = g["old_factor"]
        print(f"  baseline, vo_cov_inflation {OLD_VO_COV_INFLATION}: {label:<9} NEES per axis "
              f"{' '.join(f'{x:.3f}' for x in o['per_axis'])}, per dof {o['nees_per_dof']:.3f}")
    for label, other in compare.items():
        print(f"\n{label}, same images:")
        for cam, c in other["cameras"].items():
            drift = [f"{p} {c[p]['trans_pct']:.3f} % {c[p]['rot_deg_per_m']:.4f} deg/m" for p in ("up", "back")]
            print(f"  {cam:<11} " + "  ".join(drift) + f"  ({c['fps']:.0f} fps)")
        dual = other["dual"]
        drift = [f"{p} {dual[p]['trans_pct']:.3f} % {dual[p]['rot_deg_per_m']:.4f} deg/m" for p in ("up", "back")]
        print("  dual        " + "  ".join(drift))
        for cam, c in other["cameras"].items():
            k = c["keyframe_steps"]["up"]
            print(f"  {cam:<11} up keyframe steps {k['n']}: rot mean {' '.join(f'{x:+.4f}' for x in k['rot_mean_deg'])} "
                  f"std {' '.join(f'{x:.4f}' for x in k['rot_std_deg'])} deg, trans z mean {k['trans_mean_mm'][2]:+.2f} mm")
    if args.json:
        args.json.write_text(json.dumps({"clear": clear, "blind_front": blind, "degradation": deg, "compare": compare},
                                        indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
