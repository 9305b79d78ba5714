"""The online pipeline: frame -> odometry -> loop detector -> loop pose -> pose graph.

One `Pipeline.run()` processes a sequence frame by frame, exactly as a robot would: every
stage sees only the past, iSAM2 is updated once per frame with that frame's new factors,
and each stage's output is a plain dataclass recorded in the result.

Three stages, which `overlap=True` runs in three threads joined by bounded queues, so that
on two cores the costly CNN local pass of frame k overlaps the odometry and global pass of
frame k+1 and the loop pose and graph of frame k-1:
1. sense: frame load, odometry step, the CNN global pass;
2. detect: the CNN local pass, search, matching, RANSAC (`LoopDetector.process_global`);
3. back: loop pose and graph, in the caller's thread.
Each stage keeps its own order and no stage reads another's state, so the results are the
same as sequential (the heavy work of OpenCV, torch, OpenVINO and BLAS releases the GIL).
A loop gets its metric pose only when the graph wants it (`PoseGraph.wants_loop`). Frame i's
detector/graph key is i + `index_offset`, `match_frame(key)` a match's frame and camera.

Checkpoints: `run(state, checkpoint_every, on_checkpoint)` runs the frames in pieces that
end at the multiples of `checkpoint_every`; the worker threads end with each piece, so at
its end every stage has finished the same frame and `on_checkpoint` sees a consistent
state (`RunState` plus the stages' own), which slam/maps/checkpoint.py saves and restores.
"""

from __future__ import annotations

import itertools
import logging
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from loopclosure.types import LoopResult
from odometry.loop_config import LoopPoseConfig
from odometry.loop_pose import estimate_loop_pose
from odometry.types import LoopPose, OdometryStep
from slam.backend.graph import PoseGraph
from slam.backend.graph_types import LoopDecision
from slam.datasets.base import Frame, Sequence
from slam.odometry_sources import OdometrySource

log = logging.getLogger(__name__)

STAGES = ("odometry", "detector", "loop_pose", "graph", "total")


@dataclass
class FrameRecord:
    """What happened at one frame, for callbacks, timing and the loop list."""

    index: int
    odometry: OdometryStep
    frame: Frame | None = None
    loop: LoopResult | None = None
    loop_pose: LoopPose | None = None
    decision: LoopDecision | None = None
    timings_ms: dict[str, float] = field(default_factory=dict)


@dataclass
class LoopEvent:
    """One detector loop and what the later stages made of it."""

    query_index: int
    match_index: int
    n_inliers: int
    similarity: float
    pose_ok: bool
    accepted: bool
    reason: str
    method: str = ""
    T_match_query: np.ndarray | None = None
    covariance: np.ndarray | None = None
    skipped: bool = False


@dataclass
class PipelineResult:
    """Odometry-only and corrected trajectories (N, 4, 4), the loops and per-frame timings."""

    sequence_name: str
    odometry_poses: np.ndarray
    corrected_poses: np.ndarray
    gt_poses: np.ndarray | None
    timestamps: np.ndarray
    loops: list[LoopEvent]
    detector_results: list[LoopResult]
    timings_ms: dict[str, np.ndarray]
    failed_odometry_frames: list[int]

    @property
    def accepted_loops(self) -> list[LoopEvent]:
        return [lp for lp in self.loops if lp.accepted]

    @property
    def rejected_loops(self) -> list[LoopEvent]:
        return [lp for lp in self.loops if not lp.accepted and not lp.skipped]

    @property
    def skipped_loops(self) -> list[LoopEvent]:
        """Detected loops whose pose was not computed: the graph already tied the places."""
        return [lp for lp in self.loops if lp.skipped]


@dataclass
class GraphLoopInput:
    """A loop the graph was given at run position `position` (what `PoseGraph.add_loop`
    received), so a checkpoint can replay the graph's inputs."""

    position: int
    query_index: int
    match_index: int
    T_match_query: np.ndarray
    covariance: np.ndarray
    source: str


