"""Odometry sources for the pipeline: one `step(frame)` over a `Frame`, whatever the sensor.

The libraries in `odometry/` take arrays; these adapters pick the arrays a sensor needs out
of a `Frame`, so the pipeline never branches on the odometry kind.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any, Literal, Protocol

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from odometry.types import OdometryStep
from slam.backend.simulation import OdometrySimConfig, diag_covariance, simulate_odometry
from slam.datasets.base import DatasetError, Frame, Sequence

log = logging.getLogger(__name__)

OdometryKind = Literal["stereo", "mono", "lidar", "gt-noisy", "poses"]
#: a replayed LiDAR odometry may differ from the checkpointed steps by kiss-icp's own
#: run-to-run jitter (parallel reductions, about 1e-14 m), not more
LIDAR_REPLAY_TOLERANCE = 1e-9


class OdometrySource(Protocol):
    kind: str

    def step(self, frame: Frame) -> OdometryStep: ...

    def state_dict(self) -> dict[str, np.ndarray]:
        """Array-only state for a checkpoint (slam/maps/checkpoint.py)."""
        ...

    def load_state_dict(self, state: dict[str, np.ndarray]) -> None: ...


class _VOState:
    """state_dict / load_state_dict of a source whose state is its VO's (`self._vo`)."""

    _vo: Any

    def state_dict(self) -> dict[str, np.ndarray]:
        return self._vo.state_dict()

    def load_state_dict(self, state: dict[str, np.ndarray]) -> None:
        self._vo.load_state_dict(state)


class StereoSource(_VOState):
    kind = "stereo"

    def __init__(self, sequence: Sequence, config=None):
        from odometry.stereo import StereoOdometry

        calib = sequence.calibration
        if not sequence.has_camera:
            raise ValueError(f"{sequence.name}: stereo odometry needs images, and this sequence "
                             "has none (LiDAR only); use --odometry lidar")
        if calib.baseline_m is None:
            raise ValueError(f"{sequence.name}: stereo odometry needs a stereo baseline in the "
                             "calibration (folder: --baseline METRES or a --camera YAML with "
                             "the right camera), or use --odometry mono")
        if not sequence.has_right:
            raise ValueError(f"{sequence.name}: stereo odometry needs right images (folder: "
                             "--right DIR), or use --odometry mono")
        self._vo = StereoOdometry(calib.K, calib.baseline_m, config)

    def step(self, frame: Frame) -> OdometryStep:
        if frame.right is None:
            raise ValueError(f"frame {frame.index}: stereo odometry needs a right image")
        step = self._vo.step(frame.left, frame.right, frame.index)
        step.keypoints = self._vo.tracked_points
        step.rig_offset_px = self._vo.rig_offset  # what this frame's loop pose triangulates with
        return step


SCALE_DESCRIPTIONS = {
    "gt_speed": "gt_speed: each step's length is the ground-truth distance (metric)",
    "free": "free: no metric scale; the first step is 1 unit long and later steps keep that "
            "scale by triangulation (the trajectory is in arbitrary units, with slow scale drift)",
    "unit": "unit: every step is 1 unit long (no scale at all)",
}


class MonoSource(_VOState):
    """Monocular VO whose step length comes from `scale_source` (odometry/mono.py).

    "auto" (the run config's default) is "gt_speed" when the sequence has ground-truth poses,
    else "free" (no ground truth needed). `scale` describes the choice (summary.json's
    `odometry_scale`); every step's `reason` names its source too.
    """

    kind = "mono"

    def __init__(self, sequence: Sequence, config=None):
        from odometry.config import MonoVOConfig
        from odometry.mono import MonoOdometry

        if not sequence.has_camera:
            raise ValueError(f"{sequence.name}: mono odometry needs images, and this sequence "
                             "has none (LiDAR only); use --odometry lidar")
        data = {} if config is None else config.model_dump()
        source = data.get("scale_source", "auto")
        self._gt = sequence.gt_poses
        if source == "auto":
            source = "gt_speed" if self._gt is not None else "free"
            if source == "free":
                log.warning("%s: mono VO without ground-truth poses: %s", sequence.name,
                            SCALE_DESCRIPTIONS["free"])
        if source == "gt_speed" and self._gt is None:
            raise ValueError(f"{sequence.name}: mono VO with mono_vo.scale_source 'gt_speed' "
                             "needs ground-truth poses (folder: --poses FILE); set it to 'free' "
                             "(or 'auto') to run without them")
        if source == "external":
            raise ValueError("mono_vo.scale_source 'external' needs a scale from another "
                             "sensor, which the pipeline does not provide; use 'free', "
                             "'gt_speed' or 'auto'")
        self.config = MonoVOConfig.model_validate({**data, "scale_source": source})
        self.scale = SCALE_DESCRIPTIONS[source]
        self._vo = MonoOdometry(sequence.calibration.K, self.config)

    def step(self, frame: Frame) -> OdometryStep:
        scale = None
        if self.config.scale_source == "gt_speed" and frame.index > 0:
            gt = self._gt
            scale = float(np.linalg.norm(gt[frame.index, :3, 3] - gt[frame.index - 1, :3, 3]))
        step = self._vo.step(frame.left, frame.index, scale=scale)
        step.keypoints = self._vo.tracked_points
        return step


