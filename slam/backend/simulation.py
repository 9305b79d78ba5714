"""Drifting odometry and true/wrong loop measurements from a ground-truth trajectory.

Back-end studies (the KITTI drift sweep, its tests, the `gt-noisy` odometry source) need an
odometry stream whose error looks like a real VO's and a loop stream with a known share of
wrong loops, all reproducible from a seed:

- odometry (`OdometrySimConfig`): each ground-truth step with its translation scaled by
  (1 + scale_error), a constant heading bias (about the camera y axis, down in KITTI) and
  white Gaussian noise in the Pose3 tangent (rx, ry, rz, tx, ty, tz). The covariance handed
  to the back end is the white noise only, times `reported_cov_scale`: the bias is not
  modelled, as a real VO does not model its own bias.
- true loops (`LoopSimConfig`): one per labelled query frame (its closest labelled match
  within `max_loop_distance_m`), every `loop_every`-th query, measured as the ground-truth
  relative pose perturbed by loop noise of the reported covariance.
- wrong loops, `wrong_fraction` of all loops, of one `wrong_kind`:
  "random": random frame pairs far apart in truth, given a true loop's (plausible) pose;
  "aliasing": a true query matched to an earlier place 10-50 m from its real match with a
  similar heading, measured with the true loop's small relative pose;
  "burst": `burst_length` consecutive labelled query frames matched to a look-alike street
  15-60 m from their real matches: the place where the query segment would be if it were
  rigidly moved onto another stretch of the earlier trajectory, so the burst's loops are
  mutually consistent (they all agree on one wrong hypothesis);
  "pose": true pairs whose metric pose failed, as on real KITTI pairs
  (benchmarks/loop_pose_real.py): half collapse to T about I (the translation lost, the
  rotation kept, as when same-cell pairs and aliased corners agree), half are off by
  `pose_error` (1 deg and 1 m, as from far points only). Each replaces its true loop.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field
from scipy.spatial import cKDTree

from odometry.geometry import se3_exp

WrongKind = Literal["random", "aliasing", "burst", "pose"]


class OdometrySimConfig(BaseModel):
    """Drift of the simulated odometry (defaults: a libviso2-class stereo VO)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    seed: int = 0
    rot_sigma: float = Field(8e-4, gt=0, description="per-step white rotation noise, rad")
    trans_sigma: float = Field(0.01, gt=0, description="per-step white translation noise, m")
    scale_error: float = Field(0.015, gt=-1, lt=1, description="translation scale error")
    heading_bias_deg: float = Field(0.01, description="constant heading bias per step, deg")
    reported_cov_scale: float = Field(
        1.0, gt=0, description="reported covariance = white-noise covariance x this")


class LoopSimConfig(BaseModel):
    """Noise and outliers of the simulated loop measurements."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    seed: int = 0
    loop_every: int = Field(1, ge=1, description="keep every k-th labelled query frame")
    max_loop_distance_m: float = Field(10.0, gt=0, description="drop labelled pairs farther")
    rot_sigma: float = Field(0.005, gt=0, description="loop rotation noise, rad")
    trans_sigma: float = Field(0.05, gt=0, description="loop translation noise, m")
    reported_cov_scale: float = Field(
        1.0, gt=0, description="reported loop covariance = noise covariance x this (< 1: "
        "over-confident, as real loop poses are: docs/RESULTS.md)")
    wrong_fraction: float = Field(0.0, ge=0, lt=1, description="share of wrong loops")
    wrong_kind: WrongKind = "random"
    random_min_distance_m: float = Field(50.0, gt=0, description="true distance, random kind")
    min_gap_frames: int = Field(100, ge=1, description="frames between a wrong pair's ends")
    aliasing_distance_m: tuple[float, float] = (10.0, 50.0)
    burst_length: int = Field(20, ge=2)
    burst_distance_m: tuple[float, float] = (15.0, 60.0)
    max_heading_deg: float = Field(30.0, gt=0, description="look-alike places face the same way")
    pose_error: tuple[float, float] = Field(
        (1.0, 1.0), description="pose kind: rotation (deg) and translation (m) error")


class SimConfig(BaseModel):
    """A simulated back-end input: drifting odometry plus true and wrong loops."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    odometry: OdometrySimConfig = Field(default_factory=OdometrySimConfig)
    loops: LoopSimConfig = Field(default_factory=LoopSimConfig)


@dataclass
class SimLoop:
    """One loop measurement: T_match_query with its covariance; `true` marks real loops."""

    query: int
    match: int
    T_match_query: np.ndarray
    covariance: np.ndarray
    true: bool
    kind: str = "true"


