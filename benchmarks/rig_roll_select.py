"""Choose whether the stereo VO's rig offset gets a roll term, on the select worlds (issue 11).

The window BA's rig offset `u_r = u_r_ideal + c0 + c1 (u_r_ideal - cx) / fx` covers a shift
of the right camera's principal point and a focal-length error. A right camera rolled about
its optical axis after rectification adds `c2 (v - cy) / fy` to its columns (and tilts its
rows, which the BA does not use): a disparity error that grows towards the top and the bottom
of the image, of opposite sign above and below the horizon (`local_ba.estimate_rig_roll`).

For each select town (loopclosure/splits.py: synthetic seeds 3-6, 300 frames) the default
stereo VO (`estimate_rig_offset: auto`) runs with the roll term off and on, on four rigs:
clean right images, and right images resampled as by c = (1, 1), (1, 1, 1) and (0.5, 0.5,
-1) px (`slam.datasets.synthetic.rig_offset`). The roll prior sigma is 2 px, as for c0 and
c1 (not tuned).

Rule, fixed before the run: roll on becomes the default when it leaves every clean run's
poses identical and has the lower mean t_rel (50 / 100 m segments) over all the offset runs.

With `--system` it measures what the system delivers instead: the loop-corrected ATE of
`fildslam run` (default config otherwise) on the select towns rendered stereo-only (600
frames, no LiDAR, so the visual loop poses are not refined by ICP), on the (1, 1) and the
(1, 1, 1) px rigs, roll off and on (about 15 min on 2 cores). Rule, written down after the
first study and before this one's results: the roll term stays the default only if the mean
corrected ATE over both rigs' runs is not higher with it.

Usage: .venv/bin/python benchmarks/rig_roll_select.py [--frames 300] [--system [--work DIR]]
Writes benchmarks/results/rig_roll_select.json (rig_roll_system.json with --system).
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import json
import platform
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from loopclosure.splits import split_of
from odometry.config import StereoVOConfig
from odometry.stereo import StereoOdometry
from slam.datasets.synthetic import make_sequence
from slam.datasets.synthetic.rig_offset import offset_right_images
from slam.run_folder import atomic_write_text

sys.path.insert(0, str(REPO / "benchmarks"))
from rig_offset_probe import drift

RESULTS = REPO / "benchmarks" / "results" / "rig_roll_select.json"
SYSTEM_RESULTS = REPO / "benchmarks" / "results" / "rig_roll_system.json"
SELECT_SEEDS = (3, 4, 5, 6)
RIGS = {"clean": None, "offset_1_1": (1.0, 1.0), "offset_1_1_roll_1": (1.0, 1.0, 1.0),
        "offset_0.5_0.5_roll_-1": (0.5, 0.5, -1.0)}
VARIANTS = {"roll_off": {"estimate_rig_roll": False}, "roll_on": {"estimate_rig_roll": True}}


def run(K, b, lefts, rights, gt, local_ba: dict) -> dict:
    vo = StereoOdometry(K, b, StereoVOConfig(local_ba=local_ba))
    poses, t0 = [np.eye(4)], time.perf_counter()
    for i, (left, right) in enumerate(zip(lefts, rights, strict=True)):
        st = vo.step(left, right, i)
        if i:
            poses.append(poses[-1] @ st.T_prev_curr)
    est = np.array(poses)
    w = vo.window
    probe_roll = (w.probe_sum_roll / w.probe_windows).round(3).tolist() if w.probe_windows else []
    return {"status": w.offset_status, "rig_offset_px": vo.rig_offset.round(3).tolist(),
            "probe_windows": w.probe_windows, "probe_mean_roll_model_px": probe_roll,
            **drift(est, gt), "ms_per_frame": 1e3 * (time.perf_counter() - t0) / len(lefts), "_poses": est}


def system(work: Path, frames: int) -> None:
    """The `--system` study (module doc)."""
    from slam.config import SlamConfig
    from slam.datasets.synthetic.rig_offset import write_offset_world
    from slam.run import run_sequence

    rows, t0 = [], time.perf_counter()
    for seed in SELECT_SEEDS:
        assert split_of(f"synthetic/seed{seed}") == "select"
        for rig in ("offset_1_1", "offset_1_1_roll_1"):
            root = write_offset_world(work / f"world{seed}_{rig}", seed, frames, RIGS[rig],
                                      lidar=False)
            for label, local_ba in VARIANTS.items():
                cfg = SlamConfig.model_validate({"stereo_vo": {"local_ba": local_ba}})
                s = run_sequence("kitti", root, work / f"run{seed}_{rig}_{label}", config=cfg,
                                 sequence="00", progress=False, overwrite=True)
                r = {"seed": seed, "rig": rig, "variant": label,
                     "ate_odometry_m": s["ate_odometry_m"], "ate_corrected_m": s["ate_corrected_m"],
                     "n_loops_accepted": s["n_loops_accepted"]}
                rows.append(r)
                print(f"seed {seed} {rig:18s} {label:9s} odometry {r['ate_odometry_m']:.4f} m  "
                      f"corrected {r['ate_corrected_m']:.4f} m  loops {r['n_loops_accepted']}",
                      flush=True)
    means = {f"{rig}/{label}": float(np.mean([r["ate_corrected_m"] for r in rows
                                              if r["rig"] == rig and r["variant"] == label]))
             for rig in ("offset_1_1", "offset_1_1_roll_1") for label in VARIANTS}
    print("mean corrected ATE:", {k: round(v, 4) for k, v in means.items()})
    atomic_write_text(SYSTEM_RESULTS, json.dumps(
        {"machine": platform.platform(), "frames": frames, "seeds": SELECT_SEEDS, "rows": rows,
         "mean_ate_corrected_m": means, "seconds": time.perf_counter() - t0}, indent=1) + "\n")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=None, help="300 (600 with --system)")
    ap.add_argument("--system", action="store_true", help="the loop-corrected ATE study")
    ap.add_argument("--work", type=Path, default=Path("/tmp/fildslam_rig_roll"))
    args = ap.parse_args()
    if args.system:
        system(args.work, args.frames or 600)
        return
    args.frames = args.frames or 300
    rows = []
    for seed in SELECT_SEEDS:
        assert split_of(f"synthetic/seed{seed}") == "select"
        seq = make_sequence(n_frames=args.frames, seed=seed, lidar=False)
        frames = [seq[i] for i in range(len(seq))]
        K, b = seq.calibration.K, seq.calibration.baseline_m
        gt = np.array([f.gt_pose for f in frames])
        lefts, clean = [f.left for f in frames], [f.right for f in frames]
        for rig, c in RIGS.items():
            rights = clean if c is None else offset_right_images(clean, K, c)
            poses = {}
            for label, local_ba in VARIANTS.items():
                r = run(K, b, lefts, rights, gt, local_ba)
                poses[label] = r.pop("_poses")
                r.update(seed=seed, rig=rig, variant=label)
                rows.append(r)
                print(f"seed {seed} {rig:24s} {label:9s} {r['status']:10s} probes "
                      f"{r['probe_mean_roll_model_px']} c {r['rig_offset_px']}"
                      f"  end {r['end_drift_percent']:.3f} %  t_rel {r['t_rel_percent']:.3f} %",
                      flush=True)
            rows[-1]["identical_to_roll_off"] = bool(np.array_equal(poses["roll_on"],
                                                                    poses["roll_off"]))
    summary = {}
    for label in VARIANTS:
        mine = [r for r in rows if r["variant"] == label]
        summary[label] = {rig: {"mean_t_rel_percent": float(np.mean(
            [r["t_rel_percent"] for r in mine if r["rig"] == rig])), "mean_end_drift_percent":
            float(np.mean([r["end_drift_percent"] for r in mine if r["rig"] == rig]))}
            for rig in RIGS}
        summary[label]["offset_rigs_mean_t_rel_percent"] = float(np.mean(
            [r["t_rel_percent"] for r in mine if r["rig"] != "clean"]))
    clean_same = all(r["identical_to_roll_off"] for r in rows
                     if r["rig"] == "clean" and r["variant"] == "roll_on")
    better = (summary["roll_on"]["offset_rigs_mean_t_rel_percent"]
              < summary["roll_off"]["offset_rigs_mean_t_rel_percent"])
    chosen = "roll_on" if clean_same and better else "roll_off"
    print(f"\n{'rig':24s} {'t_rel off / on %':>18s} {'end drift off / on %':>22s}")
    for rig in RIGS:
        a, b_ = summary["roll_off"][rig], summary["roll_on"][rig]
        print(f"{rig:24s} {a['mean_t_rel_percent']:8.3f} / {b_['mean_t_rel_percent']:.3f}"
              f" {a['mean_end_drift_percent']:12.3f} / {b_['mean_end_drift_percent']:.3f}")
    print(f"offset rigs mean t_rel: {summary['roll_off']['offset_rigs_mean_t_rel_percent']:.3f}"
          f" / {summary['roll_on']['offset_rigs_mean_t_rel_percent']:.3f} %; clean identical: "
          f"{clean_same}; chosen: {chosen}")
    atomic_write_text(RESULTS, json.dumps(
        {"machine": platform.platform(), "frames": args.frames, "seeds": SELECT_SEEDS,
         "rigs": {k: v for k, v in RIGS.items()}, "rows": rows, "summary": summary,
         "clean_identical": clean_same, "chosen": chosen, "load_avg": os.getloadavg()},
        indent=1))


if __name__ == "__main__":
    main()