class LidarSource:
    kind = "lidar"

    def __init__(self, sequence: Sequence, config=None):
        if getattr(sequence, "lidar_files", ()) is None:  # a file layout without any scan
            raise ValueError(f"{sequence.name}: --odometry lidar needs LiDAR scans and the "
                             "dataset has none (KITTI: SEQ/velodyne/NNNNNN.bin)")
        self._sequence, self._config = sequence, config
        self._lo = self._fresh()
        self._n, self._last = 0, np.eye(4)

    def _fresh(self):
        from odometry.lidar import LidarOdometry

        return LidarOdometry(self._config, T_cam_lidar=self._sequence.calibration.T_cam_lidar)

    def state_dict(self) -> dict[str, np.ndarray]:
        """Frames stepped so far and the last step: kiss-icp keeps its voxel map and motion
        state in C++ objects that cannot be read back, so a resume replays the scans."""
        return {"replay_frames": np.array(self._n), "last_T": self._last.copy()}

    def load_state_dict(self, state: dict[str, np.ndarray]) -> None:
        """Rebuild kiss-icp's state by stepping through the first `replay_frames` scans again;
        ValueError when the replay does not reproduce the checkpointed last step."""
        n, last = int(state["replay_frames"]), np.asarray(state["last_T"], np.float64)
        self._lo, self._n, self._last = self._fresh(), 0, np.eye(4)
        for i in range(n):
            try:
                self.step(self._sequence[i])
            except ValueError:  # the frame failed the first time too (the pipeline logged it)
                self._n = i + 1
        if not np.allclose(self._last, last, rtol=0.0, atol=LIDAR_REPLAY_TOLERANCE):
            raise ValueError(f"LiDAR odometry replay of {n} frames does not reproduce the "
                             f"checkpoint (last step differs by "
                             f"{np.abs(self._last - last).max():.2e}); the scans changed?")

    def step(self, frame: Frame) -> OdometryStep:
        if frame.lidar is None:  # a missing scan (the loaders allow it): the empty-scan
            log.warning("frame %d: no LiDAR scan", frame.index)  # fallback, ok=False
        scan = np.zeros((0, 3)) if frame.lidar is None else frame.lidar
        out = self._lo.step(scan, frame.index)
        self._n, self._last = frame.index + 1, np.asarray(out.T_prev_curr, np.float64)
        return out


class GtNoisySource:
    """Ground-truth motion with seeded drift (slam.backend.simulation's noise model, known covariance)."""

    kind = "gt-noisy"

    def __init__(self, sequence: Sequence, config: OdometrySimConfig | None = None):
        if sequence.gt_poses is None:
            raise ValueError(f"{sequence.name}: the gt-noisy odometry source needs ground-truth poses")
        self.config = config or OdometrySimConfig()
        rng = np.random.default_rng(self.config.seed)
        self._steps, self._covariance = simulate_odometry(sequence.gt_poses, self.config, rng)

    def step(self, frame: Frame) -> OdometryStep:
        i = frame.index
        if i == 0:
            return OdometryStep(index=0, T_prev_curr=np.eye(4), covariance=self._covariance)
        return OdometryStep(index=i, T_prev_curr=self._steps[i - 1], covariance=self._covariance,
                            reason="gt-noisy")

    def state_dict(self) -> dict[str, np.ndarray]:
        """Stateless: every step was drawn up front from the seed."""
        return {}

    def load_state_dict(self, state: dict[str, np.ndarray]) -> None:
        if state:
            raise ValueError(f"gt-noisy odometry has no state, got {sorted(state)[:3]}")


