"""How far the end-to-end correction is from what its loops allow: the demo's ATE floor.

    .venv/bin/python benchmarks/demo_floor.py [--seeds 0 1 2] [--frames 600]

For each synthetic town (seed 0 is `make demo`'s world; 1 and 2 are towns no test asserts on)
the full pipeline runs with the default config (stereo VO + FILD++ + loop pose + iSAM2), then:
- `batch LM`: GTSAM's batch Levenberg-Marquardt over the written graph.g2o (is the online
  iSAM2 estimate converged?);
- `exact loops`: the same graph with every loop's measurement replaced by the ground-truth
  relative pose (`slam.backend.graph_io.exact_loop_oracle`): the floor of any back end given
  this odometry and these loop pairs;
- the same floor with the odometry covariances replaced by isotropic ones over a grid of
  rotation / translation sigmas (does another odometry weighting lower the floor?);
- `dense exact`: the run's odometry with an exact loop at every revisit frame (nearest
  ground-truth frame beyond the detector's window, within 3 / 8 m): what closing every
  revisit, not only the detected loops, would allow.
Reports ATE (SE3-aligned RMSE) of each and the corrected / odometry ratio of each.

Writes benchmarks/results/demo_floor.json.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import tempfile
from pathlib import Path

import gtsam
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from slam.backend.graph_io import exact_loop_oracle
from slam.config import SlamConfig
from slam.demo import ensure_world
from slam.metrics import ate
from slam.run import run_sequence
from slam.run_folder import atomic_write_text
from slam.trajectory import read_kitti_poses

RESULTS = Path(__file__).resolve().parent / "results" / "demo_floor.json"
ROT_SIGMAS = (1e-4, 4.5e-4, 2e-3, 1e-2)  # rad per step
TRANS_SIGMAS = (1e-3, 9e-3, 3e-2)  # m per step
DENSE_RADII_M = (3.0, 8.0)  # revisit radius of the dense exact-loop floor


def _batch_lm(graph: gtsam.NonlinearFactorGraph, initial: gtsam.Values) -> np.ndarray:
    graph = gtsam.NonlinearFactorGraph(graph)
    graph.add(gtsam.PriorFactorPose3(0, initial.atPose3(0),
                                     gtsam.noiseModel.Isotropic.Sigma(6, 1e-6)))
    result = gtsam.LevenbergMarquardtOptimizer(graph, initial).optimize()
    return np.stack([result.atPose3(k).matrix() for k in range(initial.size())])


def _isotropic_floor(g2o: Path, gt: np.ndarray, rot: float, trans: float) -> float:
    """exact_loop_oracle with the odometry factors' covariances replaced."""
    graph, initial = gtsam.readG2o(str(g2o), True)
    noise = gtsam.noiseModel.Diagonal.Sigmas(np.r_[[rot] * 3, [trans] * 3])
    rebuilt = gtsam.NonlinearFactorGraph()
    for a, b, f, odometry in _edges(graph):
        if odometry:
            rebuilt.add(gtsam.BetweenFactorPose3(a, b, f.measured(), noise))
        else:
            rebuilt.add(gtsam.BetweenFactorPose3(
                a, b, gtsam.Pose3(np.linalg.inv(gt[a]) @ gt[b]),
                gtsam.noiseModel.Isotropic.Sigma(6, 1e-3)))
    return ate(_batch_lm(rebuilt, initial), gt).rmse


def _edges(graph: gtsam.NonlinearFactorGraph):
    """(a, b, factor, is_odometry) per between factor of a read g2o graph (odometry: the
    consecutive-frame steps)."""
    for k in range(graph.size()):
        f = graph.at(k)
        a, b = (int(x) for x in f.keys())  # noqa: SIM118
        yield a, b, f, abs(b - a) == 1


