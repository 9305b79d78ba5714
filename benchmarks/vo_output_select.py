"""Choose the stereo VO's output mode for rigs with a rectification offset (issue 11).

The output mode was chosen on the clean select towns (`relative`, by the loop-corrected ATE
of `fildslam run`), where `auto` rig-offset estimation never starts. This script runs the
same selection on the select towns (loopclosure/splits.py: synthetic seeds 3-6, 600 frames,
stereo + LiDAR) with their right images resampled as by a rig offset c = (1, 1) px, for
`stereo_vo.output` = relative, latest and auto (relative until the offset is estimated,
latest from then on; on a clean rig auto is relative exactly, tests/test_stereo_vo.py).

Rule: the lowest mean loop-corrected ATE over the offset towns; `auto` replaces the default
only if it is that one (it changes nothing on a clean rig).

Usage: .venv/bin/python benchmarks/vo_output_select.py [--seeds 3 4 5 6] [--frames 600]
Writes benchmarks/results/vo_output_select.json (about 15 min on 2 cores).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from loopclosure.splits import split_of
from slam.config import SlamConfig
from slam.datasets.synthetic.rig_offset import write_offset_world
from slam.run import run_sequence
from slam.run_folder import atomic_write_text

RESULTS = REPO / "benchmarks" / "results" / "vo_output_select.json"
MODES = ("relative", "latest", "auto")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[3, 4, 5, 6])
    ap.add_argument("--frames", type=int, default=600)
    args = ap.parse_args()
    rows = []
    with tempfile.TemporaryDirectory(prefix="vo_output_") as tmp:
        for seed in args.seeds:
            assert split_of(f"synthetic/seed{seed}") == "select"
            t0 = time.perf_counter()
            world = write_offset_world(Path(tmp) / f"world_{seed}", seed, args.frames)
            print(f"seed {seed}: offset world rendered ({time.perf_counter() - t0:.0f} s)",
                  flush=True)
            for mode in MODES:
                config = SlamConfig.model_validate({"stereo_vo": {"output": mode}})
                summary = run_sequence("kitti", world, Path(tmp) / f"run_{seed}_{mode}",
                                       config=config, sequence="00", progress=False)
                row = {"seed": seed, "output": mode,
                       "ate_odometry_m": summary["ate_odometry_m"],
                       "ate_corrected_m": summary["ate_corrected_m"],
                       "t_rel_odometry_percent": summary.get("t_rel_odometry_percent", float("nan")),
                       "n_loops_accepted": summary["n_loops_accepted"]}
                rows.append(row)
                print(f"  {mode:8s} odometry {row['ate_odometry_m']:.3f} m  corrected "
                      f"{row['ate_corrected_m']:.3f} m  t_rel {row['t_rel_odometry_percent']:.2f} %"
                      f"  loops {row['n_loops_accepted']}", flush=True)
    mean = {m: float(np.mean([r["ate_corrected_m"] for r in rows if r["output"] == m]))
            for m in MODES}
    mean_odo = {m: float(np.mean([r["ate_odometry_m"] for r in rows if r["output"] == m]))
                for m in MODES}
    chosen = min(MODES, key=lambda m: mean[m])
    print("\nmean over the offset towns: " + ", ".join(
        f"{m} {mean[m]:.3f} m (odometry {mean_odo[m]:.3f} m)" for m in MODES))
    print(f"lowest loop-corrected ATE: {chosen}")
    out = {"machine": platform.platform(), "frames": args.frames, "seeds": args.seeds,
           "offset_px": [1.0, 1.0], "rows": rows, "mean_ate_corrected_m": mean,
           "mean_ate_odometry_m": mean_odo, "lowest": chosen, "load_avg": os.getloadavg()}
    atomic_write_text(RESULTS, json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