@dataclass
class RunState:
    """What `Pipeline.run` has accumulated after its first `done` frames: per-frame records
    and timings for the outputs, and every input the pose graph received (its odometry and
    loop measurements, one `update` per frame), which a checkpoint replays into a fresh
    graph (slam/maps/checkpoint.py)."""

    done: int
    odometry_poses: np.ndarray  # (n, 4, 4), chained odometry
    timestamps: np.ndarray
    timings_ms: dict[str, np.ndarray]
    loops: list[LoopEvent]
    detections: list[LoopResult]
    failed: list[int]
    frame_index: np.ndarray  # (n,) frame index of each run position (the graph keys)
    step_T: np.ndarray  # (n, 4, 4) odometry step given to the graph
    step_cov: np.ndarray  # (n, 6, 6) its covariance
    graph_loops: list[GraphLoopInput] = field(default_factory=list)

    @classmethod
    def empty(cls, n: int) -> RunState:
        return cls(done=0, odometry_poses=np.empty((n, 4, 4)), timestamps=np.empty(n),
                   timings_ms={s: np.zeros(n) for s in STAGES}, loops=[], detections=[],
                   failed=[], frame_index=np.zeros(n, np.int64), step_T=np.empty((n, 4, 4)),
                   step_cov=np.empty((n, 6, 6)))

    def add(self, frame: Frame, record: FrameRecord) -> None:
        """Append one frame's record (the frame after the last one added)."""
        i, step = self.done, record.odometry
        self.timestamps[i] = frame.timestamp
        self.odometry_poses[i] = self.odometry_poses[i - 1] @ step.T_prev_curr if i else np.eye(4)
        self.frame_index[i] = frame.index
        self.step_T[i], self.step_cov[i] = step.T_prev_curr, step.covariance
        if not step.ok:
            self.failed.append(i)
        if record.loop is not None:
            self.detections.append(record.loop)
            if record.loop.accepted:
                self.loops.append(_loop_event(record))
        lp = record.loop_pose
        if lp is not None and lp.ok:
            self.graph_loops.append(GraphLoopInput(i, lp.query_index, lp.match_index,
                                                   lp.T_match_query, lp.covariance, lp.method))
        for stage, ms in record.timings_ms.items():
            self.timings_ms[stage][i] = ms
        self.done = i + 1


FrameCallback = Callable[[FrameRecord], None]


class PipelineObserver(Protocol):
    """Sees every frame's record as it is done and the result at the end (e.g. a viewer)."""

    def on_frame(self, record: FrameRecord) -> None: ...

    def on_finish(self, result: PipelineResult) -> None: ...


