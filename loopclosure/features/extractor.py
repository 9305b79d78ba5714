"""Two-pass FILD++ feature extractor: one network, a global pass at s_g and a local pass at s_l.

Global: backbone tap at image scale s_g, global-average (or GeM) pooled, L2-normalised.
Local: dense tap at scale s_l; each cell is a keypoint at its receptive-field centre (original
pixels); cells scored by the attention head (or by feature L2 norm when no trained attention
weights exist), kept where score > threshold, capped at max_features by score, then
L2 -> PCA -> L2.

EfficientNet-Lite0 layers (benchmarks/features.py --accuracy): global = "head" (1280-d,
stride 32, GeM), chosen on the vpr_corridor select queries (loopclosure/splits.py);
local = "stage5" (112 ch, stride 16), first chosen on the EuRoC pairs (now a test item), then
re-chosen on the select split against stage4 and stage6 heads fitted the same way
(loopclosure/splits.py SELECTIONS; docs/RESULTS.md, "Honest model selection").

The backbone passes run through a runner (loopclosure/features/runtime.py): torch eager, or
the same network exported to OpenVINO / ONNX Runtime (FeatureConfig.runtime; outputs equal
torch's to 1e-4 relative). Everything after the backbone (pooling, attention, selection, PCA)
is the same code for every runtime.
"""

from __future__ import annotations

import logging
from pathlib import Path

import cv2
import numpy as np
import torch

from loopclosure.features.backbones import DEFAULT_LAYERS, Backbone, build_backbone
from loopclosure.features.calibration import calibration_images
from loopclosure.features.config import FeatureConfig
from loopclosure.features.heads import PCA, AttentionHead, Heads, l2n, load_heads, split_heads
from loopclosure.features.runtime import (
    GlobalNet,
    LocalNet,
    make_runner,
    resolve_device,
    resolve_runtime,
)
from loopclosure.types import LocalFeatures

log = logging.getLogger(__name__)
WEIGHTS_DIR = Path(__file__).resolve().parents[1] / "weights"
SHIPPED_HEADS = {"efficientnet-lite0": WEIGHTS_DIR / "efficientnet_lite0_heads.pt"}
L2_SOURCE = "l2-norm (no trained attention weights)"
DELF_THRESHOLD = 15.0  # the paper's delta, for DELF-trained attention scores


def validate_image(image: np.ndarray) -> np.ndarray:
    """Check an image and return it as contiguous grey uint8 (H, W); colour is taken as BGR."""
    if not isinstance(image, np.ndarray):
        raise ValueError(  # noqa: TRY004 - the API contract: bad images raise ValueError
            f"image must be a numpy array, got {type(image).__name__}")
    if image.ndim == 3 and image.shape[2] == 1:
        image = image[..., 0]
    if image.ndim not in (2, 3) or (image.ndim == 3 and image.shape[2] != 3):
        raise ValueError(f"image must be H x W or H x W x 3, got shape {image.shape}")
    if image.size == 0 or min(image.shape[:2]) < 2:
        raise ValueError(f"image is empty or degenerate: shape {image.shape}")
    if image.dtype != np.uint8:
        if np.issubdtype(image.dtype, np.floating) and not np.isfinite(image).all():
            raise ValueError(f"image contains NaN/inf values (dtype {image.dtype})")
        raise ValueError(f"image must be uint8 (0..255), got dtype {image.dtype}")
    if image.ndim == 3:
        image = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    return np.ascontiguousarray(image)


def resize(grey: np.ndarray, scale: float) -> np.ndarray:
    """Resize by `scale` (area for shrinking, bilinear for enlarging), at least 2x2 pixels."""
    if scale == 1.0:
        return grey
    h, w = grey.shape
    size = (max(2, round(w * scale)), max(2, round(h * scale)))
    interp = cv2.INTER_AREA if scale < 1.0 else cv2.INTER_LINEAR
    return cv2.resize(grey, size, interpolation=interp)


