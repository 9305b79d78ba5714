"""The declared fit / select / test split of every data set the detector is built or judged on.

- fit: the attention head and PCA are trained on these (loopclosure.features.fit reads them
  from here and records them in the heads' metadata);
- select: every free choice (acceptance rule and its threshold, similarity normalisation,
  presets) is made on these (benchmarks/detector_splits.py --split select);
- test: the tests assert on these only, and nothing is fitted or chosen on them.

tests/test_splits.py fails if the shipped heads name a non-fit item, if a choice in
`SELECTIONS` names a non-select item, or if the split has a gap or an overlap. The back-end
studies on KITTI ground-truth poses are outside this file: they choose nothing about the
detector. The back end's own select towns (`stage="backend"`) are declared here too, but the
detector chooses nothing on them: they are not in `items()` / `ALL_SELECT`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

Split = Literal["fit", "select", "test"]

#: vpr_corridor places (reference indices) of the select half; the rest is test.
VPR_SELECT_PLACES = range(55)

#: the select items of the heads and layer choices (measured for every heads candidate); the
#: acceptance rule is chosen over every select item, the towns at other image sizes too.
HEADS_SELECT = ("synthetic/seed3", "synthetic/seed4", "synthetic/seed5", "synthetic/seed6",
                "vpr_corridor/select")


_SIZES = "does an operating point transfer across image sizes"

#: towns added to select on 2026-12-24 (fifth session) before anything was run on them: do
#: the choices made on the 17 earlier select sets transfer to places none of them saw, and
#: does the test look's hypothesis (distinct 13.7 px + coverage 15) hold there
#: (docs/RESULTS.md, "Fresh select towns").
FRESH_SEEDS = (9, 10, 11)
_FRESH = "fresh select town, declared before any run on it"

#: towns whose same-direction revisit is driven 3.5 m to the left of the first lap's lane
#: (another lane, SyntheticConfig.revisit_shift_m), declared on 2026-12-24 (sixth session)
#: before any run on them: the select towns' loops were nearly all under 2 m apart, real
#: revisits are often a lane apart (docs/RESULTS.md, "A loop covariance floor").
SHIFT_SEEDS = (3, 4, 5, 6)
SHIFT_M = 3.5


@dataclass(frozen=True)
class DataItem:
    """One named set: where it comes from and what it is used for."""

    name: str
    split: Split
    what: str
    stage: Literal["detector", "backend"] = "detector"


ITEMS: tuple[DataItem, ...] = (
    DataItem("synthetic/seed1", "fit",
             "synthetic town seed 1, first lap (`fildslam synth --seed 1`): attention + PCA"),
    DataItem("synthetic/seed7", "fit",
             "synthetic town seed 7, first lap: a larger fit set, measured on select"),
    DataItem("synthetic/seed8", "fit",
             "synthetic town seed 8, first lap: a larger fit set, measured on select"),
    DataItem("kitti_snippets/seq1", "fit",
             "KITTI 06 frames 0-50, left images (real, outdoor): attention + PCA"),
    DataItem("synthetic/seed3", "select", "synthetic town seed 3, 600 frames, 121 loop queries"),
    DataItem("synthetic/seed4", "select", "synthetic town seed 4, 600 frames"),
    DataItem("synthetic/seed5", "select", "synthetic town seed 5, 600 frames (VO choices)"),
    DataItem("synthetic/seed6", "select", "synthetic town seed 6, 600 frames (VO choices)"),
    DataItem("vpr_corridor/select", "select",
             "vpr_corridor as a two-traverse sequence, places 0-54 (real, indoor, 160x120)"),
    DataItem("synthetic/seed3@320x96", "select",
             f"synthetic town seed 3 at 320x96 (half the default size), 600 frames: {_SIZES}"),
    DataItem("synthetic/seed4@320x96", "select",
             f"synthetic town seed 4 at 320x96 (half the default size), 600 frames: {_SIZES}"),
    DataItem("synthetic/seed5@320x96", "select",
             f"synthetic town seed 5 at 320x96 (half the default size), 600 frames: {_SIZES}"),
    DataItem("synthetic/seed6@320x96", "select",
             f"synthetic town seed 6 at 320x96 (half the default size), 600 frames: {_SIZES}"),
    DataItem("synthetic/seed3@1241x376", "select",
             f"synthetic town seed 3 at 1241x376 (KITTI's size), 600 frames: {_SIZES}"),
    DataItem("synthetic/seed4@1241x376", "select",
             f"synthetic town seed 4 at 1241x376 (KITTI's size), 600 frames: {_SIZES}"),
    DataItem("synthetic/seed5@1241x376", "select",
             f"synthetic town seed 5 at 1241x376 (KITTI's size), 600 frames: {_SIZES}"),
    DataItem("synthetic/seed6@1241x376", "select",
             f"synthetic town seed 6 at 1241x376 (KITTI's size), 600 frames: {_SIZES}"),
    DataItem("synthetic/seed3@yaw30", "select",
             "synthetic town seed 3, cameras turned 30 deg after the first lap: revisits "
             "seen at an angle (within the GT rule's 40 deg)"),
    DataItem("synthetic/seed4@yaw30", "select",
             "synthetic town seed 4, cameras turned 30 deg after the first lap: revisits "
             "seen at an angle (within the GT rule's 40 deg)"),
    DataItem("synthetic/seed5@yaw30", "select",
             "synthetic town seed 5, cameras turned 30 deg after the first lap: revisits "
             "seen at an angle (within the GT rule's 40 deg)"),
    DataItem("synthetic/seed6@yaw30", "select",
             "synthetic town seed 6, cameras turned 30 deg after the first lap: revisits "
             "seen at an angle (within the GT rule's 40 deg)"),
    *(DataItem(f"synthetic/seed{s}", "select",
               f"synthetic town seed {s}, 600 frames: {_FRESH}") for s in FRESH_SEEDS),
    *(DataItem(f"synthetic/seed{s}@yaw30", "select",
               f"synthetic town seed {s}, cameras turned 30 deg after the first lap: {_FRESH}")
      for s in FRESH_SEEDS),
    *(DataItem(f"synthetic/seed{s}@shift{SHIFT_M:g}", "select",
               f"synthetic town seed {s}, the revisit driven {SHIFT_M:g} m to the left: the "
               "back end's choices; no detector choice", "backend") for s in SHIFT_SEEDS),
    DataItem(f"synthetic/seed2@shift{SHIFT_M:g}", "test",
             f"synthetic town seed 2, the revisit driven {SHIFT_M:g} m to the left: the back "
             "end on revisits from another lane (tests/test_pipeline.py)", "backend"),
    DataItem("synthetic/seed0", "test", "synthetic town seed 0 (the demo's and the tests')"),
    DataItem("synthetic/seed2", "test", "synthetic town seed 2"),
    DataItem("vpr_corridor/test", "test",
             "vpr_corridor as a two-traverse sequence, places 55-110 (real, indoor)"),
    DataItem("euroc_pairs", "test",
             "EuRoC V1_01 loop pairs img_0-img_1, img_2-img_3 and the non-loop img_0-img_2"),
    DataItem("kitti_snippets/seq2", "test",
             "KITTI 01 frames 0-50 (real highway, no revisit): negatives only"),
    DataItem("kitti_snippets/seq2@stereo-revisit", "test",
             "KITTI 01 frames 0-50 as a stereo revisit (slam/datasets/stereo_revisit.py): the "
             "left camera's even frames, then the right camera's odd frames 1000 s later, "
             "after KITTI 06 frames 0-50 as distractors (real, 1241x376), declared on "
             "2026-12-24 (seventh session) before any run on it"),
)

#: every select item of the detector: the acceptance rule and its thresholds are chosen over
#: all of them.
ALL_SELECT = tuple(item.name for item in ITEMS if item.split == "select"
                   and item.stage == "detector")
#: the back end's select towns beyond the detector's (the revisits from another lane).
BACKEND_SELECT = tuple(item.name for item in ITEMS if item.stage == "backend"
                       and item.split == "select")

#: every choice made under this split and the items it was made on (all must be `select`).
#: (The early stop, chosen with seed 2, is off by default since the screened walk: the
#: paper's decision, nothing to choose.)
SELECTIONS: dict[str, tuple[str, ...]] = {
    "heads: attention trained 40 epochs on synthetic/seed1 + kitti_snippets/seq1 (mean "
    "recall at 100 % precision over these 5 items, towns with the co-visible truth, 0.801; "
    "20 epochs 0.792, 20 epochs with seeds 7 and 8 too 0.790; with the GPS-style labels "
    "0.785 / 0.774 / 0.752; benchmarks/results/detector_splits.json runs shipped, "
    "heads_e20, heads_s178. Also vpr_corridor places 0-27 as fit data, measured against the "
    "20-epoch heads on a select half of places 28-54 in commit ee64b9c: 0.775 vs 0.818)":
        HEADS_SELECT,
    "features.local_layer = stage5: mean recall at 100 % precision over these 5 items (towns: "
    "co-visible truth) 0.801, against 0.792 for stage4 and stage6 heads fitted the same way; "
    "at tau 30 stage6 recalls 0.934-0.942 on the towns, stage5 0.959-1.0 (detector_splits.json "
    "runs shipped, heads_stage4, heads_stage6; with the GPS-style labels stage6 had tied)":
        HEADS_SELECT,
    "features.input_normalisation = imagenet (ImageNet's mean / std; heads fitted the same "
    "way on TF Lite's (x - 127) / 128, run heads_tflite: mean recall at 100 % precision over "
    "these 5 items 0.792 against 0.801, the corridor's 0.000 against 0.055, and a look-alike "
    "on seed 4 at tau 30; detector_splits.json)":
        HEADS_SELECT,
    "features.global_layer = head, pooling = gem (recall@1 of the corridor's select queries "
    "0.764; head + GAP 0.636, stage5 + GAP 0.618, stage6 + GeM 0.600; "
    "benchmarks/features.py --only accuracy)":
        ("vpr_corridor/select",),
    "detector.acceptance.rule = inliers: each rule at its loosest parameter with precision "
    "1.0 on every select set (towns at 640x192, 320x96 and 1241x376 and with the cameras "
    "turned 30 deg on the revisits, co-visible truth; the corridor; the fresh towns of "
    "seeds 9-11 moved no parameter) gives a mean recall over the 23 items of 0.8780 for "
    "coverage (11 cells), 0.8776 for relative (alpha 0.55), 0.8726 for inliers (tau 30) "
    "and 0.8722 for nfa (log10 NFA <= -23); but the loop-corrected ATE of the towns is not "
    "lower with coverage or relative at 640x192 (7 towns), 320x96 or 1241x376 "
    "(benchmarks/acceptance_ate.py; tau 0.0677 / 0.3864 / 0.0249 m, coverage 0.0684 / "
    "0.3897 / 0.0250, relative 0.0680 / 0.3906 / 0.0249), so the fixed tau stays; nfa at "
    "log10 NFA <= 0 keeps look-alikes on seed 4 (benchmarks/detector_splits.py, "
    "*_covisible)":
        ALL_SELECT,
    "detector.acceptance.relative_alpha = 0.55 (preset `relative`): the loosest of "
    "0.05-1.5 with precision 1.0 on every select set (0.3, the value of the 5-item select, keeps a look-alike on seed 4 at "
    "320x96 and one on seed 6 at 1241x376); the reference gap (0.5 s) and the floor (12, the "
    "nfa rule's) were set before the study, not tuned":
        ALL_SELECT,
    "detector.acceptance.min_cells = 11 (preset `coverage`): the loosest of 1-40 with "
    "precision 1.0 on every select set (10 keeps a look-alike on seed 6 at 1241x376); the 8 x 8 grid and the floor "
    "(12) were set before the study":
        ALL_SELECT,
    "detector.min_inliers = 30 (tau; also the relative rule's cap): the loosest tau with "
    "precision 1.0 on every select set (28 keeps a look-alike on seed 6 at 1241x376; on the "
    "5-item select every tau >= 28 had, with the same recall up to 32)":
        ALL_SELECT,
    "detector.matching.distinct_px = None (the plain ratio test stays) and preset "
    "`distinct` = 17.1 px with tau 46: radii 1.2 / 1.5 / 2.0 grid steps (13.7 / 17.1 / 22.9 "
    "px, set before the study), each at its loosest tau with precision 1.0 on every select "
    "set (44 / 46 / 46), mean recall over the 23 items 0.8808 / 0.8815 / 0.8808 against "
    "0.8726 for the plain test at tau 30 (most of it on the turned towns); the best radius "
    "(ties: the smaller) makes the preset. Over the 17 items before the fresh towns of seeds "
    "9-11 it was 13.7 px (0.8741 / 0.8736 / 0.8736), the preset until then. Not the "
    "default: the loop-corrected ATE of the towns with it at tau is mixed (17.1 px: 0.0693 "
    "/ 0.3864 / 0.0240 m at 640x192 / 320x96 / 1241x376 against 0.0677 / 0.3864 / 0.0249 "
    "m), and match + RANSAC costs about 1 ms more per query (3.87 against 2.90 ms in one "
    "run, the 2.8 ms budget missed; "
    "detector_splits_variants/distinct_r*.json, acceptance_ate.json, "
    "loop_detection_policies.json)":
        ALL_SELECT,
    "detector.temporal.tolerance_frames = 5 (beta 2, the paper's) and preset "
    "`angled-revisits` = 20: tolerances 2 / 5 / 10 / 20 / 40 frames (set before the study), "
    "each at its loosest tau with precision 1.0 on every select set (30 for all), mean "
    "recall 0.8311 / 0.8726 / 0.8879 / 0.8935 / 0.8935; the best (ties: the smaller) is 20, "
    "most of it on the turned towns. Not the default: with it one select town (seed 3) "
    "accepts one more loop and its loop-corrected ATE rises from 0.0661 to 0.0664 m, so the "
    "mean at 640x192 is higher; at 1241x376 seed 6 likewise, 0.0254 -> 0.0270 m "
    "(benchmarks/temporal_tolerance.py, acceptance_ate.json variant tolerance20)":
        ALL_SELECT,
    "graph.loop_floor_rot_deg_per_m = graph.loop_floor_trans_per_m = 0 (no loop covariance "
    "floor per metre of separation): k x (0.004 deg, 1 mm) per metre, k = 1 / 2 / 4, raises "
    "the 640x192 towns' mean loop-corrected ATE (0.06783 / 0.06806 / 0.06844 m against "
    "0.06768), so no k passes the declared rule (not higher in any group); it is lower at "
    "1241x376 and in the towns revisited from another lane (benchmarks/acceptance_ate.py, "
    "variants loop_floor*; benchmarks/loop_covariance.py)":
        tuple(n for n in ALL_SELECT if n.startswith("synthetic/") and "yaw" not in n)
        + BACKEND_SELECT,
    "detector.ransac.method = FM_RANSAC and preset `magsac` = USAC_MAGSAC with tau 28: "
    "FM_RANSAC / USAC_MAGSAC / USAC_ACCURATE (3 px, set before the study), each at its "
    "loosest tau with precision 1.0 on every select set (30 / 28 / 32), mean recall over the "
    "23 items 0.8726 / 0.8748 / 0.8726; MAGSAC is best, but its loop-corrected ATE is higher "
    "at 640x192 (0.06784 against 0.06768 m; lower at 320x96, 0.3784 against 0.3864, and "
    "1241x376, 0.0233 against 0.0249), so FM_RANSAC stays (detector_splits_variants/"
    "ransac_*.json, acceptance_ate.json variant ransac_magsac, "
    "loop_detection_policies_ransac.json)":
        ALL_SELECT,
    "preset `xfeat` = XFeat local features with tau 16, its loosest tau with precision 1.0 "
    "on every select set; mean recall over the 23 items 0.8821 against 0.8726 for the "
    "attention features at 30, but the loop-corrected ATE is higher at 320x96 (0.3881 "
    "against 0.3864 m; lower at 640x192, 0.0659 against 0.0677, and 1241x376, 0.0232 against "
    "0.0249), so not the default; the attention features stay by the declared protocol "
    "(detector_splits_variants/xfeat.json, acceptance_ate.json variant xfeat16)":
        ALL_SELECT,
    "graph.outliers.loop_floor_rot_deg = 0.13, loop_floor_trans_m = 0.04 (PCM's loop floor; "
    "the value fitted on kitti_snippets/seq1's loop poses, the per-axis sigma of their median "
    "error): adopted because the drift sweep's cells still meet their targets and the select "
    "towns' loop-corrected ATE is the same, to 5e-15 m, with the same loops accepted, at "
    "every size and on the lane-apart towns (measured with the floor in the gate too; "
    "acceptance_ate.json variant defence_floor, backend_drift_defence_floor.json)":
        tuple(n for n in ALL_SELECT if n.startswith("synthetic/") and "yaw" not in n)
        + BACKEND_SELECT,
    "loop_pose.use_rig_offset = True (benchmarks/loop_pose_offset.py: stereo-only towns "
    "with an injected (1, 1) px offset, corrected ATE 0.1735 m mean against 0.1876 m "
    "without, lower on all four; clean towns identical. Adopted first on the physics and "
    "KITTI 01's loop poses (test), confirmed here)":
        ("synthetic/seed3", "synthetic/seed4", "synthetic/seed5", "synthetic/seed6"),
    "stereo_vo.output = relative (loop-corrected ATE of `fildslam run`; odometry/config.py)":
        ("synthetic/seed3", "synthetic/seed4", "synthetic/seed5", "synthetic/seed6"),
    "stereo_vo.output = auto: latest once a rig offset is estimated "
    "(benchmarks/vo_output_select.py, the towns with an injected offset)":
        ("synthetic/seed3", "synthetic/seed4", "synthetic/seed5", "synthetic/seed6"),
    "stereo_vo.local_ba.rig_offset_gate_px = 0.1 (probe |c0| without / with a 1 px offset; "
    "seeds 1 and 2 were measured too, before this entry: fit and test)":
        ("synthetic/seed3",),
    "stereo_vo.local_ba.rig_offset_fast_gate_px = 0.3 (benchmarks/rig_offset_probe.py)":
        ("synthetic/seed3", "synthetic/seed4", "synthetic/seed5", "synthetic/seed6"),
    "stereo_vo.local_ba.rig_offset_gain_min = 0.1 (benchmarks/rig_offset_probe.py --gain-sweep)":
        ("synthetic/seed3", "synthetic/seed4", "synthetic/seed5", "synthetic/seed6"),
    "stereo_vo.local_ba.rig_offset_probe_windows = 3 (benchmarks/rig_offset_probe.py: probe1 "
    "/ 2 / 3 all decide right with a 2x margin on the clean and offset towns; chosen "
    "probe3_fast0.3, rig_offset_probe.json)":
        ("synthetic/seed3", "synthetic/seed4", "synthetic/seed5", "synthetic/seed6"),
    "stereo_vo.local_ba.estimate_rig_roll = True (benchmarks/rig_roll_select.py: mean t_rel "
    "of the offset rigs 0.390 % with the roll term against 0.649 % without, the clean towns "
    "identical; rig_roll_select.json)":
        ("synthetic/seed3", "synthetic/seed4", "synthetic/seed5", "synthetic/seed6"),
    "preset `realtime` = features.local_max_pixels 250,000: set by speed alone (>= 10 Hz end "
    "to end at KITTI size). First timed on the KITTI snippets (seq1 fit, seq2 test: a "
    "timing, no detection figure), confirmed on select town seed 3 rendered at 1241x376 "
    "(150 frames, stereo): 14.2 Hz against the default's 6.1 Hz on the AVX2 VM "
    "(benchmarks/results/realtime_select_realtime_preset.json, realtime_select_default.json)":
        ("synthetic/seed3@1241x376",),
}

#: choices fixed by a speed or memory budget alone, on generated data whose timing does
#: not depend on which real images seeded it (no detection figure, label or threshold of a
#: test item enters them): they name what was timed.
TIMING_CHOICES: dict[str, str] = {
    "preset `large-map` = hnsw.ef_search 80": "the largest ef of {40, 56, 80, 112, 160} whose "
    "mean search stays within the 2 ms budget at 1 M places: places drawn from a descriptor "
    "model fitted to the KITTI snippets, the corridor's references planted among them "
    "(benchmarks/scale.py --ef-sweep; the recall it buys is reported, not used)",
    "preset `fast` = the paper's low-cost scales 0.25, 500 local features, ef 20": "taken "
    "from the paper's text (its 8 ms extraction), not measured here",
    "preset `sift` = SIFT features with a 134,000 B store budget per frame": "the budget "
    "that keeps all 1000 128-d SIFT features in the int8 store (a memory figure); SIFT itself "
    "is OpenCV's, no threshold tuned",
}


def items(split: Split, stage: Literal["detector", "backend"] = "detector") -> list[str]:
    """Names of the items of one stage in one split."""
    return [item.name for item in ITEMS if item.split == split and item.stage == stage]


def split_of(name: str) -> Split:
    """The split of a named item; KeyError naming it when it is not declared."""
    for item in ITEMS:
        if item.name == name:
            return item.split
    raise KeyError(f"{name!r} is not a declared data item (loopclosure/splits.py)")


def vpr_places(split: Split) -> list[int]:
    """vpr_corridor reference indices of the select or test half."""
    if split == "fit":
        return []
    selected = set(VPR_SELECT_PLACES)
    return [i for i in range(111) if (i in selected) == (split == "select")]
