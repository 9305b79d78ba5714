"""Shared geometry for odometry, loop poses and the back end: SE(3) algebra, stereo
triangulation (PnP lives in `odometry.pnp`).

- `se3_inverse(T)`, `se3_exp(xi)`, `se3_log(T)`, `so3_exp(w)`, `so3_log(R)`, `skew(v)`,
  `adjoint(T)`: the one home of the SE(3) algebra (`slam` imports it too). Each takes one
  pose / vector or a batch (..., 4, 4) / (..., 6) / (..., 3) and returns the same leading shape.
  Tangent vectors are `xi = (rx, ry, rz, tx, ty, tz)` (GTSAM Pose3 order) and a perturbed pose
  is `T @ se3_exp(xi)`, i.e. the perturbation lives in the body frame of `T`.
- `triangulate_stereo(kps_left, right_or_disparity, K, baseline_m) -> (N, 3)` points in the left
  camera frame of a rectified pair.
- `se3_orthonormalize(T)`: pose(s) with the rotation block projected back onto SO(3).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation


def skew(v: np.ndarray) -> np.ndarray:
    """Cross-product matrices (..., 3, 3) of (..., 3) vectors: skew(a) @ b == cross(a, b)."""
    v = np.asarray(v, dtype=np.float64)
    if v.shape[-1:] != (3,):
        raise ValueError(f"skew: expected (..., 3) vectors, got shape {v.shape}")
    W = np.zeros(v.shape + (3,))
    W[..., 0, 1], W[..., 0, 2] = -v[..., 2], v[..., 1]
    W[..., 1, 0], W[..., 1, 2] = v[..., 2], -v[..., 0]
    W[..., 2, 0], W[..., 2, 1] = -v[..., 1], v[..., 0]
    return W


def adjoint(T: np.ndarray) -> np.ndarray:
    """6x6 adjoint [[R, 0], [t^ R, R]] of one (4, 4) or many (..., 4, 4) poses in
    (rotation, translation) tangent order: xi_a = Ad(T_a_b) xi_b (gtsam AdjointMap)."""
    R, t = T[..., :3, :3], T[..., :3, 3]
    if T.ndim == 2:  # one pose: skip the batched skew construction (per-frame hot path)
        ad = np.zeros((6, 6))
        ad[:3, :3] = ad[3:, 3:] = R
        x, y, z = t
        ad[3:, :3] = np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]]) @ R
        return ad
    ad = np.zeros(T.shape[:-2] + (6, 6))
    ad[..., :3, :3] = R
    ad[..., 3:, 3:] = R
    ad[..., 3:, :3] = skew(t) @ R
    return ad


def so3_exp(w: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) of (..., 3) rotation vectors (Rodrigues)."""
    w = np.asarray(w, dtype=np.float64)
    theta = np.linalg.norm(w, axis=-1)[..., None, None]
    W = skew(w)
    small = theta < 1e-10
    th = np.where(small, 1.0, theta)
    a = np.where(small, 1.0, np.sin(th) / th)
    b = np.where(small, 0.0, (1.0 - np.cos(th)) / th**2)
    return np.eye(3) + a * W + b * (W @ W)


def so3_log(R: np.ndarray) -> np.ndarray:
    """Rotation vectors (..., 3) of (..., 3, 3) rotations; scipy only near theta = pi."""
    R = np.asarray(R, dtype=np.float64)
    shape = R.shape[:-2]
    R = R.reshape(-1, 3, 3)
    cos = np.clip((np.einsum("nii->n", R) - 1.0) / 2.0, -1.0, 1.0)
    th = np.arccos(cos)
    vee = np.stack([R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]], 1)
    sin = np.sin(th)
    small = th < 1e-4
    scale = np.where(small, 0.5 + th**2 / 12.0, th / (2.0 * np.where(small, 1.0, sin)))
    w = vee * scale[:, None]
    near_pi = th > np.pi - 1e-3
    if near_pi.any():
        w[near_pi] = Rotation.from_matrix(R[near_pi]).as_rotvec()
    return w.reshape(shape + (3,))


def _left_jacobian(w: np.ndarray) -> np.ndarray:
    """SO(3) left Jacobians (..., 3, 3) of (..., 3) rotation vectors."""
    theta = np.linalg.norm(w, axis=-1)[..., None, None]
    W = skew(w)
    small = theta < 1e-10
    th = np.where(small, 1.0, theta)
    a = np.where(small, 0.5, (1.0 - np.cos(th)) / th**2)
    b = np.where(small, 0.0, (th - np.sin(th)) / th**3)
    return np.eye(3) + a * W + b * (W @ W)


