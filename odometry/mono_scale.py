"""Free monocular scale: carry the first step's baseline (1 unit) along by triangulation.

A single camera cannot see metric scale. With `MonoVOConfig.scale_source = "free"` the first
step's length is 1 unit; every later step's length is chosen so that the points it triangulates
in the reference frame have the depths the previous step gave them (median ratio over the tracks
seen in both pairs). The trajectory is then one consistent similarity transform away from the
metric one, with the unknown scale slowly drifting; `OdometryStep.reason` says "scale: free ...".
"""

from __future__ import annotations

import numpy as np


def triangulate_depths(R: np.ndarray, t: np.ndarray, p_ref: np.ndarray, p_cur: np.ndarray,
                       K: np.ndarray, min_angle_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """Depths (z) of pixel pairs in the reference and the current camera, x_cur = R x_ref + t.

    Midpoint triangulation of normalised rays; a pair whose rays meet at less than
    `min_angle_deg`, or behind either camera, gets NaN in both outputs.
    """
    n = len(p_ref)
    if n == 0:
        return np.zeros(0), np.zeros(0)
    Kinv = np.linalg.inv(K)
    b_ref = np.hstack([p_ref, np.ones((n, 1))]) @ Kinv.T  # rays in the reference frame
    b_cur = (np.hstack([p_cur, np.ones((n, 1))]) @ Kinv.T) @ R  # current rays, ref frame
    c = -R.T @ np.asarray(t, dtype=np.float64).reshape(3)  # current centre in the ref frame
    # minimise |a b_ref - (c + s b_cur)|^2 over (a, s)
    aa = np.einsum("ij,ij->i", b_ref, b_ref)
    bb = np.einsum("ij,ij->i", b_cur, b_cur)
    ab = np.einsum("ij,ij->i", b_ref, b_cur)
    ac = b_ref @ c
    bc = b_cur @ c
    det = aa * bb - ab**2
    with np.errstate(divide="ignore", invalid="ignore"):
        a = (bb * ac - ab * bc) / det
        s = (ab * ac - aa * bc) / det
        cos = ab / np.sqrt(aa * bb)
    X = 0.5 * (a[:, None] * b_ref + c + s[:, None] * b_cur)
    z_ref = X[:, 2]
    z_cur = (X @ R.T + np.asarray(t).reshape(3))[:, 2]
    ok = (np.isfinite(z_ref) & np.isfinite(z_cur) & (a > 0) & (s > 0)
          & (np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))) >= min_angle_deg))
    nan = np.full(n, np.nan)
    return np.where(ok, z_ref, nan), np.where(ok, z_cur, nan)


def relative_scale(known_depth_ref: np.ndarray, unit_depth_ref: np.ndarray,
                   min_points: int) -> tuple[float | None, int]:
    """Median of known / unit-baseline depths over the points that have both, and their count.

    None when fewer than `min_points` points have both (the caller then keeps its last step).
    """
    ok = (np.isfinite(known_depth_ref) & np.isfinite(unit_depth_ref)
          & (known_depth_ref > 0) & (unit_depth_ref > 0))
    count = int(ok.sum())
    if count < min_points:
        return None, count
    return float(np.median(known_depth_ref[ok] / unit_depth_ref[ok])), count
