"""The temporal check's tolerance chosen on select (issue 12): how far apart the matches of two
consecutive queries may be.

    .venv/bin/python benchmarks/temporal_tolerance.py [--cache FILE] [--work DIR]

For each tolerance of `TOLERANCES` (fixed before the study) the inliers rule is swept over
tau on every select set with the paper's beta = 2 (towns: co-visible truth), exactly as
benchmarks/detector_splits.py scores it; the tolerance's operating point is its loosest tau
with precision 1.0 on every select set, and the tolerance with the best mean recall there
wins (ties: the smaller). The candidates come from detector_splits.py's gathering (its
`--cache` file, or gathered here with the shipped heads). The loop-corrected ATE, the
system check, is in benchmarks/acceptance_ate.py (variants `tolerance*`).

Writes benchmarks/results/temporal_tolerance.json.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from detector_splits import TAUS, evaluate_sequence, gather  # benchmarks/detector_splits.py

from loopclosure.config import DetectorConfig, TemporalConfig
from loopclosure.splits import ALL_SELECT
from slam.run_folder import atomic_write_text

RESULTS = Path(__file__).resolve().parent / "results" / "temporal_tolerance.json"
TOLERANCES = (2, 5, 10, 20, 40)


def sweep(data: dict, tolerance: int, threshold_px: float) -> dict:
    """The inliers rule's curve at this tolerance (co-visible truth where the set has it)."""
    return evaluate_sequence(data, "inliers", TAUS, threshold_px,
                             TemporalConfig(tolerance_frames=tolerance), "covisible" in data)


def operating_point(curves: dict[str, dict]) -> dict:
    """Loosest tau with no false loop on any set, and each set's recall there."""
    tau = min(t for t in TAUS if all(
        next(o for o in c["curve"] if o["threshold"] == t)["fp"] == 0 for c in curves.values()))
    recall = {n: next(o for o in c["curve"] if o["threshold"] == tau)["recall"]
              for n, c in curves.items()}
    return {"loosest_tau": tau, "mean_recall": sum(recall.values()) / len(recall),
            "recall": recall,
            "recall_at_100_precision": {n: c["recall_at_100_precision"]
                                        for n, c in curves.items()}}


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cache", type=Path, default=None,
                        help="detector_splits.py --cache file (gathered candidates)")
    parser.add_argument("--work", type=Path, default=Path("/tmp/fildslam_splits"))
    args = parser.parse_args(argv)
    cfg = DetectorConfig()
    cache = json.loads(args.cache.read_text()) if args.cache and args.cache.is_file() else {}
    for name in ALL_SELECT:
        if name not in cache:
            cache[name] = gather(name, cfg, args.work)
    points = {}
    for tol in TOLERANCES:
        curves = {n: sweep(cache[n], tol, cfg.ransac.threshold_px) for n in ALL_SELECT}
        points[str(tol)] = operating_point(curves)
    best = max(TOLERANCES, key=lambda t: (round(points[str(t)]["mean_recall"], 9), -t))
    print(f"temporal tolerance on the {len(ALL_SELECT)} select sets (beta "
          f"{cfg.temporal.beta}; each at its loosest tau with precision 1.0)")
    print("| tolerance (frames) | loosest tau | mean recall | turned towns |")
    print("|---|---|---|---|")
    for tol in TOLERANCES:
        p = points[str(tol)]
        turned = " / ".join(f"{r:.3f}" for n, r in p["recall"].items() if "yaw" in n)
        print(f"| {tol} | {p['loosest_tau']} | {p['mean_recall']:.4f} | {turned} |")
    print(f"best: {best} frames (shipped: {cfg.temporal.tolerance_frames})")
    result = {"tolerances": list(TOLERANCES), "beta": cfg.temporal.beta,
              "select_items": list(ALL_SELECT), "points": points, "best": best,
              "machine": platform.platform()}
    atomic_write_text(RESULTS, json.dumps(result, indent=1) + "\n")
    print(f"wrote {RESULTS}")
    return result


if __name__ == "__main__":
    main()
