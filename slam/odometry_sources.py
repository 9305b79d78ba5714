"""Odometry sources for the pipeline: one `step(frame)` over a `Frame`, whatever the sensor.

The libraries in `odometry/` take arrays; these adapters pick the arrays a sensor needs out
of a `Frame`, so the pipeline never branches on the odometry kind.
"""

from __future__ import annotations

import logging
from typing import Any, Literal, Protocol

import numpy as np

from odometry.types import OdometryStep
from slam.backend.simulation import OdometrySimConfig, simulate_odometry
from slam.datasets.base import Frame, Sequence

log = logging.getLogger(__name__)

OdometryKind = Literal["stereo", "mono", "lidar", "gt-noisy"]
LIDAR_NO_CHECKPOINT = (
    "LiDAR odometry cannot be checkpointed: kiss-icp keeps its voxel map, adaptive threshold "
    "and motion state inside its C++ objects, which cannot be read back exactly (a rebuilt "
    "map iterates its voxels in another order), so a resumed run would not match the "
    "uninterrupted one; run LiDAR odometry without --checkpoint-every / --resume")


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
        from odometry.lidar import LidarOdometry

        self._lo = LidarOdometry(config, T_cam_lidar=sequence.calibration.T_cam_lidar)

    def state_dict(self) -> dict[str, np.ndarray]:
        raise ValueError(LIDAR_NO_CHECKPOINT)

    def load_state_dict(self, state: dict[str, np.ndarray]) -> None:
        raise ValueError(LIDAR_NO_CHECKPOINT)

    def step(self, frame: Frame) -> OdometryStep:
        if frame.lidar is None:
            raise ValueError(f"frame {frame.index}: LiDAR odometry needs a scan")
        return self._lo.step(frame.lidar, frame.index)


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


def make_odometry_source(kind: OdometryKind, sequence: Sequence, config=None) -> OdometrySource:
    """The odometry source named `kind`, configured by its stage config."""
    sources = {"stereo": StereoSource, "mono": MonoSource, "lidar": LidarSource,
               "gt-noisy": GtNoisySource}
    if kind not in sources:
        raise ValueError(f"unknown odometry source {kind!r}; choose one of {sorted(sources)}")
    return sources[kind](sequence, config)
