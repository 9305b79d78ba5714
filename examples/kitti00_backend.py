"""KITTI 00 back-end demo: drifting odometry + labelled loops (+ wrong ones) -> iSAM2 graph.

From the KITTI 00 ground truth this synthesises odometry with a VO's drift (a translation
scale error and a heading bias, the covariance reporting only the white noise), one loop
measurement per hand-labelled query frame (groundTruthKITTI00.mat, BoTW-LCD) and a share of
wrong loops, runs slam.backend.graph.PoseGraph online (one update per frame, false-loop
defence on) and reports ATE (SE(3) Umeyama) before/after, beside the oracle (only the true
loops, batch LM) and ORB-SLAM2's figure.

    .venv/bin/python examples/kitti00_backend.py --out runs/kitti00_backend [--drift vo]
        [--kind random|aliasing|burst] [--fractions 0 0.3]

`--drift vo` (the default) is a libviso2-class stereo VO: 1.5 % scale error and a heading
bias of 0.01 deg per frame, about 50 m of dead-reckoning ATE on KITTI 00.
"""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path

from slam.backend.graph_types import GraphConfig, loop_row
from slam.backend.simulation import LoopSimConfig, OdometrySimConfig, SimConfig, simulate
from slam.backend.study import OnlineResult, oracle_poses, run_online
from slam.datasets.loop_truth import load_loop_matrix
from slam.loop_table import write_loops_csv
from slam.metrics import ate
from slam.trajectory import read_kitti_poses

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
GT = DATA / "kitti00_trajectories" / "KITTI_00_gt.txt"
ORB = DATA / "kitti00_trajectories" / "KITTI_00_ORB.txt"
LOOPS = DATA / "loop_ground_truth" / "groundTruthKITTI00.mat"
DRIFTS = {"mild": (0.005, 0.002), "vo": (0.015, 0.01), "strong": (0.03, 0.02)}
log = logging.getLogger("kitti00_backend")


def write_outputs(out: Path, tag: str, gt, run, result: OnlineResult) -> None:
    result.graph.write_poses(out / f"poses_{tag}.txt")
    result.graph.write_poses(out / f"poses_{tag}_tum.txt", fmt="tum")
    rows = []
    for r, t, k in zip(result.loops, result.truth, result.kinds, strict=True):
        row = loop_row(r)
        row.gt_loop = bool(t)
        row.method = f"{row.method} ({k})" if k else row.method
        rows.append(row)
    write_loops_csv(out / f"loops_{tag}.csv", rows)
    from slam.plots import loop_verdicts, plot_trajectories

    edges = [(r.query, r.match) for r in rows]
    verdicts = loop_verdicts([r.graph_accepted for r in rows], [r.gt_loop for r in rows])
    plot_trajectories(out / f"trajectory_{tag}.png", gt=gt, odometry=run.dead_reckoning,
                      corrected=result.poses, loops=edges, verdicts=verdicts,
                      title=f"KITTI 00 back end ({tag})")


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--drift", choices=sorted(DRIFTS), default="vo")
    parser.add_argument("--cov-scale", type=float, default=1.0,
                        help="reported covariance / white-noise covariance (0.1: 10x smaller)")
    parser.add_argument("--kind", choices=["random", "aliasing", "burst"], default="random")
    parser.add_argument("--fractions", type=float, nargs="+", default=[0.0, 0.3])
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(message)s")
    gt = read_kitti_poses(GT)
    matrix = load_loop_matrix(LOOPS, n_frames=len(gt))
    scale, bias = DRIFTS[args.drift]
    odo = OdometrySimConfig(seed=args.seed, scale_error=scale, heading_bias_deg=bias,
                            reported_cov_scale=args.cov_scale)
    graph = GraphConfig()
    args.out.mkdir(parents=True, exist_ok=True)
    runs = {}
    for fraction in args.fractions:
        tag = f"{args.drift}_{args.kind}{round(100 * fraction):02d}"
        sim = simulate(gt, matrix, SimConfig(odometry=odo, loops=LoopSimConfig(
            seed=args.seed, wrong_fraction=fraction, wrong_kind=args.kind)))
        result = run_online(sim, graph)
        write_outputs(args.out, tag, gt, sim, result)
        runs[tag] = {"wrong_fraction": fraction, "ate_odometry_m": ate(sim.dead_reckoning, gt).rmse,
                     "ate_backend_m": ate(result.poses, gt).rmse,
                     "ate_oracle_m": ate(oracle_poses(sim, graph), gt).rmse, **result.summary()}
        log.info("%s: %s", tag, json.dumps(runs[tag]))
    summary = {"ate_orb_slam2_m": ate(read_kitti_poses(ORB), gt).rmse, "runs": runs,
               "odometry": odo.model_dump(), "graph": graph.model_dump()}
    (args.out / "summary.json").write_text(json.dumps(summary, indent=2))
    print(f"{'run':18s} {'ATE odo':>8s} {'ATE opt':>8s} {'oracle':>8s} {'true kept':>10s}"
          f" {'wrong kept':>10s} {'ms/frame':>9s}")
    for tag, s in runs.items():
        print(f"{tag:18s} {s['ate_odometry_m']:8.2f} {s['ate_backend_m']:8.3f}"
              f" {s['ate_oracle_m']:8.3f} {s['kept_true']:>4d}/{s['loops_true']:<5d}"
              f" {s['kept_wrong']:>4d}/{s['loops_wrong']:<5d} {s['ms_per_frame_mean']:9.2f}")
    print(f"ORB-SLAM2 stereo ATE: {summary['ate_orb_slam2_m']:.3f} m")
    return summary


if __name__ == "__main__":
    main()
