"""LocalStore: compact local features of past frames, in memory or in an append-only,
crash-safe, memory-mapped file (`store.folder`; loopclosure/disk_store.py).

Local-feature storage, per feature: keypoints as uint16 of round(2 x): exact for integer and
half-integer positions, at most 0.25 px rounding otherwise (the CNN extractor's receptive-field
centres at local scale 1.4 are not on a half-pixel grid, SIFT is sub-pixel); coordinates
0..32767.5 px, border values down to -1 px are clipped to 0. Descriptors as int8 (default;
x127, re-normalised on read, max abs error 0.004) or float16; scores float16. A frame is capped
at `max_bytes_per_frame` (64 KiB) by keeping its highest-scored features: with D = 40 that is
1424 features in int8 (46 B each, so all 1000 fit in 46 KB) or 762 in float16 (86 B each).
"""

from __future__ import annotations

import numpy as np

from loopclosure.config import StoreConfig
from loopclosure.disk_store import DiskStore
from loopclosure.match_int8 import remember_stored
from loopclosure.types import LocalFeatures

_KP_SCALE = 2.0
_KP_MAX = 65535 / _KP_SCALE
UNIT_NORM_TOL = 1e-3  # |norm - 1| allowed of a stored local descriptor (float32 rounding)


class LocalStore:
    """Compact local features of past frames, in memory or in an append-only file on disk."""

    def __init__(self, config: StoreConfig, dim: int = 40, reopen: bool = False):
        """`config.folder` set: on disk (loopclosure/disk_store.py), a new store unless
        `reopen`, which recovers the last committed state of the folder's store."""
        self.config = config
        self.dim = dim
        self._desc_dtype = np.dtype(np.float16 if config.dtype == "float16" else np.int8)
        self.bytes_per_feature = 4 + dim * self._desc_dtype.itemsize + 2
        self.max_features = config.max_bytes_per_frame // self.bytes_per_feature
        self._mem: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
        self._disk: DiskStore | None = None
        if config.folder is not None:
            self._disk = DiskStore(config.folder, dim, self._desc_dtype, reopen=reopen,
                                   fsync=config.fsync)

    def __len__(self) -> int:
        return len(self._disk) if self._disk is not None else len(self._mem)

    def __contains__(self, index: int) -> bool:
        return index in (self._disk if self._disk is not None else self._mem)

    def ids(self) -> list[int]:
        return self._disk.ids() if self._disk is not None else sorted(self._mem)

    def check(self, local: LocalFeatures) -> None:
        """Raise ValueError if `local` cannot be stored (shapes, NaN/inf, keypoint range)."""
        self._validated(local)

    def _validated(self, local: LocalFeatures) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        kp = np.asarray(local.keypoints, dtype=np.float64).reshape(-1, 2)
        desc = np.asarray(local.descriptors, dtype=np.float32)
        scores = np.asarray(local.scores, dtype=np.float32).reshape(-1)
        n = kp.shape[0]
        if desc.shape != (n, self.dim) or scores.shape != (n,):
            raise ValueError(
                f"local features: expected keypoints (N,2), descriptors (N,{self.dim}), "
                f"scores (N,), got {kp.shape}, {desc.shape}, {scores.shape}"
            )
        if not (np.all(np.isfinite(kp)) and np.all(np.isfinite(desc))):
            raise ValueError("local features contain NaN/inf values")
        if n and (kp.min() < -1.0 or kp.max() > _KP_MAX):
            raise ValueError(f"keypoints outside -1..{_KP_MAX} px cannot be stored")
        norms = np.linalg.norm(desc, axis=1)
        off = np.flatnonzero(np.abs(norms - 1.0) > UNIT_NORM_TOL)
        if off.size:  # raw (e.g. SIFT) values would saturate the int8 codes: no match, no error
            raise ValueError(f"local descriptors must be L2-normalised: row {off[0]} has norm "
                             f"{norms[off[0]]:.4g} ({off.size} of {n} rows off by more than "
                             f"{UNIT_NORM_TOL:g})")
        return kp, desc, scores

    def encode(self, local: LocalFeatures) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Validate, cap to the byte budget (best scores kept) and quantise one frame."""
        kp, desc, scores = self._validated(local)
        if kp.shape[0] > self.max_features:
            keep = np.sort(np.argsort(-scores, kind="stable")[: self.max_features])
            kp, desc, scores = kp[keep], desc[keep], scores[keep]
        kp_q = np.rint(np.clip(kp, 0.0, _KP_MAX) * _KP_SCALE).astype(np.uint16)
        if self._desc_dtype == np.int8:
            desc_q = np.clip(np.rint(desc * 127.0), -127, 127).astype(np.int8)
        else:
            desc_q = desc.astype(np.float16)
        return kp_q, desc_q, scores.astype(np.float16)

    def decode(self, kp_q: np.ndarray, desc_q: np.ndarray, sc: np.ndarray) -> LocalFeatures:
        desc = desc_q.astype(np.float32)
        if self._desc_dtype == np.int8:
            norms = np.maximum(np.linalg.norm(desc, axis=1, keepdims=True), 1e-12)
            desc /= norms
            remember_stored(desc, desc_q, norms[:, 0])  # the int8 matcher reuses the codes
        kp = kp_q.astype(np.float32) / np.float32(_KP_SCALE)
        return LocalFeatures(keypoints=kp, descriptors=desc, scores=sc.astype(np.float32))

    def put(self, index: int, local: LocalFeatures) -> int:
        """Store frame `index`; returns the bytes it takes."""
        if index in self:
            raise ValueError(f"local features of frame {index} are already stored")
        arrays = self.encode(local)
        self._put_encoded(index, *arrays)
        return sum(a.nbytes for a in arrays)

    def _put_encoded(self, index: int, kp_q, desc_q, sc) -> None:
        if self._disk is None:
            self._mem[index] = (kp_q, desc_q, sc)
        else:
            self._disk.put(index, kp_q, desc_q, sc)

    def _get_encoded(self, index: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return self._mem[index] if self._disk is None else self._disk.get(index)

    def remove(self, index: int) -> None:
        """Forget frame `index` (on disk its bytes stay: the file is append-only)."""
        if self._disk is None:
            self._mem.pop(int(index), None)
        else:
            self._disk.remove(int(index))

    def close(self) -> None:
        """Close the on-disk store's files (nothing to do in memory)."""
        if self._disk is not None:
            self._disk.close()

    def get(self, index: int) -> LocalFeatures:
        if index not in self:
            raise KeyError(f"no local features stored for frame {index}")
        return self.decode(*self._get_encoded(index))

    def nbytes(self, index: int) -> int:
        return sum(a.nbytes for a in self._get_encoded(index))

    def to_arrays(self) -> dict[str, np.ndarray]:
        ids = self.ids()
        parts = [self._get_encoded(i) for i in ids]
        return {
            "store_ids": np.asarray(ids, dtype=np.int64),
            "store_counts": np.asarray([p[0].shape[0] for p in parts], dtype=np.int64),
            "store_kp": np.concatenate([p[0] for p in parts]) if parts else np.zeros((0, 2), np.uint16),
            "store_desc": (
                np.concatenate([p[1] for p in parts])
                if parts
                else np.zeros((0, self.dim), self._desc_dtype)
            ),
            "store_scores": np.concatenate([p[2] for p in parts]) if parts else np.zeros(0, np.float16),
        }

    def from_arrays(self, arrays) -> None:
        ends = np.cumsum(arrays["store_counts"])
        starts = ends - arrays["store_counts"]
        for i, s, e in zip(arrays["store_ids"], starts, ends, strict=True):
            self._put_encoded(
                int(i),
                arrays["store_kp"][s:e],
                arrays["store_desc"][s:e].astype(self._desc_dtype),
                arrays["store_scores"][s:e],
            )
