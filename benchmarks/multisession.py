"""Multi-session against one session: where the map is cut does not matter.

    .venv/bin/python benchmarks/multisession.py [--cuts 290 294 300]

The synthetic world of tests/test_multisession.py (360 frames, stereo, a lap of ~294 frames
then ~66 revisit frames; gt-noisy odometry, psi 15 s) runs once as one session, then for each
cut C: frames 0..C-1 as a session map (`run --save-map`), frames C..359 as a second session
against it (`run --map`). The first lap ends at the world's `circuit_frames` (294); 290 cuts
before it, 300 after. Reports the merged trajectory's ATE (SE3-aligned, both sessions in the
map frame) against the single session's, the cross-session loops, and the first session's
own loops. Writes benchmarks/results/multisession.json.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from slam.config import SlamConfig
from slam.datasets.factory import load_sequence
from slam.datasets.kitti import link_kitti_slice
from slam.datasets.synthetic import make_sequence, write_kitti_layout
from slam.metrics import ate
from slam.run import run_sequence
from slam.run_folder import atomic_write_text
from slam.trajectory import read_kitti_poses

RESULTS = Path(__file__).resolve().parent / "results" / "multisession.json"
WORLD = {"n_frames": 360, "seed": 0, "lidar": False, "revisit_after_s": 20.0,
         "loop_min_gap_s": 15.0, "same_fraction": 1.0}  # tests/conftest.py synthetic_small


def _config() -> SlamConfig:
    cfg = SlamConfig()
    cfg.detector.psi_s = 15.0
    cfg.run.progress = False
    return cfg


def measure_cut(world: Path, cut: int, n: int, gt: np.ndarray, work: Path) -> dict:
    first = run_sequence("kitti", world, work / "first", config=_config(), odometry="gt-noisy",
                         max_frames=cut, save_map=work / "map")
    part = link_kitti_slice(world, work / "part2", cut, n)
    second = run_sequence("kitti", part, work / "second", config=_config(),
                          odometry="gt-noisy", map_dir=work / "map")
    ms = second["multisession"]
    merged = read_kitti_poses(work / "second" / "poses_merged.txt")
    return {"cut": cut, "first_session_loops_accepted": first["n_loops_accepted"],
            "cross_loops_detected": ms["cross_loops_detected"],
            "cross_loops_accepted": ms["cross_loops_accepted"],
            "cross_loops_rejected": ms["cross_loops_rejected"],
            "ate_merged_m": ate(merged, gt, align="se3").rmse}


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cuts", type=int, nargs="+", default=[290, 294, 300])
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="multisession_") as tmp:
        world = write_kitti_layout(make_sequence(**WORLD), Path(tmp) / "world", workers=2)
        meta = json.loads((world / "sequences" / "00" / "synthetic.json").read_text())
        gt = load_sequence("kitti", world, sequence="00").gt_poses
        gt = np.linalg.inv(gt[0]) @ gt
        single = run_sequence("kitti", world, Path(tmp) / "single", config=_config(),
                              odometry="gt-noisy")
        rows = [measure_cut(world, c, len(gt), gt, Path(tmp) / f"cut_{c}") for c in args.cuts]
    for r in rows:
        r["ratio_to_single"] = r["ate_merged_m"] / single["ate_corrected_m"]
    print(f"\nsingle session ATE {single['ate_corrected_m']:.4f} m; first lap "
          f"{meta['circuit_frames']} frames")
    print(f"{'cut':>4} {'own loops':>9} {'cross acc':>9} {'cross rej':>9} {'merged':>8} "
          f"{'ratio':>6}")
    for r in rows:
        print(f"{r['cut']:>4} {r['first_session_loops_accepted']:>9} "
              f"{r['cross_loops_accepted']:>9} {r['cross_loops_rejected']:>9} "
              f"{r['ate_merged_m']:>8.4f} {r['ratio_to_single']:>6.3f}")
    result = {"machine": platform.platform(), "world": WORLD,
              "first_lap_frames": meta["circuit_frames"],
              "ate_single_m": single["ate_corrected_m"], "rows": rows}
    atomic_write_text(RESULTS, json.dumps(result, indent=2) + "\n")
    print(f"wrote {RESULTS}")
    return result


if __name__ == "__main__":
    main()
