"""Training of the attention head as in DELF / FILD++ (paper, "Training Strategy"): the backbone
is frozen, the attention scores weight the L2-normalised local features, their mean goes to a
linear classifier, cross-entropy loss, SGD (lr 0.01 halved every 10 epochs, 20 epochs).

Dataset: an image folder `root/class_name/*.jpg|png`, one class per place. Backbone features
are computed once (frozen backbone); each step trains on a random crop of the cached feature
map (augmentation, 50-100 % per side), so training is cheap and deterministic for a seed.
The hidden width is 256 (DELF: 512) to keep CPU training short; SGD momentum 0.9, batch 16.
"""

from __future__ import annotations

import logging
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from loopclosure.features.backbones import Backbone
from loopclosure.features.extractor import resize
from loopclosure.features.heads import AttentionHead

log = logging.getLogger(__name__)
IMAGE_SUFFIXES = {".jpg", ".jpeg", ".png"}


def list_image_folder(root: str | Path) -> tuple[list[Path], list[int], list[str]]:
    """(image paths, class ids, class names) of `root/class/*`; clear errors if malformed."""
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"dataset folder not found: {root}")
    classes, paths, labels = [], [], []
    for folder in sorted(p for p in root.iterdir() if p.is_dir()):
        files = sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        if not files:
            log.warning("%s: class folder without images, skipped", folder)
            continue
        paths += files
        labels += [len(classes)] * len(files)
        classes.append(folder.name)
    if len(classes) < 2 or not paths:
        raise ValueError(f"{root}: need >= 2 class folders with images (root/class/*.png|jpg), "
                         f"found {len(classes)} classes, {len(paths)} images")
    return paths, labels, classes


def read_grey(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise ValueError(f"cannot read image {path} (missing or corrupt)")
    return img


@torch.no_grad()  # not inference_mode: the cached tensors feed autograd later
def cache_features(backbone: Backbone, paths: list[Path], layer: str, scale: float
                   ) -> list[torch.Tensor]:
    """Frozen backbone features (C, h, w) of each image at `scale`."""
    out = []
    for k, p in enumerate(paths):
        x = backbone.normalise(resize(read_grey(p), scale))
        out.append(backbone.run(x, (layer,))[layer][0].clone())
        if (k + 1) % 50 == 0:
            log.info("cached backbone features of %d / %d images", k + 1, len(paths))
    return out


def _random_crop(f: torch.Tensor, gen: torch.Generator, min_frac: float = 0.5) -> torch.Tensor:
    _, h, w = f.shape
    ch = max(1, int(h * (min_frac + (1 - min_frac) * torch.rand(1, generator=gen).item())))
    cw = max(1, int(w * (min_frac + (1 - min_frac) * torch.rand(1, generator=gen).item())))
    y0 = int(torch.randint(0, h - ch + 1, (1,), generator=gen))
    x0 = int(torch.randint(0, w - cw + 1, (1,), generator=gen))
    return f[:, y0:y0 + ch, x0:x0 + cw]


def attention_logits(head: AttentionHead, fc: nn.Linear, f: torch.Tensor) -> torch.Tensor:
    """Logits y = W * mean_n(alpha(f_n) * f_n / |f_n|) for one (C, h, w) feature map."""
    feats = F.normalize(f[None], dim=1)
    alpha = head(f[None])
    pooled = (alpha * feats).mean(dim=(2, 3))
    return fc(pooled)[0]


def train_attention(backbone: Backbone, dataset_dir: str | Path, epochs: int = 20,
                    lr: float = 0.01, seed: int = 0, layer: str = "stage5",
                    scale: float = 1.0, batch_size: int = 16, hidden: int = 256
                    ) -> dict[str, torch.Tensor]:
    """Train an attention head on frozen `backbone` features; return its state dict.

    Logs the final training accuracy. Deterministic for a given seed.
    """
    paths, labels, classes = list_image_folder(dataset_dir)
    torch.manual_seed(seed)
    gen = torch.Generator().manual_seed(seed)
    feats = cache_features(backbone, paths, layer, scale)
    channels = feats[0].shape[0]
    head = AttentionHead(channels, hidden)
    fc = nn.Linear(channels, len(classes))
    params = list(head.parameters()) + list(fc.parameters())
    opt = torch.optim.SGD(params, lr=lr, momentum=0.9, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.StepLR(opt, step_size=10, gamma=0.5)
    y = torch.tensor(labels)
    for epoch in range(epochs):
        order = torch.randperm(len(paths), generator=gen)
        total, correct = 0.0, 0
        for start in range(0, len(order), batch_size):
            idx = order[start:start + batch_size]
            logits = torch.stack([attention_logits(head, fc, _random_crop(feats[i], gen))
                                  for i in idx.tolist()])
            loss = F.cross_entropy(logits, y[idx])
            opt.zero_grad()
            loss.backward()
            opt.step()
            total += loss.item() * len(idx)
            correct += int((logits.argmax(1) == y[idx]).sum())
        sched.step()
        log.info("attention epoch %d: loss %.4f, train accuracy %.3f", epoch + 1,
                 total / len(paths), correct / len(paths))
    return {k: v.detach().clone() for k, v in head.state_dict().items()}
