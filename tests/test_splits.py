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
from loopclosure.features.backbones import DEFAULT_LAYERS
from loopclosure.features.config import FeatureConfig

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
    assert set(run["results"]) == {i.name for i in splits.ITEMS
                                   if i.split != "fit" and i.stage == "detector"}


def test_the_shipped_heads_and_layer_won_on_the_select_split():
    """Among the fit-only candidates measured in the results file (heads, local layers, input
    normalisations), the shipped heads at the shipped layer have the best mean recall at
    100 % precision over the select items, the towns with the co-visible truth (no test item
    decides)."""
    runs = json.loads(SPLIT_RESULTS.read_text())["runs"]

    def select_mean(run):
        rs = [run["results"][n].get("inliers_covisible", run["results"][n]["inliers"])
              ["recall_at_100_precision"] for n in splits.HEADS_SELECT]
        return sum(rs) / len(rs)

    layer = runs["shipped"]["heads_layer"]
    assert layer == torch.load(HEADS, weights_only=True)["meta"]["layer"]
    assert layer == DEFAULT_LAYERS["efficientnet-lite0"]["local"]
    candidates = {k: r for k, r in runs.items() if r.get("heads_fit_items") and "note" not in r
                  and all(splits.split_of(n) == "fit" for n in r["heads_fit_items"])}
    assert "shipped" in candidates and len(candidates) >= 5
    assert {r["heads_layer"] for r in candidates.values()} >= {"stage4", "stage5", "stage6"}
    # the input normalisation too: TF Lite's (x - 127) / 128 against ImageNet's (older runs
    # name none: their heads were fitted on ImageNet's)
    inputs = {r.get("heads_input_normalisation", "imagenet") for r in candidates.values()}
    assert inputs == {"imagenet", "tflite"}
    assert FeatureConfig().input_normalisation == "imagenet"
    best = max(candidates, key=lambda k: select_mean(candidates[k]))
    assert candidates[best]["heads_sha256"] == candidates["shipped"]["heads_sha256"]


def test_fitting_refuses_a_non_fit_item():
    from loopclosure.features.fit import check_fit_items

    check_fit_items(["synthetic/seed1", "kitti_snippets/seq1"])
    with pytest.raises(ValueError, match="synthetic/seed0"):
        check_fit_items(["synthetic/seed1", "synthetic/seed0"])


def test_a_drive_named_as_a_fit_town_must_be_that_town(tmp_path):
    """`fit.py --drive synthetic/seed1=FOLDER`: the name goes into the heads' metadata, so
    the folder's world must be seed 1 (its synthetic.json), not any folder."""
    import json

    from loopclosure.features.fit import check_drive_source

    images = tmp_path / "sequences" / "00" / "image_0"
    images.mkdir(parents=True)
    with pytest.raises(ValueError, match="no synthetic.json"):
        check_drive_source("synthetic/seed1", images)
    meta = images.parent / "synthetic.json"
    meta.write_text(json.dumps({"config": {"seed": 2}}))  # a test town's frames
    with pytest.raises(ValueError, match="holds the town of seed 2, not seed 1"):
        check_drive_source("synthetic/seed1", images)
    meta.write_text(json.dumps({"config": {"seed": 1}}))
    check_drive_source("synthetic/seed1", images)


def test_every_choice_was_made_on_select_items():
    for choice, names in splits.SELECTIONS.items():
        for name in names:
            assert splits.split_of(name) == "select", f"{choice}: chosen on {name}"


def test_every_preset_names_where_it_was_chosen():
    """A preset is a choice too: each (but the default and the paper's) is named in
    SELECTIONS (chosen on select items) or in TIMING_CHOICES (a speed budget alone)."""
    from loopclosure.presets import PRESETS

    declared = " ".join([*splits.SELECTIONS, *splits.TIMING_CHOICES])
    undeclared = [name for name in PRESETS if name not in ("default", "paper")
                  and f"`{name}`" not in declared]
    assert not undeclared, undeclared


