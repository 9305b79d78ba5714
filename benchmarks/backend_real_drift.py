"""The back end on a real VO's drift: S-PTAM's estimate of KITTI 00 as the odometry.

Every cell of benchmarks/backend_drift.py simulates the drift. Here the odometry is the
frame-to-frame motion of S-PTAM's trajectory (../shared/data/kitti00_trajectories, a real
stereo SLAM system's output on KITTI 00's images, no loop closed), reported with the
simulated VO's white-noise covariance; the loops are simulated as in the sweep (one per
labelled query, honest or 2x over-confident covariance, none or 30 % wrong ones), loop seeds
0-4. Same targets, same oracle (docs/RESULTS.md, "A real VO's drift"). Prints one table and
writes benchmarks/results/backend_real_drift.json.

    .venv/bin/python benchmarks/backend_real_drift.py [--seeds 0 1] [--pcm-probability P]
                                                      [--out FILE] [--workers 2]
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))  # benchmarks/backend_drift.py

from backend_drift import DATA, ROOT, TARGETS, run_cell

from slam.backend.graph_types import GraphConfig
from slam.metrics import ate
from slam.run_folder import atomic_write_text
from slam.trajectory import read_kitti_poses

ODOMETRY = "kitti00_trajectories/KITTI_00_SPTAM.txt"
#: the ground-truth frame of S-PTAM's pose 0: its steps match the ground truth's one frame
#: later (per-axis step error 0.05-0.09 deg against 0.15-0.20 unshifted; its last pose is a
#: copy of the one before), docs/RESULTS.md "A real VO's drift"
FIRST_FRAME = 1
#: (wrong-loop kind, reported loop covariance / loop noise covariance) of the settings
SETTINGS = (("none", 1.0), ("none", 0.25), ("random", 0.25), ("aliasing", 0.25),
            ("burst", 0.25))


def cells(seeds: list[int], outliers: dict | None = None) -> list[dict]:
    """One cell per setting and seed; the simulated drift's parameters are unused (0)."""
    return [{"sequence": "00", "odometry_file": ODOMETRY, "odometry_first_frame": FIRST_FRAME,
             "scale_error": 0.0,
             "heading_bias_deg": 0.0, "reported_cov_scale": 1.0, "wrong_kind": kind,
             "seed": seed} | ({"loop_reported_cov_scale": lc} if lc != 1.0 else {})
            | ({"outliers": outliers} if outliers else {})
            for kind, lc in SETTINGS for seed in seeds]


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    parser.add_argument("--pcm-probability", type=float, default=None,
                        help="outliers.pcm_probability of the cells (default: the config's)")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--out", type=Path,
                        default=ROOT / "benchmarks" / "results" / "backend_real_drift.json")
    args = parser.parse_args(argv)
    gt = read_kitti_poses(DATA / "kitti00_trajectories" / "KITTI_00_gt.txt")[FIRST_FRAME:]
    sptam_ate = ate(read_kitti_poses(DATA / ODOMETRY)[:len(gt)], gt).rmse
    t0 = time.perf_counter()
    print(f"S-PTAM's own ATE on KITTI 00 frames {FIRST_FRAME}-{FIRST_FRAME + len(gt) - 1}: "
          f"{sptam_ate:.3f} m")
    print(f"{'wrong':8s} {'loop cov':>8s} {'seed':>4s} {'ATE DR':>7s} {'ATE':>7s} {'oracle':>7s}"
          f" {'ratio':>5s} {'true kept':>9s} {'wrong':>7s} ok", flush=True)
    rows = []
    with ProcessPoolExecutor(max_workers=args.workers) as pool:
        outliers = (None if args.pcm_probability is None
                    else {"pcm_probability": args.pcm_probability})
        for r in pool.map(run_cell, cells(args.seeds, outliers)):
            r["meets_targets"] = bool(r["meets_targets"] and r["ate_backend_m"] < sptam_ate)
            rows.append(r)
            print(f"{r['wrong_kind']:8s} {r.get('loop_reported_cov_scale', 1.0):8.2f}"
                  f" {r['seed']:4d} {r['ate_dead_reckoning_m']:7.3f} {r['ate_backend_m']:7.3f}"
                  f" {r['ate_oracle_m']:7.3f} {r['ate_over_oracle']:5.3f}"
                  f" {r['kept_true']:4d}/{r['loops_true']:<4d}"
                  f" {r['kept_wrong']:3d}/{r['loops_wrong']:<3d}"
                  f" {'yes' if r['meets_targets'] else 'NO'}", flush=True)
    report = {
        "odometry": ODOMETRY, "odometry_first_frame": FIRST_FRAME, "sptam_ate_m": sptam_ate, "cells": rows,
        "targets": {k: v for k, v in TARGETS.items() if k != "ms_per_frame_mean_kitti00"}
        | {"ate_below_sptam": True},
        "cells_meeting_targets": sum(r["meets_targets"] for r in rows), "n_cells": len(rows),
        "wall_s": time.perf_counter() - t0, "workers": args.workers,
        "machine": platform.processor() or platform.machine(),
        "graph_config": GraphConfig().model_dump(),
    }
    print(f"{report['cells_meeting_targets']}/{len(rows)} cells meet every target")
    atomic_write_text(args.out, json.dumps(report, indent=1))
    return report


if __name__ == "__main__":
    main()
