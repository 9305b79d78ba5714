"""Live view of a run through rerun (the optional `viz` extra: `pip install 'fildslam[viz]'`).

A `PipelineObserver`: the pipeline knows nothing of rerun, and nothing imports rerun unless
a viewer is made. Entities (camera frame of the first camera: x right, y down, z forward):
- `world/camera` the camera at its odometry pose; `world/camera/image` the left image with
  its pinhole, `.../features` the points the VO tracks, `.../loop_matches` the inliers of an
  accepted loop; `world/camera/lidar` the scan in the camera frame (decimated);
- `world/odometry`, `world/corrected` (the graph's estimate, every `every` frames and after
  each loop), `world/ground_truth` (at the end, when known), `world/loops` loop edges
  between corrected poses; `stats/*` scalars (inliers, frame time).
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

import numpy as np

from slam.pipeline import FrameRecord, Pipeline, PipelineResult

log = logging.getLogger(__name__)

COLOURS = {"odometry": (230, 120, 30), "corrected": (40, 110, 230), "ground_truth": (90, 90, 90),
           "loops": (220, 40, 40), "features": (60, 220, 60), "loop_matches": (230, 40, 200)}


def import_rerun():
    """The rerun module, or an ImportError that says how to install it."""
    try:
        import rerun
    except ImportError as exc:
        raise ImportError("the live view needs rerun-sdk: pip install 'fildslam[viz]' "
                          f"(or pip install rerun-sdk) ({exc})") from None
    return rerun


class RerunViewer:
    """Logs each frame of a pipeline to rerun: a spawned viewer, or an .rrd file (`save`)."""

    def __init__(self, pipeline: Pipeline, *, save: str | Path | None = None,
                 spawn: bool = True, every: int = 10, max_points: int = 20000,
                 app_id: str = "fildslam"):
        rr = import_rerun()
        self.rr = rr
        self.graph = pipeline.graph
        self.every = max(1, int(every))
        self.max_points = int(max_points)
        self.save = None if save is None else Path(save)
        self.rec = rr.RecordingStream(app_id)
        if self.save is not None:  # written beside it, renamed at the end of the run
            self.save.parent.mkdir(parents=True, exist_ok=True)
            self._partial = self.save.with_name(f".{self.save.name}.{os.getpid()}.partial")
            self.rec.save(str(self._partial))
        elif spawn:
            self.rec.spawn()
        calib = pipeline.sequence.calibration
        self.T_cam_lidar = calib.T_cam_lidar
        self.rec.log("world", rr.ViewCoordinates.RDF, static=True)
        if calib.image_size is not None:
            self.rec.log("world/camera/image", rr.Pinhole(
                image_from_camera=calib.K, resolution=list(calib.image_size)), static=True)
        self._T = np.eye(4)
        self._odometry: list[np.ndarray] = []
        self._loops: list[tuple[int, int]] = []

    def _strip(self, name: str, points: np.ndarray) -> None:
        if len(points) >= 2:
            self.rec.log(f"world/{name}", self.rr.LineStrips3D(
                [points], colors=[COLOURS[name]], radii=self.rr.Radius.ui_points(1.5)))

    def _scalar(self, name: str, value: float) -> None:
        rr = self.rr
        cls = getattr(rr, "Scalars", None)
        self.rec.log(f"stats/{name}", cls(value) if cls is not None else rr.Scalar(value))

    def _trajectories(self, corrected: np.ndarray) -> None:
        self._strip("odometry", np.asarray(self._odometry))
        self._strip("corrected", corrected[:, :3, 3])
        ends = [(corrected[q, :3, 3], corrected[m, :3, 3]) for q, m in self._loops
                if q < len(corrected) and m < len(corrected)]
        if ends:
            self.rec.log("world/loops", self.rr.LineStrips3D(
                [np.asarray(e) for e in ends], colors=[COLOURS["loops"]],
                radii=self.rr.Radius.ui_points(1.0)))

    def on_frame(self, record: FrameRecord) -> None:
        rr, rec, frame = self.rr, self.rec, record.frame
        rec.set_time("frame", sequence=record.index)
        if frame is not None:
            rec.set_time("time", duration=float(frame.timestamp))
        if self._odometry:
            self._T = self._T @ record.odometry.T_prev_curr
        self._odometry.append(self._T[:3, 3].copy())
        rec.log("world/camera", rr.Transform3D(translation=self._T[:3, 3],
                                               mat3x3=self._T[:3, :3]))
        if frame is not None and frame.left.size:
            rec.log("world/camera/image", rr.Image(frame.left))
            kp = record.odometry.keypoints
            if kp is not None and len(kp):
                rec.log("world/camera/image/features", rr.Points2D(
                    kp, colors=[COLOURS["features"]], radii=rr.Radius.ui_points(2.0)))
        if frame is not None and frame.lidar is not None and len(frame.lidar):
            self._log_scan(frame.lidar)
        loop = record.loop
        if loop is not None and loop.accepted and len(loop.query_keypoints):
            rec.log("world/camera/image/loop_matches", rr.Points2D(
                loop.query_keypoints, colors=[COLOURS["loop_matches"]],
                radii=rr.Radius.ui_points(3.0)))
        decided = record.decision is not None and record.decision.accepted
        if decided:
            self._loops.append((record.loop_pose.query_index, record.loop_pose.match_index))
        self._scalar("odometry_inliers", float(record.odometry.n_inliers))
        self._scalar("frame_ms", float(record.timings_ms.get("total", 0.0)))
        if decided or record.index % self.every == 0:
            self._trajectories(self.graph.current_poses())

    def _log_scan(self, scan: np.ndarray) -> None:
        pts = scan[:: max(1, len(scan) // self.max_points), :3].astype(np.float64)
        if self.T_cam_lidar is not None:
            pts = pts @ self.T_cam_lidar[:3, :3].T + self.T_cam_lidar[:3, 3]
        self.rec.log("world/camera/lidar", self.rr.Points3D(
            pts, radii=self.rr.Radius.ui_points(1.0)))

    def on_finish(self, result: PipelineResult) -> None:
        """The final trajectories and loop edges (those the graph kept); closes a file sink."""
        n = len(result.odometry_poses)
        self.rec.set_time("frame", sequence=max(n - 1, 0))
        self._odometry = list(result.odometry_poses[:, :3, 3])
        self._loops = [(lp.query_index, lp.match_index) for lp in result.accepted_loops]
        self._trajectories(result.corrected_poses)
        if result.gt_poses is not None:
            self._strip("ground_truth", result.gt_poses[:n, :3, 3])
        self.rec.flush()
        if self.save is not None:
            self.rec.disconnect()
            os.replace(self._partial, self.save)  # a failed run leaves the old recording
            log.info("rerun recording written to %s", self.save)


def rerun_observer(save: str | Path | None = None, spawn: bool = True, **options):
    """`run_sequence(..., observer=rerun_observer(...))`: a factory of `RerunViewer`s."""
    import_rerun()  # fail before the run starts when the extra is missing

    def make(pipeline: Pipeline) -> RerunViewer:
        return RerunViewer(pipeline, save=save, spawn=spawn, **options)

    return make
