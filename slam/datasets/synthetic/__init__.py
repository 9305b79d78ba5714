"""Synthetic revisit world: a procedural town driven at 10 Hz with exact ground truth.

`make_sequence(...)` returns a lazily rendered `SyntheticSequence` (rectified stereo grey
images, 64-beam LiDAR scans, GT poses, GT loop matrix); `write_kitti_layout` stores it in the
KITTI odometry layout. See `trajectory.py` for the route policy and `render.py` for the exact
ray casting. Importing this package registers the "synthetic" dataset kind.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from slam.datasets.base import Calibration, DatasetError, Frame, Sequence
from slam.datasets.factory import register_loader
from slam.datasets.loop_truth import loops_from_poses
from slam.datasets.synthetic import render
from slam.datasets.synthetic.textures import load_photos
from slam.datasets.synthetic.trajectory import (
    PHASE_CIRCUIT,
    DriveParams,
    plan_drive,
    shift_revisit,
)
from slam.datasets.synthetic.world import build_world

KITTI_FX_PER_PX = 718.856 / 1241.0  # KITTI 00 focal length per pixel of image width
LIDAR_BEHIND_CAMERA_M = 0.27  # KITTI: the Velodyne sits ~0.27 m behind camera 0


class SyntheticConfig(BaseModel):
    """Synthetic town, route and sensors (KITTI-like defaults)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    n_frames: int = Field(600, ge=2)
    seed: int = 0
    width: int = Field(640, ge=64)
    height: int = Field(192, ge=32)
    fx: float | None = Field(None, gt=0, description="default: KITTI's 718.856 px per 1241 px")
    baseline_m: float = Field(0.54, gt=0)
    camera_height_m: float = Field(1.65, gt=0.3)
    fps: float = Field(10.0, gt=0)
    speed_mps: float = Field(9.0, gt=1.0, le=20.0)
    revisit_after_s: float = Field(41.0, gt=5.0, description="minimum duration of one lap")
    same_fraction: float = Field(0.65, ge=0.0, le=1.0,
                                 description="share of post-lap frames driven the same way")
    lidar: bool = True
    lidar_height_m: float = Field(1.73, gt=0.3)
    lidar_beams: int = Field(64, ge=1)
    lidar_elevation_deg: tuple[float, float] = (2.0, -24.8)
    lidar_azimuth_steps: int = Field(1800, ge=16)
    lidar_max_range_m: float = Field(80.0, gt=1.0)
    lidar_noise_m: float = Field(0.0, ge=0.0, description="Gaussian range noise (0: exact)")
    loop_max_distance_m: float = Field(6.0, gt=0)
    loop_max_angle_deg: float = Field(40.0, gt=0, le=180)
    loop_min_gap_s: float = Field(40.0, gt=0, description="FILD++ non-search window psi")
    vignetting: float = Field(0.15, ge=0.0, lt=1.0)
    noise_sigma: float = Field(1.0, ge=0.0, description="image noise, grey levels")
    photo_dir: Path | None = None
    revisit_yaw_deg: float = Field(
        0.0, ge=-60.0, le=60.0, description="camera yaw added to every frame after the first "
        "lap (the cameras turned on the rig, left positive): revisits seen at that angle, "
        "for detector studies; cameras only, so it needs lidar off")
    revisit_shift_m: float = Field(
        0.0, ge=-1.0, le=5.0, description="the same-direction revisit driven this far to the "
        "left of the first lap's lane (a lane change after the lap, and back before the "
        "U-turn): revisits seen from another lane; the whole vehicle moves, LiDAR too")

    @model_validator(mode="after")
    def _check(self) -> SyntheticConfig:
        if self.loop_min_gap_s >= self.revisit_after_s:
            raise ValueError(f"loop_min_gap_s ({self.loop_min_gap_s}) must be below "
                             f"revisit_after_s ({self.revisit_after_s}) or no revisit counts")
        if self.revisit_yaw_deg and self.lidar:
            raise ValueError("revisit_yaw_deg turns the cameras only: set lidar off")
        return self

    @property
    def focal(self) -> float:
        return self.fx if self.fx is not None else KITTI_FX_PER_PX * self.width