def _at(block: dict, threshold: float) -> dict:
    return next(o for o in block["curve"] if o["threshold"] == threshold)


ACCEPTANCE_ATE = REPO / "benchmarks" / "results" / "acceptance_ate.json"


def _rule_block(r: dict, rule: str) -> dict:
    """A rule's sweep for one set (towns: with the co-visible truth); a set without
    reference frames (the EuRoC pairs) holds the relative rule to tau: the inliers sweep."""
    if rule not in r:
        return r["inliers"]
    return r.get(f"{rule}_covisible", r[rule])


def _select_blocks(results: dict, rule: str) -> list[dict]:
    names = splits.items("select")
    assert set(names) == set(splits.ALL_SELECT) and "vpr_corridor/select" in names
    assert sum(n.startswith("synthetic/") and "@" in n for n in names) == 15  # sizes, yaw
    assert {f"synthetic/seed{s}" for s in splits.FRESH_SEEDS} <= set(names)
    return [_rule_block(results[n], rule) for n in names]


def _loosest(blocks: list[dict]) -> float:
    """The loosest threshold with no false positive on any block (nfa's thresholds are
    -log10 NFA: larger is stricter, like the others)."""
    grid = [o["threshold"] for o in blocks[0]["curve"]]
    return min(t for t in grid if all(_at(b, t)["fp"] == 0 for b in blocks))


def test_the_operating_point_was_chosen_on_the_select_split():
    """Rule and parameters rest on select results: the towns at three image sizes with the
    co-visible truth (a detection of frames that see the same walls is not a false loop) and
    the corridor. Every rule's shipped parameter is its loosest with precision 1.0 on every
    select set; coverage and relative then recall more than the fixed tau (mostly at
    320x96), nfa less, but the loop-corrected ATE of the select towns, what the system
    delivers, is not lower with either at any of the three sizes, so the fixed tau stays
    the default; nfa at its a-contrario default (0) keeps look-alikes on a select town."""
    results = json.loads(SPLIT_RESULTS.read_text())["runs"]["shipped"]["results"]
    cfg = DetectorConfig()
    assert cfg.acceptance.rule == "inliers"
    for choice in ("detector.acceptance.rule", "detector.acceptance.relative_alpha",
                   "detector.acceptance.min_cells", "detector.min_inliers"):
        key = next(k for k in splits.SELECTIONS if k.startswith(choice))
        assert set(splits.SELECTIONS[key]) == set(splits.items("select")) <= set(results)
    shipped = {"inliers": cfg.min_inliers, "relative": cfg.acceptance.relative_alpha,
               "coverage": cfg.acceptance.min_cells}
    mean = {}
    for rule in ("relative", "inliers", "nfa", "coverage"):
        blocks = _select_blocks(results, rule)
        point = _loosest(blocks)
        if rule in shipped:
            assert point == shipped[rule], rule
        mean[rule] = sum(_at(b, point)["recall"] for b in blocks) / len(blocks)
    assert mean["coverage"] > mean["inliers"] > mean["nfa"]
    assert mean["relative"] > mean["inliers"]
    ate = json.loads(ACCEPTANCE_ATE.read_text())
    towns = {n for n in splits.items("select") if n.startswith("synthetic/") and "yaw" not in n}
    # at all three sizes, and the back end's towns revisited from another lane
    assert {n.rsplit("/", 1)[0] for n in ate["runs"]} == towns | set(splits.BACKEND_SELECT)
    by_size = ate["mean_ate_corrected_m_by_size"]
    assert set(by_size) == {"640x192", "320x96", "1241x376"}
    assert by_size["640x192"] == ate["mean_ate_corrected_m"]
    assert {t for ts in ate["towns_by_size"].values() for t in ts} == towns  # means over all
    for size, means in by_size.items():  # not lower at any size
        for rule in ("relative", "coverage"):
            rows = [(ate["runs"][f"{town}/{rule}"], ate["runs"][f"{town}/inliers"])
                    for town in ate["towns_by_size"][size]]
            # relative keeps the inliers rule's loops where its tau is capped at 30: the same
            # trajectory, its mean equal up to the graph's float rounding
            same_loops = all(r["n_loops_accepted"] == i["n_loops_accepted"]
                             and abs(r["ate_corrected_m"] - i["ate_corrected_m"]) < 1e-12
                             for r, i in rows)
            assert same_loops or means[rule] >= means["inliers"], (size, rule)
    nfa_default = -cfg.acceptance.max_log10_nfa
    assert any(_at(b, nfa_default)["fp"] > 0 for b in _select_blocks(results, "nfa"))