class FeatureExtractor:
    """Global + attention-selected local CNN features from one backbone (see module doc)."""

    def __init__(self, cfg: FeatureConfig, backbone: Backbone, heads: Heads,
                 heads_file: str | None, device: str = "cpu", runtime: str = "torch") -> None:
        self.cfg = cfg
        self.backbone = backbone
        self.device = device  # resolved (runtime.resolve_device): never "auto"
        self.runtime = runtime  # resolved (runtime.resolve_runtime)
        self._attention: AttentionHead | None = None
        self.runner = None
        layers = DEFAULT_LAYERS[cfg.backbone]
        self.global_layer = cfg.global_layer or layers["global"]
        self.local_layer = cfg.local_layer or layers["local"]
        for tap in (self.global_layer, self.local_layer):
            if tap not in backbone.channels:
                raise ValueError(f"{cfg.backbone} has no layer {tap!r}; "
                                 f"choose from {sorted(backbone.channels)}")
        self.heads_file = heads_file
        self.meta = heads.meta
        fitted_on = heads.meta.get("input_normalisation", "imagenet")  # older heads: ImageNet
        if (heads.attention is not None or heads.pca is not None) \
                and fitted_on != cfg.input_normalisation:
            raise ValueError(f"{heads_file or backbone.weights}: heads fitted on "
                             f"{fitted_on!r} input, the config asks for "
                             f"{cfg.input_normalisation!r} (features.input_normalisation)")
        self.attention = None
        self.attention_source = L2_SOURCE
        head_layer = heads.meta.get("layer", self.local_layer)
        if heads.attention is not None and head_layer != self.local_layer:
            log.warning("%s: heads were fitted on layer %s, not %s: not using them",
                        heads_file, head_layer, self.local_layer)
            heads = Heads(meta=heads.meta)
        if heads.attention is not None:
            self.attention = _load_attention(heads.attention, backbone.channels[self.local_layer],
                                             heads_file or backbone.weights)
            self.attention_source = f"trained attention head ({heads_file or backbone.weights})"
        self.pca: PCA | None = None
        if heads.pca is not None and heads.pca.components.shape[1] == \
                backbone.channels[self.local_layer]:
            self.pca = heads.pca
            if cfg.pca_whiten is not None:
                self.pca.whiten = cfg.pca_whiten
            if self.pca.dim < cfg.pca_dim:
                raise ValueError(f"{heads_file}: PCA has {self.pca.dim} dims < pca_dim "
                                 f"{cfg.pca_dim}")
            self.pca = self.pca.truncated(cfg.pca_dim)
        if cfg.score_threshold is not None:
            self.score_threshold = float(cfg.score_threshold)
        elif self.attention is None:
            self.score_threshold = 0.0  # L2-norm scores: no calibrated delta, keep top-N
        else:
            self.score_threshold = float(heads.meta.get("score_threshold", DELF_THRESHOLD))
        self._warn_fallbacks()
        self._local_backend = None
        if cfg.local_method != "attention":
            self._local_backend = _make_local_backend(cfg, device)
        self._build_runner()

    @property
    def attention(self) -> AttentionHead | None:
        return self._attention

    @attention.setter
    def attention(self, head: AttentionHead | None) -> None:
        """Replacing the head (fit.py does) rebuilds the runner, so the local pass uses it."""
        self._attention = None if head is None else head.to(self.device).eval()
        if self.runner is not None:
            self._build_runner()

    def _build_runner(self) -> None:
        nets = {"global": GlobalNet(self.backbone, self.global_layer, self.cfg.pooling,
                                    self.cfg.gem_p),
                "local": LocalNet(self.backbone, self.local_layer, self._attention)}
        self.runner = make_runner(nets, self.backbone, self.runtime, self.device,
                                  self.cfg.cache_dir, self.cfg.num_threads, self.cfg.precision,
                                  self._calibration_inputs)

    def _calibration_inputs(self) -> list[np.ndarray]:
        """The int8 local pass's calibration inputs: the generated images
        (features/calibration.py) at this extractor's local scale, normalised."""
        return [self.backbone.normalise_numpy(resize(img, self.local_scale_for(img.shape)))
                for img in calibration_images()]

    def _warn_fallbacks(self) -> None:
        if self.cfg.local_method != "attention":
            return
        if self.attention is None:
            log.warning("%s local features: scoring by %s; threshold %.3g",
                        self.cfg.backbone, L2_SOURCE, self.score_threshold)
        if self.pca is None:
            log.warning("%s local features: no PCA for layer %s; descriptors stay %d-d "
                        "(fit one with loopclosure.features.fit)", self.cfg.backbone,
                        self.local_layer, self.backbone.channels[self.local_layer])

    @property
    def global_dim(self) -> int:
        return self.backbone.channels[self.global_layer]

    @property
    def local_dim(self) -> int:
        if self._local_backend is not None:
            return self._local_backend.dim
        if self.pca is None:
            return self.backbone.channels[self.local_layer]
        return self.cfg.pca_dim

    def describe(self) -> dict:
        """What is running: backbone, layers, scales, attention/PCA sources, weight files."""
        return {
            "backbone": self.cfg.backbone, "weights": self.backbone.weights,
            "device": self.device, "runtime": self.runtime,
            "global_layer": self.global_layer, "global_dim": self.global_dim,
            "global_scale": self.cfg.global_scale, "pooling": self.cfg.pooling,
            "local_method": self.cfg.local_method, "local_layer": self.local_layer,
            "local_scale": self.cfg.local_scale, "local_max_pixels": self.cfg.local_max_pixels,
            "local_min_pixels": self.cfg.local_min_pixels,
            "global_min_pixels": self.cfg.global_min_pixels,
            "local_dim": self.local_dim,
            "attention_source": self.attention_source if self.cfg.local_method == "attention"
            else self.cfg.local_method,
            "score_threshold": self.score_threshold, "max_features": self.cfg.max_features,
            "pca": None if self.pca is None else {"dim": self.cfg.pca_dim,
                                                  "whiten": self.pca.whiten},
            "heads_file": self.heads_file, "heads_meta": self.meta,
        }

    def local_scale_for(self, shape: tuple[int, ...]) -> float:
        """The local pass's scale for an image of this (H, W): local_scale, lowered where
        local_max_pixels caps the resized image's area, raised where local_min_pixels
        floors it."""
        return _bounded_scale(shape, self.cfg.local_scale, self.cfg.local_min_pixels,
                              self.cfg.local_max_pixels)

    def global_scale_for(self, shape: tuple[int, ...]) -> float:
        """The global pass's scale: global_scale, raised where global_min_pixels floors the
        resized image's area."""
        return _bounded_scale(shape, self.cfg.global_scale, self.cfg.global_min_pixels, None)

    # ---------------------------------------------------------------- passes
    def local_maps(self, grey: np.ndarray) -> tuple[np.ndarray, np.ndarray, tuple[int, int]]:
        """The local pass on a grey image: features (C, h, w), scores (h, w) float32 and the
        resized image's (H, W)."""
        img = resize(grey, self.local_scale_for(grey.shape))
        fmap, scores = self.runner.run("local", img)
        return fmap[0], scores[0, 0], img.shape

    def extract_global(self, image: np.ndarray) -> np.ndarray:
        """(D,) float32 L2-normalised global descriptor."""
        grey = validate_image(image)
        (pooled,) = self.runner.run("global", resize(grey, self.global_scale_for(grey.shape)))
        return l2n(pooled[0].astype(np.float64)).astype(np.float32)

    def extract_local(self, image: np.ndarray) -> LocalFeatures:
        """Keypoints (N, 2) float32 original pixels, descriptors (N, D) L2-normalised, scores."""
        grey = validate_image(image)
        if self._local_backend is not None:
            return self._local_backend.extract(grey)
        kps, desc, scores = self.local_raw(grey)
        if self.pca is not None:
            desc = self.pca.transform(desc)
        return LocalFeatures(keypoints=kps, descriptors=np.ascontiguousarray(desc, np.float32),
                             scores=scores)

    def local_raw(self, grey: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Selected cells before PCA: keypoints, L2-normalised float64 backbone descriptors,
        scores (for fitting PCA and calibrating the threshold). Cells with score > threshold,
        by decreasing score (ties in cell order), at most max_features."""
        fmap, scores, shape = self.local_maps(grey)
        w = scores.shape[1]
        flat = scores.ravel()
        keep = np.flatnonzero(flat > self.score_threshold)
        keep = keep[np.argsort(-flat[keep], kind="stable")[: self.cfg.max_features]]
        desc = l2n(fmap.reshape(fmap.shape[0], -1)[:, keep].T.astype(np.float64))
        kps = self._keypoints(keep // w, keep % w, shape, grey.shape)
        return kps, desc, flat[keep].astype(np.float32)

    def extract(self, image: np.ndarray) -> tuple[np.ndarray, LocalFeatures]:
        """Both passes: (global descriptor, local features)."""
        grey = validate_image(image)
        return self.extract_global(grey), self.extract_local(grey)

    def _keypoints(self, rows: np.ndarray, cols: np.ndarray, scaled: tuple[int, int],
                   original: tuple[int, int]) -> np.ndarray:
        """Receptive-field centres of cells, mapped back to original-image pixels."""
        ay, by = self.backbone.centre_map(self.local_layer, scaled[0])
        ax, bx = self.backbone.centre_map(self.local_layer, scaled[1])
        u, v = ax * cols + bx, ay * rows + by  # pixel indices in the resized image
        sx, sy = original[1] / scaled[1], original[0] / scaled[0]
        x = (u + 0.5) * sx - 0.5  # half-pixel-centre convention of cv2.resize
        y = (v + 0.5) * sy - 0.5
        return np.stack([x, y], axis=1).astype(np.float32).reshape(-1, 2)


def _load_attention(state: dict, channels: int, source: str) -> AttentionHead:
    hidden = int(state["conv1.weight"].shape[0]) if "conv1.weight" in state else 256
    head = AttentionHead(channels, hidden)
    try:
        head.load_state_dict(state, strict=True)
    except RuntimeError as exc:
        raise ValueError(f"{source}: attention weights do not fit a {channels}-channel "
                         f"layer: {exc}") from exc
    return head.eval()


def _make_local_backend(cfg: FeatureConfig, device: str):
    if cfg.local_method == "sift":
        from loopclosure.features.sift import SiftFeatures

        return SiftFeatures(cfg.max_features, rootsift=cfg.rootsift)
    from loopclosure.features.xfeat import XFeatFeatures

    return XFeatFeatures(cfg.max_features, device=device)


def _resolve_heads(cfg: FeatureConfig, backbone: Backbone) -> tuple[Heads, str | None]:
    if cfg.heads_path is not None:
        return load_heads(cfg.heads_path), str(cfg.heads_path)
    if backbone.checkpoint_heads:
        return split_heads(backbone.checkpoint_heads, str(cfg.checkpoint)), str(cfg.checkpoint)
    shipped = SHIPPED_HEADS.get(cfg.backbone)
    if shipped is not None and shipped.is_file() and cfg.checkpoint is None:
        return load_heads(shipped), str(shipped)
    return Heads(), None


def build_extractor(cfg: FeatureConfig | None = None) -> FeatureExtractor:
    """Build the configured extractor (loads backbone weights and heads; errors are clear)."""
    cfg = cfg or FeatureConfig()
    device = resolve_device(cfg.device)
    runtime = resolve_runtime(cfg.runtime, device)
    if cfg.precision != "f32" and runtime != "openvino":  # bf16 / int8: OpenVINO only
        raise ValueError(f"precision {cfg.precision} runs through OpenVINO only, and the CNN "
                         f"would run on {runtime} ({device}); install openvino or set "
                         "precision: f32")
    if cfg.num_threads is not None and runtime == "torch":
        torch.set_num_threads(cfg.num_threads)  # process-wide torch setting
    backbone = build_backbone(cfg)
    backbone.module.to(device)
    heads, heads_file = _resolve_heads(cfg, backbone)
    return FeatureExtractor(cfg, backbone, heads, heads_file, device, runtime)


def _bounded_scale(shape: tuple[int, ...], scale: float, floor: int | None,
                   cap: int | None) -> float:
    """`scale`, changed so that the resized area lies in [floor, cap] pixels."""
    area = float(shape[0]) * float(shape[1])
    if cap is not None and area * scale**2 > cap:
        scale = float(np.sqrt(cap / area))
    if floor is not None and area * scale**2 < floor:
        scale = float(np.sqrt(floor / area))
    return scale
