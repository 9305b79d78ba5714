"""FILD++ feature extraction: backbones, attention + PCA heads, the two-pass extractor, and SIFT /
XFeat local-feature backends.

    from loopclosure.features import FeatureConfig, build_extractor
    ext = build_extractor(FeatureConfig())
    g, local = ext.extract(grey_uint8)
"""

from loopclosure.features.config import FeatureConfig
from loopclosure.features.extractor import FeatureExtractor, build_extractor, validate_image

__all__ = ["FeatureConfig", "FeatureExtractor", "build_extractor", "validate_image"]
