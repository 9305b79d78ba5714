"""The declared fit / select / test split is respected: heads fitted on fit items only,
thresholds chosen on select items only, from the select results file."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from loopclosure import splits
from loopclosure.acceptance import epipolar_alpha, log10_nfa
from loopclosure.config import DetectorConfig

REPO = Path(__file__).resolve().parents[1]
HEADS = REPO / "loopclosure" / "weights" / "efficientnet_lite0_heads.pt"
SPLIT_RESULTS = REPO / "benchmarks" / "results" / "detector_splits.json"


def test_every_item_has_one_split_and_every_split_is_used():
    names = [item.name for item in splits.ITEMS]
    assert len(names) == len(set(names))
    for split in ("fit", "select", "test"):
        assert splits.items(split), split
    with pytest.raises(KeyError, match="not a declared"):
        splits.split_of("kitti_snippets/seq9")
    select, test = set(splits.vpr_places("select")), set(splits.vpr_places("test"))
    assert not select & test and select | test == set(range(111))


def test_shipped_heads_were_fitted_on_fit_items_only():
    meta = torch.load(HEADS, weights_only=True)["meta"]
    names = meta.get("fit_items")
    assert names, "the heads' metadata must name the split items they were fitted on"
    for name in names:
        assert splits.split_of(name) == "fit", f"heads fitted on {name} ({splits.split_of(name)})"


def test_the_published_split_results_are_of_the_shipped_heads():
    """The README / RESULTS table (runs.shipped) measured this very file."""
    import hashlib

    run = json.loads(SPLIT_RESULTS.read_text())["runs"]["shipped"]
    assert run["heads_sha256"] == hashlib.sha256(HEADS.read_bytes()).hexdigest()
    assert set(run["results"]) == {i.name for i in splits.ITEMS if i.split != "fit"}


def test_the_shipped_heads_won_on_the_select_split():
    """Among the fit-only candidates at the shipped local layer measured in the results file,
    the shipped heads have the best mean recall at 100 % precision over the select items (no
    test item decides). The layer itself is not a choice made under the split yet
    (loopclosure/splits.py): other layers' runs are measured, not candidates."""
    runs = json.loads(SPLIT_RESULTS.read_text())["runs"]

    def select_mean(run):
        rs = [r["inliers"]["recall_at_100_precision"] for r in run["results"].values()
              if r["split"] == "select"]
        assert len(rs) == len(splits.items("select"))
        return sum(rs) / len(rs)

    layer = runs["shipped"]["heads_layer"]
    assert layer == torch.load(HEADS, weights_only=True)["meta"]["layer"]
    candidates = {k: r for k, r in runs.items() if r.get("heads_fit_items") and "note" not in r
                  and r["heads_layer"] == layer
                  and all(splits.split_of(n) == "fit" for n in r["heads_fit_items"])}
    assert "shipped" in candidates and len(candidates) >= 3
    best = max(candidates, key=lambda k: select_mean(candidates[k]))
    assert candidates[best]["heads_sha256"] == candidates["shipped"]["heads_sha256"]


def test_fitting_refuses_a_non_fit_item():
    from loopclosure.features.fit import check_fit_items

    check_fit_items(["synthetic/seed1", "kitti_snippets/seq1"])
    with pytest.raises(ValueError, match="synthetic/seed0"):
        check_fit_items(["synthetic/seed1", "synthetic/seed0"])


def test_every_choice_was_made_on_select_items():
    for choice, names in splits.SELECTIONS.items():
        for name in names:
            assert splits.split_of(name) == "select", f"{choice}: chosen on {name}"


def test_the_acceptance_rule_was_chosen_on_the_select_split():
    """The select results the default rule rests on: on both select towns the inliers rule
    reaches a recall at 100 % precision the nfa rule does not (planar look-alikes)."""
    results = json.loads(SPLIT_RESULTS.read_text())["runs"]["shipped"]["results"]
    rule = next(k for k in splits.SELECTIONS if k.startswith("detector.acceptance.rule"))
    assert set(splits.SELECTIONS[rule]) <= set(results)
    assert DetectorConfig().acceptance.rule == "inliers"
    for name in ("synthetic/seed3", "synthetic/seed4"):
        r = results[name]
        assert r["split"] == "select"
        assert r["inliers"]["recall_at_100_precision"] >= 0.9
        assert r["nfa"]["recall_at_100_precision"] < r["inliers"]["recall_at_100_precision"]


def test_log10_nfa_matches_the_orsa_formula_by_exact_arithmetic():
    for n, k, w, h in [(40, 20, 640, 192), (200, 30, 1241, 376), (33, 23, 752, 480)]:
        alpha = 2 * 3.0 * math.hypot(w, h) / (w * h)
        assert epipolar_alpha(w, h, 3.0) == pytest.approx(alpha)
        exact = 3 * (n - 7) * math.comb(n, k) * math.comb(k, 7) * alpha ** (k - 7)
        assert log10_nfa(n, k, w, h, 3.0) == pytest.approx(math.log10(exact), abs=1e-9)
    # more inliers of the same matches is more significant; a larger image too
    assert log10_nfa(100, 40, 640, 480, 3.0) < log10_nfa(100, 30, 640, 480, 3.0)
    assert log10_nfa(100, 30, 1280, 960, 3.0) < log10_nfa(100, 30, 640, 480, 3.0)
    assert log10_nfa(20, 7, 640, 480, 3.0) == math.inf
    with pytest.raises(ValueError, match="inliers"):
        log10_nfa(10, 11, 640, 480, 3.0)


def test_acceptance_rules_in_the_detector_decision():
    from loopclosure.decision import acceptance_test, image_extent
    from loopclosure.types import Candidate, LocalFeatures

    nfa = DetectorConfig.model_validate({"acceptance": {"rule": "nfa"}})
    paper = DetectorConfig()
    euroc = Candidate(0, 0.9, n_matches=33, n_inliers=23)  # EuRoC img_1 -> img_0
    chance = Candidate(0, 0.9, n_matches=400, n_inliers=30)  # 30 of 400: no evidence
    assert acceptance_test(nfa, euroc, (752, 480))[0]
    assert not acceptance_test(paper, euroc, (752, 480))[0]
    ok, why = acceptance_test(nfa, chance, (752, 480))
    assert not ok and "not significant" in why
    assert acceptance_test(paper, chance, (752, 480))[0]
    assert nfa.inlier_floor() == nfa.acceptance.min_inliers and paper.inlier_floor() == 30
    kp = np.array([[10.0, 5.0], [99.2, 40.0]], np.float32)
    local = LocalFeatures(kp, np.zeros((2, 40), np.float32), np.zeros(2, np.float32))
    assert image_extent(local) == (101, 41)
