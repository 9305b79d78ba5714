"""ResNet50 stem + layer1..layer3 (1024 channels, stride 16), the FILD++ / DELF backbone, in plain
torch with torchvision's parameter names (conv1, bn1, layer1.0.conv1, ..., downsample.0/1), so a
torchvision ImageNet state dict or a converted DELF/FILD++ checkpoint loads directly.

No ResNet50 weights ship with fildslam (none are available offline): the user gives a checkpoint.
"""

from __future__ import annotations

from pathlib import Path
from typing import ClassVar

import torch
import torch.nn.functional as F
from torch import nn

NO_WEIGHTS_MESSAGE = (
    "no ResNet50 weights ship with fildslam and none can be downloaded offline: pass "
    "FeatureConfig(backbone='resnet50', checkpoint='path/to/resnet50.pth') with a torchvision "
    "ImageNet state dict (e.g. resnet50-0676ba61.pth, saved with torch.save(model.state_dict())) "
    "or a converted DELF/FILD++ checkpoint; use backbone='efficientnet-lite0' for the shipped "
    "default"
)
# Keys of a full ResNet50 / DELF checkpoint that the stride-16 backbone does not use.
IGNORED_PREFIXES = ("fc.", "layer4.")
HEAD_PREFIXES = ("attention.", "pca.")


class Bottleneck(nn.Module):
    """torchvision Bottleneck (v1.5: stride on the 3x3 conv)."""

    def __init__(self, cin: int, width: int, stride: int) -> None:
        super().__init__()
        cout = width * 4
        self.conv1 = nn.Conv2d(cin, width, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(width)
        self.conv2 = nn.Conv2d(width, width, 3, stride, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(width)
        self.conv3 = nn.Conv2d(width, cout, 1, bias=False)
        self.bn3 = nn.BatchNorm2d(cout)
        self.downsample: nn.Sequential | None = None
        if stride != 1 or cin != cout:
            self.downsample = nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False),
                                            nn.BatchNorm2d(cout))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = F.relu(self.bn1(self.conv1(x)))
        y = F.relu(self.bn2(self.conv2(y)))
        y = self.bn3(self.conv3(y))
        idt = x if self.downsample is None else self.downsample(x)
        return F.relu(y + idt)


def _layer(cin: int, width: int, blocks: int, stride: int) -> nn.Sequential:
    mods = [Bottleneck(cin, width, stride)]
    mods += [Bottleneck(width * 4, width, 1) for _ in range(blocks - 1)]
    return nn.Sequential(*mods)


class ResNet50Conv4(nn.Module):
    """ResNet50 up to layer3 (conv4_x): 1024 channels at stride 16."""

    channels = 1024
    # (kernel, stride, padding) of every strided layer on the path, for receptive-field centres.
    strided: ClassVar[list[tuple[int, int, int]]] = [(7, 2, 3), (3, 2, 1), (3, 2, 1), (3, 2, 1)]

    def __init__(self) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(3, 64, 7, 2, 3, bias=False)
        self.bn1 = nn.BatchNorm2d(64)
        self.layer1 = _layer(64, 64, 3, 1)
        self.layer2 = _layer(256, 128, 4, 2)
        self.layer3 = _layer(512, 256, 6, 2)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = F.relu(self.bn1(self.conv1(x)))
        x = F.max_pool2d(x, 3, 2, 1)
        return self.layer3(self.layer2(self.layer1(x)))


def read_state_dict(path: str | Path) -> dict[str, torch.Tensor]:
    """Read a state dict (or {"state_dict": ...} / {"model": ...}) with weights_only=True."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint not found: {path}")
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # corrupt file or pickled objects beyond plain tensors
        raise ValueError(f"{path}: cannot read as a torch state dict with weights_only=True "
                         f"({type(exc).__name__}: {exc})") from exc
    for key in ("state_dict", "model"):
        if isinstance(obj, dict) and isinstance(obj.get(key), dict):
            obj = obj[key]
    if not isinstance(obj, dict) or not all(isinstance(v, torch.Tensor) for v in obj.values()):
        raise ValueError(f"{path}: expected a dict of tensors (a state dict), got {type(obj)}")
    return {k.removeprefix("module."): v for k, v in obj.items()}


def split_checkpoint(state: dict[str, torch.Tensor]) -> tuple[dict, dict]:
    """Split into (backbone keys, head keys 'attention.*'/'pca.*'); drop fc/layer4 keys."""
    backbone, heads = {}, {}
    for key, value in state.items():
        key = key.removeprefix("backbone.")
        if key.startswith(IGNORED_PREFIXES):
            continue
        (heads if key.startswith(HEAD_PREFIXES) else backbone)[key] = value
    return backbone, heads


def load_resnet50(checkpoint: str | Path | None, allow_random_weights: bool = False
                  ) -> tuple[ResNet50Conv4, dict[str, torch.Tensor]]:
    """Build the backbone and load `checkpoint`; returns (model, optional head tensors)."""
    model = ResNet50Conv4()
    if checkpoint is None:
        if not allow_random_weights:
            raise ValueError(NO_WEIGHTS_MESSAGE)
        return model.eval(), {}
    backbone, heads = split_checkpoint(read_state_dict(checkpoint))
    expected = set(model.state_dict())
    missing = sorted(expected - set(backbone))
    unexpected = sorted(set(backbone) - expected)
    if missing or unexpected:
        raise ValueError(
            f"{checkpoint}: not a torchvision-named ResNet50 state dict: "
            f"{len(missing)} missing keys (e.g. {missing[:3]}), {len(unexpected)} unexpected "
            f"keys (e.g. {unexpected[:3]}); expected conv1/bn1/layer1..layer3 names, optional "
            f"fc./layer4. (ignored) and attention./pca. entries")
    try:
        model.load_state_dict(backbone, strict=True)
    except RuntimeError as exc:  # shape mismatch
        raise ValueError(f"{checkpoint}: ResNet50 tensor shapes do not match: {exc}") from exc
    return model.eval(), heads
