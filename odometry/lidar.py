"""LiDAR odometry: a thin adapter over kiss-icp (Vizzo et al., RA-L 2023).

kiss-icp registers each scan to its local voxel map and keeps the LiDAR-frame trajectory.
This adapter adds what the pose graph needs and kiss-icp does not give:
- input checks (shape, non-finite points, empty / too sparse scans) with logged, flagged
  steps and a constant-velocity fallback instead of a crash;
- the step expressed in the *camera* frame through the LiDAR-to-camera extrinsic
  (T_prev_curr_cam = T_cam_lidar @ T_prev_curr_lidar @ inv(T_cam_lidar));
- a covariance from the point-to-plane Gauss-Newton Hessian of the registered scan against
  the previous scan (see `icp_covariance`).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import numpy as np
import open3d as o3d
from kiss_icp.config import KISSConfig
from kiss_icp.kiss_icp import KissICP
from pydantic import BaseModel, ConfigDict, Field
from scipy.spatial import cKDTree

from odometry.geometry import adjoint
from odometry.types import OdometryStep

log = logging.getLogger(__name__)


class LidarOdometryConfig(BaseModel):
    """kiss-icp settings (its own defaults) plus the adapter's checks and covariance model.

    voxel_size None means max_range / 100, as kiss-icp's own pipeline does.
    initial_threshold is kiss-icp's first correspondence gate (m); the default 2 m also
    covers keyframe scans about 1 m apart (MulRan KAIST03 sample).
    """

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    max_range: float = Field(100.0, gt=0)
    min_range: float = Field(0.0, ge=0)
    deskew: bool = True
    voxel_size: float | None = Field(None, gt=0)
    max_points_per_voxel: int = Field(20, ge=1)
    initial_threshold: float = Field(2.0, gt=0)
    min_motion_th: float = Field(0.1, ge=0)
    # Steps 1..bootstrap_frames are registered scan-to-scan by point-to-plane ICP, not by
    # kiss-icp (see LidarOdometry._bootstrap); 0 leaves every step to kiss-icp.
    bootstrap_frames: int = Field(3, ge=0)
    max_num_iterations: int = Field(500, ge=1)
    convergence_criterion: float = Field(1e-4, gt=0)
    max_num_threads: int = Field(0, ge=0)  # 0: kiss-icp picks
    min_points: int = Field(100, ge=1)  # fewer valid points: no registration, fallback
    min_correspondences: int = Field(50, ge=6)  # fewer: the step is flagged not ok
    # Degenerate geometry (flagged not ok): translation std above degenerate_sigma_m, or
    # surface normals spanning a translation direction less than min_conditioning (see
    # ICPCovariance.conditioning; an open corridor scores < 1e-4, KAIST03 streets 1e-2 to
    # 1e-1, the synthetic town's facade-lined streets 1e-4 to 1e-2).
    degenerate_sigma_m: float = Field(0.5, gt=0)
    min_conditioning: float = Field(1e-4, ge=0)
    # Neighbouring LiDAR residuals are strongly correlated, so the independent-residual
    # Hessian is over-confident; its covariance is multiplied by this factor (variance).
    # Calibrated on KAIST03: predicted per-axis std ~1.5x the observed RMS step error.
    covariance_inflation: float = Field(16.0, gt=0)
    # Lower bound for the residual variance used in the covariance (m), and the per-axis
    # standard deviations of a failed (fallback) step (rad, m), also the covariance's prior.
    min_residual_sigma: float = Field(0.02, gt=0)
    fallback_sigma_rot: float = Field(0.1, gt=0)
    fallback_sigma_trans: float = Field(1.0, gt=0)

    def to_kiss(self) -> KISSConfig:
        """The equivalent kiss-icp config with voxel_size resolved."""
        cfg = KISSConfig()
        cfg.data.max_range = self.max_range
        cfg.data.min_range = self.min_range
        cfg.data.deskew = self.deskew
        cfg.mapping.voxel_size = self.voxel_size or self.max_range / 100.0
        cfg.mapping.max_points_per_voxel = self.max_points_per_voxel
        cfg.registration.max_num_iterations = self.max_num_iterations
        cfg.registration.convergence_criterion = self.convergence_criterion
        cfg.registration.max_num_threads = self.max_num_threads
        cfg.adaptive_threshold.initial_threshold = self.initial_threshold
        cfg.adaptive_threshold.min_motion_th = self.min_motion_th
        return cfg


def plane_normals(points: np.ndarray, tree: cKDTree, k: int,
                  max_flatness: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
    """Unit surface normals (N, 3) from the PCA of each point's k nearest neighbours.

    Also returns a mask of planar neighbourhoods (smallest eigenvalue below max_flatness
    times the middle one); corners and edges have no well-defined normal.
    """
    _, nn = tree.query(points, k=k)
    nb = tree.data[nn]  # (N, k, 3)
    c = nb - nb.mean(axis=1, keepdims=True)
    vals, vecs = np.linalg.eigh(np.einsum("nki,nkj->nij", c, c))
    return vecs[:, :, 0], vals[:, 0] < max_flatness * vals[:, 1]


@dataclass
class ICPCovariance:
    """`icp_covariance` result: 6x6 covariance (right perturbation, source frame, GTSAM
    order), inlier correspondences, their point-to-plane RMSE (m), and `conditioning`: the
    smallest over the largest eigenvalue of the translational information sum(n n^T)
    (near 0 when the surfaces leave a translation direction unconstrained)."""

    covariance: np.ndarray
    n_correspondences: int
    rmse: float
    conditioning: float

    @property
    def valid(self) -> bool:
        return bool(np.all(np.isfinite(self.covariance)))


def icp_covariance(
    source_curr: np.ndarray,
    target_prev: np.ndarray,
    T_prev_curr: np.ndarray,
    max_distance: float,
    min_sigma: float,
    inflation: float,
    k_normals: int = 10,
    prior_sigma: tuple[float, float] = (0.1, 1.0),
) -> ICPCovariance:
    """Covariance of a registered scan pair from its point-to-plane Gauss-Newton Hessian.

    Correspondences: nearest target point of each source point within max_distance after
    applying T_prev_curr, kept where the target's k_normals neighbours are planar and the
    point-to-plane residual r = n^T (T Exp(xi) p - q) is within 3 robust sigmas (1.4826 x
    median |r|). Jacobian n^T R [-[p]x, I] for a right perturbation xi. Covariance =
    inv(H / (inflation s^2) + prior), s^2 the inliers' mean squared residual (at least
    min_sigma^2), H = sum J^T J: it grows with misalignment, with few correspondences and
    along directions the geometry does not constrain (a corridor's axis), which a
    point-to-point Hessian would hide. The weak prior of prior_sigma (rad, m) per axis
    bounds it where the scans constrain nothing.
    """
    bad = ICPCovariance(np.full((6, 6), np.nan), 0, float("nan"), 0.0)
    R = T_prev_curr[:3, :3]
    moved = source_curr @ R.T + T_prev_curr[:3, 3]
    if len(target_prev) < k_normals or len(moved) < 6:
        return bad
    tree = cKDTree(target_prev)
    dist, idx = tree.query(moved, distance_upper_bound=max_distance)
    sel = np.flatnonzero(np.isfinite(dist))
    if len(sel) < 6:
        return bad
    normals, planar = plane_normals(target_prev[idx[sel]], tree, k_normals)
    sel, normals = sel[planar], normals[planar]
    if len(sel) < 6:  # no planar neighbourhoods (scattered points)
        return bad
    r = np.einsum("ni,ni->n", normals, moved[sel] - target_prev[idx[sel]])
    keep = np.abs(r) <= 3.0 * 1.4826 * np.median(np.abs(r)) + 1e-9
    sel, normals, r = sel[keep], normals[keep], r[keep]
    if len(sel) < 6:
        return bad
    rmse = float(np.sqrt(np.mean(r**2)))
    nR = normals @ R  # n^T R
    J = np.concatenate([np.cross(source_curr[sel], nR), nR], axis=1)  # n^T R [-[p]x, I]
    info = J.T @ J / (inflation * max(rmse, min_sigma) ** 2)
    info += np.diag([prior_sigma[0] ** -2] * 3 + [prior_sigma[1] ** -2] * 3)
    cov = np.linalg.inv(info)
    ev = np.linalg.eigvalsh(normals.T @ normals)
    return ICPCovariance(0.5 * (cov + cov.T), len(sel), rmse, float(ev[0] / max(ev[-1], 1e-12)))


@dataclass
class ScanAlignment:
    """Result of `align_scans`: T_target_source, its covariance (source frame) and quality."""

    T: np.ndarray
    covariance: np.ndarray
    fitness: float
    inlier_rmse: float
    n_correspondences: int


def align_scans(source: np.ndarray, target: np.ndarray, T_init: np.ndarray, *, voxel: float,
                max_distance: float, iterations: int = 50,
                inflation: float = 4.0) -> ScanAlignment:
    """Point-to-plane ICP (open3d) of a source scan onto a target scan from T_init.

    Scans: (N, >=3) points, non-finite rows dropped, voxel-downsampled. fitness is the
    fraction of source points with a target point within max_distance; the covariance is
    `icp_covariance` at the result (right perturbation, source frame, GTSAM order).
    """
    src, tgt = (_cloud(s, name, voxel) for s, name in ((source, "source scan"),
                                                       (target, "target scan")))
    if len(src.points) < 6 or len(tgt.points) < 6:
        raise ValueError(f"align_scans: too few finite points ({len(src.points)} source, "
                         f"{len(tgt.points)} target after voxelisation)")
    tgt.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=3 * voxel, max_nn=30))
    reg = o3d.pipelines.registration.registration_icp(
        src, tgt, max_distance, np.asarray(T_init, dtype=np.float64),
        o3d.pipelines.registration.TransformationEstimationPointToPlane(),
        o3d.pipelines.registration.ICPConvergenceCriteria(max_iteration=iterations))
    T = np.array(reg.transformation)
    ic = icp_covariance(np.asarray(src.points), np.asarray(tgt.points), T, max_distance, 0.02,
                        inflation)
    return ScanAlignment(T, ic.covariance, float(reg.fitness), float(reg.inlier_rmse),
                         ic.n_correspondences)


def voxel_centroids(xyz: np.ndarray, voxel: float) -> np.ndarray:
    """(M, 3) centroids of the points in each occupied cell of a `voxel`-metre grid, cells in
    lexicographic (x, y, z) order: np.unique(cells, axis=0)'s, through one packed int64 key
    per point (21 bits per axis) where the cells span less than 2**21 per axis: a 1-D sort,
    several times faster than the row-wise unique (docs/RESULTS.md, "Demo")."""
    if len(xyz) == 0:
        return np.zeros((0, 3))
    cells = np.floor(xyz / voxel).astype(np.int64)
    cells -= cells.min(axis=0)
    if (cells.max(axis=0) < 2**21).all():
        key = (cells[:, 0] << 42) | (cells[:, 1] << 21) | cells[:, 2]
        _, inv, cnt = np.unique(key, return_inverse=True, return_counts=True)
    else:
        _, inv, cnt = np.unique(cells, axis=0, return_inverse=True, return_counts=True)
    inv = inv.ravel()
    return np.stack([np.bincount(inv, xyz[:, k]) / cnt for k in range(3)], axis=1)


def _cloud(scan: np.ndarray, name: str, voxel: float) -> o3d.geometry.PointCloud:
    arr = np.asarray(scan)
    if arr.ndim != 2 or arr.shape[1] < 3:
        raise ValueError(f"{name}: expected an (N, >=3) point array, got shape {arr.shape}")
    xyz = arr[:, :3].astype(np.float64)
    xyz = xyz[np.isfinite(xyz).all(1)]
    return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz)).voxel_down_sample(voxel)


def check_scan(points: np.ndarray, index: int) -> np.ndarray:
    """Validate a scan's shape and return its xyz columns as float64 (N, 3)."""
    arr = np.asarray(points)
    if arr.ndim != 2 or arr.shape[1] not in (3, 4):
        raise ValueError(f"LiDAR scan {index}: expected an (N, 3) or (N, 4) array, "
                         f"got shape {arr.shape}")
    if not np.issubdtype(arr.dtype, np.number):
        raise ValueError(f"LiDAR scan {index}: expected a numeric array, got dtype {arr.dtype}")
    return arr[:, :3].astype(np.float64)


class LidarOdometry:
    """Scan-to-map odometry, steps reported in the camera frame (identity extrinsic if None)."""

    def __init__(self, config: LidarOdometryConfig | None = None,
                 T_cam_lidar: np.ndarray | None = None):
        self.config = config or LidarOdometryConfig()
        X = np.eye(4) if T_cam_lidar is None else np.asarray(T_cam_lidar, dtype=np.float64)
        if X.shape != (4, 4) or not np.all(np.isfinite(X)):
            raise ValueError(f"T_cam_lidar: expected a finite 4x4 matrix, got {X.shape}")
        self.T_cam_lidar = X
        self._X_inv = np.linalg.inv(X)
        self._ad = adjoint(X)
        self._kiss = KissICP(self.config.to_kiss())
        self._lidar_poses: list[np.ndarray] = []
        self._prev_scan: np.ndarray | None = None
        self._prev_frame: np.ndarray | None = None
        self._scan_pose = np.eye(4)  # kiss-icp pose of _prev_scan / _prev_frame (a dropped
        # scan's fallback moves last_pose on, not them)

    @property
    def poses(self) -> np.ndarray:
        """(N, 4, 4) camera-frame trajectory T_w_c, world = first camera frame."""
        if not self._lidar_poses:
            return np.zeros((0, 4, 4))
        P = np.stack(self._lidar_poses)
        return self.T_cam_lidar @ P @ self._X_inv

    @property
    def lidar_poses(self) -> np.ndarray:
        """(N, 4, 4) kiss-icp's LiDAR-frame trajectory, world = first LiDAR frame."""
        return np.stack(self._lidar_poses) if self._lidar_poses else np.zeros((0, 4, 4))

    def to_camera(self, T_lidar: np.ndarray) -> np.ndarray:
        """A LiDAR-frame relative transform expressed in the camera frame."""
        return self.T_cam_lidar @ T_lidar @ self._X_inv

    def step(self, points: np.ndarray, index: int,
             timestamps: np.ndarray | None = None) -> OdometryStep:
        """Register one scan; returns T_prev_curr in the camera frame (identity first).

        timestamps: optional per-point times in [0, 1] for kiss-icp's deskewing.
        """
        t0 = time.perf_counter()
        xyz = check_scan(points, index)
        stamps = np.zeros(0) if timestamps is None else np.asarray(timestamps, np.float64).ravel()
        if stamps.size and stamps.size != len(xyz):
            raise ValueError(f"LiDAR scan {index}: {stamps.size} timestamps for {len(xyz)} points")
        reasons: list[str] = []
        n_input = len(xyz)
        finite = np.all(np.isfinite(xyz), axis=1)
        if stamps.size:
            finite &= np.isfinite(stamps)
        if not finite.all():
            n_bad = int((~finite).sum())
            log.warning("LiDAR scan %d: dropped %d non-finite points of %d", index, n_bad,
                        len(xyz))
            reasons.append(f"dropped {n_bad} non-finite points")
            xyz = xyz[finite]
            stamps = stamps[finite] if stamps.size else stamps
        if len(xyz) < self.config.min_points:
            what = "empty scan" if n_input == 0 else f"only {len(xyz)} valid points"
            log.warning("LiDAR scan %d: %s (< %d), constant-velocity fallback", index, what,
                        self.config.min_points)
            return self._fallback(index, "; ".join([*reasons, what]), t0)

        first = not self._lidar_poses
        prev_pose = self._kiss.last_pose.copy()
        frame, source, bootstrapped = self._register(xyz, stamps, index)
        if bootstrapped:
            reasons.append("bootstrap step (point-to-plane, scan to scan)")
        t_reg = time.perf_counter()
        pose = self._kiss.last_pose.copy()
        self._lidar_poses.append(pose)
        # Covariance target: the scan at map resolution (kiss-icp's voxel_size / 2 grid).
        prev_scan, self._prev_scan = self._prev_scan, np.asarray(self._kiss.voxelize(frame)[1])
        scan_pose, self._scan_pose = self._scan_pose, pose
        self._prev_frame = frame
        timings = {"register": 1e3 * (t_reg - t0)}
        if first or prev_scan is None:
            reasons.append("first frame")
            return OdometryStep(index, np.eye(4), np.eye(6) * 1e-12, True, "; ".join(reasons),
                                n_features=len(source), timings_ms=timings)
        T_l = np.linalg.inv(prev_pose) @ pose
        gate = 3.0 * self._kiss.adaptive_threshold.get_threshold()
        c = self.config
        ic = icp_covariance(np.asarray(source), prev_scan, np.linalg.inv(scan_pose) @ pose,
                            gate, c.min_residual_sigma,
                            c.covariance_inflation,
                            prior_sigma=(c.fallback_sigma_rot, c.fallback_sigma_trans))
        n_corr = ic.n_correspondences
        ok = n_corr >= c.min_correspondences and ic.valid
        if ok:
            cov = self._ad @ ic.covariance @ self._ad.T
            worst = float(np.sqrt(np.linalg.eigvalsh(ic.covariance[3:, 3:]).max()))
            if worst > c.degenerate_sigma_m or ic.conditioning < c.min_conditioning:
                ok = False
                reasons.append(f"degenerate scan geometry: translation std {worst:.2f} m, "
                               f"surface-normal conditioning {ic.conditioning:.1e}")
                log.warning("LiDAR scan %d: %s", index, reasons[-1])
        else:
            reasons.append(f"only {n_corr} ICP correspondences")
            log.warning("LiDAR scan %d: only %d correspondences, step flagged", index, n_corr)
            cov = self._fallback_covariance()
        t1 = time.perf_counter()
        timings.update(covariance=1e3 * (t1 - t_reg), total=1e3 * (t1 - t0))
        return OdometryStep(index, self.to_camera(T_l), cov, ok, "; ".join(reasons),
                            n_features=len(source), n_inliers=n_corr, timings_ms=timings)

    def _register(self, xyz: np.ndarray, stamps: np.ndarray,
                  index: int) -> tuple[np.ndarray, np.ndarray, bool]:
        """Register one scan (kiss-icp, or the bootstrap for the first steps); returns the
        deskewed scan, the points used for registration and whether it was a bootstrap step."""
        n_registered = len(self._lidar_poses)
        if self._prev_frame is not None and 1 <= n_registered <= self.config.bootstrap_frames:
            try:
                return (*self._bootstrap(xyz, stamps), True)
            except ValueError as err:  # too few points after voxelisation: let kiss-icp try
                log.warning("LiDAR scan %d: bootstrap registration failed (%s)", index, err)
        return (*self._kiss.register_frame(xyz, stamps), False)

    def _bootstrap(self, xyz: np.ndarray, stamps: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """First steps: point-to-plane ICP against the previous scan, then the scan enters
        kiss-icp's map at that pose and kiss-icp's motion model takes the step as its velocity.

        Why: kiss-icp starts at zero velocity against a one-scan map, and point-to-point ICP
        against a single scan aliases on the ground's scan rings (on flat ground the rings of
        consecutive scans nearly coincide), pulling the estimate toward zero motion: 0.13 to
        0.45 m for 0.9 m steps in the synthetic town. Point-to-plane residuals on the ground
        constrain only height, roll and pitch, so the ground cannot pull the step back.
        """
        kiss = self._kiss
        frame = kiss.preprocessor.preprocess(xyz, stamps, kiss.last_delta)
        source, frame_downsample = kiss.voxelize(frame)
        voxel = 0.5 * kiss.config.mapping.voxel_size
        guess = kiss.last_pose @ kiss.last_delta
        # against the previous scan from the pose it was taken at (after a dropped scan,
        # last_pose is a guess one step further on)
        fit = align_scans(frame, self._prev_frame, np.linalg.inv(self._scan_pose) @ guess,
                          voxel=voxel, max_distance=self.config.initial_threshold)
        new_pose = self._scan_pose @ fit.T
        # kiss-icp's own update step (KissICP.register_frame) with the bootstrap pose.
        kiss.adaptive_threshold.update_model_deviation(np.linalg.inv(guess) @ new_pose)
        kiss.local_map.update(frame_downsample, new_pose)
        kiss.last_delta = np.linalg.inv(kiss.last_pose) @ new_pose
        kiss.last_pose = new_pose
        return frame, source

    def _fallback(self, index: int, reason: str, t0: float) -> OdometryStep:
        """No registration: predict with the last motion and keep kiss-icp's state in step."""
        if not self._lidar_poses:
            # Nothing to extrapolate from: this frame becomes the origin.
            self._lidar_poses.append(np.eye(4))
            return OdometryStep(index, np.eye(4), self._fallback_covariance(), False, reason,
                                timings_ms={"total": 1e3 * (time.perf_counter() - t0)})
        delta = self._kiss.last_delta.copy()
        self._kiss.last_pose = self._kiss.last_pose @ delta
        self._lidar_poses.append(self._kiss.last_pose.copy())
        return OdometryStep(index, self.to_camera(delta), self._fallback_covariance(), False,
                            reason, timings_ms={"total": 1e3 * (time.perf_counter() - t0)})

    def _fallback_covariance(self) -> np.ndarray:
        c = self.config
        return np.diag([c.fallback_sigma_rot**2] * 3 + [c.fallback_sigma_trans**2] * 3)