def test_the_operating_point_transfers_to_the_fresh_select_towns():
    """The towns of seeds 9-11 (plain and turned), added to select after every choice above
    was made on the other 17 sets: each rule's shipped parameter, and the distinct preset's
    tau, already had precision 1.0 there (their loosest admissible values are looser), so
    adding them moved no threshold."""
    from loopclosure.presets import DISTINCT_TAU

    fresh = [f"synthetic/seed{s}{v}" for s in splits.FRESH_SEEDS for v in ("", "@yaw30")]
    assert set(fresh) <= set(splits.items("select"))
    runs = json.loads(SPLIT_RESULTS.read_text())["runs"]
    cfg = DetectorConfig()
    results = runs["shipped"]["results"]
    for rule, shipped in (("inliers", cfg.min_inliers), ("coverage", cfg.acceptance.min_cells),
                          ("relative", cfg.acceptance.relative_alpha)):
        blocks = [_rule_block(results[n], rule) for n in fresh]
        assert _loosest(blocks) < shipped, rule
        assert all(_at(b, shipped)["fp"] == 0 and b["n_gt_queries"] > 100 for b in blocks)
    variants = SPLIT_RESULTS.with_name("detector_splits_variants")
    distinct = json.loads((variants / "distinct_r17.1.json").read_text())["runs"]
    blocks = [_rule_block(distinct["distinct_r17.1"]["results"][n], "inliers") for n in fresh]
    assert _loosest(blocks) < DISTINCT_TAU


def test_the_distinct_second_neighbour_was_judged_on_select():
    """The distinct second neighbour (preset `distinct`): of the radii measured on select,
    each at its loosest tau with precision 1.0 on every select set, the preset's has the
    best mean recall (ties: the smaller radius) and its tau is that loosest tau; all recall
    more than the plain test at tau 30, but the loop-corrected ATE of the select towns is
    higher at 640x192 and lower at 1241x376, and the match + RANSAC time misses its 2.8 ms
    budget, so the plain test stays the default. On test, looked at after the choice, the
    preset keeps precision 1.0. (The fresh towns of seeds 9-11 moved the best radius from
    13.7 to 17.1 px.)"""
    from loopclosure.presets import DISTINCT_PX, DISTINCT_TAU, get_preset

    runs = json.loads(SPLIT_RESULTS.read_text())["runs"]
    variants = [json.loads(f.read_text())["runs"] for f in
                sorted(SPLIT_RESULTS.with_name("detector_splits_variants").glob("*.json"))]
    distinct = {float(r["config_overrides"][0].split("=")[1]): r for runs_ in variants
                for r in runs_.values() if r["config_overrides"][0].startswith(
                    "matching.distinct_px=")}
    assert len(distinct) >= 3 and DISTINCT_PX in distinct
    assert all(r["heads_sha256"] == runs["shipped"]["heads_sha256"] for r in distinct.values())
    preset = get_preset("distinct")
    assert (preset.matching.distinct_px, preset.min_inliers) == (DISTINCT_PX, DISTINCT_TAU)
    assert DetectorConfig().matching.distinct_px is None
    plain_blocks = _select_blocks(runs["shipped"]["results"], "inliers")
    plain = sum(_at(b, DetectorConfig().min_inliers)["recall"] for b in plain_blocks)
    score = {}
    for radius, run in distinct.items():
        blocks = _select_blocks(run["results"], "inliers")
        tau = _loosest(blocks)
        score[radius] = (round(sum(_at(b, tau)["recall"] for b in blocks), 9), -radius, tau)
        assert score[radius][0] > plain, radius
    assert max(score, key=score.get) == DISTINCT_PX
    assert score[DISTINCT_PX][2] == DISTINCT_TAU
    ate = json.loads(ACCEPTANCE_ATE.read_text())
    variant = ate["variants"][f"distinct{DISTINCT_PX:g}_inliers"]
    assert variant == {"matching": {"distinct_px": DISTINCT_PX}, "min_inliers": DISTINCT_TAU}
    by_size = {size: m[f"distinct{DISTINCT_PX:g}_inliers"] / m["inliers"]
               for size, m in ate["mean_ate_corrected_m_by_size"].items()}
    assert by_size["640x192"] > 1.0 > by_size["1241x376"]  # mixed: higher, then lower
    timing = json.loads((REPO / "benchmarks" / "results" / "loop_detection_policies.json")
                        .read_text())["scaling"]["policies"]
    assert timing["distinct"]["config"] == variant
    # the same run: the distinct test costs more per query than the default and misses the
    # budget (the default's own figure moves with the VM: 2.50 ms, then 2.90-2.99 ms)
    cost = {k: timing[k]["match_plus_ransac_ms_mean"] for k in ("distinct", "default")}
    assert cost["distinct"] > 2.8 and cost["distinct"] - cost["default"] > 0.3, cost
    for name, r in distinct[DISTINCT_PX]["results"].items():
        if r["split"] == "test":
            assert _at(_rule_block(r, "inliers"), DISTINCT_TAU)["fp"] == 0, name


