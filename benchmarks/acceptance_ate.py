"""Acceptance rule against the loop-corrected ATE on the select towns (issue 12).

The detector-level choice (benchmarks/detector_splits.py) counts recall at 100 % precision;
what the product delivers is the corrected trajectory. For each select town (synthetic
seeds 3-6, 600 frames, stereo + LiDAR, as `make demo` renders) `fildslam run` runs with the
default SlamConfig and `detector.acceptance.rule` set to `inliers` (tau 30), `relative`
(relative_alpha) and `coverage` (min_cells); recorded: odometry and corrected ATE, loops accepted.

Usage: .venv/bin/python benchmarks/acceptance_ate.py [--work /tmp/fildslam_acceptance]
Prints a table and writes benchmarks/results/acceptance_ate.json.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from loopclosure.splits import split_of
from slam.config import SlamConfig
from slam.demo import ensure_world
from slam.run import run_sequence
from slam.run_folder import atomic_write_text

RESULTS = REPO / "benchmarks" / "results" / "acceptance_ate.json"
SELECT_SEEDS = (3, 4, 5, 6)
RULES = ("inliers", "relative", "coverage")


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--work", type=Path, default=Path("/tmp/fildslam_acceptance"))
    args = parser.parse_args(argv)
    rows = {}
    for seed in SELECT_SEEDS:
        assert split_of(f"synthetic/seed{seed}") == "select"
        world = ensure_world(args.work / f"world{seed}", 600, seed, True)
        for rule in RULES:
            cfg = SlamConfig.model_validate({"detector": {"acceptance": {"rule": rule}}})
            s = run_sequence("kitti", world, args.work / f"run{seed}_{rule}", config=cfg,
                             sequence="00", progress=False, overwrite=True)
            rows[f"synthetic/seed{seed}/{rule}"] = {
                "ate_odometry_m": s["ate_odometry_m"], "ate_corrected_m": s["ate_corrected_m"],
                "n_loops_accepted": s["n_loops_accepted"]}
            print(f"seed {seed} {rule:9s} odometry {s['ate_odometry_m']:.4f} m  corrected "
                  f"{s['ate_corrected_m']:.4f} m  loops {s['n_loops_accepted']}", flush=True)
    means = {rule: sum(rows[f"synthetic/seed{s}/{rule}"]["ate_corrected_m"]
                       for s in SELECT_SEEDS) / len(SELECT_SEEDS) for rule in RULES}
    print("mean corrected ATE:", {k: round(v, 4) for k, v in means.items()})
    result = {"runs": rows, "mean_ate_corrected_m": means, "machine": platform.platform()}
    atomic_write_text(RESULTS, json.dumps(result, indent=1) + "\n")
    print(f"wrote {RESULTS}")
    return result


if __name__ == "__main__":
    main()
