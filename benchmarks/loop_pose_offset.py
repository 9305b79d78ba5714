"""The loop pose with and without the stereo VO's rig-offset estimate, on the select towns.

KITTI 01's loop poses were 13 % long because its right image carries an offset of about 1 px
(benchmarks/loop_pose_real.py); the pipeline now hands each loop pose the VO's running offset
estimate (`loop_pose.use_rig_offset`, default True). This checks what that does to the
corrected trajectory on select data (loopclosure/splits.py: synthetic seeds 3-6): the towns
rendered stereo-only (no LiDAR, so no ICP refines the visual loop pose), with their right
images resampled as by a rig offset c = (1, 1) px, and also clean (where the VO estimates no
offset and both settings must agree). `fildslam run`'s default config otherwise.

Usage: .venv/bin/python benchmarks/loop_pose_offset.py [--seeds 3 4 5 6] [--work DIR]
Prints a table and writes benchmarks/results/loop_pose_offset.json (about 15 min on 2 cores).
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from loopclosure.splits import split_of
from slam.config import SlamConfig
from slam.datasets.synthetic.rig_offset import write_offset_world
from slam.run import run_sequence
from slam.run_folder import atomic_write_text

RESULTS = REPO / "benchmarks" / "results" / "loop_pose_offset.json"


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[3, 4, 5, 6])
    parser.add_argument("--frames", type=int, default=600)
    parser.add_argument("--work", type=Path, default=Path("/tmp/fildslam_loop_pose_offset"))
    args = parser.parse_args(argv)
    rows = {}
    t0 = time.perf_counter()
    for seed in args.seeds:
        assert split_of(f"synthetic/seed{seed}") == "select"
        for rig in ("offset", "clean"):
            root = write_offset_world(args.work / f"world{seed}_{rig}", seed, args.frames,
                                      (1.0, 1.0) if rig == "offset" else None, lidar=False)
            for use in (True, False):
                cfg = SlamConfig.model_validate({"loop_pose": {"use_rig_offset": use}})
                s = run_sequence("kitti", root, args.work / f"run{seed}_{rig}_{use}", config=cfg,
                                 sequence="00", progress=False, overwrite=True)
                key = f"synthetic/seed{seed}/{rig}/{'vo_offset' if use else 'no_offset'}"
                rows[key] = {"ate_odometry_m": s["ate_odometry_m"],
                             "ate_corrected_m": s["ate_corrected_m"],
                             "n_loops_accepted": s["n_loops_accepted"]}
                print(f"seed {seed} {rig:6s} loop pose {'with' if use else 'without':7s} the "
                      f"VO's offset: odometry {s['ate_odometry_m']:.4f} m, corrected "
                      f"{s['ate_corrected_m']:.4f} m, loops {s['n_loops_accepted']}", flush=True)
    means = {}
    for rig in ("offset", "clean"):
        for mode in ("vo_offset", "no_offset"):
            vals = [rows[f"synthetic/seed{s}/{rig}/{mode}"]["ate_corrected_m"] for s in args.seeds]
            means[f"{rig}/{mode}"] = sum(vals) / len(vals)
    print("mean corrected ATE:", {k: round(v, 4) for k, v in means.items()})
    result = {"runs": rows, "mean_ate_corrected_m": means, "seeds": args.seeds,
              "frames": args.frames, "seconds": time.perf_counter() - t0,
              "machine": platform.platform()}
    atomic_write_text(RESULTS, json.dumps(result, indent=1) + "\n")
    print(f"wrote {RESULTS}")
    return result


if __name__ == "__main__":
    main()