class PosesOdometryConfig(BaseModel):
    """Your own odometry's trajectory as the odometry source (`run.odometry: poses`): the
    steps between its consecutive poses, each reported with these sigmas."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    path: Path | None = Field(None, description="KITTI or TUM pose file (--odometry-poses)")
    format: Literal["auto", "kitti", "tum"] = "auto"
    first_frame: int = Field(
        0, ge=0, description="KITTI rows: the sequence frame of the file's first pose (e.g. 1 "
        "for the S-PTAM estimate of KITTI 00 shipped with evo)")
    max_time_offset_s: float = Field(
        0.02, gt=0, description="TUM rows: a frame takes the pose within this of its time")
    rot_sigma_deg: float = Field(0.05, gt=0, description="reported sigma of a step, deg")
    trans_sigma_m: float = Field(0.01, gt=0, description="reported sigma of a step, m")
    missing_rot_sigma_deg: float = Field(
        3.0, gt=0, description="sigma of the guessed step of a frame with no pose, deg")
    missing_trans_sigma_m: float = Field(
        1.0, gt=0, description="sigma of the guessed step of a frame with no pose, m")


class PosesSource:
    """Steps from a trajectory file, frame by frame (KITTI rows by frame number from
    `first_frame`, TUM rows by timestamp). A frame with no pose (outside the file, or no TUM
    row near its time) gets the constant-velocity guess with the `missing_*` sigmas and
    `ok=False` (their count logged once); the next frame with a pose steps from that guess
    to the file's pose, so the chain keeps the file's trajectory after the gap."""

    kind = "poses"

    def __init__(self, sequence: Sequence, config: PosesOdometryConfig | None = None):
        self.config = cfg = config or PosesOdometryConfig()
        if cfg.path is None:
            raise ValueError("odometry 'poses' needs a pose file: --odometry-poses FILE (or "
                             "poses_odometry.path in the config)")
        path = Path(cfg.path)
        if not path.is_file():
            raise DatasetError(path, "odometry pose file not found")
        from slam.trajectory import read_poses

        stamps, poses = read_poses(path, cfg.format)
        n = len(sequence)
        self._poses: list[np.ndarray | None] = [None] * n
        if stamps is None:
            for r, pose in enumerate(poses[: max(n - cfg.first_frame, 0)]):
                self._poses[cfg.first_frame + r] = pose
        else:
            self._by_time(path, sequence, stamps, poses)
        if not any(p is not None for p in self._poses):
            hint = ("" if stamps is None else
                    f" (its times {stamps[0]:.3f}-{stamps[-1]:.3f} s, the frames' "
                    f"{float(sequence.timestamps[0]):.3f}-{float(sequence.timestamps[-1]):.3f}"
                    " s: one clock?)")
            raise DatasetError(path, f"no pose for any of the {n} frames of {sequence.name}"
                               + hint)
        self.path = path
        missing = [i for i, p in enumerate(self._poses) if p is None]
        if missing:
            log.warning("%s: %d of %d frames have no pose (the first: %s); each gets a "
                        "constant-velocity guess", path, len(missing), n, missing[:5])
        self._covariance = diag_covariance(np.radians(cfg.rot_sigma_deg), cfg.trans_sigma_m)
        self._missing_covariance = diag_covariance(np.radians(cfg.missing_rot_sigma_deg),
                                                   cfg.missing_trans_sigma_m)
        self._reset()

    def _by_time(self, path: Path, sequence: Sequence, stamps, poses) -> None:
        from slam.trajectory import associate_by_time

        frames, rows = associate_by_time(np.asarray(sequence.timestamps, np.float64), stamps,
                                         self.config.max_time_offset_s)
        for f, r in zip(frames, rows, strict=True):
            self._poses[int(f)] = poses[int(r)]

    def _reset(self) -> None:
        self._file_pose = np.full((4, 4), np.nan)  # the file's pose of the last posed frame
        self._since = np.eye(4)  # guessed motion since that frame
        self._last_step = np.eye(4)

    def step(self, frame: Frame) -> OdometryStep:
        i = frame.index
        pose = self._poses[i] if 0 <= i < len(self._poses) else None
        anchored = np.isfinite(self._file_pose).all()
        if pose is not None and (i == 0 or anchored):
            T = np.eye(4) if i == 0 else np.linalg.inv(self._file_pose @ self._since) @ pose
            self._file_pose, self._since = pose, np.eye(4)
            if i:
                self._last_step = T
            return OdometryStep(index=i, T_prev_curr=T, covariance=self._covariance,
                                reason="poses")
        guess = np.eye(4) if i == 0 else self._last_step
        if pose is not None:  # the file starts here: anchor on this frame, guess its step
            self._file_pose, self._since = pose, np.eye(4)
            reason = (f"{self.path}: first pose at frame {i}; the step from frame {i - 1} is "
                      "guessed")
        else:
            self._since = self._since @ guess
            reason = f"{self.path}: no pose for frame {i}; constant-velocity guess"
        log.debug("odometry %s", reason)  # counted once at the start
        return OdometryStep(index=i, T_prev_curr=guess, covariance=self._missing_covariance,
                            ok=False, reason=reason)

    def state_dict(self) -> dict[str, np.ndarray]:
        return {"file_pose": self._file_pose.copy(), "since": self._since.copy(),
                "last_step": self._last_step.copy()}

    def load_state_dict(self, state: dict[str, np.ndarray]) -> None:
        missing = {"file_pose", "since", "last_step"} - set(state)
        if missing:
            raise ValueError(f"poses odometry state lacks {sorted(missing)}")
        self._file_pose = np.asarray(state["file_pose"], np.float64).copy()
        self._since = np.asarray(state["since"], np.float64).copy()
        self._last_step = np.asarray(state["last_step"], np.float64).copy()


def make_odometry_source(kind: OdometryKind, sequence: Sequence, config=None) -> OdometrySource:
    """The odometry source named `kind`, configured by its stage config."""
    sources = {"stereo": StereoSource, "mono": MonoSource, "lidar": LidarSource,
               "gt-noisy": GtNoisySource, "poses": PosesSource}
    if kind not in sources:
        raise ValueError(f"unknown odometry source {kind!r}; choose one of {sorted(sources)}")
    return sources[kind](sequence, config)