class Pipeline:
    """Runs odometry, the FILD++ detector, the loop pose and the iSAM2 graph over a sequence.

    detector may be None (odometry-only run). Loops whose metric pose cannot be computed are
    recorded with the loop-pose stage's reason and never reach the graph.
    """

    def __init__(self, sequence: Sequence, odometry: OdometrySource, detector, graph: PoseGraph,
                 loop_pose_config: LoopPoseConfig | None = None, max_frames: int | None = None,
                 progress: bool = False, callbacks: list[FrameCallback] | None = None,
                 overlap: bool = False):
        self.sequence = sequence
        self.odometry = odometry
        self.detector = detector
        self.graph = graph
        self.loop_pose_config = loop_pose_config or LoopPoseConfig()
        n = len(sequence)
        self.n_frames = n if max_frames is None else min(n, max_frames)
        self.progress = progress
        self.callbacks = list(callbacks or [])
        self.overlap = overlap
        self.index_offset = 0

    def match_frame(self, key: int):
        """(Frame, Calibration) of the frame with detector/graph key `key`."""
        return self.sequence[key - self.index_offset], self.sequence.calibration

    def run(self, state: RunState | None = None, checkpoint_every: int | None = None,
            on_checkpoint: Callable[[RunState], None] | None = None) -> PipelineResult:
        """Process the frames after `state.done` (all of them without a state). Every
        `checkpoint_every` frames the overlapped stages are drained (no stage is ahead of
        the others) and `on_checkpoint(state)` is called: the place to save a checkpoint."""
        n = self.n_frames
        state = state if state is not None else RunState.empty(n)
        if state.done > n:
            raise ValueError(f"the run state is at frame {state.done}, past the last frame {n}")
        bar = _progress_bar(n, self.sequence.name, state.done) if self.progress else None
        last = time.perf_counter()
        for a, b in _segments(state.done, n, checkpoint_every):
            for front in self._fronts(a, b):
                record = self._back(*front)
                now = time.perf_counter()
                record.timings_ms["total"] = 1e3 * (now - last)  # wall time per frame
                last = now
                state.add(front[0], record)
                for callback in self.callbacks:
                    callback(record)
                if bar is not None:
                    bar.update(1)
                    bar.set_postfix(loops=sum(lp.accepted for lp in state.loops),
                                    refresh=False)
            if on_checkpoint is not None and b < n:
                on_checkpoint(state)  # every stage has finished frame b - 1, none is ahead
                last = time.perf_counter()  # the checkpoint is not a frame's time
        if bar is not None:
            bar.close()
        corrected = self.graph.poses()  # its final flush may still decide held loops
        self._reconcile(state.loops)
        return PipelineResult(
            sequence_name=self.sequence.name,
            odometry_poses=state.odometry_poses[:n],
            corrected_poses=corrected,
            gt_poses=None if self.sequence.gt_poses is None else self.sequence.gt_poses[:n],
            timestamps=state.timestamps[:n],
            loops=state.loops,
            detector_results=state.detections,
            timings_ms={k: v[:n] for k, v in state.timings_ms.items()},
            failed_odometry_frames=state.failed,
        )

    def _fronts(self, start: int, stop_at: int):
        """Stages 1 and 2 of frames start..stop_at-1, in order: inline, or each in a worker
        thread at most two frames ahead of the next stage (the threads end with the range)."""
        if not self.overlap:
            for i in range(start, stop_at):
                yield self._detect(self._sense(i))
            return
        stop = threading.Event()
        sensed: queue.Queue = queue.Queue(maxsize=2)
        detected: queue.Queue = queue.Queue(maxsize=2)

        def stage(source, work, sink) -> None:
            try:
                for item in source():
                    if stop.is_set():
                        return
                    sink.put(("ok", work(item)))
            except BaseException as exc:  # noqa: BLE001 (handed to the consumer, which raises it)
                sink.put(("error", exc))
                return
            sink.put(("done", None))

        def drain(q: queue.Queue):
            while True:
                try:  # polled: after a stop the producer may never send "done" (the clean-up
                    kind, item = q.get(timeout=0.05)  # below empties the queues)
                except queue.Empty:
                    if stop.is_set():
                        return
                    continue
                if kind == "done":
                    return
                if kind == "error":
                    raise item
                yield item

        workers = [
            threading.Thread(target=stage, args=(lambda: range(start, stop_at), self._sense,
                                                 sensed), name="fildslam-sense", daemon=True),
            threading.Thread(target=stage, args=(lambda: drain(sensed), self._detect, detected),
                             name="fildslam-detect", daemon=True),
        ]
        for w in workers:
            w.start()
        try:
            yield from drain(detected)
        finally:
            stop.set()
            for w in workers:  # unblock workers waiting on a full queue
                while w.is_alive():
                    for q in (sensed, detected):
                        try:
                            q.get_nowait()
                        except queue.Empty:
                            pass
                    w.join(timeout=0.05)

    def _sense(self, i: int):
        """Stage 1: frame load, odometry step, the CNN global pass of frame i."""
        t0 = time.perf_counter()
        frame = self.sequence[i]
        step = self.odometry.step(frame)
        if not step.ok:
            log.warning("frame %d: odometry failed (%s); using its fallback", frame.index, step.reason)
        t1 = time.perf_counter()
        global_desc = None
        if self.detector is not None:
            global_desc = self.detector.extractor.extract_global(frame.left)
        t2 = time.perf_counter()
        return frame, step, global_desc, {"odometry": 1e3 * (t1 - t0), "global": 1e3 * (t2 - t1)}

    def _detect(self, sensed) -> tuple[Frame, OdometryStep, LoopResult | None, dict[str, float]]:
        """Stage 2: the rest of loop detection (local pass, search, verification)."""
        frame, step, global_desc, timings = sensed
        loop = None
        if self.detector is not None:
            loop = self.detector.process_global(global_desc, frame.left,
                                                frame.index + self.index_offset,
                                                global_ms=timings["global"])
        timings = {"odometry": timings["odometry"],
                   "detector": loop.timings_ms["total"] if loop is not None else 0.0}
        return frame, step, loop, timings

    def _back(self, frame: Frame, step: OdometryStep, loop: LoopResult | None,
              timings: dict[str, float]) -> FrameRecord:
        """Loop pose (for the loops the graph wants) and the graph update of one frame."""
        t2 = time.perf_counter()
        self.graph.add_odometry(frame.index + self.index_offset, step.T_prev_curr,
                                step.covariance)
        record = FrameRecord(index=frame.index, odometry=step, frame=frame, loop=loop)
        wanted = loop is not None and loop.accepted and self.graph.wants_loop(
            loop.query_index, int(loop.match_index))
        pose_s = 0.0
        if wanted:
            t_pose = time.perf_counter()
            record.loop_pose = self._loop_pose(frame, loop, step.rig_offset_px)
            pose_s = time.perf_counter() - t_pose
            if record.loop_pose.ok:
                lp = record.loop_pose
                record.decision = self.graph.add_loop(  # the defence's tests: graph time
                    lp.query_index, lp.match_index, lp.T_match_query, lp.covariance,
                    source=lp.method)
        self.graph.update()
        t4 = time.perf_counter()
        record.timings_ms = dict(timings, loop_pose=1e3 * pose_s,
                                 graph=1e3 * (t4 - t2 - pose_s))
        return record

    def _loop_pose(self, query: Frame, loop: LoopResult,
                   right_offset_px: np.ndarray | None = None) -> LoopPose:
        match, calib = self.match_frame(int(loop.match_index))
        # the VO's offset is this rig's: not for a match frame of another session's rig
        if calib is not self.sequence.calibration or not self.loop_pose_config.use_rig_offset:
            right_offset_px = None
        query, loop = self.in_match_camera(query, loop, calib)
        use_scans = query.lidar is not None and match.lidar is not None
        return estimate_loop_pose(
            loop.query_index, loop.match_index, loop.query_keypoints, loop.match_keypoints,
            calib.K, baseline_m=calib.baseline_m, match_left=match.left, match_right=match.right,
            query_left=query.left,
            query_scan=query.lidar if use_scans else None,
            match_scan=match.lidar if use_scans else None,
            T_cam_lidar=calib.T_cam_lidar, F=loop.F, config=self.loop_pose_config,
            right_offset_px=right_offset_px)

    def in_match_camera(self, query: Frame, loop: LoopResult, calib) -> tuple[Frame, LoopResult]:
        """The query frame and its loop in the pixels of the match frame's camera `calib`:
        unchanged here (one camera); a session pipeline maps another rig's query into the
        map camera (slam/maps/multisession.py)."""
        return query, loop

    def _reconcile(self, loops: list[LoopEvent]) -> None:
        """Loops the graph later removed (outlier defence) are marked rejected with its reason."""
        final = {(r.query_index, r.match_index): r for r in self.graph.loops()}
        for event in loops:
            rec = final.get((event.query_index, event.match_index))
            if rec is not None and event.pose_ok:
                event.accepted = rec.status == "accepted"
                event.reason = rec.reason


