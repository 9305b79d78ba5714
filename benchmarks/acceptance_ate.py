"""Acceptance rule against the loop-corrected ATE on the select towns (issue 12).

The detector-level choice (benchmarks/detector_splits.py) counts recall at 100 % precision;
what the product delivers is the corrected trajectory. For each select town (synthetic
seeds 3-6, 600 frames, stereo + LiDAR, as `make demo` renders) `fildslam run` runs with the
default SlamConfig and each detector variant of `VARIANTS`: `detector.acceptance.rule` set to
`inliers` (tau 30), `relative` (relative_alpha) and `coverage` (min_cells), and the distinct
second neighbour (`matching.distinct_px`) at two radii, with tau and min_cells at their
loosest admissible values on select under each (detector_splits_variants.json runs
distinct_r17.1, distinct_r13.7); recorded: odometry and corrected ATE, loops accepted.

Usage: .venv/bin/python benchmarks/acceptance_ate.py [--work /tmp/fildslam_acceptance]
                                                     [--only VARIANT ...]
Prints a table and writes benchmarks/results/acceptance_ate.json (`--only`: those variants
re-run, the others kept from the file).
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
VARIANTS: dict[str, dict] = {
    "inliers": {"acceptance": {"rule": "inliers"}},
    "relative": {"acceptance": {"rule": "relative"}},
    "coverage": {"acceptance": {"rule": "coverage"}},
    # the distinct second neighbour at each radius of the select study with its loosest
    # admissible tau and cell count there (detector_splits_variants.json)
    "distinct17.1_inliers": {"matching": {"distinct_px": 17.1}, "min_inliers": 46},
    "distinct17.1_coverage": {"matching": {"distinct_px": 17.1},
                              "acceptance": {"rule": "coverage", "min_cells": 15}},
    "distinct13.7_inliers": {"matching": {"distinct_px": 13.7}, "min_inliers": 44},
    "distinct13.7_coverage": {"matching": {"distinct_px": 13.7},
                              "acceptance": {"rule": "coverage", "min_cells": 15}},
}


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--work", type=Path, default=Path("/tmp/fildslam_acceptance"))
    parser.add_argument("--only", nargs="+", choices=list(VARIANTS), default=list(VARIANTS))
    args = parser.parse_args(argv)
    saved = json.loads(RESULTS.read_text()) if RESULTS.is_file() else {"runs": {}}
    rows = {k: v for k, v in saved["runs"].items() if k.rsplit("/", 1)[1] in VARIANTS}
    for seed in SELECT_SEEDS:
        assert split_of(f"synthetic/seed{seed}") == "select"
        world = ensure_world(args.work / f"world{seed}", 600, seed, True)
        for name in args.only:
            cfg = SlamConfig.model_validate({"detector": VARIANTS[name]})
            s = run_sequence("kitti", world, args.work / f"run{seed}_{name}", config=cfg,
                             sequence="00", progress=False, overwrite=True)
            rows[f"synthetic/seed{seed}/{name}"] = {
                "ate_odometry_m": s["ate_odometry_m"], "ate_corrected_m": s["ate_corrected_m"],
                "n_loops_accepted": s["n_loops_accepted"]}
            print(f"seed {seed} {name:17s} odometry {s['ate_odometry_m']:.4f} m  corrected "
                  f"{s['ate_corrected_m']:.4f} m  loops {s['n_loops_accepted']}", flush=True)
    done = [v for v in VARIANTS if all(f"synthetic/seed{s}/{v}" in rows for s in SELECT_SEEDS)]
    means = {v: sum(rows[f"synthetic/seed{s}/{v}"]["ate_corrected_m"]
                    for s in SELECT_SEEDS) / len(SELECT_SEEDS) for v in done}
    print("mean corrected ATE:", {k: round(v, 4) for k, v in means.items()})
    result = {"runs": rows, "mean_ate_corrected_m": means, "variants": VARIANTS,
              "machine": platform.platform()}
    atomic_write_text(RESULTS, json.dumps(result, indent=1) + "\n")
    print(f"wrote {RESULTS}")
    return result


if __name__ == "__main__":
    main()
