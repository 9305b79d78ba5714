"""DiskStore: an append-only, crash-safe file of encoded local-feature records, read through a
memory map (only the frames asked for are read: the detector's top-n candidates).

Files in the folder:
- `local.data`: the records back to back (keypoints uint16 (N,2), descriptors (N,D), scores
  float16 (N,)), never rewritten;
- `local.index`: one 24-byte entry per put or remove: frame id int64, data offset int64,
  count int32 (-1: removed), CRC-32 of the record's bytes uint32;
- `local.lock`: held (flock) while a store has the folder open: one store per folder;
- `local.commit`: two 32-byte slots (sequence, index entries, data bytes, CRC-32), written in
  turn. A put writes its data and index entry first, then (after fsync when `fsync`) the
  other slot; a reader takes the valid slot with the higher sequence, so a crash at any
  point leaves the last committed state, and torn tails beyond it are cut on open.

Without `fsync` a put survives the process being killed (the bytes are in the OS page cache
before the commit is written) but not a power loss; with it, both, at the cost of the syncs.
RAM: about 100 B per frame (the id -> entry map and the entry arrays).
"""

from __future__ import annotations

import fcntl
import mmap
import os
import struct
import zlib
from pathlib import Path

import numpy as np

_ENTRY = np.dtype([("id", "<i8"), ("offset", "<i8"), ("count", "<i4"), ("crc", "<u4")])
_SLOT = struct.Struct("<QQQI4x")  # seq, entries, data bytes, crc32 of the first 24 bytes


class StoreCorrupt(ValueError):
    """A record's bytes do not match the CRC its index entry recorded."""