def camera_pose_map(xy: np.ndarray, yaw: float, height: float) -> np.ndarray:
    """T_map_cam of a level camera (x right, y down, z forward) heading `yaw` in the map."""
    c, s = np.cos(yaw), np.sin(yaw)
    T = np.eye(4)
    T[:3, 0] = (s, -c, 0.0)
    T[:3, 1] = (0.0, 0.0, -1.0)
    T[:3, 2] = (c, s, 0.0)
    T[:3, 3] = (xy[0], xy[1], height)
    return T


class SyntheticSequence(Sequence):
    """Lazily rendered synthetic drive; `gt_poses` camera-to-world (world = first camera),
    `loop_matrix` (N, N) uint8 [later, earlier], `phases` per frame (trajectory.PHASE_*)."""

    def __init__(self, config: SyntheticConfig):
        self.config = config
        self.name = f"synthetic-s{config.seed}"
        self.fps = config.fps
        params = DriveParams(speed_mps=config.speed_mps, fps=config.fps)
        self.drive = plan_drive(np.random.default_rng([config.seed, 0]), config.n_frames,
                                config.revisit_after_s, config.same_fraction, params)
        self.drive = shift_revisit(self.drive, config.revisit_shift_m, config.fps)
        self._photos = load_photos(config.photo_dir)
        self._world = None
        f = config.focal
        K = np.array([[f, 0.0, config.width / 2.0], [0.0, f, config.height / 2.0],
                      [0.0, 0.0, 1.0]])
        T_cam_lidar = np.eye(4)
        T_cam_lidar[:3, :3] = [[0, -1, 0], [0, 0, -1], [1, 0, 0]]
        T_cam_lidar[:3, 3] = (0.0, config.camera_height_m - config.lidar_height_m,
                              -LIDAR_BEHIND_CAMERA_M)
        self.calibration = Calibration(K=K, baseline_m=config.baseline_m,
                                       T_cam_lidar=T_cam_lidar if config.lidar else None,
                                       image_size=(config.width, config.height))
        turned = np.where(self.drive.phase != PHASE_CIRCUIT, np.radians(config.revisit_yaw_deg),
                          0.0)
        self._camera_yaw = np.asarray(self.drive.yaw, np.float64) + turned
        self._T_map_cam = np.stack([camera_pose_map(p, y, config.camera_height_m)
                                    for p, y in zip(self.drive.xy, self._camera_yaw,
                                                    strict=True)])
        self._gt = np.linalg.inv(self._T_map_cam[0]) @ self._T_map_cam
        self.loop_matrix = loops_from_poses(
            self._gt, config.loop_max_distance_m, config.loop_max_angle_deg,
            max(round(config.loop_min_gap_s * config.fps), 1))

    @property
    def world(self):
        """The town (built on first use: poses and loops need no rendering)."""
        if self._world is None:
            self._world = build_world(np.random.default_rng([self.config.seed, 1]),
                                      self.drive.rectangle, self._photos)
        return self._world

    def __len__(self) -> int:
        return self.config.n_frames

    @property
    def gt_poses(self) -> np.ndarray:
        return self._gt.copy()

    @property
    def timestamps_invented(self) -> bool:
        """False: the world is sampled at exactly `fps`, so index / fps are its true times."""
        return False

    @property
    def phases(self) -> np.ndarray:
        return self.drive.phase.copy()

    @property
    def T_map_world(self) -> np.ndarray:
        """Map frame (x east, y north, z up; the renderer's) from the world (first camera)."""
        return self._T_map_cam[0].copy()

    def camera_yaw(self, index: int) -> float:
        """Heading of the cameras in the map: the drive's, plus `revisit_yaw_deg` after the
        first lap."""
        return float(self._camera_yaw[index])

    def _cameras(self, index: int) -> list[tuple[np.ndarray, float]]:
        xy, yaw = self.drive.xy[index], self.camera_yaw(index)
        right = np.array([np.sin(yaw), -np.cos(yaw)])
        return [(xy, yaw), (xy + self.config.baseline_m * right, yaw)]

    def render_views(self, index: int) -> tuple[list[np.ndarray], list[np.ndarray]]:
        """Noise-free float images and depth maps (Z, inf = sky) of the left/right cameras."""
        index = self._check_index(index)
        images, depths = [], []
        for xy, yaw in self._cameras(index):
            img, depth = render.render_camera(self.world, xy, yaw, self.config.camera_height_m,
                                              self.calibration.K, self.calibration.image_size)
            images.append(img)
            depths.append(depth)
        return images, depths

    def lidar_origin_map(self, index: int) -> tuple[np.ndarray, float]:
        xy, yaw = self.drive.xy[index], float(self.drive.yaw[index])
        fwd = np.array([np.cos(yaw), np.sin(yaw)])
        return xy - LIDAR_BEHIND_CAMERA_M * fwd, yaw

    def render_scan(self, index: int) -> np.ndarray:
        """(N, 4) float32 x y z intensity in the LiDAR frame (x forward, y left, z up)."""
        index = self._check_index(index)
        c = self.config
        xy, yaw = self.lidar_origin_map(index)
        elev = np.linspace(c.lidar_elevation_deg[0], c.lidar_elevation_deg[1], c.lidar_beams)
        pts = render.render_lidar(self.world, xy, yaw, c.lidar_height_m, elev,
                                  c.lidar_azimuth_steps, c.lidar_max_range_m)
        if c.lidar_noise_m > 0:
            rng = np.random.default_rng([c.seed, index, 7])
            r = np.linalg.norm(pts[:, :3], axis=1, keepdims=True)
            pts[:, :3] *= 1.0 + rng.normal(0, c.lidar_noise_m, (len(pts), 1)) / r
        return pts

    def _photometric(self, img: np.ndarray, index: int, cam: int) -> np.ndarray:
        c = self.config
        h, w = img.shape
        if c.vignetting > 0:
            yy, xx = np.mgrid[0:h, 0:w]
            r2 = ((xx - w / 2) ** 2 + (yy - h / 2) ** 2) / ((w / 2) ** 2 + (h / 2) ** 2)
            img = img * (1.0 - c.vignetting * r2).astype(np.float32)
        if c.noise_sigma > 0:
            rng = np.random.default_rng([c.seed, index, cam])
            img = img + rng.normal(0.0, c.noise_sigma, img.shape).astype(np.float32)
        return np.clip(np.rint(img), 0, 255).astype(np.uint8)

    def __getitem__(self, index: int) -> Frame:
        index = self._check_index(index)
        images, _ = self.render_views(index)
        left, right = (self._photometric(im, index, k) for k, im in enumerate(images))
        return Frame(index=index, timestamp=index / self.fps, left=left, right=right,
                     lidar=self.render_scan(index) if self.config.lidar else None,
                     gt_pose=self._gt[index].copy(), source={"synthetic": self.name})


