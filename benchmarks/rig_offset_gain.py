"""Choose how fast the running rig-offset estimate moves, on the select worlds (issue 11).

Once `auto` starts estimating the offset, each window moves the running estimate by
gain x its Gauss-Newton step of c, gain = max(1 / (n + 1), `rig_offset_gain_min`); the
alternative `rig_offset_mode: window` re-estimates c jointly in every window under a prior
around the previous estimate. The gain floor 0.2 had been picked on seeds 1-3 (seed 2 is
test data now). This runs the stereo VO (default config otherwise: fast gate, output auto)
on the select towns (synthetic seeds 3-6, 300 frames) with their right images resampled as
by a rig offset c = (1, 1) px, for gain floors 0.05 / 0.1 / 0.2 / 0.35 / 0.5 and the window
mode (0.05 was added after a first run found 0.1 the lowest of 0.1-0.5: the grid's edge).
Clean rigs never estimate the offset, so none of this changes them.

Rule: the lowest mean t_rel (50 / 100 m segments) over the offset towns.

Usage: .venv/bin/python benchmarks/rig_offset_gain.py [--frames 300]
Writes benchmarks/results/rig_offset_gain.json.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import json
import platform
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "benchmarks"))

from rig_offset_probe import SELECT_SEEDS, drift

from loopclosure.splits import split_of
from odometry.config import StereoVOConfig
from odometry.stereo import StereoOdometry
from slam.datasets.synthetic import make_sequence
from slam.datasets.synthetic.rig_offset import offset_right_images
from slam.run_folder import atomic_write_text

RESULTS = REPO / "benchmarks" / "results" / "rig_offset_gain.json"
VARIANTS = {"gain_min_0.05": {"rig_offset_gain_min": 0.05},
            "gain_min_0.1": {"rig_offset_gain_min": 0.1},
            "gain_min_0.2": {"rig_offset_gain_min": 0.2},
            "gain_min_0.35": {"rig_offset_gain_min": 0.35},
            "gain_min_0.5": {"rig_offset_gain_min": 0.5},
            "window_mode": {"rig_offset_mode": "window"}}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=300)
    args = ap.parse_args()
    rows = []
    for seed in SELECT_SEEDS:
        assert split_of(f"synthetic/seed{seed}") == "select"
        seq = make_sequence(n_frames=args.frames, seed=seed, lidar=False)
        frames = [seq[i] for i in range(len(seq))]
        K, b = seq.calibration.K, seq.calibration.baseline_m
        gt = np.array([f.gt_pose for f in frames])
        rights = offset_right_images([f.right for f in frames], K)
        for label, local_ba in VARIANTS.items():
            vo = StereoOdometry(K, b, StereoVOConfig(local_ba=local_ba))
            poses = [np.eye(4)]
            for i, (f, right) in enumerate(zip(frames, rights, strict=True)):
                st = vo.step(f.left, right, i)
                if i:
                    poses.append(poses[-1] @ st.T_prev_curr)
            r = {"seed": seed, "variant": label, "rig_offset_px": vo.rig_offset.round(3).tolist(),
                 **drift(np.array(poses), gt)}
            rows.append(r)
            print(f"seed {seed} {label:14s} c {r['rig_offset_px']}  end {r['end_drift_percent']:.2f} %"
                  f"  t_rel {r['t_rel_percent']:.2f} %", flush=True)
    summary = {k: {"mean_t_rel_percent": float(np.mean([r["t_rel_percent"] for r in rows
                                                         if r["variant"] == k])),
                   "mean_end_drift_percent": float(np.mean([r["end_drift_percent"] for r in rows
                                                             if r["variant"] == k]))}
               for k in VARIANTS}
    chosen = min(summary, key=lambda k: summary[k]["mean_t_rel_percent"])
    for k, v in summary.items():
        print(f"{k:14s} mean t_rel {v['mean_t_rel_percent']:.3f} %  end "
              f"{v['mean_end_drift_percent']:.3f} %")
    print(f"lowest mean t_rel: {chosen}")
    atomic_write_text(RESULTS, json.dumps(
        {"machine": platform.platform(), "frames": args.frames, "seeds": SELECT_SEEDS,
         "rows": rows, "summary": summary, "lowest": chosen, "load_avg": os.getloadavg()},
        indent=1))


if __name__ == "__main__":
    main()
