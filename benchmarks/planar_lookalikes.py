"""Planar look-alikes: does asking tau of planar verifications only admit a lower count?

    .venv/bin/python benchmarks/planar_lookalikes.py [--split select|test] [--items NAME ...]
                                                     [--cache FILE] [--work DIR]

Gathers each declared item as benchmarks/detector_splits.py does (every top-5 candidate
verified, inlier counts down to 8), with the kept candidate's planarity R_H
(loopclosure.acceptance.homography_score_ratio, ORB-SLAM2's model selection; planar above
PLANAR_RH = 0.40). Rule `planar`: a query passes with k >= tau (the default's 30), or with
k >= tau_low and R_H <= 0.40; swept over tau_low with the temporal check, scored with the
towns' co-visible truth. Prints, per item, the recall and false positives per tau_low, the
loosest tau_low with precision 1.0 on every item, and the look-alikes (false detections
with >= 8 inliers) with their R_H. Writes benchmarks/results/planar_lookalikes.json
(one entry per split).
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import detector_splits as ds  # benchmarks/detector_splits.py

from loopclosure.acceptance import PLANAR_RH
from loopclosure.config import DetectorConfig
from loopclosure.splits import ITEMS
from slam.run_folder import atomic_write_text

RESULTS = Path(__file__).resolve().parent / "results" / "planar_lookalikes.json"
TAU_LOWS = list(range(8, 31, 2))


def planar_view(data: dict, tau: int, tau_low: int) -> dict:
    """The item's rows with every candidate of a query the planar rule rejects zeroed, so that
    `ds.evaluate_sequence` under the inliers rule at tau_low scores the planar rule."""
    rows = []
    for row in data["rows"]:
        best = max((c[3] for c in row["candidates"]), default=0)
        rh = row.get("planarity")
        reject = best < tau and (rh is None or rh > PLANAR_RH)
        rows.append({**row, "candidates": [[c[0], c[1], c[2], 0] for c in row["candidates"]]
                     if reject else row["candidates"]})
    return {**data, "rows": rows}


def lookalikes(data: dict) -> list[dict]:
    """Kept candidates with >= 8 inliers that are neither GT loops nor co-visible."""
    gt = {tuple(p) for p in data["gt_pairs"]}
    seen = {(q, m) for q, m, _f in data.get("covisible", [])}
    out = []
    for row in data["rows"]:
        verified = [c for c in row["candidates"] if c[3] > 0]
        if not verified:
            continue
        idx, _s, n, k = max(verified, key=lambda c: c[3])
        if k >= 8 and (row["query"], idx) not in gt | seen:
            out.append({"query": row["query"], "match": idx, "matches": n, "inliers": k,
                        "planarity": row.get("planarity")})
    return out


def evaluate(data: dict, cfg: DetectorConfig) -> dict:
    covisible = "covisible" in data
    px, tau = cfg.ransac.threshold_px, cfg.min_inliers
    curve = []
    for low in TAU_LOWS:
        r = ds.evaluate_sequence(planar_view(data, tau, low), "inliers", [low], px,
                                 cfg.temporal, covisible)
        curve.append(r["curve"][0])
    fixed = ds.evaluate_sequence(data, "inliers", [tau], px, cfg.temporal, covisible)
    verified = [(max(c[3] for c in r["candidates"]), r["planarity"]) for r in data["rows"]
                if r.get("planarity") is not None and any(c[3] > 0 for c in r["candidates"])]
    return {"planar": curve, "fixed_tau": fixed["curve"][0], "lookalikes": lookalikes(data),
            "planar_share_by_inliers": _planar_share(verified)}


def _planar_share(verified: list[tuple[int, float]]) -> list[dict]:
    """Share of kept candidates that are planar, per inlier band."""
    out = []
    for lo, hi in [(8, 16), (16, 30), (30, 60), (60, 10**6)]:
        rh = [p for k, p in verified if lo <= k < hi]
        out.append({"inliers": [lo, hi], "n": len(rh),
                    "planar": int(sum(p > PLANAR_RH for p in rh))})
    return out


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--split", choices=["select", "test"], default="select")
    parser.add_argument("--items", nargs="+", default=None)
    parser.add_argument("--cache", type=Path, default=None)
    parser.add_argument("--work", type=Path, default=Path("/tmp/fildslam_splits"))
    args = parser.parse_args(argv)
    cfg = DetectorConfig()
    names = [i.name for i in ITEMS if i.split == args.split and i.stage == "detector"
             and i.name != "euroc_pairs"]
    if args.items:
        unknown = sorted(set(args.items) - set(names))
        if unknown:
            parser.error(f"--items {unknown}: not declared {args.split} sequence items")
        names = [n for n in names if n in args.items]
    cache = json.loads(args.cache.read_text()) if args.cache and args.cache.is_file() else {}
    for name in names:
        if name not in cache:
            t0 = time.perf_counter()
            cache[name] = ds.gather(name, cfg, args.work)
            print(f"{name}: gathered in {time.perf_counter() - t0:.0f} s", flush=True)
            if args.cache is not None:
                atomic_write_text(args.cache, json.dumps(cache))
    results = {n: evaluate(cache[n], cfg) for n in names}
    admissible = [low for k, low in enumerate(TAU_LOWS)
                  if all(results[n]["planar"][k]["fp"] == 0 for n in names)]
    loosest = min(admissible) if admissible else None
    print(f"\n{'item':36s} tau30 R  " + " ".join(f"{t:>9d}" for t in TAU_LOWS))
    for n in names:
        r = results[n]
        cells = " ".join(f"{p['recall']:.3f}/{p['fp']:<3d}" for p in r["planar"])
        print(f"{n:36s} {r['fixed_tau']['recall']:.3f}  {cells}")
    mean = {low: float(np.mean([results[n]["planar"][k]["recall"] for n in names]))
            for k, low in enumerate(TAU_LOWS)}
    fixed_mean = float(np.mean([results[n]["fixed_tau"]["recall"] for n in names]))
    print(f"\nmean recall: tau 30 {fixed_mean:.4f}; planar " +
          ", ".join(f"{low}: {m:.4f}" for low, m in mean.items()))
    print(f"loosest tau_low with precision 1.0 on every item: {loosest}")
    for n in names:
        for la in results[n]["lookalikes"]:
            if la["inliers"] >= 12:
                print(f"  look-alike {n}: {la}")
    out = {"split": args.split, "items": names, "tau": cfg.min_inliers,
           "planar_rh": PLANAR_RH, "tau_lows": TAU_LOWS, "loosest_admissible": loosest,
           "mean_recall_planar": mean, "mean_recall_fixed_tau": fixed_mean,
           "results": results}
    saved = json.loads(RESULTS.read_text()) if RESULTS.is_file() else {}
    saved[args.split] = out
    saved["machine"] = platform.platform()
    atomic_write_text(RESULTS, json.dumps(ds._round_points(saved), indent=1) + "\n")
    print(f"wrote {RESULTS}")
    return out


if __name__ == "__main__":
    main()
