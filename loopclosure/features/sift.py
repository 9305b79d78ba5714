"""SIFT local features (OpenCV) behind the LocalFeatures interface: L2-normalised 128-d
descriptors (RootSIFT optional), capped at max_features by detector response."""

from __future__ import annotations

import cv2
import numpy as np

from loopclosure.features.heads import l2n
from loopclosure.types import LocalFeatures


class SiftFeatures:
    """cv2.SIFT_create wrapper; deterministic for a given image."""

    dim = 128

    def __init__(self, max_features: int = 1000, rootsift: bool = False) -> None:
        self.max_features = max_features
        self.rootsift = rootsift
        self._sift = cv2.SIFT_create(nfeatures=max_features)

    def extract(self, grey: np.ndarray) -> LocalFeatures:
        """Grey uint8 (H, W) -> LocalFeatures (keypoints in pixels, (N, 128) descriptors)."""
        kps, desc = self._sift.detectAndCompute(grey, None)
        if desc is None or len(kps) == 0:
            return LocalFeatures(np.zeros((0, 2), np.float32), np.zeros((0, 128), np.float32),
                                 np.zeros(0, np.float32))
        resp = np.array([k.response for k in kps], np.float32)
        pts = np.array([k.pt for k in kps], np.float32).reshape(-1, 2)
        order = np.argsort(-resp, kind="stable")[: self.max_features]
        desc = desc[order].astype(np.float32)
        if self.rootsift:  # Arandjelovic & Zisserman 2012: sqrt of the L1-normalised SIFT
            desc = np.sqrt(desc / np.maximum(desc.sum(axis=1, keepdims=True), 1e-12))
        return LocalFeatures(keypoints=pts[order], descriptors=l2n(desc), scores=resp[order])