def se3_exp(xi: np.ndarray) -> np.ndarray:
    """Poses (..., 4, 4) of (..., 6) tangent vectors (rx, ry, rz, tx, ty, tz), as gtsam's
    Pose3.Expmap: one (6,) vector gives one (4, 4) pose."""
    xi = np.asarray(xi, dtype=np.float64)
    if xi.shape[-1:] != (6,):
        raise ValueError(f"se3_exp: expected (..., 6) tangent vectors, got shape {xi.shape}")
    T = np.zeros(xi.shape[:-1] + (4, 4))
    T[..., :3, :3] = so3_exp(xi[..., :3])
    T[..., :3, 3] = (_left_jacobian(xi[..., :3]) @ xi[..., 3:, None])[..., 0]
    T[..., 3, 3] = 1.0
    return T


def se3_log(T: np.ndarray) -> np.ndarray:
    """Tangent vectors (..., 6) = (omega, V^-1 t) of (..., 4, 4) poses, inverse of `se3_exp`
    (gtsam Pose3.Logmap); one (4, 4) pose gives one (6,) vector."""
    T = np.asarray(T, dtype=np.float64)
    shape = T.shape[:-2]
    R = T[..., :3, :3].reshape(-1, 3, 3)
    t = T[..., :3, 3].reshape(-1, 3)
    w = so3_log(R)
    th = np.linalg.norm(w, axis=1)
    W = skew(w)
    # c = (1 - (th/2) cot(th/2)) / th^2; its series below 1e-3 rad, where the closed form
    # cancels (with 1 - cos th it lost mm over 17 m at th = 1e-6)
    small = th < 1e-3
    half = np.where(small, 1.0, th) / 2
    c = np.where(small, 1.0 / 12.0 + th**2 / 720.0,
                 (1 - half * np.cos(half) / np.sin(half)) / (2 * half) ** 2)
    Vinv = np.eye(3) - 0.5 * W + c[:, None, None] * (W @ W)
    rho = (Vinv @ t[:, :, None])[:, :, 0]
    return np.concatenate([w, rho], axis=1).reshape(shape + (6,))


def se3_inverse(T: np.ndarray) -> np.ndarray:
    """Inverse of one (4, 4) or many (..., 4, 4) rigid transforms."""
    T = np.asarray(T, dtype=np.float64)
    out = np.zeros_like(T)
    Rt = np.swapaxes(T[..., :3, :3], -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -(Rt @ T[..., :3, 3:4])[..., 0]
    out[..., 3, 3] = 1.0
    return out


def transform_points(T: np.ndarray, X: np.ndarray) -> np.ndarray:
    """Apply a 4x4 transform to (N, 3) points."""
    return X @ T[:3, :3].T + T[:3, 3]


def triangulate_stereo(
    kps_left: np.ndarray, right_or_disparity: np.ndarray, K: np.ndarray, baseline_m: float
) -> np.ndarray:
    """3-D points (N, 3) in the left camera frame of a rectified stereo pair.

    `right_or_disparity` is either the (N, 2) right-image keypoints or the (N,) disparities
    `x_left - x_right` in pixels. Non-positive disparities give NaN points.
    """
    kps_left = np.asarray(kps_left, dtype=np.float64).reshape(-1, 2)
    other = np.asarray(right_or_disparity, dtype=np.float64)
    disp = kps_left[:, 0] - other.reshape(-1, 2)[:, 0] if other.ndim == 2 else other.reshape(-1)
    if disp.shape[0] != kps_left.shape[0]:
        raise ValueError(
            f"triangulate_stereo: {kps_left.shape[0]} left keypoints but {disp.shape[0]} "
            "right keypoints/disparities"
        )
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        Z = np.where(disp > 0, fx * baseline_m / disp, np.nan)
    X = (kps_left[:, 0] - cx) * Z / fx
    Y = (kps_left[:, 1] - cy) * Z / fy
    return np.stack([X, Y, Z], axis=1)


def se3_orthonormalize(T: np.ndarray) -> np.ndarray:
    """Pose(s) with the rotation block projected onto SO(3) (nearest rotation, by SVD).

    Long products of poses (a constant-velocity prior fed back into the next estimate)
    let rounding grow; `se3_inverse` assumes an orthonormal block, so re-project them."""
    T = np.array(T, dtype=np.float64)
    U, _, Vt = np.linalg.svd(T[..., :3, :3])
    d = np.sign(np.linalg.det(U @ Vt))
    U[..., :, 2] *= d[..., None]
    T[..., :3, :3] = U @ Vt
    return T
