"""benchmarks/machine.py: every benchmark record says when, on what code and on which CPU it
was measured (results of different runs in one JSON file can be told apart)."""

from __future__ import annotations

import importlib.util
import re
import shutil
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
# by its file: benchmarks/ on sys.path would shadow the odometry package (benchmarks/odometry.py)
_spec = importlib.util.spec_from_file_location("fildslam_bench_machine",
                                               REPO / "benchmarks" / "machine.py")
machine = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(machine)


def test_provenance_names_the_time_and_the_commit():
    p = machine.provenance()
    assert re.fullmatch(r"\d{4}-\d\d-\d\dT\d\d:\d\d:\d\dZ", p["measured_at_utc"])
    if (REPO / ".git").exists() and shutil.which("git"):  # a checkout: its commit and edits
        assert re.fullmatch(r"[0-9a-f]{40}", p["git_commit"]) and isinstance(p["git_dirty"], bool)
    else:
        assert p["git_commit"] is None and p["git_dirty"] is None
    record = machine.describe()
    assert record["git_commit"] == p["git_commit"] and record["cpu_count"] >= 1
