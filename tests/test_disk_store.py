"""The on-disk local store: append-only, memory-mapped, crash-safe (loopclosure/disk_store.py)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from loopclosure.config import StoreConfig
from loopclosure.disk_store import StoreCorrupt
from loopclosure.local_store import LocalStore
from loopclosure.types import LocalFeatures

REPO = Path(__file__).resolve().parents[1]


def _local(seed: int, n: int = 50, dim: int = 40) -> LocalFeatures:
    rng = np.random.default_rng(seed)
    desc = rng.normal(size=(n, dim)).astype(np.float32)
    desc /= np.linalg.norm(desc, axis=1, keepdims=True)
    return LocalFeatures(keypoints=rng.uniform(0, 600, (n, 2)).astype(np.float32),
                         descriptors=desc, scores=rng.uniform(0, 1, n).astype(np.float32))


def _same(a: LocalFeatures, b: LocalFeatures) -> bool:
    return all(np.array_equal(x, y) for x, y in ((a.keypoints, b.keypoints),
                                                 (a.descriptors, b.descriptors),
                                                 (a.scores, b.scores)))


def test_disk_store_matches_memory_and_survives_reopen(tmp_path):
    for dtype in ("int8", "float16"):
        folder = tmp_path / dtype
        mem, disk = (LocalStore(StoreConfig(dtype=dtype)),
                     LocalStore(StoreConfig(dtype=dtype, folder=folder)))
        for i in range(30):
            lf = _local(i, n=10 + i)
            mem.put(i, lf)
            disk.put(i, lf)
        disk.remove(7)
        mem.remove(7)
        assert disk.ids() == mem.ids() and 7 not in disk and len(disk) == 29
        for i in mem.ids():
            assert _same(disk.get(i), mem.get(i))
        disk.close()
        again = LocalStore(StoreConfig(dtype=dtype, folder=folder), reopen=True)
        assert again.ids() == mem.ids()  # the remove is on disk too
        assert all(_same(again.get(i), mem.get(i)) for i in mem.ids())
        again.put(100, _local(100))
        assert _same(again.get(100), LocalStore(StoreConfig(dtype=dtype)).decode(
            *LocalStore(StoreConfig(dtype=dtype)).encode(_local(100))))
        again.close()
        fresh = LocalStore(StoreConfig(dtype=dtype, folder=folder))  # not reopen: a new store
        assert len(fresh) == 0 and (folder / "local.data").stat().st_size == 0


def test_torn_tails_and_a_torn_commit_fall_back_to_the_last_commit(tmp_path):
    folder = tmp_path / "s"
    store = LocalStore(StoreConfig(folder=folder))
    for i in range(10):
        store.put(i, _local(i))
    store.close()
    sizes = {n: (folder / n).stat().st_size for n in ("local.data", "local.index")}
    for name in sizes:  # a crash after writing part of an 11th record, before its commit
        with (folder / name).open("ab") as fh:
            fh.write(os.urandom(500))
    store = LocalStore(StoreConfig(folder=folder), reopen=True)
    assert store.ids() == list(range(10))
    assert {n: (folder / n).stat().st_size for n in sizes} == sizes  # the tails were cut
    store.put(10, _local(10))
    assert _same(store.get(10), LocalStore(StoreConfig(folder=tmp_path / "ref")).decode(
        *store.encode(_local(10))))
    store.close()
    # the newest commit slot torn (11 commits so far: the newest is in slot 11 % 2 = 1)
    with (folder / "local.commit").open("r+b") as fh:
        fh.seek(32 + 5)
        fh.write(b"\xff\xff")
    store = LocalStore(StoreConfig(folder=folder), reopen=True)
    assert store.ids() == list(range(10))  # back to the previous commit
    # a flipped data byte is caught by the record's CRC
    with (folder / "local.data").open("r+b") as fh:
        fh.seek(100)
        byte = fh.read(1)
        fh.seek(100)
        fh.write(bytes([byte[0] ^ 0xFF]))
    with pytest.raises(StoreCorrupt, match="frame 0"):
        store.get(0)
    store.close()


WRITER = """
import sys
import numpy as np
sys.path.insert(0, {tests!r})
from test_disk_store import _local
from loopclosure.config import StoreConfig
from loopclosure.local_store import LocalStore
store = LocalStore(StoreConfig(folder={folder!r}))
for i in range(100000):
    store.put(i, _local(i, n=200))
    print(i, flush=True)
"""


def test_a_killed_writer_leaves_every_committed_frame_readable(tmp_path):
    folder = tmp_path / "s"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(
        [str(REPO), *filter(None, [os.environ.get("PYTHONPATH")])])}
    proc = subprocess.Popen([sys.executable, "-c", WRITER.format(
        tests=str(REPO / "tests"), folder=str(folder))], stdout=subprocess.PIPE, env=env,
        text=True)
    last, deadline = -1, time.monotonic() + 120
    while last < 300:
        assert time.monotonic() < deadline and proc.poll() is None
        last = int(proc.stdout.readline())
    os.kill(proc.pid, signal.SIGKILL)  # mid-stream, wherever the writer is
    proc.wait()
    proc.stdout.close()
    store = LocalStore(StoreConfig(folder=folder), reopen=True)
    ids = store.ids()
    assert ids == list(range(len(ids))) and len(ids) > last  # printed ones were committed
    ref = LocalStore(StoreConfig())
    for i in (0, last // 2, ids[-1]):
        assert _same(store.get(i), ref.decode(*ref.encode(_local(i, n=200))))
    for i in ids:
        store.get(i)  # every committed record passes its CRC
    store.close()


def test_one_store_per_folder(tmp_path):
    """A second store on an open folder (e.g. a map loaded while the detector that saved it
    still runs) is refused before it truncates the first one's files under its memory map
    (which read wrong records, or died of SIGBUS); once the first closes, it opens."""
    folder = tmp_path / "s"
    first = LocalStore(StoreConfig(folder=folder))
    first.put(0, _local(0))
    with pytest.raises(ValueError, match="open in another detector"):
        LocalStore(StoreConfig(folder=folder))
    assert _same(first.get(0), LocalStore(StoreConfig()).decode(
        *LocalStore(StoreConfig()).encode(_local(0))))  # untouched
    first.close()
    again = LocalStore(StoreConfig(folder=folder), reopen=True)
    assert again.ids() == [0]
    again.close()