@pytest.mark.parametrize("rule", ["inliers", "relative", "coverage"])
def test_precision_is_one_at_the_default_on_every_test_set(rule):
    """Issue 12's target on the test split, at the shipped operating point (and at the
    relative and coverage rules'): no false loop (towns: co-visible truth; corridor, EuRoC, KITTI
    negatives: their labels), and on every test set with revisits but EuRoC (the towns, the
    corridor, the KITTI stereo revisit) a recall within 0.1 of the recall at 100 % precision."""
    results = json.loads(SPLIT_RESULTS.read_text())["runs"]["shipped"]["results"]
    cfg = DetectorConfig()
    test = {n: r for n, r in results.items() if r["split"] == "test"}
    assert {"synthetic/seed0", "synthetic/seed2", "vpr_corridor/test", "euroc_pairs",
            "kitti_snippets/seq2", "kitti_snippets/seq2@stereo-revisit"} <= set(test)
    for name, r in test.items():
        block = _rule_block(r, rule)
        point = {"relative": cfg.acceptance.relative_alpha, "coverage":
                 cfg.acceptance.min_cells}.get(rule, cfg.min_inliers) if rule in r \
            else cfg.min_inliers
        at = _at(block, point)
        assert at["fp"] == 0, name
        if name != "euroc_pairs" and block["n_gt_queries"]:
            assert at["recall"] >= block["recall_at_100_precision"] - 0.1, name
    for name in ("synthetic/seed0", "synthetic/seed2"):
        assert _rule_block(test[name], rule)["recall_at_100_precision"] >= 0.95


@pytest.mark.xfail(strict=True, reason="EuRoC img_0/img_1 has 18 inliers of 26 ratio-test "
                   "matches here (the pipeline's rectified images; 18 of 27 raw) with the "
                   "fit-only heads, under tau = 30: recall 0.5 at the default against 1.0 at "
                   "100 % precision (tau <= 18)")
def test_euroc_recall_at_the_default_is_within_0_1_of_its_best():
    results = json.loads(SPLIT_RESULTS.read_text())["runs"]["shipped"]["results"]
    block = results["euroc_pairs"]["inliers"]
    at = _at(block, DetectorConfig().min_inliers)
    assert at["recall"] >= block["recall_at_100_precision"] - 0.1


XFEAT_RUN = SPLIT_RESULTS.with_name("detector_splits_variants") / "xfeat.json"


