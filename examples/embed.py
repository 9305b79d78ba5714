"""Loop closure inside your own SLAM loop: detector -> loop pose -> pose graph, by hand.

    .venv/bin/python examples/embed.py runs/demo/world [--frames 600]

The three library pieces the pipeline composes, called directly on a stereo stream (here a
KITTI-layout folder, e.g. the world `make demo` renders): your odometry gives T_prev_curr and
a covariance per frame; `LoopDetector.process` proposes verified loops; `estimate_loop_pose`
turns a loop's inliers into a metric T_match_query with a covariance; `PoseGraph` decides
whether to trust it and returns the corrected trajectory.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from loopclosure.config import DetectorConfig
from loopclosure.detector import LoopDetector
from odometry.loop_pose import estimate_loop_pose
from odometry.stereo import StereoOdometry
from slam.backend.graph import PoseGraph
from slam.backend.graph_types import GraphConfig
from slam.datasets.factory import load_sequence


def correct(root: Path, frames: int | None = None,
            detector_config: DetectorConfig | None = None,
            ) -> tuple[np.ndarray, np.ndarray, int]:
    """Odometry and corrected camera poses (N, 4, 4) and the number of loops accepted."""
    seq = load_sequence("kitti", root, sequence="00")
    K, baseline = seq.calibration.K, seq.calibration.baseline_m
    vo = StereoOdometry(K, baseline)
    detector = LoopDetector(detector_config or DetectorConfig(), fps=seq.fps)
    graph = PoseGraph(GraphConfig())
    odometry = [np.eye(4)]
    n = len(seq) if frames is None else min(frames, len(seq))
    for i in range(n):
        frame = seq[i]
        step = vo.step(frame.left, frame.right, i)                  # your odometry
        graph.add_odometry(i, step.T_prev_curr, step.covariance)
        if i:
            odometry.append(odometry[-1] @ step.T_prev_curr)
        loop = detector.process(frame.left, i, timestamp=frame.timestamp)
        if loop.accepted and graph.wants_loop(i, loop.match_index):
            match = seq[loop.match_index]
            pose = estimate_loop_pose(
                i, loop.match_index, loop.query_keypoints, loop.match_keypoints, K,
                baseline_m=baseline, match_left=match.left, match_right=match.right,
                query_left=frame.left, F=loop.F,
                right_offset_px=vo.rig_offset)                  # the VO's rig-offset estimate
            if pose.ok:                                             # checked metric pose
                graph.add_loop(i, loop.match_index, pose.T_match_query, pose.covariance,
                               source=pose.method)
        graph.update()                                              # converged after loops
    accepted = sum(r.status == "accepted" for r in graph.loops())
    return np.stack(odometry), graph.poses(), accepted


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("root", type=Path, help="KITTI-layout folder with sequence 00")
    parser.add_argument("--frames", type=int, default=None)
    args = parser.parse_args(argv)
    from slam.metrics import ate
    from slam.trajectory import read_kitti_poses

    odometry, corrected, loops = correct(args.root, args.frames)
    gt_file = args.root / "poses" / "00.txt"
    print(f"{len(corrected)} frames, {loops} loops accepted")
    if gt_file.is_file():
        gt = read_kitti_poses(gt_file)[: len(corrected)]
        print(f"ATE odometry {ate(odometry, gt).rmse:.3f} m -> corrected "
              f"{ate(corrected, gt).rmse:.3f} m")


if __name__ == "__main__":
    main()
