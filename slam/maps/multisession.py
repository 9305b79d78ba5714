"""Multi-session: `fildslam run ... --map MAP` runs a new sequence against a saved session map.

- The detector is the map's (its config, its places); the new session's frames are added to
  it with keys offset + i (offset = the map's frame count), so every query searches the
  map's places as well as the session's own (`LoopDetector.new_session` makes the map's
  last frames searchable and clears the temporal history).
- A loop whose match is a map frame gets its metric pose from the same loop-pose stage,
  with the match frame read from the map's own dataset, reopened with its recorded loader
  options (slam/maps/session.py: a missing dataset, or one whose camera is no longer the
  one the map recorded, is named before the first frame) and that dataset's camera.
- The graph is a `slam.backend.sessions.SessionGraph`: the map in the map frame (a chain
  tied to its saved trajectory, or fixed), the new chain in its own frame, linked by the
  accepted group of cross-session loops.
- Outputs (in OUT besides the usual ones, whose indices stay the new sequence's own):
  poses_corrected*.txt in the map frame once linked, poses_map_session.txt (the map's
  trajectory, as the cross-session loops corrected it), poses_merged.txt (map then new session, map frame), loops_cross_session.csv
  (query = new frame, match = map index) and a "multisession" block in summary.json.
- `--save-map OUT_MAP` writes the merged map: both sessions' places and poses in the map
  frame, each session's dataset as a source. An unlinked session (no accepted group) has
  no pose in the map frame: its places are left out and the map is saved as it was.
"""

from __future__ import annotations

import dataclasses
import logging
from pathlib import Path

import numpy as np

from loopclosure.types import LoopResult
from odometry.camera_change import (
    camera_change,
    lidar_to_rig,
    map_fundamental,
    map_pixels,
    same_camera,
    warp_image,
)
from slam.backend.sessions import SessionGraph
from slam.datasets.base import Frame, Sequence
from slam.loop_table import LoopRow, sigmas_of, write_loops_csv
from slam.maps.session import SessionMap, load_session_map, save_session_map, source_of
from slam.odometry_sources import make_odometry_source
from slam.outputs import loop_status
from slam.pipeline import LoopEvent, Pipeline, PipelineResult
from slam.trajectory import write_kitti_poses

log = logging.getLogger(__name__)


def open_map(folder: str | Path) -> SessionMap:
    """A session map to run against, its datasets checked now (a missing one is named)."""
    session = load_session_map(folder)
    session.check_sources()
    if session.detector.database is None:
        raise ValueError(f"{folder}: the map holds no places")
    return session


