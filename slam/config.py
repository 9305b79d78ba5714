"""One YAML config for a whole run, composing each stage's own config model.

Each stage keeps its parameters in its own package (`loopclosure.config.DetectorConfig`,
`odometry.config.StereoVOConfig`, ...); this model only gathers them so a run is described
by one file (`fildslam dump-config > run.yaml`, edit, `fildslam run ... --config run.yaml`).
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from loopclosure.config import DetectorConfig
from loopclosure.files import read_yaml_mapping
from odometry.config import MonoVOConfig, StereoVOConfig
from odometry.lidar import LidarOdometryConfig
from odometry.loop_config import LoopPoseConfig
from slam.backend.graph_types import GraphConfig
from slam.backend.sessions import CrossSessionConfig
from slam.backend.simulation import OdometrySimConfig
from slam.datasets.base import DatasetError
from slam.odometry_sources import OdometryKind, PosesOdometryConfig


class RunConfig(BaseModel):
    """What the pipeline runs: the odometry source, loop detection on/off, frame limit."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    odometry: OdometryKind = "stereo"
    detect_loops: bool = True
    max_frames: int | None = Field(None, ge=1)
    progress: bool = True
    overlap: bool = Field(
        True, description="front (odometry, detection) of frame k+1 in a worker thread "
        "while the back (loop pose, graph) of frame k finishes; results are identical")
    threads: int | None = Field(
        None, ge=1, description="thread budget of every library (torch, OpenVINO / ONNX "
        "Runtime, OpenCV, BLAS; slam/threads.py); None = all available cores, or half of them "
        "with overlap on")
    cnn_threads: int | None = Field(
        None, ge=1, description="threads of the OpenVINO / ONNX Runtime CNN (torch eager keeps "
        "`threads`); None = `threads` when that is set, else all available cores even with "
        "overlap on: the CNN is the pipeline's slowest stage (slam/threads.py)")


class MonoRunConfig(MonoVOConfig):
    """MonoVOConfig plus "auto": "gt_speed" when the sequence has ground-truth poses, else
    "free" (first step = 1 unit, scale carried by triangulation; slam/odometry_sources.py)."""

    scale_source: Literal["auto", "gt_speed", "external", "unit", "free"] = Field(
        "auto", description="auto: gt_speed with ground-truth poses, else free (no metric "
        "scale: the first step is 1 unit and later steps keep it); see odometry/mono.py")


class DatasetConfig(BaseModel):
    """Loader options of `fildslam run folder DIR` (the CLI's --fx ... --camera override
    them). Relative paths are tried as given, then next to the image folder."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    fx: float | None = Field(None, gt=0, description="focal length x, px (--fx)")
    fy: float | None = Field(None, gt=0, description="focal length y, px (--fy)")
    cx: float | None = Field(None, description="principal point x, px (--cx)")
    cy: float | None = Field(None, description="principal point y, px (--cy)")
    baseline_m: float | None = Field(None, gt=0, description="stereo baseline, m (--baseline)")
    right: Path | None = Field(None, description="right-image folder (--right)")
    poses: Path | None = Field(None, description="KITTI or TUM pose file (--poses)")
    fps: float | None = Field(None, gt=0, description="frame rate (--fps); default from the "
                              "timestamps, else 10")
    times: Path | None = Field(None, description="one timestamp (s) per image (--times)")
    camera: Path | None = Field(None, description="Kalibr / OpenCV / ORB-SLAM camera YAML "
                                "(--camera); slam/datasets/camera_yaml.py")

    def loader_options(self) -> dict:
        """The options that are set, as keyword arguments of the loader."""
        return {LOADER_NAMES.get(k, k): v for k, v in self.model_dump().items()
                if v is not None}


LOADER_NAMES = {"camera": "camera_file"}
"""DatasetConfig field -> `load_folder` keyword, where they differ."""


class SlamConfig(BaseModel):
    """The whole run: pipeline choices plus every stage's config (paper defaults)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    run: RunConfig = Field(default_factory=RunConfig)
    dataset: DatasetConfig = Field(default_factory=DatasetConfig)
    detector: DetectorConfig = Field(default_factory=DetectorConfig)
    stereo_vo: StereoVOConfig = Field(default_factory=StereoVOConfig)
    mono_vo: MonoRunConfig = Field(
        default_factory=MonoRunConfig,
        description="monocular VO; scale from the GT speed when there is ground truth, else "
        "free (see MonoRunConfig)")
    lidar: LidarOdometryConfig = Field(default_factory=LidarOdometryConfig)
    gt_noise: OdometrySimConfig = Field(default_factory=OdometrySimConfig)
    poses_odometry: PosesOdometryConfig = Field(
        default_factory=PosesOdometryConfig,
        description="run.odometry: poses, your own odometry's trajectory file")
    loop_pose: LoopPoseConfig = Field(default_factory=LoopPoseConfig)
    graph: GraphConfig = Field(default_factory=GraphConfig)
    sessions: CrossSessionConfig = Field(
        default_factory=CrossSessionConfig,
        description="run --map: cross-session loops and the map's poses (slam/backend/sessions.py)")

    def odometry_config(self):
        """The config model of the selected odometry source."""
        return {"stereo": self.stereo_vo, "mono": self.mono_vo, "lidar": self.lidar,
                "gt-noisy": self.gt_noise, "poses": self.poses_odometry}[self.run.odometry]

    @classmethod
    def from_yaml(cls, path: str | Path) -> SlamConfig:
        path = Path(path)
        try:
            data = read_yaml_mapping(path)
        except ValueError as exc:  # named the file; DatasetError as every bad input file
            raise DatasetError(path, str(exc).removeprefix(f"{path}: ")) from exc
        try:
            return cls.model_validate(data)
        except ValidationError as exc:
            raise DatasetError(path, f"invalid config:\n{exc}") from exc

    def to_yaml(self) -> str:
        return yaml.safe_dump(self.model_dump(mode="json"), sort_keys=False)