def make_sequence(n_frames: int = 600, seed: int = 0, width: int = 640, height: int = 192,
                  lidar: bool = True, photo_dir: str | Path | None = None,
                  **options) -> SyntheticSequence:
    """A synthetic drive; further `SyntheticConfig` fields as keyword options."""
    config = SyntheticConfig(n_frames=n_frames, seed=seed, width=width, height=height,
                             lidar=lidar, photo_dir=photo_dir, **options)
    return SyntheticSequence(config)


def load_synthetic(path: str | Path, **options) -> SyntheticSequence:
    """`load_sequence("synthetic", path, **options)`: path "." for defaults, or a JSON/YAML
    file of `SyntheticConfig` fields; keyword options override its fields."""
    path = Path(path)
    fields: dict = {}
    if path != Path("."):
        if not path.is_file():
            raise DatasetError(path, "synthetic: expected '.' or a JSON/YAML config file")
        if path.suffix.lower() == ".json":
            fields = json.loads(path.read_text())
        elif path.suffix.lower() in (".yaml", ".yml"):
            import yaml

            fields = yaml.safe_load(path.read_text()) or {}
        else:
            raise DatasetError(path, "synthetic config must be .json, .yaml or .yml")
        if not isinstance(fields, dict):
            raise DatasetError(path, "synthetic config must be a mapping of fields")
    try:
        config = SyntheticConfig(**{**fields, **options})
    except ValueError as exc:
        raise DatasetError(path, f"bad synthetic config: {exc}") from None
    return SyntheticSequence(config)


register_loader("synthetic", load_synthetic)

from slam.datasets.synthetic.write import synth_command, write_kitti_layout

__all__ = [
    "SyntheticConfig",
    "SyntheticSequence",
    "load_synthetic",
    "make_sequence",
    "synth_command",
    "write_kitti_layout",
]
