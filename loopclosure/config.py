"""DetectorConfig: every FILD++ parameter, paper values as defaults (An et al., JFR 2022).

Paper parameter table (Table "Parameters list") and text:
- psi = 40 s non-search window, n = 5 neighbours, epsilon = 0.7 ratio test, beta = 2
  temporal consistency, M = 48.
- ef: the table lists ef = 40; the HNSW section's text says "ef = 20 was selected" and that
  a larger ef raises the *adding* time, i.e. the paper's ef is used at construction too. We
  follow the final parameter table: ef_construction = 40 and ef_search = 40 (ef_search must
  also be >= n; hnswlib raises it internally otherwise).
- tau (inlier threshold of Algorithm 1) is not given in the paper (its PR curves sweep it);
  the default is checked on the select split (see docs in `min_inliers`).
- RANSAC: the paper uses a RANSAC fundamental matrix (OpenCV FM_RANSAC); the threshold,
  confidence and iteration count are not given, so OpenCV-style values are used.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, model_validator

from loopclosure.features import FeatureConfig
from loopclosure.files import read_yaml_mapping

NFA_MIN_INLIERS = 12
MIN_INLIER_CELLS = 11

RansacMethod = Literal["FM_RANSAC", "FM_LMEDS", "USAC_DEFAULT", "USAC_MAGSAC", "USAC_ACCURATE"]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


class HnswConfig(_Strict):
    """hnswlib graph parameters (paper: M = 48, ef = 40, cosine similarity)."""

    M: int = Field(48, ge=2)
    ef_construction: int = Field(40, ge=1)
    ef_search: int = Field(40, ge=1)
    space: Literal["cosine"] = "cosine"
    initial_capacity: int = Field(1024, ge=1, description="grown by doubling (resize_index)")
    num_threads: int = Field(1, ge=1, description="1 keeps insertion deterministic")


class MatchingConfig(_Strict):
    """Brute-force kNN (k = 2) matching of 40-d local descriptors with Lowe's ratio test."""

    ratio: float = Field(0.7, gt=0.0, le=1.0, description="paper epsilon: d1 < ratio * d2")
    mutual: bool = Field(False, description="also require the match to be mutual best")
    distinct_px: float | None = Field(
        None, gt=0.0, description="take the ratio test's second neighbour among the stored "
        "features farther than this (px, stored image) from the first, so that the first "
        "one's own grid neighbours do not make it ambiguous (loopclosure/second_neighbour.py; "
        "float32 product; preset `distinct`: 17.1 px, 1.5 grid steps of 16 / local_scale px at "
        "the default scale 1.4, so scale it with the local scale). None: the plain test (the "
        "paper; the distinct test recalls more on select but costs the real-time budget and "
        "does not lower the select towns' ATE at every size, loopclosure/splits.py "
        "SELECTIONS)")
    kernel: Literal["float32", "int8"] = Field(
        "float32", description="similarity product: float32 (ONNX Runtime's Gemm, "
        "loopclosure/match_product.py) or int8 (ONNX Runtime's "
        "exact integer product, the rows its rounding could flip re-checked in float32: the "
        "same pairs; loopclosure/match_int8.py). int8 had been faster on real features than "
        "numpy's product; against ONNX Runtime's float32 product it is slower in every "
        "measurement (docs/RESULTS.md), so it is an option")


class RansacConfig(_Strict):
    """Fundamental-matrix RANSAC (OpenCV findFundamentalMat)."""

    method: RansacMethod = Field(
        "FM_RANSAC",
        description="paper: RANSAC. FM_RANSAC, kept on select (loopclosure/splits.py "
        "SELECTIONS): USAC_MAGSAC recalls more at its loosest tau (28) but its "
        "loop-corrected ATE is not lower at every image size (preset `magsac`)",
    )
    threshold_px: float = Field(3.0, gt=0.0, description="epipolar distance threshold, pixels")
    confidence: float = Field(0.999, gt=0.0, lt=1.0)
    max_iters: int = Field(2000, ge=1)


class StoreConfig(_Strict):
    """Compact storage of past frames' local features (see local_store.LocalStore)."""

    dtype: Literal["float16", "int8"] = Field(
        "int8",
        description="descriptor storage: int8 (x127; 1000 40-d features take 46 KB) or "
        "float16 (762 fit in 64 KiB); int8 kept more inliers at equal budget on KITTI",
    )
    max_bytes_per_frame: int = Field(
        65536, ge=256, description="cap; the lowest-scored features are dropped to fit"
    )
    folder: Path | None = Field(
        None, description="keep the local store on disk in this folder (append-only, "
        "memory-mapped, crash-safe: loopclosure/disk_store.py); only candidates are read")
    fsync: bool = Field(
        False, description="on disk: fsync before each commit (survives a power loss, not "
        "only a killed process; slower adds)")


