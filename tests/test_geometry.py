"""SE(3) algebra of odometry.geometry (the one home of it): against GTSAM's Pose3, batch vs
single-pose paths, exp/log round trips on seeded random poses, including the small-angle and
near-pi branches."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from odometry.geometry import (
    adjoint,
    se3_exp,
    se3_inverse,
    se3_log,
    skew,
    so3_exp,
    so3_log,
)


def random_poses(rng, n, scale=3.0):
    return np.stack([se3_exp(rng.normal(size=6) * [1, 1, 1, scale, scale, scale])
                     for _ in range(n)])


def random_tangents(rng: np.random.Generator, n: int) -> np.ndarray:
    """Tangent vectors with rotation angles spread over (0, pi), plus the special branches:
    zero, tiny (below the series cut-offs) and within 1e-3 of pi."""
    axis = rng.normal(size=(n, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    angle = rng.uniform(0.0, np.pi - 1e-2, n)
    angle[:4] = [0.0, 1e-12, 1e-7, np.pi - 5e-4]
    return np.c_[axis * angle[:, None], rng.normal(scale=5.0, size=(n, 3))]


def test_log_adjoint_inverse_match_gtsam():
    rng = np.random.default_rng(0)
    T = random_poses(rng, 20)
    logs = se3_log(T)
    for k in range(len(T)):
        p = gtsam.Pose3(T[k])
        np.testing.assert_allclose(logs[k], gtsam.Pose3.Logmap(p), atol=1e-9)
        np.testing.assert_allclose(adjoint(T[k]), p.AdjointMap(), atol=1e-12)
        np.testing.assert_allclose(se3_inverse(T[k]), p.inverse().matrix(), atol=1e-12)


def test_exp_matches_gtsam_expmap():
    rng = np.random.default_rng(3)
    xi = random_tangents(rng, 40)
    T = se3_exp(xi)
    for k in range(len(xi)):
        np.testing.assert_allclose(T[k], gtsam.Pose3.Expmap(xi[k]).matrix(), atol=1e-12)


def test_batch_and_single_pose_paths_agree():
    rng = np.random.default_rng(1)
    xi = random_tangents(rng, 30)
    T = se3_exp(xi)
    assert T.shape == (30, 4, 4) and se3_log(T).shape == (30, 6)
    batched = {"exp": T, "log": se3_log(T), "inv": se3_inverse(T), "ad": adjoint(T),
               "so3_exp": so3_exp(xi[:, :3]), "so3_log": so3_log(T[:, :3, :3]),
               "skew": skew(xi[:, :3])}
    for k in range(len(xi)):
        single = {"exp": se3_exp(xi[k]), "log": se3_log(T[k]), "inv": se3_inverse(T[k]),
                  "ad": adjoint(T[k]), "so3_exp": so3_exp(xi[k, :3]),
                  "so3_log": so3_log(T[k, :3, :3]), "skew": skew(xi[k, :3])}
        for name, value in single.items():
            assert value.shape == batched[name].shape[1:], name
            np.testing.assert_allclose(value, batched[name][k], atol=1e-12, err_msg=name)
    # any leading shape: (2, 15, 6) in, (2, 15, 4, 4) out, same values
    np.testing.assert_array_equal(se3_exp(xi.reshape(2, 15, 6)), T.reshape(2, 15, 4, 4))
    np.testing.assert_array_equal(se3_log(T.reshape(2, 15, 4, 4)), batched["log"].reshape(2, 15, 6))


def test_exp_log_round_trip_and_inverse_on_random_poses():
    rng = np.random.default_rng(2)
    xi = random_tangents(rng, 200)
    T = se3_exp(xi)
    np.testing.assert_allclose(se3_log(T), xi, atol=1e-9)
    # rotations stay orthonormal with det +1; T^-1 T = I
    R = T[:, :3, :3]
    np.testing.assert_allclose(R @ np.swapaxes(R, 1, 2), np.broadcast_to(np.eye(3), R.shape),
                               atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)
    np.testing.assert_allclose(se3_inverse(T) @ T, np.broadcast_to(np.eye(4), T.shape),
                               atol=1e-12)
    # log then exp gives back the pose (rotation vectors of any length, wrapped into [0, pi])
    P = random_poses(rng, 50)
    np.testing.assert_allclose(se3_exp(se3_log(P)), P, atol=1e-9)
    # adjoint transports tangents: T Exp(xi) T^-1 == Exp(Ad_T xi)
    v = rng.normal(scale=0.1, size=(50, 6))
    np.testing.assert_allclose(P @ se3_exp(v) @ se3_inverse(P),
                               se3_exp((adjoint(P) @ v[:, :, None])[:, :, 0]), atol=1e-9)
    # skew is the cross product
    a, b = rng.normal(size=(2, 50, 3))
    np.testing.assert_allclose((skew(a) @ b[:, :, None])[:, :, 0], np.cross(a, b), atol=1e-12)


def test_shape_errors_name_the_function():
    with pytest.raises(ValueError, match="se3_exp"):
        se3_exp(np.zeros(5))
    with pytest.raises(ValueError, match="skew"):
        skew(np.zeros((4, 2)))


def test_se3_log_is_accurate_at_small_rotations():
    """Against the matrix exponential: at 1e-6 rad and 17 m the closed form with 1 - cos
    lost 2.9 mm; the series below 1e-3 rad keeps it to 1e-12."""
    from scipy.linalg import expm

    from odometry.geometry import se3_log, skew

    rng = np.random.default_rng(1)
    for th in (1e-7, 1e-6, 3e-5, 9e-4, 1.1e-3, 0.3, 3.0):
        for _ in range(20):
            axis = rng.normal(size=3)
            xi = np.r_[axis / np.linalg.norm(axis) * th, rng.normal(size=3) * 10]
            M = np.zeros((4, 4))
            M[:3, :3], M[:3, 3] = skew(xi[:3]), xi[3:]
            np.testing.assert_allclose(se3_log(expm(M)), xi, atol=1e-10, rtol=0)
