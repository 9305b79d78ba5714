"""Configuration of the two-pass feature extractor (FILD++ paper defaults where they apply)."""

from __future__ import annotations

import re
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

    device: "auto" (default) runs on CUDA when torch sees a device, else on the CPU; "cpu";
    "cuda" / "cuda:N" (a clear error without CUDA). runtime: how the CNN runs. "auto" (default)
    is torch on CUDA and on the CPU the fastest installed runtime: OpenVINO (f32), then ONNX
    Runtime, then torch eager (measured in benchmarks/features.py; outputs equal torch's to
    1e-4 relative, tests/test_runtime.py). The exported graphs are cached in cache_dir
    (None: $FILDSLAM_CACHE_DIR, else ~/.cache/fildslam; see export_cache.py). num_threads: the
    CNN's threads (None: the process budget of slam/threads.py, else torch's count).

    pooling: the paper uses GAP; the default is GeM (p=3) because it measured better with the
    shipped EfficientNet-Lite0 (vpr_corridor recall@1 0.766 GeM vs 0.631 GAP, head layer,
    scale 2.0, benchmarks/features.py --accuracy). Set pooling="gap" for the paper's pooling.
    """

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    backbone: Literal["efficientnet-lite0", "resnet50"] = "efficientnet-lite0"
    checkpoint: Path | None = None
    allow_random_weights: bool = False
    global_scale: float = Field(0.5, gt=0.0, le=4.0)
    local_scale: float = Field(1.4, gt=0.0, le=4.0)
    local_max_pixels: int | None = Field(
        None, ge=1024, description="cap on the local pass's input size in pixels: larger "
        "images get a smaller scale than local_scale, so the pass costs the same at any "
        "resolution (the 'realtime' preset); None = always local_scale (the paper)")
    local_min_pixels: int | None = Field(
        None, ge=1024, description="floor on the local pass's input size in pixels: smaller "
        "images get a larger scale than local_scale, so a 160x120 camera still gives enough "
        "feature cells to verify (None = always local_scale)")
    global_min_pixels: int | None = Field(
        None, ge=256, description="floor on the global pass's input size in pixels: smaller "
        "images get a larger scale than global_scale (None = always global_scale)")
    global_layer: str | None = None
    local_layer: str | None = None
    input_normalisation: Literal["imagenet", "tflite"] = Field(
        "imagenet", description="the CNN's input (x - mean) / std on 0..255 grey: ImageNet's "
        "per-channel mean and std, or TF Lite's (x - 127) / 128; heads are fitted on one and "
        "record it (chosen on select, loopclosure/splits.py)")
    pooling: Literal["gap", "gem"] = "gem"
    gem_p: float = Field(3.0, ge=1.0)
    local_method: Literal["attention", "sift", "xfeat"] = "attention"
    score_threshold: float | None = Field(None, ge=0.0)
    max_features: int = Field(1000, ge=1)
    pca_dim: int = Field(40, ge=1)
    pca_whiten: bool | None = None
    rootsift: bool = False
    heads_path: Path | None = None
    device: str = Field("auto", description="auto | cpu | cuda[:N]; auto = CUDA when present")
    runtime: Literal["auto", "torch", "openvino", "onnxruntime"] = Field(
        "auto", description="CNN inference runtime; auto = torch on CUDA, else OpenVINO "
        "(then ONNX Runtime, then torch) on the CPU")
    cache_dir: Path | None = Field(
        None, description="folder of cached CNN exports; None = $FILDSLAM_CACHE_DIR or "
        "~/.cache/fildslam")
    num_threads: int | None = Field(
        None, ge=1, description="CNN threads; None = the process thread budget")
    precision: Literal["f32", "bf16", "int8"] = Field(
        "f32", description="CNN arithmetic: f32 (outputs equal torch's); bf16 through "
        "OpenVINO on CPUs with native bf16 (AVX512-BF16 / AMX; elsewhere it runs in f32 and "
        "says so); int8: the local pass quantised by NNCF (pip install nncf) on generated "
        "calibration images (features/calibration.py), the global pass f32. Both faster, "
        "outputs changed, accuracy measured in docs/RESULTS.md ('Reduced precision')")

    @model_validator(mode="after")
    def _check(self) -> FeatureConfig:
        if self.device not in ("auto", "cpu") and not re.fullmatch(r"cuda(:\d+)?", self.device):
            raise ValueError(f"device must be 'auto', 'cpu' or 'cuda[:N]', got {self.device!r}")
        if self.local_min_pixels is not None and self.local_max_pixels is not None \
                and self.local_min_pixels > self.local_max_pixels:
            raise ValueError(f"local_min_pixels {self.local_min_pixels} is above "
                             f"local_max_pixels {self.local_max_pixels}: no local scale meets both")
        if self.precision != "f32" and self.runtime not in ("auto", "openvino"):
            raise ValueError(f"precision {self.precision} runs through OpenVINO only; runtime "
                             f"is {self.runtime!r} (set runtime: openvino, or precision: f32)")
        if self.precision == "int8" and self.local_method != "attention":
            raise ValueError(f"precision int8 quantises the CNN's local pass; local_method "
                             f"{self.local_method!r} has none (set precision: f32 or bf16)")
        return self
