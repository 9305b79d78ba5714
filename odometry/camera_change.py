"""A rectified pinhole camera's image and pixels as another camera at the same pose sees them.

Two pinhole cameras at one pose differ only by their intrinsics, so their pixels are related
by the homography H = K_to K_from^-1 (an affine map: both K are upper triangular). A loop
pose between frames of two rigs (a new session against a map, another car's camera) can
then be computed entirely in the match camera's pixels: the query image warped with H, its
keypoints mapped by H and the fundamental matrix by H^-T. Exact for rectified (undistorted)
images, up to the resampling of the warp.
"""

from __future__ import annotations

import cv2
import numpy as np


def camera_change(K_from: np.ndarray, K_to: np.ndarray) -> np.ndarray:
    """H (3x3) with x_to = H x_from for homogeneous pixels of two cameras at one pose."""
    K_from, K_to = np.asarray(K_from, np.float64), np.asarray(K_to, np.float64)
    if K_from.shape != (3, 3) or K_to.shape != (3, 3) or not (
            np.isfinite(K_from).all() and np.isfinite(K_to).all()):
        raise ValueError("camera_change: K_from and K_to must be finite 3x3 matrices")
    return K_to @ np.linalg.inv(K_from)


def same_camera(K_a: np.ndarray, K_b: np.ndarray, size_a, size_b, tol_px: float = 0.01) -> bool:
    """Whether two cameras give the same pixels (K within tol_px, same image size)."""
    if size_a is not None and size_b is not None and tuple(size_a) != tuple(size_b):
        return False
    return bool(np.allclose(np.asarray(K_a, float), np.asarray(K_b, float), rtol=0, atol=tol_px))


def map_pixels(H: np.ndarray, pixels: np.ndarray) -> np.ndarray:
    """(N, 2) pixels through the homography H."""
    p = np.asarray(pixels, np.float64).reshape(-1, 2)
    q = p @ H[:2, :2].T + H[:2, 2]
    w = p @ H[2, :2] + H[2, 2]
    return q / w[:, None]


def map_fundamental(F: np.ndarray | None, H_query: np.ndarray) -> np.ndarray | None:
    """F with x_q^T F x_m = 0 for the query's pixels mapped by H_query (x_q' = H x_q)."""
    if F is None:
        return None
    return np.linalg.inv(H_query).T @ np.asarray(F, np.float64)


def warp_image(image: np.ndarray, H: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """The image as the target camera (width, height = size) sees it; outside the source's
    field of view is 0."""
    return cv2.warpPerspective(np.ascontiguousarray(image), H, (int(size[0]), int(size[1])),
                               flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                               borderValue=0)


def lidar_to_rig(points: np.ndarray, T_cam_lidar_from: np.ndarray,
                 T_cam_lidar_to: np.ndarray) -> np.ndarray:
    """(N, >=3) LiDAR points of one rig in the LiDAR frame of another whose camera is at the
    same pose (extra columns, e.g. intensity, kept)."""
    T = np.linalg.inv(np.asarray(T_cam_lidar_to, np.float64)) @ np.asarray(T_cam_lidar_from,
                                                                           np.float64)
    out = np.array(points, dtype=np.float32, copy=True)
    out[:, :3] = (np.asarray(points[:, :3], np.float64) @ T[:3, :3].T + T[:3, 3]).astype(
        np.float32)
    return out
