"""The rerun live view (extra `viz`): a short stereo run logged to a file sink, read back."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from conftest import shared_path

from slam.config import SlamConfig
from slam.datasets import load_sequence
from slam.pipeline import LoopEvent

rr = pytest.importorskip("rerun")


def _entities(path) -> dict[str, int]:
    """Entity path -> rows logged, read back from the .rrd file."""
    counts: dict[str, int] = {}
    for chunk in rr.chunk.RrdReader(path).stream():
        counts[chunk.entity_path] = counts.get(chunk.entity_path, 0) + chunk.num_rows
    return counts


def test_viewer_logs_images_features_trajectories_and_loops(tmp_path):
    from slam.run import build_pipeline
    from slam.viewer import RerunViewer

    seq = load_sequence("kitti", shared_path("kitti_stereo_snippets", "seq1"))
    config = SlamConfig().model_copy(deep=True)
    config.run.detect_loops, config.run.progress, config.run.max_frames = False, False, 6
    pipeline = build_pipeline(seq, config)
    path = tmp_path / "view.rrd"
    path.write_bytes(b"an earlier recording")
    viewer = RerunViewer(pipeline, save=path, every=2)
    pipeline.callbacks.append(viewer.on_frame)
    result = pipeline.run()
    assert path.read_bytes() == b"an earlier recording"  # replaced only when the run is done
    loop = LoopEvent(query_index=5, match_index=0, n_inliers=50, similarity=0.9, pose_ok=True,
                     accepted=True, reason="test", T_match_query=np.eye(4))
    viewer.on_finish(dataclasses.replace(result, loops=[loop]))
    assert path.stat().st_size > 10_000
    assert [p.name for p in tmp_path.iterdir()] == ["view.rrd"]  # no partial file left
    rows = _entities(path)
    assert rows["/world/camera/image"] >= 6  # the pinhole (static) + one image per frame
    assert rows["/world/camera/image/features"] == 6
    assert rows["/world/camera"] == 6
    for name in ("odometry", "corrected", "ground_truth", "loops"):
        assert f"/world/{name}" in rows, sorted(rows)
    assert "/world/camera/lidar" not in rows  # the snippet has no scans
    assert rows["/stats/frame_ms"] == 6
