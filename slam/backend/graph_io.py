"""Standard g2o pose-graph benchmarks fed through the `PoseGraph` API.

Kept apart from `slam.backend.graph` so the online graph stays about the online graph; the tests
solve `../shared/data/pose_graphs` with this and compare to GTSAM's batch LM.
"""

from __future__ import annotations

from pathlib import Path

import gtsam
import numpy as np

from slam.backend.graph import PoseGraph
from slam.backend.graph_types import GraphConfig
from slam.backend.outliers import OutlierConfig


def _pose2_to_3(p: gtsam.Pose2) -> gtsam.Pose3:
    return gtsam.Pose3(gtsam.Rot3.Rz(p.theta()), np.array([p.x(), p.y(), 0.0]))


def _cov2_to_3(cov2: np.ndarray, flat_sigma: float) -> np.ndarray:
    """(x, y, theta) covariance -> Pose3 (rx, ry, rz, tx, ty, tz), out-of-plane stiff."""
    cov = np.diag([flat_sigma**2] * 6)
    idx = [3, 4, 2]
    cov[np.ix_(idx, idx)] = cov2
    return cov


def g2o_config() -> GraphConfig:
    """Config for trusted benchmark graphs: no outlier layers, Gaussian loops, the files'
    own odometry and loop covariances (no floors)."""
    return GraphConfig(loop_kernel="none", odometry_floor_rot_deg_per_m=0.0,
                       odometry_floor_trans_per_m=0.0, loop_floor_rot_deg_per_m=0.0,
                       loop_floor_trans_per_m=0.0,
                       outliers=OutlierConfig(gate=False, pcm=False))


def load_g2o(path: str | Path, is3D: bool, config: GraphConfig | None = None,
             online: bool = True, flat_sigma: float = 0.1) -> PoseGraph:
    """Feed a g2o pose graph through the PoseGraph API, pose by pose (iSAM2 online).

    Edges (k-1, k) are odometry, all others loops, added once both poses exist; online=False
    makes one iSAM2 update at the end (a batch elimination) instead of one per pose. 2-D graphs
    become planar Pose3 graphs (rz = theta, out-of-plane sigmas `flat_sigma`); their cost
    equals the Pose2 cost because Pose3's log of a planar motion is Pose2's log.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: g2o file not found")
    try:
        graph, initial = gtsam.readG2o(str(path), is3D)
    except RuntimeError as err:
        raise ValueError(f"{path}: not a readable g2o file ({err})") from err
    odometry: dict[int, tuple[gtsam.Pose3, np.ndarray]] = {}
    loops: dict[int, list[tuple[int, int, gtsam.Pose3, np.ndarray]]] = {}
    for k in range(graph.size()):
        f = graph.at(k)
        a, b = (int(x) for x in f.keys())  # noqa: SIM118 (gtsam KeyVector)
        meas = f.measured() if is3D else _pose2_to_3(f.measured())
        cov = f.noiseModel().covariance()
        cov = cov if is3D else _cov2_to_3(cov, flat_sigma)
        if b == a + 1 and b not in odometry:
            odometry[b] = (meas, cov)
        else:
            loops.setdefault(max(a, b), []).append((b, a, meas, cov))
    keys = sorted(int(k) for k in initial.keys())  # noqa: SIM118
    if keys != list(range(keys[0], keys[0] + len(keys))) or set(odometry) != set(keys[1:]):
        raise ValueError(f"{path}: poses are not one chain of consecutive ids with odometry")
    first = initial.atPose3(keys[0]) if is3D else _pose2_to_3(initial.atPose2(keys[0]))
    pg = PoseGraph(config or g2o_config())
    pg.add_odometry(keys[0], first.matrix(), np.eye(6))
    for key in keys[1:]:
        meas, cov = odometry[key]
        pg.add_odometry(key, meas.matrix(), cov)
        for query, match, z, zcov in loops.get(key, []):
            pg.add_loop(query, match, z.matrix(), zcov, source="g2o")
        if online:
            pg.update()
    pg.update(force=True)
    return pg


def exact_loop_oracle(path: str | Path, gt_poses: np.ndarray,
                      loop_sigma: float = 1e-3) -> np.ndarray:
    """Batch LM over a written run graph with every loop's measurement replaced by the
    ground-truth relative pose (isotropic `loop_sigma`), odometry factors kept as written.

    The floor any back end can reach with that run's odometry and loop pairs: what remains
    is odometry error the loops do not observe.
    """
    path = Path(path)
    graph, initial = gtsam.readG2o(str(path), True)
    n = initial.size()
    if gt_poses.shape != (n, 4, 4):
        raise ValueError(f"{path}: {n} poses in the graph, ground truth has shape "
                         f"{gt_poses.shape}")
    oracle = gtsam.NonlinearFactorGraph()
    loop_noise = gtsam.noiseModel.Isotropic.Sigma(6, loop_sigma)
    for k in range(graph.size()):
        f = graph.at(k)
        a, b = (int(x) for x in f.keys())  # noqa: SIM118 (gtsam KeyVector)
        if abs(b - a) == 1:
            oracle.add(f)
        else:
            rel = np.linalg.inv(gt_poses[a]) @ gt_poses[b]
            oracle.add(gtsam.BetweenFactorPose3(a, b, gtsam.Pose3(rel), loop_noise))
    oracle.add(gtsam.PriorFactorPose3(0, initial.atPose3(0),
                                      gtsam.noiseModel.Isotropic.Sigma(6, 1e-6)))
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(100)
    params.setRelativeErrorTol(1e-8)
    params.setAbsoluteErrorTol(1e-10)
    result = gtsam.LevenbergMarquardtOptimizer(oracle, initial, params).optimize()
    return np.stack([result.atPose3(k).matrix() for k in range(n)])