def test_the_xfeat_preset_tau_was_chosen_on_select():
    """XFeat local features with the shipped global pass: tau is their loosest with precision
    1.0 on every select set (16), where they recall more than the attention features at 30;
    their loop-corrected ATE is higher at 320x96 (lower at 640x192 and 1241x376), so, like
    MAGSAC, they stay a preset, and the declared protocol keeps FILD++'s attention features
    the default whatever the study showed."""
    from loopclosure.presets import XFEAT_TAU, get_preset

    run = json.loads(XFEAT_RUN.read_text())["runs"]["xfeat"]
    shipped = json.loads(SPLIT_RESULTS.read_text())["runs"]["shipped"]
    assert run["config_overrides"] == ["features.local_method=xfeat"]
    assert run["heads_sha256"] == shipped["heads_sha256"]
    blocks = _select_blocks(run["results"], "inliers")
    assert _loosest(blocks) == XFEAT_TAU
    base = _select_blocks(shipped["results"], "inliers")
    recall = sum(_at(b, XFEAT_TAU)["recall"] for b in blocks) / len(blocks)
    assert recall > sum(_at(b, 30)["recall"] for b in base) / len(base) + 0.005
    preset = get_preset("xfeat")
    assert (preset.features.local_method, preset.min_inliers) == ("xfeat", XFEAT_TAU)
    ate = json.loads(ACCEPTANCE_ATE.read_text())
    assert ate["variants"]["xfeat16"] == {"features": {"local_method": "xfeat"},
                                          "min_inliers": XFEAT_TAU}
    means = ate["mean_ate_corrected_m_by_size"]
    assert means["320x96"]["xfeat16"] > means["320x96"]["inliers"]  # fails the gate
    assert means["640x192"]["xfeat16"] < means["640x192"]["inliers"]
    assert DetectorConfig().features.local_method == "attention"


def test_the_xfeat_preset_meets_the_targets_on_every_test_set():
    """Measured once after the choice (docs/RESULTS.md): at tau 16, precision 1.0 on every
    test set and a recall within 0.1 of the recall at 100 % precision on each, the EuRoC
    pairs included (both loops, no non-loop)."""
    from loopclosure.presets import XFEAT_TAU

    results = json.loads(XFEAT_RUN.read_text())["runs"]["xfeat"]["results"]
    test = {n: r for n, r in results.items() if r["split"] == "test"}
    assert set(test) == set(splits.items("test"))
    assert "euroc_pairs" in test and "kitti_snippets/seq2@stereo-revisit" in test
    for name, r in test.items():
        block = _rule_block(r, "inliers")
        at = _at(block, XFEAT_TAU)
        assert at["fp"] == 0, name
        if block["n_gt_queries"]:
            assert at["recall"] >= block["recall_at_100_precision"] - 0.1, name
    assert _at(test["euroc_pairs"]["inliers"], XFEAT_TAU)["recall"] == 1.0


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


def test_relative_rule_scales_tau_to_the_reference_and_never_above_it():
    """tau_q = max(floor, min(tau, ceil(alpha x k_ref))); no reference: tau."""
    from loopclosure.decision import acceptance_test, relative_tau
    from loopclosure.types import Candidate

    cfg = DetectorConfig.model_validate({"acceptance": {"rule": "relative",
                                                        "relative_alpha": 0.3}})
    floor, tau = cfg.acceptance.min_inliers, cfg.min_inliers
    assert relative_tau(cfg, None) == tau
    assert relative_tau(cfg, 0) == floor and relative_tau(cfg, 20) == floor
    assert relative_tau(cfg, 61) == 19  # ceil(18.3)
    assert relative_tau(cfg, 1000) == tau
    weak = Candidate(0, 0.9, n_matches=40, n_inliers=20)
    assert acceptance_test(cfg, weak, (512, 384), relative_tau(cfg, 40))[0]  # tau_q 12
    ok, why = acceptance_test(cfg, weak, (512, 384), relative_tau(cfg, 500))
    assert not ok and "tau=30" in why
    assert cfg.inlier_floor() == tau