class VerificationConfig(_Strict):
    """Order and pre-checks of the per-candidate verification (detector.py)."""

    ransac_min_matches: int | None = Field(
        None,
        ge=8,
        description="RANSAC only candidates with at least this many ratio-test matches; None: "
        "tau (fewer matches cannot give tau inliers, so decisions are unchanged; inlier counts "
        "below tau are then not computed: set 8 for PR sweeps below tau)",
    )
    screen_fraction: float | None = Field(
        0.3,
        gt=0.0,
        le=1.0,
        description="match a seeded random sample of this fraction of the query's features "
        "first and stop when it shows the candidate is unlikely to reach the matches it needs "
        "(verification.screened_ratio_match); None matches every row (the paper). Picked on "
        "match time alone (benchmarks/match_screen.py): the loss is bounded by screen_alpha",
    )
    screen_alpha: float = Field(
        1e-3,
        gt=0.0,
        lt=0.5,
        description="screening: the most probability with which a candidate that has the "
        "matches it needs is dropped (a hypergeometric tail, data-independent; not tuned)",
    )
    early_stop_tau_factor: float | None = Field(
        None,
        ge=1.0,
        description="stop verifying further candidates (in the walk's order: sampled matches "
        "first) once one has >= factor x tau inliers; it may keep a neighbouring frame where "
        "a later candidate has more inliers. None (default): every candidate that could "
        "matter is verified, the paper's decision. It was 3 until 2026-12-18 (chosen with "
        "synthetic seeds 1 and 2; seed 2 is test data now); without it the screened walk "
        "costs 10-15 % more on revisit queries (benchmarks/match_screen.py, loop_detection.py)",
    )


class LazyConfig(_Strict):
    """Deferred local features (`local_features: lazy`, see detector.py)."""

    z_floor: float | None = Field(
        None,
        description="optional floor on the best candidate's normalised global similarity "
        "z = (s - mean) / std (mean, std: the query's similarities to a reservoir sample of "
        "the searchable frames: relative to the query and the database, not a fixed "
        "similarity); a query below it skips its local pass. None: every query with a "
        "candidate runs it (frames without candidates still defer). Off by default: verified "
        "and unverified queries' z overlap on the select towns (synthetic seeds 1, 2), as do "
        "revisit and new-place queries in the 52,480-frame descriptor model, so no floor was "
        "both safe and useful (benchmarks/results/lazy_features.json, loop_detection.json)",
    )
    reservoir: int = Field(256, ge=8, description="database frames sampled for the z statistics")
    cache_max_mb: float = Field(
        512.0,
        gt=0.0,
        description="without an image provider: lossless PNG copies of frames whose local pass "
        "was deferred; past this size the oldest frame's local pass runs and its image is dropped",
    )


class TemporalConfig(_Strict):
    """Temporal consistency: beta consecutive queries verified to adjacent places."""

    beta: int = Field(2, ge=1, description="queries in the chain, this one included")
    tolerance_frames: int = Field(
        5, ge=0, description="map frames allowed between consecutive queries' matches (the "
        "matches' ranks in id order, so keyframe ids need not be consecutive; "
        "chosen on select; preset `angled-revisits`: 20, for revisits seen at an angle, "
        "loopclosure/splits.py SELECTIONS)"
    )


class AcceptanceConfig(_Strict):
    """When a verified candidate counts as a loop (loopclosure/acceptance.py)."""

    rule: Literal["inliers", "nfa", "relative", "coverage"] = Field(
        "inliers", description="inliers: at least min_inliers (the paper's tau); relative: "
        "tau scaled to the camera's own same-place inliers (relative_alpha below; never "
        "stricter than tau; preset `relative`); nfa: the a-contrario significance of the "
        "inliers given the matches and the image size; coverage: at least min_inliers "
        "inliers spread over min_cells cells of a coverage_grid grid in both images (preset "
        "`coverage`). On the select split (towns at 320x96, 640x192 and 1241x376 and with "
        "turned cameras, co-visible truth; the corridor) coverage and relative at their "
        "loosest parameters with precision 1.0 recall more than inliers (most at 320x96, "
        "where tau 30 recalls 2.5 % less than coverage on each town), but neither lowers the "
        "loop-corrected ATE of the select towns at any of the three sizes "
        "(benchmarks/acceptance_ate.py), so inliers "
        "stays; nfa at its a-contrario default 0 accepts junction look-alikes "
        "(docs/RESULTS.md, benchmarks/detector_splits.py)")
    max_log10_nfa: float = Field(
        0.0, description="nfa rule: accept when log10 NFA <= this (0 = at most one chance "
        "match expected, the a-contrario convention; not tuned)")
    min_inliers: int = Field(
        NFA_MIN_INLIERS, ge=8, description="nfa, relative and coverage rules: inlier floor "
        "(nfa, coverage: also the RANSAC pre-check and early-stop reference in place of tau)")
    relative_alpha: float = Field(
        0.55, gt=0, description="relative rule (the loosest alpha of the sweep 0.05-1.5 with "
        "precision 1.0 on every select set; 0.5 admits a look-alike at 320x96): a query "
        "needs max(min_inliers, min(tau, alpha x k_ref)) inliers, k_ref its inliers against "
        "the frame `relative_gap_s` before it (what a same-place match gives this camera in "
        "this scene: few on small or weakly textured images, many on rich ones; 0 when that "
        "pair fails), tau (min_inliers of the detector) as the cap, so never stricter than "
        "the fixed rule")
    min_cells: int = Field(
        MIN_INLIER_CELLS, ge=1, description="coverage rule: grid cells that must hold an "
        "inlier, in both images (loopclosure/acceptance.py inlier_cells), beside the inlier "
        "floor min_inliers; the loosest of 1-40 with precision 1.0 on every select set (10 "
        "admits a look-alike at 1241x376)")
    coverage_grid: int = Field(
        8, ge=1, le=64, description="coverage rule: the grid is coverage_grid x "
        "coverage_grid cells over each image, whatever its size (set before the study, not "
        "tuned)")
    relative_gap_s: float = Field(
        0.5, gt=0, description="relative rule: the reference frame, max(1, round(gap x fps)) "
        "frames back in the non-search window (no reference there, or without its local "
        "features: tau)")

    @model_validator(mode="after")
    def _reachable(self) -> AcceptanceConfig:
        if self.rule == "coverage" and self.min_cells > self.coverage_grid ** 2:
            raise ValueError(f"min_cells {self.min_cells} can never be met on a "
                             f"{self.coverage_grid} x {self.coverage_grid} grid "
                             f"({self.coverage_grid ** 2} cells): no loop would be accepted")
        return self


