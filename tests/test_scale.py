"""A 20 k-place database with its local features on disk (benchmarks/scale.py's build): RAM
beyond the index stays under 2 KB a place, only the top-n candidates' features are read, and
the planted real places are found about as well as by an exact search."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest
from conftest import shared_path

from loopclosure.disk_store import DiskStore

REPO = Path(__file__).resolve().parents[1]


def _scale_module():
    spec = importlib.util.spec_from_file_location("scale_bench", REPO / "benchmarks" / "scale.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.slow
def test_twenty_thousand_places_with_local_features_on_disk(tmp_path, monkeypatch):
    shared_path("vpr_corridor")
    shared_path("kitti_stereo_snippets")
    scale = _scale_module()
    real = scale.corridor_descriptors(shared_path("vpr_corridor"))
    distractors = {"name": "KITTI snippet frames", **scale.kitti_descriptors(n_per_seq=10)}
    reads = []
    original_get = DiskStore.get

    def counting_get(self, index):
        reads.append(int(index))
        return original_get(self, index)

    monkeypatch.setattr(DiskStore, "get", counting_get)
    row = scale.build_and_measure(20_000, real, distractors, tmp_path / "store",
                                  distractor_features=100, timing_queries=200, progress=False)
    print({k: row[k] for k in ("add_ms", "search_ms", "ram_beyond_index_bytes_per_place",
                               "disk_bytes_per_place", "recall_at_1", "recall_at_1_exact_search",
                               "recall_at_1_references_alone")})
    # only the top 5 of each of the 111 real queries were read, plus 10 planted read-backs
    assert len(reads) == 5 * row["n_queries_real"] + 10
    assert row["planted_local_features_read_back"]
    # 100 features x 46 B + a 24 B index entry per place on disk; far less than that in RAM
    assert abs(row["disk_bytes_per_place"] - (100 * 46 + 24)) < 0.02 * 4624
    assert row["ram_beyond_index_bytes_per_place"] < 2048
    # real distractors of another environment (KITTI) hardly ever beat the true corridor place
    assert row["recall_at_1_exact_search"] >= row["recall_at_1_references_alone"] - 0.03
    assert row["recall_at_1"] >= row["recall_at_1_exact_search"] - 0.1  # HNSW's loss, ef 40
    assert row["recall_at_1_references_alone"] >= 0.70