def test_the_temporal_tolerance_was_chosen_on_select():
    """The temporal check's tolerance (never chosen before; 5 frames since the detector was
    first built): of 2-40 frames, each at its loosest tau with precision 1.0 on every select
    set, 20 recalls most (most of it on the turned towns) and keeps tau 30 admissible, which
    makes the `angled-revisits` preset; but one more loop on a select town raises the
    loop-corrected ATE at 640x192, so the default stays 5."""
    from loopclosure.presets import ANGLED_TOLERANCE, get_preset

    study = json.loads((REPO / "benchmarks" / "results" / "temporal_tolerance.json")
                       .read_text())
    assert study["select_items"] == list(splits.ALL_SELECT)
    cfg = DetectorConfig()
    assert cfg.temporal.tolerance_frames in study["tolerances"]
    points = {int(t): p for t, p in study["points"].items()}
    best = max(points, key=lambda t: (round(points[t]["mean_recall"], 9), -t))
    assert best == study["best"] == ANGLED_TOLERANCE
    assert points[best]["loosest_tau"] == cfg.min_inliers
    assert points[best]["mean_recall"] > points[cfg.temporal.tolerance_frames]["mean_recall"]
    preset = get_preset("angled-revisits")
    assert preset.temporal.tolerance_frames == ANGLED_TOLERANCE
    assert preset.model_copy(update={"temporal": cfg.temporal}) == cfg
    ate = json.loads(ACCEPTANCE_ATE.read_text())
    assert ate["variants"][f"tolerance{ANGLED_TOLERANCE}"] == {
        "temporal": {"tolerance_frames": ANGLED_TOLERANCE}}
    means = ate["mean_ate_corrected_m_by_size"]["640x192"]
    assert means[f"tolerance{ANGLED_TOLERANCE}"] > means["inliers"]


def test_the_ransac_method_was_judged_on_select():
    """FM_RANSAC against USAC_MAGSAC and USAC_ACCURATE, each at its loosest tau with
    precision 1.0 on every select set: MAGSAC recalls most (USAC_ACCURATE ties FM_RANSAC),
    but its loop-corrected ATE is higher at 640x192 (lower at 320x96 and 1241x376), so
    FM_RANSAC stays the default and MAGSAC at its tau is the `magsac` preset."""
    from loopclosure.presets import MAGSAC_TAU, get_preset

    runs = json.loads(SPLIT_RESULTS.read_text())["runs"]
    variants = [json.loads(f.read_text())["runs"] for f in
                sorted(SPLIT_RESULTS.with_name("detector_splits_variants").glob("ransac_*.json"))]
    methods = {"FM_RANSAC": runs["shipped"]}
    methods.update({r["config_overrides"][0].split("=")[1]: r for runs_ in variants
                    for r in runs_.values()})
    assert set(methods) == {"FM_RANSAC", "USAC_MAGSAC", "USAC_ACCURATE"}
    assert all(r["heads_sha256"] == runs["shipped"]["heads_sha256"] for r in methods.values())
    score = {}
    for method, run in methods.items():
        blocks = _select_blocks(run["results"], "inliers")  # every select set
        tau = _loosest(blocks)
        score[method] = (round(sum(_at(b, tau)["recall"] for b in blocks), 9), tau)
    assert score["FM_RANSAC"][1] == DetectorConfig().min_inliers
    # a tie keeps FM_RANSAC (the stored recalls are rounded to 6 digits)
    assert score["USAC_ACCURATE"][0] == pytest.approx(score["FM_RANSAC"][0], abs=1e-5)
    assert max(score, key=lambda m: score[m][0]) == "USAC_MAGSAC"
    assert score["USAC_MAGSAC"][1] == MAGSAC_TAU
    preset = get_preset("magsac")
    assert (preset.ransac.method, preset.min_inliers) == ("USAC_MAGSAC", MAGSAC_TAU)
    ate = json.loads(ACCEPTANCE_ATE.read_text())
    assert ate["variants"]["ransac_magsac"] == {"ransac": {"method": "USAC_MAGSAC"},
                                                "min_inliers": MAGSAC_TAU}
    means = ate["mean_ate_corrected_m_by_size"]
    assert means["640x192"]["ransac_magsac"] > means["640x192"]["inliers"]  # fails the check
    assert means["1241x376"]["ransac_magsac"] < means["1241x376"]["inliers"]
    assert DetectorConfig().ransac.method == "FM_RANSAC"
    timing = json.loads((REPO / "benchmarks" / "results" / "loop_detection_policies_ransac.json")
                        .read_text())["scaling"]["policies"]
    assert timing["ransac_magsac"]["config"] == ate["variants"]["ransac_magsac"]
    assert timing["default"]["config"] == {}


