"""Relocalisation: where in a saved session map an image was taken (`fildslam relocalise`).

FILD++ finds the best verified place (query-only: the map is not changed, the temporal
check does not apply); the loop-pose stage measures T_match_query from the match frame's
stereo pair with all of its checks; the answer is T_map_query = T_map_match T_match_query.
The query must come from the map's camera (same K, rectified left image); in a merged map,
the camera of the session whose frame matched.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np

from odometry.loop_config import LoopPoseConfig
from odometry.loop_pose import estimate_loop_pose
from slam.maps.session import SessionMap


@dataclass
class Relocalisation:
    """One image's answer. found: a verified place with an accepted metric pose."""

    image: str
    found: bool
    reason: str
    match_index: int | None = None
    n_inliers: int = 0
    similarity: float = 0.0
    T_map_query: list[list[float]] | None = None  # 4x4, row-major
    position_sigma_m: float | None = None

    def to_dict(self) -> dict:
        return asdict(self)


def read_query_image(path: str | Path) -> np.ndarray:
    """Grey uint8 image of a query file; an unreadable one is named."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: query image not found")
    image = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if image is None:
        raise ValueError(f"{path}: not a readable image (corrupt or unknown format)")
    return image


def relocalise(session: SessionMap, image: np.ndarray, name: str = "image",
               loop_pose: LoopPoseConfig | None = None, sequence=None) -> Relocalisation:
    """Best place of `image` in the map and its pose in the map frame, or why none.
    `sequence`: the dataset of a one-session map, already open (else the map opens it)."""
    result = session.detector.query(image)
    if result.match_index is None or not result.accepted:
        return Relocalisation(name, False, f"no place found: {result.reason}")
    m = int(result.match_index)
    if sequence is None:
        match, source = session.frame(m)
    else:
        match, source = sequence[m], session.source(m)
    lp = estimate_loop_pose(-1, m, result.query_keypoints, result.match_keypoints, source.K,
                            baseline_m=source.baseline_m, match_left=match.left,
                            match_right=match.right, query_left=image, F=result.F,
                            config=loop_pose)
    common = {"match_index": m, "n_inliers": result.n_inliers,
              "similarity": float(result.similarity)}
    if not lp.ok:
        return Relocalisation(name, False, f"place {m} found but its pose was rejected: "
                              f"{lp.reason}", **common)
    if lp.method.startswith("mono"):  # an essential matrix: the translation is unit length
        return Relocalisation(name, False, f"place {m} found, but the map has no stereo "
                              "baseline: its pose from one camera has no metric scale",
                              **common)
    T = session.poses[m] @ lp.T_match_query
    sigma = float(np.sqrt(np.trace(np.asarray(lp.covariance)[3:, 3:])))
    return Relocalisation(name, True, "relocalised", T_map_query=T.tolist(),
                          position_sigma_m=sigma, **common)