def _lock_folder(folder: Path) -> int:
    """An exclusive lock on `folder/local.lock` (its descriptor): a second store on the
    folder, e.g. a map loaded while the detector that saved it still runs, would truncate
    the files under the first one's memory map (wrong records, or SIGBUS)."""
    fd = os.open(folder / "local.lock", os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(fd)
        raise ValueError(f"{folder}: this local-feature store is open in another detector (this "
                         "process or another); give the second one its own store.folder, or "
                         "close the first") from None
    return fd


class DiskStore:
    """Encoded (kp_q, desc_q, scores) records by frame id, on disk; see the module doc."""

    def __init__(self, folder: str | Path, dim: int, desc_dtype: np.dtype, *,
                 reopen: bool = False, fsync: bool = False):
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self.dim, self.desc_dtype, self.fsync = int(dim), np.dtype(desc_dtype), bool(fsync)
        self._lock = _lock_folder(self.folder)  # before anything is truncated
        paths = [self.folder / n for n in ("local.data", "local.index", "local.commit")]
        flags = os.O_RDWR | os.O_CREAT | (0 if reopen else os.O_TRUNC)
        self._data, self._index, self._commit = (os.open(p, flags, 0o644) for p in paths)
        self._seq, n_entries, self._data_len = self._read_commit() if reopen else (0, 0, 0)
        os.ftruncate(self._data, self._data_len)  # cut what a crash left past the commit
        os.ftruncate(self._index, n_entries * _ENTRY.itemsize)
        self._entries = np.zeros(max(1024, n_entries), _ENTRY)
        self._n = 0
        self._rows: dict[int, int] = {}
        if n_entries:
            raw = os.pread(self._index, n_entries * _ENTRY.itemsize, 0)
            for e in np.frombuffer(raw, _ENTRY):
                self._apply(e)
        self._map: mmap.mmap | None = None

    # --- committed state ---------------------------------------------------------------
    def _read_commit(self) -> tuple[int, int, int]:
        raw = os.pread(self._commit, 2 * _SLOT.size, 0)
        best = (0, 0, 0)
        for k in range(len(raw) // _SLOT.size):
            chunk = raw[k * _SLOT.size:(k + 1) * _SLOT.size]
            seq, n, length, crc = _SLOT.unpack(chunk)
            if crc == zlib.crc32(chunk[:24]) and seq > best[0]:
                best = (seq, n, length)
        return best

    def _write_commit(self) -> None:
        if self.fsync:
            os.fsync(self._data)
            os.fsync(self._index)
        self._seq += 1
        head = struct.pack("<QQQ", self._seq, self._n, self._data_len)
        os.pwrite(self._commit, _SLOT.pack(self._seq, self._n, self._data_len,
                                           zlib.crc32(head)), (self._seq % 2) * _SLOT.size)
        if self.fsync:
            os.fsync(self._commit)

    def _apply(self, entry) -> None:
        if self._n == len(self._entries):
            self._entries = np.resize(self._entries, 2 * len(self._entries))
        self._entries[self._n] = entry
        if int(entry["count"]) < 0:
            self._rows.pop(int(entry["id"]), None)
        else:
            self._rows[int(entry["id"])] = self._n
        self._n += 1

    # --- the store API -----------------------------------------------------------------
    def __len__(self) -> int:
        return len(self._rows)

    def __contains__(self, index: int) -> bool:
        return int(index) in self._rows

    def ids(self) -> list[int]:
        return sorted(self._rows)

    def put(self, index: int, kp_q: np.ndarray, desc_q: np.ndarray, sc: np.ndarray) -> None:
        """Append one frame's encoded record and commit it."""
        blob = b"".join(np.ascontiguousarray(a).tobytes() for a in (kp_q, desc_q, sc))
        os.pwrite(self._data, blob, self._data_len)
        entry = np.array([(int(index), self._data_len, kp_q.shape[0], zlib.crc32(blob))],
                         _ENTRY)
        os.pwrite(self._index, entry.tobytes(), self._n * _ENTRY.itemsize)
        self._data_len += len(blob)
        self._apply(entry[0])
        self._write_commit()

    def remove(self, index: int) -> None:
        """Record that frame `index` is gone (its bytes stay; the file is append-only)."""
        if int(index) not in self._rows:
            return
        entry = np.array([(int(index), 0, -1, 0)], _ENTRY)
        os.pwrite(self._index, entry.tobytes(), self._n * _ENTRY.itemsize)
        self._apply(entry[0])
        self._write_commit()

    def get(self, index: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The encoded record of frame `index`, read from the memory map and CRC-checked."""
        e = self._entries[self._rows[int(index)]]
        offset, n = int(e["offset"]), int(e["count"])
        size = n * (4 + self.dim * self.desc_dtype.itemsize + 2)
        if self._map is None or len(self._map) < offset + size:
            if self._map is not None:
                self._map.close()
            self._map = mmap.mmap(self._data, self._data_len, access=mmap.ACCESS_READ)
        blob = self._map[offset:offset + size]  # a copy of just this record
        if zlib.crc32(blob) != int(e["crc"]):
            raise StoreCorrupt(f"{self.folder}: local features of frame {index} fail their CRC")
        kp_end = 4 * n
        desc_end = kp_end + n * self.dim * self.desc_dtype.itemsize
        kp = np.frombuffer(blob, np.uint16, 2 * n, 0).reshape(n, 2)
        desc = np.frombuffer(blob, self.desc_dtype, n * self.dim, kp_end).reshape(n, self.dim)
        sc = np.frombuffer(blob, np.float16, n, desc_end)
        return kp, desc, sc

    def nbytes_on_disk(self) -> int:
        """Bytes of the three files."""
        return self._data_len + self._n * _ENTRY.itemsize + 2 * _SLOT.size

    def close(self) -> None:
        if self._map is not None:
            self._map.close()
            self._map = None
        for fd in (self._data, self._index, self._commit, self._lock):
            os.close(fd)  # the lock goes with its descriptor
        self._data = self._index = self._commit = self._lock = -1

    def __del__(self) -> None:
        if getattr(self, "_commit", -1) >= 0:
            self.close()
