"""Choose the `auto` rig-offset probe length on the select worlds (issue 11).

For each select town (loopclosure/splits.py: synthetic seeds 3-6) the stereo VO runs with
`estimate_rig_offset: auto` and 1, 2 or 3 probe windows, or 3 with the fast gate (decide at
once when the running probe mean |c0| reaches it), on the clean right images and on right
images resampled as by a rig offset c = (1, 1) px. Recorded per run: the running probe mean
|c0| after each probe window, whether estimation started, raw end drift and t_rel.

Rule: among the variants whose decision is right on every select run (off on every clean
world, on on every offset world) with a 2x margin (no clean running mean above half of a gate
it faces), the lowest mean end drift on the offset worlds; on a tie, the one that averages
more windows before deciding near the gate. The first run of this script had
no fast-gate variant and chose 1 probe window; the unit tests' clean corridor then gave
0.11 px in its first window (above the 0.1 px gate), so a decision on one window is fragile
near the gate: the fast gate keeps three windows' averaging for values near the gate.

With `--gain-sweep` it instead chooses how fast the running offset estimate moves.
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

Usage: .venv/bin/python benchmarks/rig_offset_probe.py [--frames 300] [--gain-sweep]
Writes benchmarks/results/rig_offset_probe.json (rig_offset_gain.json with --gain-sweep).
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

RESULTS = REPO / "benchmarks" / "results" / "rig_offset_probe.json"
GAIN_RESULTS = REPO / "benchmarks" / "results" / "rig_offset_gain.json"
SELECT_SEEDS = (3, 4, 5, 6)
#: (label, probe windows, fast gate px)
VARIANTS = (("probe1", 1, None), ("probe2", 2, None), ("probe3", 3, None),
            ("probe3_fast0.3", 3, 0.3))


def drift(est: np.ndarray, gt: np.ndarray) -> dict:
    from slam.metrics import kitti_segment_errors

    g = np.linalg.inv(gt[0])[None] @ gt
    length = float(np.linalg.norm(np.diff(g[:, :3, 3], axis=0), axis=1).sum())
    seg = kitti_segment_errors(est, g, lengths=(50.0, 100.0), step=1)
    return {"end_drift_percent": 100 * float(np.linalg.norm(est[-1][:3, 3] - g[-1][:3, 3]))
            / length, "t_rel_percent": seg.t_rel_percent}


def run(K, b, lefts, rights, probe_windows: int, fast_gate: float | None) -> dict:
    vo = StereoOdometry(K, b, StereoVOConfig(local_ba={"rig_offset_probe_windows": probe_windows,
                                                       "rig_offset_fast_gate_px": fast_gate}))
    poses, t0, running = [np.eye(4)], time.perf_counter(), []
    for i, (left, right) in enumerate(zip(lefts, rights, strict=True)):
        st = vo.step(left, right, i)
        if i:
            poses.append(poses[-1] @ st.T_prev_curr)
        w = vo.window
        if w.probe_windows > len(running):
            running.append(float(abs(w.probe_sum[0]) / w.probe_windows))
    return {"running_probe_c0_px": running, "probe_mean_c0_px": running[-1] if running else
            float("nan"), "status": w.offset_status,
            "rig_offset_px": vo.rig_offset.round(3).tolist(),
            "ms_per_frame": 1e3 * (time.perf_counter() - t0) / len(lefts),
            "_poses": np.array(poses)}


GAIN_VARIANTS = {"gain_min_0.05": {"rig_offset_gain_min": 0.05},
            "gain_min_0.1": {"rig_offset_gain_min": 0.1},
            "gain_min_0.2": {"rig_offset_gain_min": 0.2},
            "gain_min_0.35": {"rig_offset_gain_min": 0.35},
            "gain_min_0.5": {"rig_offset_gain_min": 0.5},
            "window_mode": {"rig_offset_mode": "window"}}


def gain_sweep(frames: int) -> None:
    """The `--gain-sweep` study (module doc): offset towns only, every gain variant."""
    rows = []
    for seed in SELECT_SEEDS:
        assert split_of(f"synthetic/seed{seed}") == "select"
        seq = make_sequence(n_frames=frames, seed=seed, lidar=False)
        seq_frames = [seq[i] for i in range(len(seq))]
        K, b = seq.calibration.K, seq.calibration.baseline_m
        gt = np.array([f.gt_pose for f in seq_frames])
        rights = offset_right_images([f.right for f in seq_frames], K)
        for label, local_ba in GAIN_VARIANTS.items():
            vo = StereoOdometry(K, b, StereoVOConfig(local_ba=local_ba))
            poses = [np.eye(4)]
            for i, (f, right) in enumerate(zip(seq_frames, rights, strict=True)):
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
               for k in GAIN_VARIANTS}
    chosen = min(summary, key=lambda k: summary[k]["mean_t_rel_percent"])
    for k, v in summary.items():
        print(f"{k:14s} mean t_rel {v['mean_t_rel_percent']:.3f} %  end "
              f"{v['mean_end_drift_percent']:.3f} %")
    print(f"lowest mean t_rel: {chosen}")
    atomic_write_text(GAIN_RESULTS, json.dumps(
        {"machine": platform.platform(), "frames": frames, "seeds": SELECT_SEEDS,
         "rows": rows, "summary": summary, "lowest": chosen, "load_avg": os.getloadavg()},
        indent=1))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--gain-sweep", action="store_true", help="the gain-floor study instead")
    args = ap.parse_args()
    if args.gain_sweep:
        gain_sweep(args.frames)
        return
    gate = StereoVOConfig().local_ba.rig_offset_gate_px
    rows = []
    for seed in SELECT_SEEDS:
        assert split_of(f"synthetic/seed{seed}") == "select"
        seq = make_sequence(n_frames=args.frames, seed=seed, lidar=False)
        frames = [seq[i] for i in range(len(seq))]
        K, b = seq.calibration.K, seq.calibration.baseline_m
        gt = np.array([f.gt_pose for f in frames])
        lefts = [f.left for f in frames]
        clean = [f.right for f in frames]
        for rig, rights in (("clean", clean), ("offset_1px", offset_right_images(clean, K))):
            for label, n, fast in VARIANTS:
                r = run(K, b, lefts, rights, n, fast)
                r.update(drift(r.pop("_poses"), gt), seed=seed, rig=rig, variant=label)
                rows.append(r)
                print(f"seed {seed} {rig:10s} {label:15s}: |c0| "
                      f"{', '.join(f'{c:.3f}' for c in r['running_probe_c0_px'])} px "
                      f"{r['status']:10s} end {r['end_drift_percent']:.2f} %  t_rel "
                      f"{r['t_rel_percent']:.2f} %", flush=True)
    summary = {}
    for label, n, fast in VARIANTS:
        mine = [r for r in rows if r["variant"] == label]
        right = all((r["status"] == "estimating") == (r["rig"] == "offset_1px") for r in mine)
        # margin: the final mean against the gate, every earlier running mean against the fast gate
        margin = all(r["running_probe_c0_px"][-1] <= gate / 2 and
                     (fast is None or max(r["running_probe_c0_px"]) <= fast / 2)
                     for r in mine if r["rig"] == "clean")
        summary[label] = {
            "probe_windows": n, "fast_gate_px": fast,
            "decisions_right": right, "margin_2x": margin,
            "clean_max_c0_px": max(max(r["running_probe_c0_px"]) for r in mine
                                   if r["rig"] == "clean"),
            "offset_min_c0_px": min(r["running_probe_c0_px"][-1] for r in mine
                                    if r["rig"] == "offset_1px"),
            "offset_mean_end_drift_percent": float(np.mean(
                [r["end_drift_percent"] for r in mine if r["rig"] == "offset_1px"])),
            "clean_mean_end_drift_percent": float(np.mean(
                [r["end_drift_percent"] for r in mine if r["rig"] == "clean"])),
        }
    ok = [k for k, v in summary.items() if v["decisions_right"] and v["margin_2x"]]
    # ties (drift equal to 0.01 %): the variant that averages more windows near the gate
    chosen = min(ok, key=lambda k: (round(summary[k]["offset_mean_end_drift_percent"], 2),
                                    -summary[k]["probe_windows"])) if ok else None
    print(f"\n{'variant':>15s} {'right':>6s} {'margin':>6s} {'clean max |c0|':>15s} "
          f"{'offset min |c0|':>16s} {'end drift clean / offset %':>27s}")
    for k, v in summary.items():
        print(f"{k:>15s} {v['decisions_right']!s:>6s} {v['margin_2x']!s:>6s} "
              f"{v['clean_max_c0_px']:15.3f} {v['offset_min_c0_px']:16.3f} "
              f"{v['clean_mean_end_drift_percent']:13.2f} / "
              f"{v['offset_mean_end_drift_percent']:.2f}")
    print(f"chosen: {chosen} (gate {gate} px)")
    out = {"machine": platform.platform(), "frames": args.frames, "seeds": SELECT_SEEDS,
           "gate_px": gate, "rows": rows, "summary": summary, "chosen": chosen,
           "load_avg": os.getloadavg()}
    atomic_write_text(RESULTS, json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
