"""Exact co-visibility of two frames of a synthetic drive, from the world's geometry.

The GT loop matrix uses a GPS-style rule (camera centres within 6 m, viewing directions
within 40 deg). Two frames outside it can still see the same walls: 40 m apart looking down
the same street, or close at 50 deg. A verified match between such frames is a true
observation of the same structure (its loop pose is recoverable), not a false loop, while a
match between frames that share no surface at all (a zebra crossing at another junction, a
wall texture reused on another building) is a real look-alike. The fraction returned here
tells the two apart: the detector's evaluation counts a detection outside the GT rule as
correct only when the frames are co-visible (`benchmarks/detector_splits.py`).

Co-visible fraction of (query, match): the share of the query's non-sky pixels (rendered at
`scale` of the image size, left camera) whose surface point lies inside the match's image,
in front of it, and is not hidden there (its depth agrees with the match's depth map).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from slam.datasets.base import DatasetError
from slam.datasets.synthetic import SyntheticConfig, SyntheticSequence, render

#: Fraction at or above which an unlabelled pair counts as co-visible. The detections outside
#: the GT rule on the synthetic towns are either at 0.0 (look-alikes) or at 0.1-0.5, with
#: nothing in between on any seed (docs/RESULTS.md); labelled pairs reach 0.37-0.97.
COVISIBLE_FRACTION = 0.1


class Covisibility:
    """Co-visible fractions of a sequence's frame pairs (low-resolution depth, cached)."""

    def __init__(self, sequence: SyntheticSequence, scale: float = 0.125):
        if not 0.0 < scale <= 1.0:
            raise ValueError(f"Covisibility: scale must be in (0, 1], got {scale}")
        self.seq = sequence
        w, h = sequence.calibration.image_size
        self.size = (max(8, round(w * scale)), max(4, round(h * scale)))
        self.K = sequence.calibration.K.copy()
        self.K[0] *= self.size[0] / w
        self.K[1] *= self.size[1] / h
        self._depth: dict[int, np.ndarray] = {}

    def _frame(self, index: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(depth Z, camera centre xy, forward, right) of the left camera of one frame."""
        xy = np.asarray(self.seq.drive.xy[index], np.float64)
        yaw = self.seq.camera_yaw(index)
        if index not in self._depth:
            _, z = render.render_camera(self.seq.world, xy, yaw,
                                        self.seq.config.camera_height_m, self.K, self.size)
            self._depth[index] = z
        fwd = np.array([np.cos(yaw), np.sin(yaw)])
        right = np.array([np.sin(yaw), -np.cos(yaw)])
        return self._depth[index], xy, fwd, right

    def fraction(self, query: int, match: int) -> float:
        """Share of the query's non-sky view that the match sees (0 when nothing)."""
        n = len(self.seq)
        if not (0 <= query < n and 0 <= match < n):
            raise IndexError(f"Covisibility: frames ({query}, {match}) outside 0..{n - 1}")
        zq, xy_q, fwd_q, right_q = self._frame(query)
        zm, xy_m, fwd_m, right_m = self._frame(match)
        height = self.seq.config.camera_height_m
        fx, fy, cx, cy = self.K[0, 0], self.K[1, 1], self.K[0, 2], self.K[1, 2]
        v, u = np.nonzero(np.isfinite(zq))
        if u.size == 0:
            return 0.0
        z = zq[v, u]
        xn, yn = (u - cx) / fx, (v - cy) / fy
        ground = xy_q[None, :] + z[:, None] * (fwd_q[None, :] + xn[:, None] * right_q[None, :])
        up = height - yn * z
        d = ground - xy_m[None, :]
        zc, xc, yc = d @ fwd_m, d @ right_m, height - up
        w, h = self.size
        with np.errstate(divide="ignore", invalid="ignore"):
            um, vm = fx * xc / zc + cx, fy * yc / zc + cy
        inside = (zc > 0.5) & (um >= 0) & (um < w - 0.5) & (vm >= 0) & (vm < h - 0.5)
        ui = np.clip(np.round(np.where(inside, um, 0)).astype(np.int64), 0, w - 1)
        vi = np.clip(np.round(np.where(inside, vm, 0)).astype(np.int64), 0, h - 1)
        seen = inside & (np.abs(zm[vi, ui] - zc) < 0.05 * zc + 0.3)
        return float(seen.mean())

    def covisible(self, query: int, match: int) -> bool:
        return self.fraction(query, match) >= COVISIBLE_FRACTION


def from_layout(root: str | Path, sequence: str = "00") -> Covisibility | None:
    """Co-visibility of a world written by `fildslam synth` (KITTI layout, its synthetic.json
    beside the images), or None for any other dataset. The world is rebuilt from the stored
    config; its loop truth must equal the written one (else the files are of another world)."""
    root = Path(root)
    meta_file = root / "sequences" / sequence / "synthetic.json"
    if not meta_file.is_file():
        return None
    try:
        config = SyntheticConfig(**json.loads(meta_file.read_text())["config"])
    except (ValueError, KeyError, TypeError) as exc:
        raise DatasetError(meta_file, f"synthetic.json: no valid world config ({exc})") from None
    seq = SyntheticSequence(config)
    loops = root / "loops" / f"{sequence}.npy"
    if loops.is_file() and not np.array_equal(np.load(loops, allow_pickle=False) > 0,
                                              seq.loop_matrix > 0):
        raise DatasetError(loops, "the loop truth differs from the world its synthetic.json "
                           "rebuilds (written by another version?)")
    return Covisibility(seq)