@dataclass
class SimRun:
    """A synthetic run: steps[k] = T_prev_curr from frame k to k+1 (k = 0..N-2)."""

    gt: np.ndarray
    steps: np.ndarray
    odo_covariance: np.ndarray
    loops: list[SimLoop]

    @property
    def dead_reckoning(self) -> np.ndarray:
        return compose_steps(self.steps)

    def loops_at(self) -> dict[int, list[SimLoop]]:
        """Loops grouped by the frame at which they arrive (their query frame)."""
        out: dict[int, list[SimLoop]] = {}
        for loop in self.loops:
            out.setdefault(loop.query, []).append(loop)
        return out


def compose_steps(steps: np.ndarray, T0: np.ndarray | None = None) -> np.ndarray:
    """Chain relative steps into absolute poses (N+1, 4, 4), starting at T0 (identity)."""
    poses = np.empty((len(steps) + 1, 4, 4))
    poses[0] = np.eye(4) if T0 is None else T0
    for k, step in enumerate(steps):
        poses[k + 1] = poses[k] @ step
    return poses


def relative_steps(poses: np.ndarray) -> np.ndarray:
    """T_prev_curr = inv(T_w_prev) @ T_w_curr for consecutive poses, shape (N-1, 4, 4)."""
    return np.linalg.inv(poses[:-1]) @ poses[1:]


def diag_covariance(rot_sigma: float, trans_sigma: float) -> np.ndarray:
    return np.diag([rot_sigma**2] * 3 + [trans_sigma**2] * 3)