class SessionPipeline(Pipeline):
    """A `Pipeline` whose detector and graph keys start after the map's frames; match frames
    below the offset are read from the map's datasets."""

    def __init__(self, session: SessionMap, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.session = session
        self.index_offset = len(session.poses)

    def match_frame(self, key: int):
        if key >= self.index_offset:
            return super().match_frame(key)
        frame, source = self.session.frame(key)
        return frame, self.session.dataset(source).calibration

    def in_match_camera(self, query: Frame, loop: LoopResult, calib) -> tuple[Frame, LoopResult]:
        """A query of this session against a map frame of another camera: its left image,
        keypoints and F as the map camera at the same pose sees them (odometry.camera_change;
        the loop pose triangulates in the map frame's stereo pair and solves PnP in its
        pixels); its scan in the map rig's LiDAR frame, or none when a rig has no LiDAR
        extrinsics. Its right image is not used by the loop pose and is dropped."""
        own = self.sequence.calibration
        if calib is own or same_camera(own.K, calib.K, own.image_size, calib.image_size):
            return query, loop
        H = camera_change(own.K, calib.K)
        size = calib.image_size or own.image_size or query.left.shape[::-1]
        lidar = None
        if query.lidar is not None and own.T_cam_lidar is not None \
                and calib.T_cam_lidar is not None:
            lidar = lidar_to_rig(query.lidar, own.T_cam_lidar, calib.T_cam_lidar)
        query = dataclasses.replace(query, left=warp_image(query.left, H, size), right=None,
                                    lidar=lidar)
        loop = dataclasses.replace(
            loop, query_keypoints=map_pixels(H, loop.query_keypoints).astype(np.float32),
            F=map_fundamental(loop.F, H))
        return query, loop


def check_session_camera(session: SessionMap, sequence: Sequence) -> None:
    """A new session needs images (its loops to the map are found by the detector). Another
    camera than the map's is fine: cross-session loop poses map the query into the map
    camera's pixels (SessionPipeline.in_match_camera)."""
    if not sequence.has_camera:
        raise ValueError(f"{sequence.name}: --map needs images (loop detection)")
    cal = sequence.calibration
    for k, src in enumerate(session.sources):
        if not same_camera(src.K, cal.K, src.image_size, cal.image_size):
            log.info("the new session's camera (K %s, size %s) is not the one of the map's "
                     "source %d (K %s, size %s): cross-session loop poses map its images into "
                     "the map camera's pixels", np.round(cal.K, 3).tolist(), cal.image_size, k,
                     np.round(src.K, 3).tolist(), src.image_size)


def build_session_pipeline(sequence: Sequence, config, session: SessionMap
                           ) -> SessionPipeline:
    """The pipeline of a new session on `session` (the map's detector, a SessionGraph with
    the config's `sessions` section)."""
    if not config.run.detect_loops:
        raise ValueError("--map needs loop detection on (run.detect_loops): the sessions are "
                         "linked by the loops between them")
    check_session_camera(session, sequence)
    offset = len(session.poses)
    detector = session.detector
    if detector.config != config.detector:
        log.warning("--map: the detector keeps the map's own settings (detector section of "
                    "%s/detector/manifest.json); the config's detector section is not used",
                    session.folder)
    detector.image_provider = lambda i: (session.frame(i)[0].left if i < offset
                                         else sequence[i - offset].left)
    detector.new_session()
    odometry = make_odometry_source(config.run.odometry, sequence, config.odometry_config())
    graph = SessionGraph(session.poses, config.graph, config.sessions, session.edges)
    return SessionPipeline(session, sequence, odometry, detector, graph,
                           loop_pose_config=config.loop_pose, max_frames=config.run.max_frames,
                           progress=config.run.progress, overlap=config.run.overlap)


def _local_detection(r: LoopResult, offset: int) -> LoopResult:
    """A detector result in the new sequence's own indices; a map match is not one of its
    loops (it is listed in loops_cross_session.csv)."""
    cross = r.match_index is not None and r.match_index < offset
    return dataclasses.replace(
        r, query_index=r.query_index - offset,
        match_index=None if r.match_index is None or cross else r.match_index - offset,
        accepted=r.accepted and not cross,
        reason=f"cross-session match: map frame {r.match_index}" if cross else r.reason,
        candidates=[dataclasses.replace(c, index=c.index - offset) for c in r.candidates
                    if c.index >= offset],
        deferred=[i - offset for i in r.deferred if i >= offset])


def split_result(result: PipelineResult, offset: int, map_frame_poses: np.ndarray | None
                 ) -> tuple[PipelineResult, list[LoopEvent]]:
    """(the run's result in the new sequence's indices and, once linked, the map frame;
    the cross-session loop events: query = new frame, match = map index)."""
    own, cross = [], []
    for e in result.loops:
        if e.match_index < offset:
            cross.append(dataclasses.replace(e, query_index=e.query_index - offset))
        else:
            own.append(dataclasses.replace(e, query_index=e.query_index - offset,
                                           match_index=e.match_index - offset))
    local = dataclasses.replace(
        result, loops=own,
        detector_results=[_local_detection(r, offset) for r in result.detector_results],
        corrected_poses=result.corrected_poses if map_frame_poses is None else map_frame_poses)
    return local, cross


def cross_loop_rows(events: list[LoopEvent], timestamps: np.ndarray) -> list[LoopRow]:
    """loops_cross_session.csv rows (the loops.csv schema; match = map index)."""
    return [LoopRow(query=e.query_index, match=e.match_index,
                    query_time_s=float(timestamps[e.query_index]), similarity=e.similarity,
                    inliers=e.n_inliers, detector_accepted=True, graph_accepted=e.accepted,
                    graph_status=loop_status(e), reason=e.reason, method=e.method,
                    T_match_query=e.T_match_query, sigmas=sigmas_of(e.covariance))
            for e in events]


def finish_session(result: PipelineResult, pipeline: SessionPipeline, out: str | Path
                   ) -> tuple[PipelineResult, dict]:
    """Map-frame result, the extra session files in `out`, and the summary's block."""
    graph: SessionGraph = pipeline.graph
    offset, session = pipeline.index_offset, pipeline.session
    in_map = graph.map_frame_poses()
    map_poses = graph.map_poses_estimate()
    local, cross = split_result(result, offset, in_map)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    write_kitti_poses(out / "poses_map_session.txt", map_poses)
    if in_map is not None:
        write_kitti_poses(out / "poses_merged.txt", np.concatenate([map_poses, in_map]))
    write_loops_csv(out / "loops_cross_session.csv", cross_loop_rows(cross, local.timestamps))
    records = graph.cross_loops()
    T = graph.T_map_session()
    block = {"map": str(session.folder), "map_frames": offset, "linked": graph.linked,
             "cross_loops_detected": len(cross),
             "cross_loops_offered": len(records),
             "cross_loops_accepted": sum(r.status == "accepted" for r in records),
             "cross_loops_rejected": sum(r.status == "rejected" for r in records),
             "min_group": graph.cross.min_group, "map_poses": graph.cross.map,
             "T_map_session": None if T is None else np.asarray(T).tolist(),
             "poses_frame": "map" if in_map is not None else "session (not linked)"}
    if not graph.linked:
        log.warning("no group of %d consistent cross-session loops: the new session is not "
                    "placed in the map frame (its poses are in its own frame)",
                    graph.cross.min_group)
    return local, {"multisession": block}


def save_merged_map(folder: str | Path, pipeline: SessionPipeline, local: PipelineResult,
                    kind: str, path: str | Path, sequence: str,
                    options: dict | None = None) -> bool:
    """Write the merged map (module doc); returns whether the new session is in it.
    `options`: the new session's loader options (recorded with its source)."""
    session, graph = pipeline.session, pipeline.graph
    offset, n = pipeline.index_offset, len(local.corrected_poses)
    detector = pipeline.detector
    if not graph.linked:
        log.warning("--save-map %s: the new session is not linked to the map; its places "
                    "are left out and the map is saved as it was", folder)
        for i in range(offset, offset + n):
            if detector.database is not None and i in detector.database:
                detector.remove(i)
        save_session_map(folder, detector, session.poses, graph.map_edges,
                         sources=session.sources)
        return False
    new = source_of(kind, path, sequence, offset, n, pipeline.sequence.calibration, options)
    poses = np.concatenate([graph.map_poses_estimate(), local.corrected_poses])
    save_session_map(folder, detector, poses, graph.edges(), sources=[*session.sources, new])
    return True
