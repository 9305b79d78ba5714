"""What the back end assumes about odometry error: the reported white noise plus an unknown
bias, constant over a leg, per metre travelled and per frame: the part of the error every VO
leaves out of the covariance it reports.

Model. Step k (length s_k) is measured as T_k Exp(n_k + s_k b_m + b_f): n_k ~ N(0, S_k) is the
reported white noise; b_m ~ N(0, diag(sr_m^2 I3, st_m^2 I3)) per metre and
b_f ~ N(0, diag(sr_f^2 I3, st_f^2 I3)) per frame are biases, constant along a leg. The leg
i -> j (right perturbation of D_i^-1 D_j, D the dead-reckoned poses) then errs by

    xi_ij = Ad(D_j^-1) sum_{k=i}^{j-1} Ad(D_{k+1}) (n_k + s_k b_m + b_f)

with covariance Ad(D_j^-1) [dC + dA Sm dA^T + dB Sf dB^T] Ad(D_j^-1)^T, where dC, dA, dB are
differences of the prefix sums C = sum Ad S Ad^T, A = sum s_k Ad(D_{k+1}), B = sum Ad(D_{k+1}):
O(1) per leg. Under a constant bias the heading error grows with the distance d and the
lateral error with d^2, as a real VO's drift does; white noise alone grows with sqrt(d), which
is why a gate on the reported covariance rejects the first true loop after a long drift.

`path_covariance` is the same model for a path through the corrected graph (odometry legs and
inserted loops), reduced to its length and frame count: isotropic, so it needs no geometry.
"""

from __future__ import annotations

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from odometry.geometry import adjoint, se3_inverse


class DriftModel(BaseModel):
    """One-sigma odometry bias the back end allows beyond the reported covariance. The
    defaults cover a libviso2-class stereo VO (about 2.4 % and 0.01 deg/m on KITTI) with a
    margin of 1.5-3x: a loop test built on them does not trust the reported covariance."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    rot_per_m_deg: float = Field(0.03, ge=0, description="rotation bias, deg per metre")
    trans_per_m: float = Field(0.04, ge=0, description="translation bias, m per metre (scale)")
    rot_per_frame_deg: float = Field(0.005, ge=0, description="rotation bias, deg per frame")
    trans_per_frame_m: float = Field(0.005, ge=0, description="translation bias, m per frame")

    def per_metre(self) -> np.ndarray:
        r, t = np.radians(self.rot_per_m_deg), self.trans_per_m
        return np.diag([r * r] * 3 + [t * t] * 3)

    def per_frame(self) -> np.ndarray:
        r, t = np.radians(self.rot_per_frame_deg), self.trans_per_frame_m
        return np.diag([r * r] * 3 + [t * t] * 3)


def transport(T: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """Covariance of a right perturbation moved through Ad_T: Ad_T cov Ad_T^T (batched)."""
    ad = adjoint(T)
    return ad @ cov @ np.swapaxes(ad, -1, -2)


def path_covariance(distance_m: float, frames: int, model: DriftModel) -> np.ndarray:
    """Isotropic 6x6 drift covariance of a path of `distance_m` metres and `frames` steps:
    rotation from the biases, translation from the scale biases plus the lateral error a
    heading bias builds up over the path (angle x half the length)."""
    rm, rf = np.radians(model.rot_per_m_deg), np.radians(model.rot_per_frame_deg)
    d, n = float(distance_m), float(frames)
    rot = (rm * d) ** 2 + (rf * n) ** 2
    trans = ((model.trans_per_m * d) ** 2 + (model.trans_per_frame_m * n) ** 2
             + (rm * d * d / 2) ** 2 + (rf * n * d / 2) ** 2)
    return np.diag([rot] * 3 + [trans] * 3)


class OdometryChain:
    """Dead reckoning with the prefix sums of the drift model (O(1) relative queries).

    Position k holds D_k (dead-reckoned pose), C_k (white-noise prefix), A_k, B_k (bias
    prefixes) and the distance travelled s_k; `relative(i, j)` gives D_i^-1 D_j and its
    covariance under the reported noise plus the drift model.
    """

    def __init__(self, model: DriftModel | None = None, capacity: int = 1024) -> None:
        self.model = model or DriftModel()
        self._Sm, self._Sf = self.model.per_metre(), self.model.per_frame()
        self._D = np.zeros((capacity, 4, 4))
        self._C = np.zeros((capacity, 6, 6))
        self._A = np.zeros((capacity, 6, 6))
        self._B = np.zeros((capacity, 6, 6))
        self._s = np.zeros(capacity)
        self.size = 0

    def _grow(self) -> None:
        for name in ("_D", "_C", "_A", "_B", "_s"):
            arr = getattr(self, name)
            setattr(self, name, np.concatenate([arr, np.zeros_like(arr)]))

    def append(self, T_prev_curr: np.ndarray | None, covariance: np.ndarray | None) -> int:
        """Add the next position (the first one with no step); returns its position."""
        if self.size == len(self._D):
            self._grow()
        k = self.size
        if k == 0 or T_prev_curr is None:
            self._D[k] = np.eye(4) if k == 0 else self._D[k - 1]
            if k:
                self._C[k], self._A[k], self._B[k] = self._C[k - 1], self._A[k - 1], self._B[k - 1]
                self._s[k] = self._s[k - 1]
        else:
            self._D[k] = self._D[k - 1] @ T_prev_curr
            ad = adjoint(self._D[k])
            step = float(np.linalg.norm(T_prev_curr[:3, 3]))
            self._C[k] = self._C[k - 1] + ad @ covariance @ ad.T
            self._A[k] = self._A[k - 1] + step * ad
            self._B[k] = self._B[k - 1] + ad
            self._s[k] = self._s[k - 1] + step
        self.size += 1
        return k

    def distance(self, i: np.ndarray | int) -> np.ndarray:
        """Distance travelled (m) up to position(s) i."""
        return self._s[i]

    def dead_reckoned(self, i: np.ndarray | int) -> np.ndarray:
        return self._D[i]

    def relative(self, i: np.ndarray, j: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Batched T_i_j = D_i^-1 D_j and its right-perturbation covariance (white + drift)."""
        i, j = np.asarray(i), np.asarray(j)
        lo, hi = np.minimum(i, j), np.maximum(i, j)
        dC = self._C[hi] - self._C[lo]
        dA = self._A[hi] - self._A[lo]
        dB = self._B[hi] - self._B[lo]
        inner = dC + dA @ self._Sm @ np.swapaxes(dA, -1, -2) + dB @ self._Sf @ np.swapaxes(dB, -1, -2)
        Dj_inv = se3_inverse(self._D[j])
        return se3_inverse(self._D[i]) @ self._D[j], transport(Dj_inv, inner)
