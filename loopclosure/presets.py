"""Named detector presets (`fildslam loops --config NAME` accepts these names too).

- "default" / "paper": DetectorConfig() - the paper's parameters and its RANSAC (OpenCV
  FM_RANSAC, kept on select against MAGSAC++ and USAC_ACCURATE), fixed tau.
- "relative": the relative acceptance rule (tau scaled to the camera's own same-place
  inliers, never above tau; for cameras whose revisits give fewer inliers than tau).
- "coverage": the coverage acceptance rule (at least 12 inliers, spread over 11 of the 8 x 8
  grid cells in both images: the same count at any image size; for small images, where a
  fixed tau loses revisits).
- "distinct": the ratio test's second neighbour outside 17.1 px (1.5 feature-grid steps at
  scale 1.4: the 8 neighbours) of the first (`matching.distinct_px`), with tau 46, its
  loosest tau with precision 1.0 on every select set: more revisits seen at an angle (the
  towns with turned cameras); the radius of the best mean select recall at that tau, a
  mixed loop-corrected ATE on the select towns (higher at 640x192, lower at 1241x376) and
  more time per query (loopclosure/splits.py SELECTIONS).
- "angled-revisits": the temporal check lets consecutive queries' matches lie up to 20
  frames apart (`temporal.tolerance_frames`, default 5): revisits seen at an angle match
  a spread of earlier frames. 20 is the select split's choice on detection (the turned
  towns gain 0.04-0.10 recall, tau 30 stays admissible), but the extra loops it let in on
  two select towns raised their loop-corrected ATE, so it is not the default
  (loopclosure/splits.py SELECTIONS).
- "magsac": OpenCV USAC_MAGSAC (MAGSAC++) for the fundamental matrix, with tau 28, its
  loosest tau with precision 1.0 on every select set: a higher mean select recall than
  FM_RANSAC at tau 30, and a lower loop-corrected ATE on the select towns at 320x96 and
  1241x376 but not at 640x192, so not the default (loopclosure/splits.py SELECTIONS).
- "fast": the paper's low-cost scales (s_g = s_l = 0.25, 8 ms extraction in the paper), at
  most 500 local features, ef = 20 (the value the paper's text selects).
- "realtime": the local pass capped at 250,000 input pixels (`local_max_pixels`): on KITTI
  frames its scale drops from 1.4 to about 0.74 (the paper's Table of scales: recall 0.926
  at 0.7 against 0.949 at 1.4 on KITTI 00), below-cap images (640x192) are unchanged. The
  cap was set by speed alone (>= 10 Hz end to end on the KITTI snippets,
  benchmarks/realtime.py); what it costs in inliers is measured, not tuned (docs/RESULTS.md).
- "large-map": HNSW `ef_search` 80 for maps of 10^5-10^6 places: the largest ef of the
  sweep {40, 56, 80, 112, 160} whose mean search stays within the 2 ms budget at 1 M places
  (chosen on timing alone; benchmarks/scale.py --ef-sweep, docs/RESULTS.md "Scale" gives the
  recall it buys). Pair it with `store.folder` to keep the local features on disk.
- "sift": SIFT local features (128-d) instead of attention features; int8 local store with a
  134,000 B per-frame budget (1000 x (4 + 128 + 2)) so all 1000 SIFT features are kept.
- "xfeat": XFeat local features (64-d; Potje et al. 2024, trained on real photographs), int8
  store, tau 16: its loosest tau with precision 1.0 on every select set (the paper's 30 for
  the attention features). Not the default: the product's detector is FILD++'s one CNN with
  two passes (loopclosure/splits.py SELECTIONS, docs/RESULTS.md "XFeat local features").
"""

from __future__ import annotations

from collections.abc import Callable

from loopclosure.config import DetectorConfig


def _default() -> DetectorConfig:
    return DetectorConfig()


def _relative() -> DetectorConfig:
    return DetectorConfig.model_validate({"acceptance": {"rule": "relative"}})


def _coverage() -> DetectorConfig:
    return DetectorConfig.model_validate({"acceptance": {"rule": "coverage"}})


DISTINCT_PX = 17.1  # 1.5 grid steps of the default local features (16 px / 1.4)
DISTINCT_TAU = 46


def _distinct() -> DetectorConfig:
    return DetectorConfig.model_validate(
        {"matching": {"distinct_px": DISTINCT_PX}, "min_inliers": DISTINCT_TAU})


ANGLED_TOLERANCE = 20  # benchmarks/results/temporal_tolerance.json "best"


def _angled_revisits() -> DetectorConfig:
    return DetectorConfig.model_validate({"temporal": {"tolerance_frames": ANGLED_TOLERANCE}})


MAGSAC_TAU = 28


def _magsac() -> DetectorConfig:
    return DetectorConfig.model_validate({"ransac": {"method": "USAC_MAGSAC"},
                                          "min_inliers": MAGSAC_TAU})


def _fast() -> DetectorConfig:
    return DetectorConfig.model_validate(
        {
            "features": {"global_scale": 0.25, "local_scale": 0.25, "max_features": 500},
            "hnsw": {"ef_construction": 20, "ef_search": 20},
        }
    )


def _realtime() -> DetectorConfig:
    return DetectorConfig.model_validate({"features": {"local_max_pixels": 250_000}})


def _large_map() -> DetectorConfig:
    return DetectorConfig.model_validate({"hnsw": {"ef_search": 80}})


def _sift() -> DetectorConfig:
    return DetectorConfig.model_validate(
        {
            "features": {"local_method": "sift"},
            "store": {"dtype": "int8", "max_bytes_per_frame": 1000 * (4 + 128 + 2)},
        }
    )


XFEAT_TAU = 16  # benchmarks/results/detector_splits_variants/xfeat.json


def _xfeat() -> DetectorConfig:
    return DetectorConfig.model_validate(
        {"features": {"local_method": "xfeat"}, "store": {"dtype": "int8"},
         "min_inliers": XFEAT_TAU}
    )


PRESETS: dict[str, Callable[[], DetectorConfig]] = {
    "default": _default,
    "paper": _default,
    "relative": _relative,
    "coverage": _coverage,
    "distinct": _distinct,
    "angled-revisits": _angled_revisits,
    "magsac": _magsac,
    "fast": _fast,
    "realtime": _realtime,
    "large-map": _large_map,
    "sift": _sift,
    "xfeat": _xfeat,
}


def get_preset(name: str) -> DetectorConfig:
    """A fresh DetectorConfig for preset `name`."""
    if name not in PRESETS:
        raise ValueError(f"unknown detector preset {name!r}; known: {', '.join(PRESETS)}")
    return PRESETS[name]()