def simulate_odometry(
    gt: np.ndarray, cfg: OdometrySimConfig, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """Scaled, heading-biased, noisy steps and the covariance reported with them."""
    steps = relative_steps(gt).copy()
    steps[:, :3, 3] *= 1.0 + cfg.scale_error
    sig = np.array([cfg.rot_sigma] * 3 + [cfg.trans_sigma] * 3)
    noise = rng.standard_normal((len(steps), 6)) * sig
    noise[:, 1] += np.radians(cfg.heading_bias_deg)
    reported = cfg.reported_cov_scale * diag_covariance(cfg.rot_sigma, cfg.trans_sigma)
    return steps @ se3_exp(noise), reported


# ----- loops --------------------------------------------------------------------------------
def select_true_pairs(
    loop_matrix: np.ndarray, gt: np.ndarray, every: int, max_distance_m: float
) -> list[tuple[int, int]]:
    """One (query, match) per labelled query frame: the closest match, every k-th query."""
    matrix = np.asarray(loop_matrix)
    if matrix.ndim != 2 or matrix.shape[0] != matrix.shape[1] or matrix.shape[0] != len(gt):
        raise ValueError(
            f"loop matrix shape {matrix.shape} does not match {len(gt)} ground-truth poses"
        )
    queries = np.flatnonzero(matrix.any(axis=1))
    pairs = []
    for q in queries[::every]:
        js = np.flatnonzero(matrix[q, :q])
        if js.size == 0:
            continue
        d = np.linalg.norm(gt[js, :3, 3] - gt[q, :3, 3], axis=1)
        if d.min() <= max_distance_m:
            pairs.append((int(q), int(js[np.argmin(d)])))
    return pairs


def _noisy(Z: np.ndarray, cfg: LoopSimConfig, rng: np.random.Generator) -> np.ndarray:
    sig = np.array([cfg.rot_sigma] * 3 + [cfg.trans_sigma] * 3)
    return Z @ se3_exp(rng.standard_normal(6) * sig)


def _facing(gt: np.ndarray, a: np.ndarray | int, b: int | np.ndarray, max_deg: float):
    """Whether the cameras at frames a look within max_deg of the camera at frame b (or of
    the pose b, when b is a 4x4 matrix)."""
    zb = b[:3, 2] if isinstance(b, np.ndarray) and b.shape == (4, 4) else gt[b, :3, 2]
    return gt[a, :3, 2] @ zb >= np.cos(np.radians(max_deg))


def random_wrong(gt, true_loops, n, cfg, rng) -> list[SimLoop]:
    """n random pairs at least `random_min_distance_m` apart, with a true loop's pose."""
    out: list[SimLoop] = []
    for _ in range(1000 * max(n, 1)):
        if len(out) == n:
            break
        q = int(rng.integers(cfg.min_gap_frames, len(gt)))
        m = int(rng.integers(0, q - cfg.min_gap_frames + 1))
        if np.linalg.norm(gt[q, :3, 3] - gt[m, :3, 3]) >= cfg.random_min_distance_m:
            template = true_loops[int(rng.integers(len(true_loops)))].T_match_query
            out.append(SimLoop(q, m, template.copy(), true_loops[0].covariance, False, "random"))
    if len(out) < n:
        raise ValueError(f"could only place {len(out)} of {n} random wrong loops")
    return out


def aliasing_wrong(gt, true_loops, n, cfg, rng) -> list[SimLoop]:
    """n true queries matched to a similar-looking earlier place 10-50 m from the real match,
    measured with the true loop's small relative pose (so the pose itself looks plausible)."""
    lo, hi = cfg.aliasing_distance_m
    out: list[SimLoop] = []
    for k in rng.permutation(len(true_loops)):
        if len(out) == n:
            break
        loop = true_loops[k]
        earlier = np.arange(max(loop.query - cfg.min_gap_frames + 1, 0))
        d = np.linalg.norm(gt[earlier, :3, 3] - gt[loop.match, :3, 3], axis=1)
        ok = earlier[(d >= lo) & (d <= hi) & _facing(gt, earlier, loop.match,
                                                     cfg.max_heading_deg)]
        if ok.size == 0:
            continue
        m = int(rng.choice(ok))
        Z = _noisy(np.linalg.inv(gt[loop.match]) @ gt[loop.query], cfg, rng)
        out.append(SimLoop(loop.query, m, Z, loop.covariance, False, "aliasing"))
    if len(out) < n:
        raise ValueError(f"could only place {len(out)} of {n} aliasing wrong loops")
    return out


def _burst_at(gt, tree, segment, cfg, rng) -> list[tuple[int, int, np.ndarray]] | None:
    """A burst on `segment` (list of (query, true match)): the segment rigidly moved by the
    transform that takes its first true match onto a look-alike earlier frame 15-60 m away;
    each query is matched to the earlier frame nearest its moved true match (within 4 m,
    same heading), or None when the moved street has no trajectory along it."""
    lo, hi = cfg.burst_distance_m
    q0, m0 = segment[0]
    last = q0 - cfg.min_gap_frames
    if last <= 0:
        return None
    cand = np.arange(last)
    d = np.linalg.norm(gt[cand, :3, 3] - gt[m0, :3, 3], axis=1)
    cand = cand[(d >= lo) & (d <= hi) & _facing(gt, cand, m0, cfg.max_heading_deg)]
    for c in rng.permutation(cand)[:50]:
        T_off = gt[c] @ np.linalg.inv(gt[m0])
        burst = []
        for q, m in segment:
            Y = T_off @ gt[m]
            dist, idx = tree.query(Y[:3, 3], k=8)
            idx = [int(i) for i, dd in zip(idx, dist, strict=True)
                   if i < last and dd <= 4.0 and _facing(gt, int(i), Y, cfg.max_heading_deg)
                   and np.linalg.norm(gt[i, :3, 3] - gt[m, :3, 3]) >= 0.8 * lo]
            if not idx:
                break
            burst.append((q, idx[0], np.linalg.inv(gt[idx[0]]) @ T_off @ gt[q]))
        if len(burst) == len(segment):
            return burst
    return None


def burst_wrong(gt, true_loops, n, cfg, rng) -> list[SimLoop]:
    """Bursts of `burst_length` consecutive labelled queries, each burst mutually consistent,
    until n wrong loops (the last burst may be shorter). Bursts do not overlap."""
    L = cfg.burst_length
    tree = cKDTree(gt[:, :3, 3])
    by_query = {lp.query: lp for lp in true_loops}
    starts = [lp.query for lp in true_loops
              if all(lp.query + k in by_query for k in range(L))]
    used: set[int] = set()
    out: list[SimLoop] = []
    for q0 in rng.permutation(starts):
        if len(out) >= n:
            break
        length = min(L, n - len(out))
        frames = range(int(q0), int(q0) + length)
        if length < 2 or any(f in used for f in frames):
            continue
        segment = [(f, by_query[f].match) for f in frames]
        burst = _burst_at(gt, tree, segment, cfg, rng)
        if burst is None:
            continue
        used.update(frames)
        cov = true_loops[0].covariance
        out += [SimLoop(q, m, _noisy(Z, cfg, rng), cov, False, "burst") for q, m, Z in burst]
    if len(out) < n:
        raise ValueError(f"could only place {len(out)} of {n} burst wrong loops")
    return out


def pose_wrong(gt, true_loops, n, cfg, rng) -> list[SimLoop]:
    """n true pairs with a failed pose (module docstring): every other one collapsed to a
    zero translation (its rotation slightly off), the rest off by `pose_error` in random
    directions. `simulate` drops the true loops they replace."""
    rot_deg, trans_m = cfg.pose_error
    out: list[SimLoop] = []
    for k, i in enumerate(np.sort(rng.choice(len(true_loops), size=n, replace=False))):
        loop = true_loops[int(i)]
        if k % 2 == 0:
            Z = np.eye(4)
            Z[:3, :3] = loop.T_match_query[:3, :3]
            Z = se3_exp(np.r_[rng.normal(0.0, np.radians(0.5), 3), 0.0, 0.0, 0.0]) @ Z
        else:
            axis, shift = rng.standard_normal(3), rng.standard_normal(3)
            xi = np.r_[np.radians(rot_deg) * axis / np.linalg.norm(axis),
                       trans_m * shift / np.linalg.norm(shift)]
            Z = loop.T_match_query @ se3_exp(xi)
        out.append(SimLoop(loop.query, loop.match, Z, loop.covariance, False, "pose"))
    return out


WRONG_MAKERS = {"random": random_wrong, "aliasing": aliasing_wrong, "burst": burst_wrong,
                "pose": pose_wrong}


def simulate(gt: np.ndarray, loop_matrix: np.ndarray, cfg: SimConfig) -> SimRun:
    """Odometry with drift plus true and wrong loops (sorted by arrival), from the seeds."""
    steps, odo_cov = simulate_odometry(gt, cfg.odometry, np.random.default_rng(cfg.odometry.seed))
    lc = cfg.loops
    rng = np.random.default_rng([lc.seed, 1])
    loop_cov = lc.reported_cov_scale * diag_covariance(lc.rot_sigma, lc.trans_sigma)
    true_loops = [
        SimLoop(q, m, _noisy(np.linalg.inv(gt[m]) @ gt[q], lc, rng), loop_cov, True)
        for q, m in select_true_pairs(loop_matrix, gt, lc.loop_every, lc.max_loop_distance_m)
    ]
    if lc.wrong_kind == "pose":  # failed poses replace true loops: the total stays
        n_wrong = round(lc.wrong_fraction * len(true_loops))
    else:
        n_wrong = round(lc.wrong_fraction / (1.0 - lc.wrong_fraction) * len(true_loops))
    wrong = WRONG_MAKERS[lc.wrong_kind](gt, true_loops, n_wrong, lc, rng) if n_wrong else []
    if lc.wrong_kind == "pose":
        failed = {(lp.query, lp.match) for lp in wrong}
        true_loops = [lp for lp in true_loops if (lp.query, lp.match) not in failed]
    loops = sorted(true_loops + wrong, key=lambda lp: (lp.query, not lp.true, lp.match))
    return SimRun(gt=gt, steps=steps, odo_covariance=odo_cov, loops=loops)


def replay_odometry(sim: SimRun, poses: np.ndarray, covariance: np.ndarray) -> SimRun:
    """The same loops over another odometry of the same frames, e.g. a real VO's estimate
    (S-PTAM's of KITTI 00): its consecutive steps, each reported with `covariance`."""
    poses = np.asarray(poses, np.float64)
    if poses.shape != sim.gt.shape:
        raise ValueError(f"odometry poses {poses.shape} do not match the run's {sim.gt.shape}")
    if not np.isfinite(poses).all():
        raise ValueError("odometry poses contain NaN or infinite values")
    return SimRun(gt=sim.gt, steps=relative_steps(poses),
                  odo_covariance=np.asarray(covariance, np.float64), loops=sim.loops)


# ----- the KITTI ground truth of the studies -------------------------------------------------
KITTI_SEQUENCES = ("00", "02", "05", "08")


def kitti_ground_truth(sequence: str, data_dir: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """(poses (N, 4, 4), loop matrix (N, N)) of a KITTI sequence from ../shared/data: 00 from
    kitti00_trajectories, the others from kitti_gt_poses; labels from loop_ground_truth
    (BoTW-LCD), except 08, which has none and revisits its loops driving the opposite way:
    its pairs come from the poses (within 10 m, any heading, at least 100 frames apart)."""
    from slam.datasets.loop_truth import load_loop_matrix, loops_from_poses
    from slam.trajectory import read_kitti_poses

    data = Path(data_dir)
    if sequence == "00":
        gt = read_kitti_poses(data / "kitti00_trajectories" / "KITTI_00_gt.txt")
    else:
        gt = read_kitti_poses(data / "kitti_gt_poses" / f"{sequence}.txt")
    if sequence == "08":
        return gt, loops_from_poses(gt, max_distance_m=10.0, max_angle_deg=None)
    mat = data / "loop_ground_truth" / f"groundTruthKITTI{sequence}.mat"
    return gt, load_loop_matrix(mat, n_frames=len(gt))
