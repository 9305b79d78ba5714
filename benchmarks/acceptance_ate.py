"""Acceptance rule against the loop-corrected ATE on the select towns (issue 12).

The detector-level choice (benchmarks/detector_splits.py) counts recall at 100 % precision;
what the product delivers is the corrected trajectory. For each select town (synthetic
seeds 3-6 and the fresh seeds 9-11, 600 frames, stereo + LiDAR, as `make demo` renders)
`fildslam run` runs with the default SlamConfig and each detector variant of `VARIANTS`:
`detector.acceptance.rule` set to `inliers` (tau 30), `relative` (relative_alpha) and
`coverage` (min_cells); the distinct second neighbour (`matching.distinct_px`) at two radii,
with tau and min_cells at their loosest admissible values on select under each
(detector_splits_variants/ runs distinct_r17.1, distinct_r13.7); and the temporal check's
tolerance chosen on select (benchmarks/temporal_tolerance.py); the RANSAC method chosen on
select (USAC_MAGSAC at its tau 28). The back end's loop
covariance floor per metre of separation (`PER_METRE_FLOORS`, `loop_floor_*`) and the
defence's loop floor (`GRAPH_VARIANTS`), detector at the default, run only when named in
`--only`. Recorded: odometry and corrected ATE, loops
accepted.

`--size WxH` renders the towns at that size instead (stereo + LiDAR; the select items
`synthetic/seedN@WxH`, seeds 3-6), so that the rules are also compared on the trajectory
where their detections differ most (320x96).

Usage: .venv/bin/python benchmarks/acceptance_ate.py [--work /tmp/fildslam_acceptance]
                                                     [--only VARIANT ...] [--size WxH]
                                                     [--seeds N ...]
Prints a table and writes benchmarks/results/acceptance_ate.json (`--only`, `--size`,
`--seeds`: those rows re-run, the others kept from the file; `mean_ate_corrected_m` per size,
over every select town of that size, `towns_by_size`).
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from machine import provenance  # benchmarks/ is on the path: the script's own folder

from loopclosure.splits import ALL_SELECT, BACKEND_SELECT, SHIFT_M, SHIFT_SEEDS, split_of
from slam.config import SlamConfig
from slam.demo import ensure_world
from slam.run import run_sequence
from slam.run_folder import atomic_write_text

RESULTS = REPO / "benchmarks" / "results" / "acceptance_ate.json"
SIZES = ("640x192", "320x96", "1241x376")


def select_seeds(size: str) -> list[int]:
    """Seeds of the select towns rendered at `size` (loopclosure/splits.py; not the turned
    towns)."""
    suffix = "" if size == "640x192" else f"@{size}"
    towns = [n.removeprefix("synthetic/seed") for n in ALL_SELECT
             if n.startswith("synthetic/seed")]
    return [int(t.removesuffix(suffix)) for t in towns
            if (t.endswith(suffix) if suffix else "@" not in t)]


VARIANTS: dict[str, dict] = {
    "inliers": {"acceptance": {"rule": "inliers"}},
    "relative": {"acceptance": {"rule": "relative"}},
    "coverage": {"acceptance": {"rule": "coverage"}},
    # the distinct second neighbour at each radius of the select study with its loosest
    # admissible tau and cell count there (detector_splits_variants/)
    "distinct17.1_inliers": {"matching": {"distinct_px": 17.1}, "min_inliers": 46},
    "distinct17.1_coverage": {"matching": {"distinct_px": 17.1},
                              "acceptance": {"rule": "coverage", "min_cells": 15}},
    "distinct13.7_inliers": {"matching": {"distinct_px": 13.7}, "min_inliers": 44},
    "distinct13.7_coverage": {"matching": {"distinct_px": 13.7},
                              "acceptance": {"rule": "coverage", "min_cells": 15}},
    # the temporal check's tolerance chosen on select (benchmarks/temporal_tolerance.py),
    # at its loosest tau there (30)
    "tolerance20": {"temporal": {"tolerance_frames": 20}},
    # the RANSAC method re-chosen on select (detector_splits_variants/ransac_*), at its
    # loosest tau there
    "ransac_magsac": {"ransac": {"method": "USAC_MAGSAC"}, "min_inliers": 28},
    # XFeat local features (detector_splits_variants/xfeat.json) at their loosest tau there
    "xfeat16": {"features": {"local_method": "xfeat"}, "min_inliers": 16},
}
LOOP_FLOOR_SLOPES = (0.004, 0.001)
"""deg and m of loop error per metre of separation on the select towns' loops (RESULTS)."""
PER_METRE_FLOORS: dict[str, dict] = {
    f"loop_floor{k}": {"loop_floor_rot_deg_per_m": k * LOOP_FLOOR_SLOPES[0],
                       "loop_floor_trans_per_m": k * LOOP_FLOOR_SLOPES[1]}
    for k in (1, 2, 4)}
