"""Backbone wrappers with what the extractor needs: taps, channels, input normalisation and the
receptive-field-centre geometry of each tap."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import nn

from loopclosure.features.config import FeatureConfig
from loopclosure.features.efficientnet import (
    TAP_CHANNELS,
    fuse_batchnorm,
    load_efficientnet_lite0,
    package_weights_path,
    same_pad,
)
from loopclosure.features.resnet import ResNet50Conv4, load_resnet50

# Measured defaults (see efficientnet-lite0 notes in loopclosure/features/extractor.py).
DEFAULT_LAYERS = {
    "efficientnet-lite0": {"global": "head", "local": "stage5"},
    "resnet50": {"global": "layer3", "local": "layer3"},
}
IMAGENET_MEAN = (0.485 * 255, 0.456 * 255, 0.406 * 255)
IMAGENET_STD = (0.229 * 255, 0.224 * 255, 0.225 * 255)
#: FeatureConfig.input_normalisation -> (mean, std) on 0..255: ImageNet's, or TF Lite's
#: (x - 127) / 128, the input range EfficientNet-Lite was trained on.
NORMALISATIONS = {"imagenet": (IMAGENET_MEAN, IMAGENET_STD),
                  "tflite": ((127.0,) * 3, (128.0,) * 3)}


@dataclass
class Backbone:
    """A frozen CNN plus its metadata."""

    name: str
    module: nn.Module
    channels: dict[str, int]
    # Input normalisation x' = (x - mean) / std on 0..255 RGB.
    mean: tuple[float, float, float]
    std: tuple[float, float, float]
    weights: str
    checkpoint_heads: dict[str, torch.Tensor] = field(default_factory=dict)
    channels_last: bool = False  # NHWC input: faster depthwise convs on CPU

    def run(self, x: torch.Tensor, taps: tuple[str, ...]) -> dict[str, torch.Tensor]:
        """(B, 3, H, W) normalised input -> {tap: (B, C, h, w)}."""
        if self.name == "resnet50":
            return {"layer3": self.module(x)}
        return self.module(x, taps)

    def normalise(self, grey: np.ndarray) -> torch.Tensor:
        """Grey uint8 (H, W) -> (1, 3, H, W) float tensor, grey replicated to 3 channels."""
        x = torch.from_numpy(np.ascontiguousarray(grey)).float()[None, None].expand(1, 3, -1, -1)
        mean = torch.tensor(self.mean).view(1, 3, 1, 1)
        std = torch.tensor(self.std).view(1, 3, 1, 1)
        x = (x - mean) / std
        return x.contiguous(memory_format=torch.channels_last) if self.channels_last else x

    def normalise_numpy(self, grey: np.ndarray) -> np.ndarray:
        """normalise() as a C-contiguous (1, 3, H, W) float32 array (the exported runtimes'
        input): the same float32 operations, so the same values."""
        g = np.ascontiguousarray(grey).astype(np.float32)
        out = np.empty((1, 3, *g.shape), np.float32)
        for c in range(3):
            np.divide(g - np.float32(self.mean[c]), np.float32(self.std[c]), out=out[0, c])
        return out

    def centre_map(self, tap: str, size: int) -> tuple[float, float]:
        """Cell index i of `tap` -> receptive-field centre a*i + b in input pixel indices, for
        an input of `size` pixels along one axis."""
        a, b = 1.0, 0.0
        for kernel, stride, pad in self._strided(tap):
            before = same_pad(size, kernel, stride)[0] if pad is None else pad
            # x_in = stride * x_out + (kernel - 1) / 2 - before, composed from the input side
            b = b + a * ((kernel - 1) / 2 - before)
            a = a * stride
            size = -(-size // stride) if pad is None else (size + 2 * pad - kernel) // stride + 1
        return a, b

    def _strided(self, tap: str) -> list[tuple[int, int, int | None]]:
        if self.name == "resnet50":
            return list(ResNet50Conv4.strided)
        return [(c.kernel_size[0], c.stride[0], None) for c in self.module.strided_layers(tap)]


def build_backbone(cfg: FeatureConfig) -> Backbone:
    """Load the configured backbone with its weights (clear error when none are available)."""
    if cfg.backbone == "resnet50":
        module, heads = load_resnet50(cfg.checkpoint, cfg.allow_random_weights)
        weights = str(cfg.checkpoint) if cfg.checkpoint else "random (allow_random_weights)"
        return Backbone("resnet50", module, {"layer3": 1024},
                        *NORMALISATIONS[cfg.input_normalisation], weights, heads)
    # The packaged ImageNet weights are always available: never random weights here.
    path = Path(cfg.checkpoint) if cfg.checkpoint is not None else package_weights_path()
    module = fuse_batchnorm(load_efficientnet_lite0(path))
    weights = str(path)
    # Input normalisation: cfg.input_normalisation (the default chosen on select). The stem
    # BatchNorm statistics fit (x - 127) / 128 (TF Lite's input range) more closely, but
    # ImageNet normalisation is 2.2x that contrast.
    # BatchNorm folded + channels-last input: 6.5 s -> 4.4 s for a KITTI local pass on one
    # loaded core (same outputs to 1e-5 relative).
    return Backbone("efficientnet-lite0", module, dict(TAP_CHANNELS),
                    *NORMALISATIONS[cfg.input_normalisation], weights, channels_last=True)
