"""Shared test fixtures: the real data in ../shared/data (skipped when absent)."""

from __future__ import annotations

import os
from contextlib import contextmanager
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = Path(os.environ.get("FILDSLAM_SHARED_DATA", REPO.parent / "shared" / "data"))


def shared_path(*parts: str) -> Path:
    """Path under ../shared/data, skipping the calling test when it is absent."""
    path = SHARED_DATA.joinpath(*parts)
    if not path.exists():
        pytest.skip(f"real data not available: {path} (the ../shared/data folder is absent)")
    return path


@pytest.fixture(scope="session")
def shared_data() -> Path:
    if not SHARED_DATA.is_dir():
        pytest.skip(f"real data not available: {SHARED_DATA} is absent")
    return SHARED_DATA


@pytest.fixture(scope="session", autouse=True)
def _cnn_export_cache(tmp_path_factory):
    """The CNN runtimes export at first use into a cache folder: one per test session, never
    the user's ~/.cache/fildslam (CI starts empty, so the first test pays the export)."""
    mp = pytest.MonkeyPatch()
    mp.setenv("FILDSLAM_CACHE_DIR", str(tmp_path_factory.mktemp("cnn_cache")))
    yield
    mp.undo()


# --- synthetic revisit world (slam.datasets.synthetic) -----------------------------------
SYNTHETIC_KITTI_OPTIONS = {"n_frames": 520, "seed": 0, "lidar_azimuth_steps": 900}
"""The session world `synthetic_kitti`: the default world (640x192 stereo, 64-beam LiDAR, a
~42 s first lap of 420 frames) cut to 520 frames with half the LiDAR azimuth steps to keep
the test session short: ~40 same-direction revisit frames > 400 frames after their first
visit, a U-turn, then ~20 opposite-direction frames with no loops. `make demo` uses 600."""

SYNTHETIC_SHIFTED_OPTIONS = {"n_frames": 600, "seed": 2, "lidar_azimuth_steps": 900,
                             "revisit_shift_m": 3.5}
"""The session world `synthetic_shifted` (test item synthetic/seed2@shift3.5): town seed 2 at
the select towns' 600 frames, its same-direction revisit driven 3.5 m to the left (a lane
change, ~3 s in the other lane, and back before the U-turn)."""

SYNTHETIC_SMALL_OPTIONS = {"n_frames": 360, "seed": 0, "lidar": False, "revisit_after_s": 20.0,
                           "loop_min_gap_s": 15.0, "same_fraction": 1.0}
"""The session world `synthetic_small`: 360 frames, stereo only, a ~29 s lap then ~70
same-direction revisit frames; loop truth uses a 15 s minimum gap (run the detector with
psi <= 15 s on it)."""


def _shared_tmp(tmp_path_factory) -> Path:
    """A folder common to every worker of this test run (pytest-xdist workers each have
    their own basetemp below the run's one); the basetemp itself without xdist."""
    base = tmp_path_factory.getbasetemp()
    return base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base


def _write_synthetic(tmp_path_factory, name: str, options: dict) -> Path:
    """Render a world once per test run: the first worker that asks renders it under a lock,
    the others wait and read the same files (rendering is deterministic per seed)."""
    import fcntl
    import json

    from slam.datasets.synthetic import make_sequence, write_kitti_layout

    shared = _shared_tmp(tmp_path_factory) / "worlds"
    shared.mkdir(exist_ok=True)
    out, done = shared / name, shared / f"{name}.done"
    with open(shared / f"{name}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if done.exists() and json.loads(done.read_text()) == options:
            return out
        if out.exists():  # a worker died while rendering: start again
            import shutil
            shutil.rmtree(out)
        out.mkdir()
        with _all_cores():
            write_kitti_layout(make_sequence(**options), out, workers=2)
        done.write_text(json.dumps(options))
    return out


@contextmanager
def _all_cores():
    """Lift this worker's one-core pin (pytest_configure) while it renders a world: the two
    render processes can then use both cores, and the other worker, when it waits for the
    same world, lends its core instead of idling. Rendering is plain numpy, one thread per
    process, so it does not oversubscribe the cores as two multi-threaded libraries would."""
    pinned = os.sched_getaffinity(0) if hasattr(os, "sched_setaffinity") else None
    if pinned is None:
        yield
        return
    try:
        os.sched_setaffinity(0, _ALL_CORES)
        yield
    finally:
        os.sched_setaffinity(0, pinned)


_ALL_CORES = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []


def pytest_configure(config) -> None:
    """Under pytest-xdist (`make test` runs `-n auto`) each worker is pinned to its own core, so
    the thread budget of every library (slam/threads.py reads the affinity) is one thread
    per worker and two workers never oversubscribe the cores."""
    worker = os.environ.get("PYTEST_XDIST_WORKER")
    if worker and hasattr(os, "sched_setaffinity"):
        cores = sorted(os.sched_getaffinity(0))
        count = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1"))
        if len(cores) >= count > 1:
            os.sched_setaffinity(0, {cores[int(worker.removeprefix("gw")) % len(cores)]})


@pytest.fixture(scope="session")
def synthetic_kitti(tmp_path_factory) -> Path:
    """Root OUT of a KITTI-layout synthetic world written once per session:
    OUT/sequences/00/{image_0,image_1,velodyne,calib.txt,times.txt,synthetic.json},
    OUT/poses/00.txt, OUT/loops/00.npy. Open it with
    `load_sequence("kitti", OUT, sequence="00")`; per-frame phases are in synthetic.json."""
    return _write_synthetic(tmp_path_factory, "synthetic_kitti", SYNTHETIC_KITTI_OPTIONS)


@pytest.fixture(scope="session")
def synthetic_shifted(tmp_path_factory) -> Path:
    """Like `synthetic_kitti`, for SYNTHETIC_SHIFTED_OPTIONS (revisits from another lane)."""
    return _write_synthetic(tmp_path_factory, "synthetic_shifted", SYNTHETIC_SHIFTED_OPTIONS)


@pytest.fixture(scope="session")
def synthetic_small(tmp_path_factory) -> Path:
    """Like `synthetic_kitti` but short and without LiDAR (SYNTHETIC_SMALL_OPTIONS)."""
    return _write_synthetic(tmp_path_factory, "synthetic_small", SYNTHETIC_SMALL_OPTIONS)


SYNTHETIC_TINY_OPTIONS = {"n_frames": 175, "seed": 0, "lidar": False, "width": 320,
                          "height": 96, "fps": 5.0, "revisit_after_s": 20.0,
                          "loop_min_gap_s": 15.0, "same_fraction": 1.0}
"""The session world `synthetic_tiny`: a 35 s drive at 5 fps and 320x96 (a 29 s lap of 144
frames, then ~30 same-direction revisit frames); run the detector with psi <= 15 s."""


@pytest.fixture(scope="session")
def synthetic_tiny(tmp_path_factory) -> Path:
    """The smallest world with accepted loops, for tests that run a pipeline several times."""
    return _write_synthetic(tmp_path_factory, "synthetic_tiny", SYNTHETIC_TINY_OPTIONS)


def pytest_collection_modifyitems(config, items) -> None:
    """Files that hold slow tests run first (each file's own order kept): under xdist
    (`--dist loadfile`, a file stays on one worker) the long files start early and the short
    ones fill in the end."""
    slow_files = {item.path for item in items if item.get_closest_marker("slow")}
    items.sort(key=lambda item: item.path not in slow_files)