"""The back end's loop covariance floor at k times the slopes, detector at the default."""
GRAPH_VARIANTS: dict[str, dict] = {
    **PER_METRE_FLOORS,
    # the defence's white loop floor, now the default in PCM. Its rows were measured with
    # the floor in PCM and the gate (commit 49e1783); the shipped default leaves the gate as
    # before (docs/RESULTS.md, "A loop floor in the defence")
    "defence_floor": {"outliers": {"loop_floor_rot_deg": 0.13, "loop_floor_trans_m": 0.04}},
}
"""GraphConfig overrides run with the detector at the default."""
ALL_VARIANTS = list(VARIANTS) + list(GRAPH_VARIANTS)


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--work", type=Path, default=Path("/tmp/fildslam_acceptance"))
    parser.add_argument("--only", nargs="+", choices=ALL_VARIANTS, default=list(VARIANTS))
    parser.add_argument("--size", default=None, metavar="WxH",
                        help="render the towns at this size (default 640x192, as the demo)")
    parser.add_argument("--seeds", nargs="+", type=int, default=None,
                        help="only these select towns (default: all at the size)")
    parser.add_argument("--shift", action="store_true",
                        help=f"the back end's select towns instead, revisits driven {SHIFT_M:g} "
                        "m to the left (640x192)")
    args = parser.parse_args(argv)
    size_name = args.size or "640x192"
    if size_name not in SIZES:
        parser.error(f"--size {size_name}: one of {', '.join(SIZES)}")
    if args.shift and args.size not in (None, "640x192"):
        parser.error("--shift: the shifted towns are rendered at 640x192 only")
    saved = json.loads(RESULTS.read_text()) if RESULTS.is_file() else {"runs": {}}
    rows = {k: v for k, v in saved["runs"].items() if k.rsplit("/", 1)[1] in ALL_VARIANTS}
    suffix = (f"@shift{SHIFT_M:g}" if args.shift
              else "" if size_name == "640x192" else f"@{size_name}")
    stamp = provenance()  # this invocation's code and start time, on each row it writes
    for seed in args.seeds or (SHIFT_SEEDS if args.shift else select_seeds(size_name)):
        town = f"synthetic/seed{seed}{suffix}"
        assert split_of(town) == "select", town
        if args.shift:
            world = ensure_world(args.work / f"world{seed}_shift{SHIFT_M:g}", 600, seed, True,
                                 revisit_shift_m=SHIFT_M)
        elif suffix:
            world = ensure_world(args.work / f"world{seed}_{args.size}", 600, seed, True,
                                 tuple(int(v) for v in args.size.lower().split("x")))
        else:
            world = ensure_world(args.work / f"world{seed}", 600, seed, True)
        for name in args.only:
            cfg = SlamConfig.model_validate({"detector": VARIANTS.get(name, {}),
                                             "graph": GRAPH_VARIANTS.get(name, {})})
            s = run_sequence("kitti", world, args.work / f"run{seed}{suffix}_{name}",
                             config=cfg, sequence="00", progress=False, overwrite=True)
            rows[f"{town}/{name}"] = {
                "ate_odometry_m": s["ate_odometry_m"], "ate_corrected_m": s["ate_corrected_m"],
                "n_loops_accepted": s["n_loops_accepted"],
                **stamp}  # rows of other runs keep their own (none before 2026-12-24)
            print(f"{town} {name:21s} odometry {s['ate_odometry_m']:.4f} m  corrected "
                  f"{s['ate_corrected_m']:.4f} m  loops {s['n_loops_accepted']}", flush=True)
    by_size, towns_by_size = {}, {}
    for size in SIZES:
        suffix = "" if size == "640x192" else f"@{size}"
        towns = [f"synthetic/seed{s}{suffix}" for s in select_seeds(size)]
        done = [v for v in ALL_VARIANTS if all(f"{t}/{v}" in rows for t in towns)]
        m = {v: sum(rows[f"{t}/{v}"]["ate_corrected_m"] for t in towns) / len(towns)
             for v in done}
        if m:
            by_size[size], towns_by_size[size] = m, towns
    means = by_size.get("640x192", {})
    print("mean corrected ATE:", {k: {v: round(x, 4) for v, x in m.items()}
                                  for k, m in by_size.items()})
    shifted_towns = list(BACKEND_SELECT)
    shifted = {v: sum(rows[f"{t}/{v}"]["ate_corrected_m"] for t in shifted_towns)
               / len(shifted_towns)
               for v in ALL_VARIANTS if all(f"{t}/{v}" in rows for t in shifted_towns)}
    if shifted:
        print(f"mean corrected ATE, revisits {SHIFT_M:g} m to the left:",
              {v: round(x, 4) for v, x in shifted.items()})
    result = {"runs": rows, "mean_ate_corrected_m": means,
              "mean_ate_corrected_m_by_size": by_size, "towns_by_size": towns_by_size,
              "mean_ate_corrected_m_shifted": shifted, "shifted_towns": shifted_towns,
              "variants": VARIANTS, "graph_variants": GRAPH_VARIANTS,
              "machine": platform.platform()}
    atomic_write_text(RESULTS, json.dumps(result, indent=1) + "\n")
    print(f"wrote {RESULTS}")
    return result


if __name__ == "__main__":
    main()
