"""Drift sweep of the back end on real KITTI trajectories: does the false-loop defence keep
the true loops and drop the wrong ones when the odometry drifts like a real VO?

For each cell: KITTI 00/02/05/08 ground truth, odometry with a scale error and a heading
bias (covariance reported as the white noise only, or 10x smaller), one loop per labelled
query frame plus 0 % or 30 % wrong loops of one kind (random far pairs, perceptual aliasing,
bursts of 20 mutually consistent wrong loops; `slam.backend.simulation`; with `--kinds pose`
30 % of the true loops carry a failed metric pose instead, the failures seen on real KITTI
pairs, and a kept one must be within 1 m of the truth), fed online to
`slam.backend.graph.PoseGraph` with the default GraphConfig. Each cell is compared with the
oracle of the same run: only the true loops, Gaussian, batch Levenberg-Marquardt, the same
odometry factors. `--loop-covs 0.04` reports the loops' covariance 25x too small (their
sigmas 5x), as the real loop poses' are on the towns revisited from another lane
(docs/RESULTS.md). Prints one table and writes benchmarks/results/backend_drift.json.

    .venv/bin/python benchmarks/backend_drift.py [--sequences 00 02] [--scales 0.015]
        [--biases 0.01] [--covs 1 0.1] [--kinds none random] [--loop-covs 0.04]
        [--pcm-probability P] [--workers 2]
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import platform
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from slam.backend.graph_types import GraphConfig
from slam.backend.simulation import (
    KITTI_SEQUENCES,
    LoopSimConfig,
    OdometrySimConfig,
    SimConfig,
    kitti_ground_truth,
    replay_odometry,
    simulate,
)
from slam.backend.study import oracle_poses, run_online
from slam.metrics import ate
from slam.run_folder import atomic_write_text
from slam.trajectory import read_kitti_poses

ROOT = Path(__file__).resolve().parents[1]
DATA = Path(os.environ.get("FILDSLAM_SHARED_DATA", ROOT.parent / "shared" / "data"))
TARGETS = {"kept_wrong": 0, "true_kept_fraction": 0.95, "ate_over_oracle": 1.10,
           "ms_per_frame_mean_kitti00": 2.0}
_GT: dict[str, tuple] = {}


def run_cell(cell: dict) -> dict:
    """One (sequence, scale, bias, covariance, wrong kind) cell: online run and oracle."""
    seq = cell["sequence"]
    if seq not in _GT:
        _GT[seq] = kitti_ground_truth(seq, DATA)
    gt, matrix = _GT[seq]
    odometry = None
    if cell.get("odometry_file"):  # a real VO's estimate, whose pose 0 is ground-truth frame
        first = cell.get("odometry_first_frame", 0)  # `first`: the run starts there
        gt, matrix = gt[first:], matrix[first:, first:]
        odometry = read_kitti_poses(DATA / cell["odometry_file"])[:len(gt)]
    kind = cell["wrong_kind"]
    sim_cfg = SimConfig(
        odometry=OdometrySimConfig(seed=cell["seed"], scale_error=cell["scale_error"],
                                   heading_bias_deg=cell["heading_bias_deg"],
                                   reported_cov_scale=cell["reported_cov_scale"]),
        loops=LoopSimConfig(seed=cell["seed"], wrong_fraction=0.0 if kind == "none" else 0.3,
                            wrong_kind="random" if kind == "none" else kind,
                            reported_cov_scale=cell.get("loop_reported_cov_scale", 1.0)))
    sim = simulate(gt, matrix, sim_cfg)
    if odometry is not None:  # instead of the simulated drift
        sim = replay_odometry(sim, odometry, sim.odo_covariance)
    config = GraphConfig.model_validate({"outliers": cell.get("outliers", {})})
    t0 = time.perf_counter()
    result = run_online(sim, config)
    online_s = time.perf_counter() - t0
    oracle = oracle_poses(sim, config)
    s = result.summary()
    out = dict(cell)
    out.update({
        "frames": len(gt), "loops_true": s["loops_true"], "loops_wrong": s["loops_wrong"],
        "kept_true": s["kept_true"], "kept_wrong": s["kept_wrong"],
        "ate_dead_reckoning_m": ate(sim.dead_reckoning, gt).rmse,
        "ate_backend_m": ate(result.poses, gt).rmse,
        "ate_oracle_m": ate(oracle, gt).rmse,
        "ate_backend_sim3_m": ate(result.poses, gt, "sim3").rmse,
        "ate_oracle_sim3_m": ate(oracle, gt, "sim3").rmse,
        "ms_per_frame_mean": s["ms_per_frame_mean"], "ms_per_frame_p95": s["ms_per_frame_p95"],
        "cpu_ms_per_frame_mean": s["cpu_ms_per_frame_mean"],
        "converge_iterations_mean": s["converge_iterations_mean"], "online_s": online_s,
    })
    out["true_kept_fraction"] = out["kept_true"] / max(out["loops_true"], 1)
    out["ate_over_oracle"] = out["ate_backend_m"] / out["ate_oracle_m"]
    errors = [np.linalg.norm(r.T_match_query[:3, 3]
                             - (np.linalg.inv(gt[r.match_index]) @ gt[r.query_index])[:3, 3])
              for r, t in zip(result.loops, result.truth, strict=True)
              if not t and r.status == "accepted"]
    out["kept_wrong_max_error_m"] = float(max(errors, default=0.0))
    wrong_ok = (out["kept_wrong_max_error_m"] < 1.0 if kind == "pose"
                else out["kept_wrong"] == 0)
    out["meets_targets"] = bool(wrong_ok and out["true_kept_fraction"] >= 0.95
                                and out["ate_over_oracle"] <= TARGETS["ate_over_oracle"])
    return out


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sequences", nargs="+", default=list(KITTI_SEQUENCES))
    parser.add_argument("--scales", type=float, nargs="+", default=[0.005, 0.015, 0.03])
    parser.add_argument("--biases", type=float, nargs="+", default=[0.0, 0.005, 0.01, 0.02],
                        help="heading bias, deg per frame")
    parser.add_argument("--covs", type=float, nargs="+", default=[1.0, 0.1],
                        help="reported covariance / white-noise covariance")
    parser.add_argument("--kinds", nargs="+", default=["none", "random", "aliasing", "burst"])
    parser.add_argument("--loop-covs", type=float, nargs="+", default=[1.0],
                        help="reported loop covariance / loop noise covariance")
    parser.add_argument("--defence-floor", type=float, nargs=2, default=None,
                        metavar=("ROT_DEG", "TRANS_M"),
                        help="outliers.loop_floor_rot_deg / loop_floor_trans_m of the cells")
    parser.add_argument("--pcm-probability", type=float, default=None,
                        help="outliers.pcm_probability of the cells (default: the config's)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--out", type=Path,
                        default=ROOT / "benchmarks" / "results" / "backend_drift.json")
    args = parser.parse_args(argv)
    outliers = {}  # OutlierConfig overrides of every cell
    if args.defence_floor:
        outliers["loop_floor_rot_deg"], outliers["loop_floor_trans_m"] = args.defence_floor
    if args.pcm_probability is not None:
        outliers["pcm_probability"] = args.pcm_probability
    cells = [{"sequence": q, "scale_error": s, "heading_bias_deg": b, "reported_cov_scale": c,
              "wrong_kind": k, "seed": args.seed}
             | ({"loop_reported_cov_scale": lc} if lc != 1.0 else {})
             | ({"outliers": outliers} if outliers else {})
             for q, s, b, c, k, lc in itertools.product(args.sequences, args.scales, args.biases,
                                                        args.covs, args.kinds, args.loop_covs)]
    load = os.getloadavg()[0]
    t0 = time.perf_counter()
    head = (f"{'seq':3s} {'scale':>5s} {'bias':>5s} {'cov':>4s} {'wrong':8s} {'ATE DR':>7s}"
            f" {'ATE':>7s} {'oracle':>7s} {'ratio':>5s} {'true kept':>9s} {'wrong':>7s}"
            f" {'ms':>5s} {'p95':>6s} ok")
    print(head, flush=True)
    rows = []
    with ProcessPoolExecutor(max_workers=args.workers) as pool:
        for r in pool.map(run_cell, cells):
            rows.append(r)
            print(f"{r['sequence']:3s} {r['scale_error']:5.3f} {r['heading_bias_deg']:5.3f}"
                  f" {r['reported_cov_scale']:4.1f} {r['wrong_kind']:8s}"
                  f" {r['ate_dead_reckoning_m']:7.2f} {r['ate_backend_m']:7.3f}"
                  f" {r['ate_oracle_m']:7.3f} {r['ate_over_oracle']:5.3f}"
                  f" {r['kept_true']:4d}/{r['loops_true']:<4d} {r['kept_wrong']:3d}/{r['loops_wrong']:<3d}"
                  f" {r['ms_per_frame_mean']:5.2f} {r['ms_per_frame_p95']:6.2f}"
                  f" {'yes' if r['meets_targets'] else 'NO'}", flush=True)
    kitti00 = [r for r in rows if r["sequence"] == "00"]
    report = {
        "cells": rows, "targets": TARGETS,
        "cells_meeting_targets": sum(r["meets_targets"] for r in rows), "n_cells": len(rows),
        "kitti00_ms_per_frame_mean": (sum(r["ms_per_frame_mean"] for r in kitti00)
                                      / len(kitti00)) if kitti00 else None,
        "kitti00_cpu_ms_per_frame_mean": (sum(r["cpu_ms_per_frame_mean"] for r in kitti00)
                                          / len(kitti00)) if kitti00 else None,
        "wall_s": time.perf_counter() - t0, "workers": args.workers,
        "load_average_1min_at_start": load, "load_average_1min_at_end": os.getloadavg()[0],
        "cpu_count": os.cpu_count(), "machine": platform.processor() or platform.machine(),
        "graph_config": GraphConfig().model_dump(),
    }
    print(f"{report['cells_meeting_targets']}/{len(rows)} cells meet every target; KITTI 00 "
          f"mean {report['kitti00_ms_per_frame_mean'] or float('nan'):.2f} ms/frame")
    atomic_write_text(args.out, json.dumps(report, indent=1))
    return report


if __name__ == "__main__":
    main()