def test_the_planar_rule_was_judged_on_select_and_not_built():
    """The planar rule (tau for planar verifications only, a lower count for the others) ran
    on exactly the select sequences and admits no count below tau: seed 6's look-alike at
    1241x376 is not planar. So the detector has no such rule (docs/RESULTS.md)."""
    study = json.loads((REPO / "benchmarks" / "results" / "planar_lookalikes.json")
                       .read_text())["select"]
    declared = {i.name for i in splits.ITEMS if i.split == "select" and i.stage == "detector"}
    assert set(study["items"]) == declared
    lows = study["tau_lows"]
    admissible = [low for k, low in enumerate(lows)
                  if all(r["planar"][k]["fp"] == 0 for r in study["results"].values())]
    assert study["loosest_admissible"] == min(admissible) == DetectorConfig().min_inliers
    blocker = [la for la in study["results"]["synthetic/seed6@1241x376"]["lookalikes"]
               if la["inliers"] >= 28]
    assert blocker and all(la["planarity"] <= study["planar_rh"] for la in blocker)
    assert "planar" not in DetectorConfig.model_fields["acceptance"].annotation.model_fields[
        "rule"].annotation.__args__


def test_the_loop_covariance_floor_was_judged_on_select_and_stays_off():
    """The back end's loop floor per metre of separation, k = 1 / 2 / 4 times the select
    towns' error slopes: adopted only if its mean loop-corrected ATE is not higher in any
    group (three sizes, the towns revisited from another lane) and 1 % lower in one; no k
    passes (higher at 640x192), so the default has no floor. The runs cover every group."""
    from slam.backend.graph_types import GraphConfig

    ate = json.loads(ACCEPTANCE_ATE.read_text())
    cfg = GraphConfig()
    assert cfg.loop_floor_rot_deg_per_m == 0 and cfg.loop_floor_trans_per_m == 0
    key = next(k for k in splits.SELECTIONS if k.startswith("graph.loop_floor"))
    assert all(splits.split_of(n) == "select" for n in splits.SELECTIONS[key])
    assert set(splits.BACKEND_SELECT) <= set(splits.SELECTIONS[key])
    assert ate["shifted_towns"] == list(splits.BACKEND_SELECT)
    groups = {**ate["mean_ate_corrected_m_by_size"], "shift": ate["mean_ate_corrected_m_shifted"]}
    floors = [k for k in ate["graph_variants"] if k.startswith("loop_floor")]
    assert len(floors) == 3
    for name in floors:
        for size, towns in ate["towns_by_size"].items():
            assert all(f"{t}/{name}" in ate["runs"] for t in towns), (name, size)
        passes = (all(g[name] <= g["inliers"] for g in groups.values())
                  and any(g[name] <= 0.99 * g["inliers"] for g in groups.values()))
        assert not passes, name
        assert groups["640x192"][name] > groups["640x192"]["inliers"]