def _loop_event(record: FrameRecord) -> LoopEvent:
    loop, pose, decision = record.loop, record.loop_pose, record.decision
    assert loop is not None
    if pose is None:  # the graph already holds a loop between these places
        return LoopEvent(query_index=loop.query_index, match_index=int(loop.match_index),
                         n_inliers=loop.n_inliers, similarity=loop.similarity, pose_ok=False,
                         accepted=False, reason="skipped: redundant with an accepted loop",
                         skipped=True)
    accepted = bool(decision is not None and decision.accepted)
    if not pose.ok:
        reason = f"loop pose rejected: {pose.reason}"
    else:
        reason = decision.reason if decision is not None else ""
    return LoopEvent(query_index=loop.query_index, match_index=int(loop.match_index),
                     n_inliers=loop.n_inliers, similarity=loop.similarity, pose_ok=pose.ok,
                     accepted=accepted, reason=reason, method=pose.method,
                     T_match_query=pose.T_match_query if pose.ok else None,
                     covariance=pose.covariance if pose.ok else None)


def _segments(start: int, n: int, every: int | None) -> list[tuple[int, int]]:
    """[start, n) cut at the multiples of `every` (one piece when None)."""
    if every is None:
        return [(start, n)] if start < n else []
    if every < 1:
        raise ValueError(f"checkpoint_every must be >= 1, got {every}")
    cuts = [start, *range((start // every + 1) * every, n, every), n]
    return [(a, b) for a, b in itertools.pairwise(cuts) if a < b]


def _progress_bar(total: int, name: str, initial: int = 0):
    from tqdm import tqdm

    return tqdm(total=total, initial=initial, desc=name, unit="frame", dynamic_ncols=True)