def _dense_exact_floor(g2o: Path, gt: np.ndarray, gap_frames: int, radius_m: float
                       ) -> tuple[float, int]:
    """The run's odometry factors plus an exact loop from every frame to its nearest
    ground-truth neighbour at least `gap_frames` earlier and within `radius_m` (every revisit
    frame closed, the detector's window kept): (ATE, loops)."""
    graph, initial = gtsam.readG2o(str(g2o), True)
    rebuilt = gtsam.NonlinearFactorGraph()
    for _, _, f, odometry in _edges(graph):
        if odometry:
            rebuilt.add(f)
    xyz, n_loops = gt[:, :3, 3], 0
    for j in range(gap_frames, len(gt)):
        d = np.linalg.norm(xyz[:j - gap_frames + 1] - xyz[j], axis=1)
        i = int(np.argmin(d))
        if d[i] <= radius_m:
            rebuilt.add(gtsam.BetweenFactorPose3(
                i, j, gtsam.Pose3(np.linalg.inv(gt[i]) @ gt[j]),
                gtsam.noiseModel.Isotropic.Sigma(6, 1e-3)))
            n_loops += 1
    return ate(_batch_lm(rebuilt, initial), gt).rmse, n_loops


def measure(seed: int, frames: int, work: Path) -> dict:
    world = ensure_world(work / f"world_{seed}", frames, seed)
    out = work / f"run_{seed}"
    summary = run_sequence("kitti", world, out, config=SlamConfig(), sequence="00")
    gt = read_kitti_poses(world / "poses" / "00.txt")
    g2o = out / "graph.g2o"
    graph, initial = gtsam.readG2o(str(g2o), True)
    odo = summary["ate_odometry_m"]
    row = {
        "seed": seed, "frames": frames,
        "ate_odometry_m": odo,
        "ate_corrected_m": summary["ate_corrected_m"],
        "ate_batch_lm_m": ate(_batch_lm(graph, initial), gt).rmse,
        "ate_exact_loops_m": ate(exact_loop_oracle(g2o, gt), gt).rmse,
        "n_loops_accepted": summary["n_loops_accepted"],
        "dense_exact_loops": {},
        "isotropic_floor_m": {f"{r:g}/{t:g}": _isotropic_floor(g2o, gt, r, t)
                              for r in ROT_SIGMAS for t in TRANS_SIGMAS},
    }
    gap = round(SlamConfig().detector.psi_s * summary["fps"])
    for radius in DENSE_RADII_M:
        floor, n_loops = _dense_exact_floor(g2o, gt, gap, radius)
        row["dense_exact_loops"][f"{radius:g} m"] = {"ate_m": floor, "loops": n_loops,
                                                     "ratio": floor / odo}
    row["ratio_corrected"] = row["ate_corrected_m"] / odo
    row["ratio_exact_loops"] = row["ate_exact_loops_m"] / odo
    row["ratio_best_isotropic_floor"] = min(row["isotropic_floor_m"].values()) / odo
    return row


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--frames", type=int, default=600)
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="demo_floor_") as tmp:
        rows = [measure(seed, args.frames, Path(tmp)) for seed in args.seeds]
    print(f"\n{'seed':>4} {'odometry':>9} {'corrected':>9} {'batch LM':>9} {'exact':>9} "
          f"{'best iso':>9} {'ratio':>6} {'floor':>6}")
    for r in rows:
        print(f"{r['seed']:>4} {r['ate_odometry_m']:>9.4f} {r['ate_corrected_m']:>9.4f} "
              f"{r['ate_batch_lm_m']:>9.4f} {r['ate_exact_loops_m']:>9.4f} "
              f"{min(r['isotropic_floor_m'].values()):>9.4f} "
              f"{100 * r['ratio_corrected']:>5.1f}% {100 * r['ratio_exact_loops']:>5.1f}%"
              + "".join(f"  dense {k}: {100 * v['ratio']:.1f}% ({v['loops']} loops)"
                        for k, v in r["dense_exact_loops"].items()))
    result = {"machine": platform.platform(), "rows": rows}
    atomic_write_text(RESULTS, json.dumps(result, indent=2) + "\n")
    print(f"wrote {RESULTS}")
    return result


if __name__ == "__main__":
    main()
