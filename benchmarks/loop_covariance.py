"""How honest the loop covariances are, by the two frames' separation (back end).

    .venv/bin/python benchmarks/loop_covariance.py [--work /tmp/fildslam_acceptance]
                                                   [--variant inliers]

Reads the loops.csv of the runs that `benchmarks/acceptance_ate.py` left in `--work` (one run
per town; `--variant`: which of its variants, default the default config), per group: the
select towns at the three sizes, and the back end's towns whose revisit runs in another lane
(`acceptance_ate.py --shift`), and takes the loops the graph accepted. Per bin of the frames'
ground-truth separation it reports the pose error against the truth over the reported sigma
(translation: the error over the square root of the covariance's translation trace; rotation
likewise), median and 90th percentile (a calibrated Gaussian gives 0.89 / 1.44 for
translation), and the same with the covariance floor of each `acceptance_ate.PER_METRE_FLOORS`
added (`loop_floor_*`, the slopes times the loop's measured translation). Also the
least-squares slope of the error against the separation, from which the floor's slopes were
taken, and per run what its summary.json says of the loops (accepted, accepted outside the
ground-truth rule, the largest pose error; the detector's precision with the co-visible truth
and its recall).

Writes benchmarks/results/loop_covariance.json.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from benchmarks.acceptance_ate import PER_METRE_FLOORS, SIZES, select_seeds
from loopclosure.splits import SHIFT_M, SHIFT_SEEDS
from slam.loop_table import read_loops_csv
from slam.run_folder import atomic_write_text

RESULTS = REPO / "benchmarks" / "results" / "loop_covariance.json"
BINS_M = ((0.0, 2.0), (2.0, 5.0), (5.0, 10.0), (10.0, float("inf")))


def accepted_loops(run: Path) -> np.ndarray:
    """(n, 6) per loop the graph accepted: ground-truth separation m, error m, error rad,
    reported translation and rotation sigma (root of the traces), measured translation m."""
    rows = []
    for r in read_loops_csv(run / "loops.csv"):
        if not r.graph_accepted or r.pose_err_m is None or r.sigmas is None:
            continue
        s = np.asarray(r.sigmas, np.float64)
        rows.append((r.gt_distance_m, r.pose_err_m, np.radians(r.pose_err_deg),
                     np.sqrt(np.sum(s[3:] ** 2)), np.sqrt(np.sum(s[:3] ** 2)),
                     float(np.linalg.norm(np.asarray(r.T_match_query)[:3, 3]))))
    return np.asarray(rows, np.float64).reshape(-1, 6)


def ratios(loops: np.ndarray, rot_deg_per_m: float, trans_per_m: float) -> tuple:
    """Error / sigma in translation and rotation with the floor of these slopes added."""
    d = loops[:, 5]
    st = np.sqrt(loops[:, 3] ** 2 + 3 * (trans_per_m * d) ** 2)
    sr = np.sqrt(loops[:, 4] ** 2 + 3 * (np.radians(rot_deg_per_m) * d) ** 2)
    return loops[:, 1] / st, loops[:, 2] / sr


def table(loops: np.ndarray, rot_deg_per_m: float, trans_per_m: float) -> list[dict]:
    t, r = ratios(loops, rot_deg_per_m, trans_per_m)
    out = []
    for lo, hi in BINS_M:
        m = (loops[:, 0] >= lo) & (loops[:, 0] < hi)
        if not m.any():
            continue
        out.append({"separation_m": [lo, None if np.isinf(hi) else hi], "loops": int(m.sum()),
                    "median_error_mm": float(np.median(loops[m, 1]) * 1e3),
                    "median_error_deg": float(np.degrees(np.median(loops[m, 2]))),
                    "trans_ratio_median": float(np.median(t[m])),
                    "trans_ratio_p90": float(np.percentile(t[m], 90)),
                    "rot_ratio_median": float(np.median(r[m])),
                    "rot_ratio_p90": float(np.percentile(r[m], 90))})
    return out


def group_runs(work: Path, variant: str) -> dict[str, list[Path]]:
    """Run folders per group: the select towns at the three sizes, and the back end's towns
    with the revisit in another lane."""
    select = []
    for size in SIZES:
        suffix = "" if size == "640x192" else f"@{size}"
        select += [work / f"run{seed}{suffix}_{variant}" for seed in select_seeds(size)]
    shifted = [work / f"run{seed}@shift{SHIFT_M:g}_{variant}" for seed in SHIFT_SEEDS]
    return {"select": select, f"shift{SHIFT_M:g}": shifted}


def run_record(run: Path) -> dict:
    """What the run's summary.json says of its loops: accepted, accepted outside the
    ground-truth rule, the largest pose error of an accepted loop, and the detector's
    precision (co-visible truth) and recall at the default."""
    s = json.loads((run / "summary.json").read_text())
    return {"run": run.name, "loops_accepted": s["n_loops_accepted"],
            "loops_accepted_outside_gt": s["n_loops_accepted_unlabelled"],
            "max_pose_err_m": s["accepted_loop_max_pose_err_m"],
            "detector_precision_covisible": s["covisible_truth"]["precision"],
            "detector_recall": s["recall"],
            "detector_recall_at_100_precision_covisible":
                s["covisible_truth"]["recall_at_100_precision"]}


def summary(runs: list[Path]) -> dict:
    loops = np.concatenate([accepted_loops(r) for r in runs])
    A = np.stack([np.ones(len(loops)), loops[:, 0]], axis=1)
    slope_t = float(np.linalg.lstsq(A, loops[:, 1], rcond=None)[0][1])
    slope_r = float(np.degrees(np.linalg.lstsq(A, loops[:, 2], rcond=None)[0][1]))
    return {"runs": [run_record(r) for r in runs], "loops": len(loops),
            "slope_error_per_m": {"trans_m": slope_t, "rot_deg": slope_r},
            "reported": table(loops, 0.0, 0.0),
            "floored": {k: {"graph": g, "bins": table(loops, g["loop_floor_rot_deg_per_m"],
                                                      g["loop_floor_trans_per_m"])}
                        for k, g in PER_METRE_FLOORS.items()}}


def print_summary(name: str, s: dict) -> None:
    slope = s["slope_error_per_m"]
    print(f"{name}: {s['loops']} accepted loops in {len(s['runs'])} runs; error slope "
          f"{slope['trans_m'] * 1e3:.2f} mm and {slope['rot_deg']:.4f} deg per metre")
    for r in s["runs"]:
        print(f"  {r['run']}: {r['loops_accepted']} loops accepted, "
              f"{r['loops_accepted_outside_gt']} outside the GT rule, largest pose error "
              f"{r['max_pose_err_m'] * 1e3:.1f} mm; detector precision "
              f"{r['detector_precision_covisible']:.3f} (co-visible), recall "
              f"{r['detector_recall']:.3f}")
    for label, bins in [("reported", s["reported"])] + [
            (k, v["bins"]) for k, v in s["floored"].items()]:
        print(f" {label}:")
        print("  separation m | loops | err mm | t ratio med / p90 | r ratio med / p90")
        for b in bins:
            lo, hi = b["separation_m"]
            print(f"  {lo:4.0f}-{hi if hi is not None else 'inf':<5} | {b['loops']:5d} | "
                  f"{b['median_error_mm']:6.1f} | {b['trans_ratio_median']:5.2f} / "
                  f"{b['trans_ratio_p90']:5.2f} | {b['rot_ratio_median']:5.2f} / "
                  f"{b['rot_ratio_p90']:5.2f}")


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--work", type=Path, default=Path("/tmp/fildslam_acceptance"))
    parser.add_argument("--variant", default="inliers")
    args = parser.parse_args(argv)
    groups = {}
    for name, runs in group_runs(args.work, args.variant).items():
        missing = [str(r) for r in runs if not (r / "loops.csv").is_file()]
        if missing:
            print(f"{name}: skipped, no loops.csv in {', '.join(missing)} (run "
                  f"benchmarks/acceptance_ate.py --only {args.variant} with --work "
                  f"{args.work} first)")
            continue
        groups[name] = summary(runs)
        print_summary(name, groups[name])
    if not groups:
        parser.error(f"no complete group of runs in {args.work}")
    result = {"variant": args.variant, "groups": groups, "machine": platform.platform()}
    atomic_write_text(RESULTS, json.dumps(result, indent=1) + "\n")
    print(f"wrote {RESULTS}")
    return result


if __name__ == "__main__":
    main()
