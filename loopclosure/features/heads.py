"""Attention head (DELF / FILD++: two 1x1 convs, ReLU, softplus) and the PCA reduction of local
descriptors (L2 -> PCA to 40-d [-> whitening] -> L2), plus the heads file they ship in."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

HEADS_FORMAT = "fildslam-heads-v1"


class AttentionHead(nn.Module):
    """Score map alpha(f) = softplus(conv2(relu(conv1(f)))), one non-negative score per cell."""

    def __init__(self, in_channels: int, hidden: int = 256) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(in_channels, hidden, 1)
        self.conv2 = nn.Conv2d(hidden, 1, 1)

    def forward(self, feats: torch.Tensor) -> torch.Tensor:
        """(B, C, h, w) features -> (B, 1, h, w) scores >= 0."""
        return F.softplus(self.conv2(F.relu(self.conv1(feats))))


@dataclass
class PCA:
    """Projection y = ((x - mean) @ components.T) [/ sqrt(eigvals + eps)], then L2."""

    mean: np.ndarray  # (D,)
    components: np.ndarray  # (d, D), rows = principal axes, by decreasing variance
    eigvals: np.ndarray  # (d,) variance along each axis
    whiten: bool = False
    eps: float = 1e-6

    @property
    def dim(self) -> int:
        return int(self.components.shape[0])

    def truncated(self, dim: int) -> PCA:
        """The first `dim` axes."""
        return PCA(self.mean, self.components[:dim], self.eigvals[:dim], self.whiten, self.eps)

    def transform(self, x: np.ndarray) -> np.ndarray:
        """(N, D) L2-normalised descriptors -> (N, d) float32, L2-normalised again."""
        y = (x - self.mean) @ self.components.T
        if self.whiten:
            y = y / np.sqrt(self.eigvals + self.eps)
        return l2n(y.astype(np.float32))

    def to_tensors(self) -> dict[str, torch.Tensor]:
        return {"pca.mean": torch.from_numpy(self.mean.astype(np.float32)),
                "pca.components": torch.from_numpy(self.components.astype(np.float32)),
                "pca.eigvals": torch.from_numpy(self.eigvals.astype(np.float32)),
                "pca.whiten": torch.tensor(int(self.whiten))}

    @classmethod
    def from_tensors(cls, t: dict[str, torch.Tensor], whiten: bool | None = None) -> PCA:
        stored = bool(int(t["pca.whiten"])) if "pca.whiten" in t else False
        return cls(mean=t["pca.mean"].double().numpy(),
                   components=t["pca.components"].double().numpy(),
                   eigvals=t["pca.eigvals"].double().numpy(),
                   whiten=stored if whiten is None else whiten)


def l2n(x: np.ndarray, axis: int = -1) -> np.ndarray:
    """L2-normalise rows (zero rows stay zero)."""
    n = np.linalg.norm(x, axis=axis, keepdims=True)
    return (x / np.maximum(n, 1e-12)).astype(x.dtype, copy=False)


def fit_pca_array(x: np.ndarray, dim: int = 40, whiten: bool = False) -> PCA:
    """PCA of (N, D) rows by SVD of the centred data (float64)."""
    x = np.asarray(x, np.float64)
    if x.ndim != 2 or x.shape[0] <= dim or x.shape[1] < dim:
        raise ValueError(f"PCA to {dim}-d needs more than {dim} rows of >= {dim} dims, "
                         f"got {x.shape}")
    if not np.isfinite(x).all():
        raise ValueError("PCA input contains NaN or inf")
    mean = x.mean(axis=0)
    _, s, vt = np.linalg.svd(x - mean, full_matrices=False)
    comps = vt[:dim]
    # Deterministic sign: largest-magnitude entry of each axis positive.
    signs = np.sign(comps[np.arange(dim), np.abs(comps).argmax(axis=1)])
    comps = comps * signs[:, None]
    eig = (s[:dim] ** 2) / (x.shape[0] - 1)
    return PCA(mean=mean, components=comps, eigvals=eig, whiten=whiten)


@dataclass
class Heads:
    """What a heads file holds: attention weights, PCA and metadata (all optional)."""

    attention: dict[str, torch.Tensor] | None = None
    pca: PCA | None = None
    meta: dict = field(default_factory=dict)


def save_heads(path: str | Path, heads: Heads) -> None:
    """Save as a flat dict of tensors + a metadata dict of plain types (weights_only safe)."""
    obj: dict = {"format": HEADS_FORMAT, "meta": dict(heads.meta)}
    if heads.attention is not None:
        obj.update({f"attention.{k}": v.detach().cpu().float()
                    for k, v in heads.attention.items()})
    if heads.pca is not None:
        obj.update(heads.pca.to_tensors())
    torch.save(obj, Path(path))


def split_heads(tensors: dict, source: str) -> Heads:
    """Build Heads from a dict with 'attention.*' / 'pca.*' keys."""
    att = {k.removeprefix("attention."): v for k, v in tensors.items()
           if k.startswith("attention.")}
    pca_keys = {"pca.mean", "pca.components", "pca.eigvals"}
    have = pca_keys & set(tensors)
    if have and have != pca_keys:
        raise ValueError(f"{source}: incomplete PCA entries {sorted(have)}; need {sorted(pca_keys)}")
    pca = PCA.from_tensors(tensors) if have else None
    return Heads(attention=att or None, pca=pca, meta=dict(tensors.get("meta", {}) or {}))


def load_heads(path: str | Path) -> Heads:
    """Load a heads file written by save_heads (torch.load weights_only=True)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"heads file not found: {path}")
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        raise ValueError(f"{path}: cannot read heads file ({type(exc).__name__}: {exc})") from exc
    if not isinstance(obj, dict) or obj.get("format") != HEADS_FORMAT:
        raise ValueError(f"{path}: not a fildslam heads file (format != {HEADS_FORMAT!r})")
    return split_heads(obj, str(path))
