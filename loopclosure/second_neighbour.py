"""The ratio test's second neighbour taken outside a radius of the first (an option,
`matching.distinct_px`).

Lowe's ratio test rejects a match when the second-nearest descriptor is nearly as close as
the nearest, because the match is then ambiguous. Dense CNN features break that reasoning:
the features of neighbouring grid cells of the stored image describe overlapping patches,
so the second-nearest is often the first one's neighbour, and the test rejects a match that
is ambiguous only by a cell, not between places. Taking the second neighbour among the
stored features farther than `radius` px from the first keeps the test against repeats
elsewhere in the image (the ambiguity it is there for) and stops it against the first
one's own neighbourhood. Every pair the plain test keeps is kept (the second similarity can
only drop); only rows whose plain second neighbour lies inside the radius are recomputed.
"""

from __future__ import annotations

import numpy as np

MAX_PASSES = 12  # next-best columns tried per row before its whole row is searched


def distinct_second(sim: np.ndarray, best: np.ndarray, second: np.ndarray,
                    s2: np.ndarray, candidates: np.ndarray, keypoints: np.ndarray,
                    radius: float) -> np.ndarray:
    """s2 with, for the rows flagged in `candidates` whose second column lies within
    `radius` of their best column in `keypoints` (the stored image), the largest similarity
    among the columns outside it (-inf when there is none).

    sim: (R, N) similarities with each row's best column already at -inf (not modified);
    best, second: (R,) columns; s2: (R,) the plain second similarities; keypoints: (N, 2) px
    of the columns. The next-best columns are taken one pass at a time (a grid feature has
    few neighbours inside a small radius), on the rows still unresolved only."""
    kp = np.asarray(keypoints, np.float64).reshape(-1, 2)
    if kp.shape[0] != sim.shape[1]:
        raise ValueError(f"distinct second neighbour: {kp.shape[0]} keypoints for "
                         f"{sim.shape[1]} stored descriptors")
    r2 = float(radius) ** 2
    out = np.array(s2, copy=True)
    idx = np.flatnonzero(candidates & (np.sum((kp[second] - kp[best]) ** 2, axis=1) <= r2))
    if not len(idx):
        return out
    sub, centre, col = sim[idx], kp[best[idx]], second[idx]
    for _ in range(MAX_PASSES):
        lines = np.arange(len(idx))
        sub[lines, col] = -np.inf  # this row's next column lies inside the radius
        col = np.argmax(sub, axis=1)
        value = sub[lines, col]
        done = (np.sum((kp[col] - centre) ** 2, axis=1) > r2) | np.isneginf(value)
        out[idx[done]] = value[done]
        if done.all():
            return out
        keep = ~done
        sub, centre, col, idx = sub[keep], centre[keep], col[keep], idx[keep]
    for r, c in zip(idx, centre, strict=True):  # still inside: the whole row
        outside = np.sum((kp - c) ** 2, axis=1) > r2
        out[r] = sim[r, outside].max() if outside.any() else -np.inf
    return out