class DetectorConfig(_Strict):
    """All FILD++ detector parameters; YAML round trip via from_yaml / to_yaml."""

    features: FeatureConfig = Field(default_factory=FeatureConfig)
    psi_s: float = Field(40.0, ge=0.0, description="non-search window, seconds (x fps frames)")
    n_neighbours: int = Field(5, ge=1, description="paper n: candidates verified per query")
    min_inliers: int = Field(
        30,
        ge=8,
        description="paper tau: RANSAC inliers needed for a verified match (not given in "
        "the paper). First set on the EuRoC / KITTI test data; on the select split (towns at "
        "three image sizes with the co-visible truth, the corridor) 30 is the loosest tau "
        "with precision 1.0 (28 admits a look-alike at 1241x376; loopclosure/splits.py "
        "SELECTIONS)",
    )
    hnsw: HnswConfig = Field(default_factory=HnswConfig)
    matching: MatchingConfig = Field(default_factory=MatchingConfig)
    ransac: RansacConfig = Field(default_factory=RansacConfig)
    store: StoreConfig = Field(default_factory=StoreConfig)
    temporal: TemporalConfig = Field(default_factory=TemporalConfig)
    verification: VerificationConfig = Field(default_factory=VerificationConfig)
    acceptance: AcceptanceConfig = Field(default_factory=AcceptanceConfig)
    local_features: Literal["eager", "lazy"] = Field(
        "eager",
        description="eager: every frame's local pass at its own query (the paper); lazy: only "
        "for queries with a candidate above the z floor, and for stored frames when they "
        "first become a candidate (from an image provider or a PNG cache); same accepted loops "
        "whenever the floor keeps every verified query",
    )
    lazy: LazyConfig = Field(default_factory=LazyConfig)
    seed: int = 0

    def inlier_floor(self) -> int:
        """tau of the pre-checks: min_inliers (rules inliers and relative: the relative rule
        passes its per-query tau instead) or acceptance.min_inliers (nfa, coverage)."""
        return self.acceptance.min_inliers if self.acceptance.rule in ("nfa", "coverage") \
            else self.min_inliers

    def window_frames(self, fps: float) -> int:
        """N_non = psi x phi: frames that stay in the FIFO before becoming searchable."""
        if not fps > 0:
            raise ValueError(f"frame rate must be positive, got {fps}")
        return round(self.psi_s * fps)

    @staticmethod
    def read_yaml_mapping(path: str | Path) -> dict:
        """The top-level mapping of a YAML config file; ValueError naming the file."""
        return read_yaml_mapping(path, ValueError, "detector config")

    @classmethod
    def from_yaml(cls, path: str | Path) -> DetectorConfig:
        """Load a YAML file; unknown keys are an error naming the file.

        A whole-run file (from `fildslam dump-config`) is read through its `detector` section.
        """
        data = cls.read_yaml_mapping(path)
        if isinstance(data.get("detector"), dict) and "features" not in data:
            data = data["detector"]
        try:
            return cls.model_validate(data)
        except Exception as exc:
            raise ValueError(f"{path}: invalid detector config: {exc}") from exc

    def to_yaml(self, path: str | Path | None = None) -> str:
        """YAML text of this config (written to `path` when given)."""
        text = yaml.safe_dump(self.model_dump(mode="json"), sort_keys=False)
        if path is not None:
            Path(path).write_text(text)
        return text