def test_the_defence_loop_floor_was_adopted_by_its_declared_rule():
    """PCM's loop floor (the fit split's value) is the default because the drift sweep's
    cells all meet their targets with it and the select towns' loop-corrected ATE is the
    same (the same loops, equal up to the graph's float rounding) in every group; with loops
    whose covariance is 25x over-confident it keeps more true loops than without, and no
    wrong one."""
    from slam.backend.outliers import OutlierConfig

    results = REPO / "benchmarks" / "results"
    floor = {"loop_floor_rot_deg": 0.13, "loop_floor_trans_m": 0.04}
    assert OutlierConfig().model_dump(include=set(floor)) == floor
    ate = json.loads(ACCEPTANCE_ATE.read_text())
    assert ate["graph_variants"]["defence_floor"] == {"outliers": floor}
    towns = {n.rsplit("/", 1)[0] for n in ate["runs"]}
    assert len(towns) == 19
    for town in towns:
        a, b = ate["runs"][f"{town}/defence_floor"], ate["runs"][f"{town}/inliers"]
        assert a["n_loops_accepted"] == b["n_loops_accepted"], town
        assert abs(a["ate_corrected_m"] - b["ate_corrected_m"]) < 1e-12, town
    for name, n_cells in (("backend_drift_defence_floor.json", 384),
                          ("backend_drift_pose_defence_floor.json", 8)):
        sweep = json.loads((results / name).read_text())
        assert sweep["n_cells"] == sweep["cells_meeting_targets"] == n_cells, name
        assert all(c["outliers"] == floor for c in sweep["cells"]), name
    over = {name: json.loads((results / name).read_text())["cells"] for name in
            ("backend_drift_loop_cov.json", "backend_drift_loop_cov_defence_floor.json")}
    assert all(c["loop_reported_cov_scale"] == 0.04 for cells in over.values() for c in cells)
    assert all(c["kept_wrong"] == 0 for cells in over.values() for c in cells)
    before, after = (min(c["true_kept_fraction"] for c in cells) for cells in over.values())
    assert after > before + 0.2


def test_revisits_from_another_lane_keep_no_wrong_loop():
    """The back end's select towns whose revisit runs 3.5 m to the left: at the default the
    detector keeps precision 1.0 (co-visible truth), the graph keeps no loop off by more than
    3 cm, and the corrected ATE is under 40 % of the odometry's on every town
    (benchmarks/loop_covariance.py, acceptance_ate.py --shift)."""
    cov = json.loads((REPO / "benchmarks" / "results" / "loop_covariance.json").read_text())
    assert cov["variant"] == "inliers"
    runs = cov["groups"][f"shift{splits.SHIFT_M:g}"]["runs"]
    assert len(runs) == len(splits.SHIFT_SEEDS)
    for r in runs:
        assert r["detector_precision_covisible"] == 1.0 and r["detector_recall"] > 0.9, r
        assert r["max_pose_err_m"] < 0.03, r
    ate = json.loads(ACCEPTANCE_ATE.read_text())["runs"]
    for town in splits.BACKEND_SELECT:
        row = ate[f"{town}/inliers"]
        assert row["ate_corrected_m"] < row["ate_odometry_m"] / 2.5, town


def test_the_temporal_tolerance_in_the_detector_decision():
    """Two consecutive verified queries whose matches lie 12 frames apart: temporally
    inconsistent at the default tolerance, a loop with the `angled-revisits` preset."""
    from loopclosure.decision import decide
    from loopclosure.presets import get_preset
    from loopclosure.types import Candidate, LocalFeatures
    from loopclosure.verification import Verification

    kp = np.array([[8.0 * i, 4.0 * (i % 7)] for i in range(40)], np.float32)
    local = LocalFeatures(kp, np.zeros((40, 40), np.float32), np.zeros(40, np.float32))
    ver = Verification(np.stack([np.arange(40), np.arange(40)], 1).astype(np.int64),
                       np.ones(40, bool), np.eye(3))
    best = Candidate(112, 0.9, n_matches=40, n_inliers=40, status="verified")
    for config, accepted in ((DetectorConfig(), False), (get_preset("angled-revisits"), True)):
        result, _ = decide(config, [(499, 100)], 500, [(112, 0.9)], [best], best, ver, kp,
                           local, image_size=(640, 192))
        assert result.accepted is accepted, result.reason
        if not accepted:
            assert "temporally inconsistent" in result.reason
