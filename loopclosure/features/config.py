"""Configuration of the two-pass feature extractor (FILD++ paper defaults where they apply)."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator


class FeatureConfig(BaseModel):
    """Global + local feature extraction.

    Paper values: s_g = 0.5, s_l = 1.4, delta = 15 (DELF-trained scores), at most 1000 local
    features, PCA to 40-d. `score_threshold=None` means "the value stored with the heads"
    (for the shipped EfficientNet-Lite0 head it was set by measurement, see
    loopclosure/features/fit.py); a number overrides it. global_layer / local_layer None
    mean the backbone's measured defaults (backbones.DEFAULT_LAYERS).

    pooling: the paper uses GAP; the default is GeM (p=3) because it measured better with the
    shipped EfficientNet-Lite0 (vpr_corridor recall@1 0.766 GeM vs 0.631 GAP, head layer,
    scale 2.0, benchmarks/features.py --accuracy). Set pooling="gap" for the paper's pooling.
    """

    model_config = ConfigDict(extra="forbid")

    backbone: Literal["efficientnet-lite0", "resnet50"] = "efficientnet-lite0"
    checkpoint: Path | None = None
    allow_random_weights: bool = False
    global_scale: float = Field(0.5, gt=0.0, le=4.0)
    local_scale: float = Field(1.4, gt=0.0, le=4.0)
    global_layer: str | None = None
    local_layer: str | None = None
    pooling: Literal["gap", "gem"] = "gem"
    gem_p: float = Field(3.0, ge=1.0)
    local_method: Literal["attention", "sift", "xfeat"] = "attention"
    score_threshold: float | None = Field(None, ge=0.0)
    max_features: int = Field(1000, ge=1)
    pca_dim: int = Field(40, ge=1)
    pca_whiten: bool | None = None
    rootsift: bool = False
    heads_path: Path | None = None
    device: str = "cpu"
    num_threads: int | None = Field(None, ge=1)

    @model_validator(mode="after")
    def _check(self) -> FeatureConfig:
        if self.device != "cpu" and not self.device.startswith("cuda"):
            raise ValueError(f"device must be 'cpu' or 'cuda[:N]', got {self.device!r}")
        return self
