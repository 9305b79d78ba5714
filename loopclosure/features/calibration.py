"""Images to calibrate the int8 local pass on (`FeatureConfig.precision: int8`).

Post-training quantisation needs inputs whose activations span what real frames give. They
are generated here, seeded and deterministic, so that the quantised model is the same on
every machine and never depends on a data set being present: grey images with a 1/f
amplitude spectrum (the statistics of natural images) and flat-intensity rectangles
(edges and corners, what the attention head keeps). What this calibration costs against f32
on real images is measured in benchmarks/precision.py (docs/RESULTS.md).
"""

from __future__ import annotations

import numpy as np

CALIBRATION_VERSION = "1f-rectangles-v1"  # part of the int8 export's cache key


def calibration_image(seed: int, height: int = 192, width: int = 640) -> np.ndarray:
    """One (height, width) uint8 grey calibration image."""
    rng = np.random.default_rng(seed)
    fy = np.fft.fftfreq(height)[:, None]
    fx = np.fft.fftfreq(width)[None, :]
    f = np.sqrt(fx**2 + fy**2)
    f[0, 0] = 1.0
    spectrum = (rng.normal(size=(height, width)) + 1j * rng.normal(size=(height, width))) / f
    img = np.real(np.fft.ifft2(spectrum))
    img = (img - img.mean()) / img.std()
    for _ in range(int(rng.integers(5, 20))):
        y0, x0 = int(rng.integers(0, height)), int(rng.integers(0, width))
        y1 = y0 + int(rng.integers(5, height // 2))
        x1 = x0 + int(rng.integers(5, width // 3))
        img[y0:y1, x0:x1] = rng.normal() * 1.5
    return np.clip(128.0 + 45.0 * img, 0, 255).astype(np.uint8)


def calibration_images(n: int = 24) -> list[np.ndarray]:
    """The calibration set: n images, seeds 0 .. n-1."""
    return [calibration_image(seed) for seed in range(n)]
