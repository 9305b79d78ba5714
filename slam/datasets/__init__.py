"""Dataset loaders: every source becomes a lazy `Sequence` of `Frame`s.

Kept light: importing `slam.datasets` loads only the base types and the factory; the
loaders (and the synthetic-world package) are imported when first used.
"""

from slam.datasets.base import Calibration, DatasetError, Frame, Sequence
from slam.datasets.factory import available_kinds, load_sequence, register_loader

__all__ = [
    "Calibration",
    "DatasetError",
    "Frame",
    "Sequence",
    "available_kinds",
    "load_sequence",
    "register_loader",
]
