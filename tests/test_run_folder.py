"""Output folders and files: atomic writes that survive a kill, and runs that never mix."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from slam.cli import app
from slam.run_folder import (
    RunFolderError,
    atomic_write_text,
    prepare_run_folder,
    previous_run_files,
)
from slam.trajectory import read_kitti_poses, write_kitti_poses

ROOT = Path(__file__).resolve().parents[1]
runner = CliRunner()


def test_failed_write_keeps_the_old_file_and_leaves_no_temporary(tmp_path, monkeypatch):
    path = tmp_path / "summary.json"
    atomic_write_text(path, '{"run": 1}')

    def broken_replace(src, dst):
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", broken_replace)
    with pytest.raises(OSError, match="disk full"):
        atomic_write_text(path, '{"run": 2}')
    assert path.read_text() == '{"run": 1}'
    assert sorted(p.name for p in tmp_path.iterdir()) == ["summary.json"]


WRITER = """
import sys, numpy as np
sys.path.insert(0, {root!r})
from slam.trajectory import write_kitti_poses
poses = np.tile(np.eye(4), ({n}, 1, 1))
poses[:, 0, 3] = np.arange({n})
print("ready", flush=True)
while True:
    write_kitti_poses({path!r}, poses)
"""


@pytest.mark.parametrize("delay_s", [0.05, 0.13, 0.21, 0.37, 0.55])
def test_sigkill_while_writing_leaves_a_whole_pose_file(tmp_path, delay_s):
    """A writer killed at 5 moments in a loop of 60,000-pose writes: the file is always
    complete (every pose, the last one included), never truncated."""
    n, path = 60_000, tmp_path / "poses.txt"
    proc = subprocess.Popen([sys.executable, "-c", WRITER.format(root=str(ROOT), n=n,
                                                                 path=str(path))],
                            stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "ready"
    deadline = time.monotonic() + 30
    while not path.exists() and time.monotonic() < deadline:  # at least one full write
        time.sleep(0.01)
    time.sleep(delay_s)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    poses = read_kitti_poses(path)
    assert poses.shape == (n, 4, 4)
    assert poses[-1, 0, 3] == n - 1
    leftovers = [p for p in tmp_path.iterdir() if p.name != "poses.txt"]
    # a temporary of the killed write may remain; the next run's folder check removes it
    assert all(p.name.startswith(".poses.txt.") for p in leftovers)
    assert set(leftovers) <= set(previous_run_files(tmp_path))


def test_run_folder_refuses_another_run_and_overwrite_clears_it(tmp_path):
    out = tmp_path / "run"
    prepare_run_folder(out)  # a new folder is created
    write_kitti_poses(out / "poses_corrected.txt", np.eye(4)[None])
    (out / "pr_curve.png").write_bytes(b"old plot")
    (out / "world").mkdir()
    (out / "notes.txt").write_text("the user's own file")
    with pytest.raises(RunFolderError, match="holds another run.*--overwrite"):
        prepare_run_folder(out)
    prepare_run_folder(out, overwrite=True)
    assert sorted(p.name for p in out.iterdir()) == ["notes.txt", "world"]
    prepare_run_folder(out)  # nothing of a run left: accepted


def test_out_that_is_a_file_is_refused(tmp_path):
    f = tmp_path / "out.txt"
    f.write_text("x")
    with pytest.raises(RunFolderError, match="is a file"):
        prepare_run_folder(f)


def test_cli_checks_out_before_any_work(tmp_path):
    """The folder check comes before the dataset is opened: a reused --out is refused even
    for a dataset that does not exist, and a file as --out is named."""
    out = tmp_path / "o"
    out.mkdir()
    (out / "summary.json").write_text("{}")
    res = runner.invoke(app, ["run", "kitti", str(tmp_path / "nowhere"), "--out", str(out)])
    assert res.exit_code == 2
    assert "holds another run" in res.output and "nowhere" not in res.output
    res = runner.invoke(app, ["loops", "kitti", str(tmp_path / "nowhere"), "--out", str(out)])
    assert res.exit_code == 2 and "holds another run" in res.output
    res = runner.invoke(app, ["run", "kitti", str(tmp_path / "nowhere"), "--out", str(out),
                              "--overwrite"])
    assert res.exit_code == 2 and "nowhere" in res.output  # now the dataset error
    assert (out / "summary.json").is_file()  # a refused run leaves the earlier outputs
    (tmp_path / "file").write_text("x")
    res = runner.invoke(app, ["demo", "--out", str(tmp_path / "file")])
    assert res.exit_code == 2 and "is a file" in res.output
