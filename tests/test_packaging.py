"""A plain (non-editable) `pip install .` carries everything the package needs at run time."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_plain_install_runs_the_detector_outside_the_checkout(tmp_path):
    """Install without the source tree on the path, then import and run from another folder:
    the shipped attention heads must come from the installed package, not the checkout."""
    target = tmp_path / "site"
    subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps",
                    "--no-build-isolation", "--target", str(target), str(REPO)],
                   check=True, capture_output=True, timeout=300)
    assert (target / "loopclosure" / "weights" / "efficientnet_lite0_heads.pt").is_file()
    script = (
        "import numpy as np, slam, loopclosure\n"
        "from loopclosure.config import DetectorConfig\n"
        "from loopclosure.detector import LoopDetector\n"
        "print(slam.__file__); print(loopclosure.__file__)\n"
        "rng = np.random.default_rng(0)\n"
        "det = LoopDetector(DetectorConfig(), fps=10.0)\n"
        "r = det.process(rng.integers(0, 255, (96, 320), dtype=np.uint8), 0)\n"
        "print('accepted', r.accepted)\n"
    )
    env = {**os.environ, "PYTHONPATH": str(target)}
    run = subprocess.run([sys.executable, "-c", script], check=False, cwd=tmp_path, env=env,
                         capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr
    slam_file, lc_file, verdict = run.stdout.strip().splitlines()[-3:]
    assert slam_file.startswith(str(target)) and lc_file.startswith(str(target))
    assert verdict == "accepted False"  # the first frame has nothing to close a loop with
