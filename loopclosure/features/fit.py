"""Fit the shipped heads: train the attention head and fit PCA, calibrate the score
threshold, and save everything with metadata. Only items of the `fit` split
(loopclosure/splits.py) may be used. The shipped heads came from

    fildslam synth --frames 600 --seed 1 --no-lidar /tmp/worlds/seed1
    python -m loopclosure.features.fit --data ../shared/data \
        --drive synthetic/seed1=/tmp/worlds/seed1/sequences/00/image_0 \
        --out loopclosure/weights/efficientnet_lite0_heads.pt

(training is deterministic for a seed on one CPU; on another the attention weights come out
within about 1e-5 relative, the PCA the same: docs/RESULTS.md);
benchmarks/results/detector_splits.json measures them and the candidates they were chosen
from.

Training set (a temporary folder of links, nothing copied into the repo): one class per place =
chunks of `--chunk` consecutive frames of the fit split's KITTI snippets (left images, real)
and of each `--drive NAME=FOLDER` (every `--drive-stride`-th frame of the first lap of a
traverse, frames before `--drive-frames`, so no place repeats). PCA: every 2nd KITTI frame and
every 2nd training frame of each drive. The item names go into the heads' metadata
(`fit_items`), which tests/test_splits.py checks against the split.
"""

from __future__ import annotations

import argparse
import datetime
import json
import logging
import re
import tempfile
from pathlib import Path

import numpy as np
import torch

from loopclosure.features.backbones import build_backbone
from loopclosure.features.config import FeatureConfig
from loopclosure.features.extractor import FeatureExtractor, validate_image
from loopclosure.features.heads import PCA, Heads, fit_pca_array, save_heads
from loopclosure.features.runtime import resolve_device
from loopclosure.features.train import IMAGE_SUFFIXES, read_grey, train_attention
from loopclosure.splits import items, split_of

log = logging.getLogger(__name__)


def fit_pca(extractor: FeatureExtractor, images: list[np.ndarray], dim: int = 40,
            whiten: bool = False) -> PCA:
    """PCA of the L2-normalised local features (selected as the extractor selects them)."""
    rows = [extractor.local_raw(validate_image(img))[1] for img in images]
    data = np.concatenate([r for r in rows if len(r)], axis=0) if rows else np.zeros((0, 0))
    return fit_pca_array(data, dim=dim, whiten=whiten)


def _link_chunks(files: list[Path], out: Path, prefix: str, chunk: int) -> int:
    for i, f in enumerate(files):
        d = out / f"{prefix}_{i // chunk:03d}"
        d.mkdir(parents=True, exist_ok=True)
        (d / f.name).symlink_to(f.resolve())
    return len(files)


KITTI_PREFIX = "kitti_snippets/"


def kitti_fit_snippets() -> list[str]:
    """The KITTI snippet folders (seq1, ...) of the fit split."""
    return [name[len(KITTI_PREFIX):] for name in items("fit") if name.startswith(KITTI_PREFIX)]


def check_fit_items(names: list[str]) -> None:
    """ValueError naming any item that is not in the fit split."""
    bad = [n for n in names if split_of(n) != "fit"]
    if bad:
        raise ValueError(f"heads may be fitted on fit-split items only; {bad} are not "
                         "(loopclosure/splits.py)")


def check_drive_source(name: str, folder: Path) -> None:
    """A `synthetic/seedN` drive must be that town: the folder's world (its sequence's
    synthetic.json, written by `fildslam synth`) must have seed N, so the heads' metadata
    cannot name a fit item while their images came from another (ValueError naming both)."""
    m = re.fullmatch(r"synthetic/seed(\d+)", name)
    if m is None:
        return
    meta_file = Path(folder).parent / "synthetic.json"
    try:
        seed = json.loads(meta_file.read_text())["config"]["seed"]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ValueError(f"--drive {name}={folder}: no synthetic.json with the world's seed "
                         f"beside it ({meta_file}: {exc}); render it with `fildslam synth "
                         f"--seed {m.group(1)}`") from exc
    if int(seed) != int(m.group(1)):
        raise ValueError(f"--drive {name}={folder}: that folder holds the town of seed {seed}, "
                         f"not seed {m.group(1)} ({meta_file})")


def _drive_frames(drive: Path, stride: int, max_frames: int | None = None) -> list[Path]:
    files = sorted(p for p in drive.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    files = files[:max_frames][::stride]
    if len(files) < 2:
        raise ValueError(f"{drive}: need a folder of at least 2 consecutive frames")
    return files


def build_place_folder(data: Path, drives: list[Path], out: Path, chunk: int,
                       drive_stride: int, drive_frames: int | None = None) -> dict:
    """Link a class-per-place image folder under `out`; returns a description of it."""
    n = 0
    snippets = kitti_fit_snippets()
    for seq in snippets:
        files = sorted((data / "kitti_stereo_snippets" / seq / "image_l").glob("*.png"))
        n += _link_chunks(files, out, f"kitti_{seq}", chunk)
    for k, drive in enumerate(drives):
        n += _link_chunks(_drive_frames(drive, drive_stride, drive_frames), out, f"drive{k}",
                          chunk)
    classes = sorted(p.name for p in out.iterdir())
    return {"classes": len(classes), "images": n, "chunk": chunk,
            "sources": f"kitti_stereo_snippets {'+'.join(snippets)} (left)"
                       + "".join(f", {d} every {drive_stride}" for d in drives)}


def pca_images(data: Path, drives: list[Path], drive_stride: int,
               drive_frames: int | None = None) -> tuple[list[np.ndarray], str]:
    """Every 2nd fit-split KITTI snippet left image and every 2nd training frame of each
    drive."""
    snippets = kitti_fit_snippets()
    kitti = [read_grey(f) for s in snippets
             for f in sorted((data / "kitti_stereo_snippets" / s / "image_l").glob("*.png"))[::2]]
    synth = [read_grey(f) for d in drives
             for f in _drive_frames(d, drive_stride, drive_frames)[::2]]
    desc = (f"kitti_stereo_snippets {'+'.join(snippets)} image_l every 2nd ({len(kitti)}), "
            f"drive frames every {2 * drive_stride} ({len(synth)})")
    return kitti + synth, desc


def calibrate_threshold(extractor: FeatureExtractor, images: list[np.ndarray],
                        quantile: float) -> float:
    """Score threshold = `quantile` of all attention scores on `images` (all cells), so the
    shipped head keeps the better-scored (1 - quantile) of the cells, then the top-N cap."""
    scores = [extractor.local_maps(validate_image(img))[1].ravel() for img in images]
    return float(np.quantile(np.concatenate(scores), quantile))


def fit_heads(data: Path, drives: dict[str, Path], cfg: FeatureConfig, epochs: int, lr: float,
              seed: int, chunk: int, quantile: float, whiten: bool,
              drive_stride: int = 2, drive_frames: int | None = None) -> Heads:
    """Train attention, fit PCA on attention-selected features, calibrate the threshold.
    `drives`: fit-split item name -> folder of its frames."""
    fit_items = [KITTI_PREFIX + s for s in kitti_fit_snippets()] + list(drives)
    check_fit_items(fit_items)
    for name, folder in drives.items():
        check_drive_source(name, folder)
    drives_named = drives
    drives = list(drives.values())
    # torch eager: the attention head changes below, nothing is worth exporting; no heads
    # (the shipped ones may be fitted on another input normalisation).
    cfg_fit = cfg.model_copy(update={"heads_path": None, "score_threshold": 0.0,
                                     "runtime": "torch"})
    ext = FeatureExtractor(cfg_fit, build_backbone(cfg_fit), Heads(), None,
                           resolve_device(cfg_fit.device), "torch")
    with tempfile.TemporaryDirectory(prefix="fildslam_places_") as tmp:
        places = build_place_folder(data, drives, Path(tmp), chunk, drive_stride, drive_frames)
        state = train_attention(ext.backbone, tmp, epochs=epochs, lr=lr, seed=seed,
                                layer=ext.local_layer, scale=cfg.local_scale)
    from loopclosure.features.extractor import _load_attention

    ext.attention = _load_attention(state, ext.backbone.channels[ext.local_layer], "training")
    images, desc = pca_images(data, drives, drive_stride, drive_frames)
    threshold = calibrate_threshold(ext, images[::3], quantile)
    ext.score_threshold = threshold
    pca = fit_pca(ext, images, dim=cfg.pca_dim, whiten=whiten)
    meta = {
        "backbone": cfg.backbone, "layer": ext.local_layer, "local_scale": cfg.local_scale,
        "score_threshold": threshold, "threshold_quantile": quantile,
        "attention_training": {**places, "epochs": epochs, "lr": lr, "seed": seed},
        "pca_images": desc, "pca_dim": cfg.pca_dim, "pca_whiten": whiten,
        "input_normalisation": cfg.input_normalisation,
        "fit_items": fit_items, "drive_frames": drive_frames,
        "date": datetime.date.today().isoformat(),
        "command": "python -m loopclosure.features.fit"
                   + "".join(f" --drive {k}={d}" for k, d in drives_named.items())
                   + f" --epochs {epochs}"
                   + (f" --local-layer {cfg.local_layer}" if cfg.local_layer else "")
                   + (f" --input-normalisation {cfg.input_normalisation}"
                      if cfg.input_normalisation != "imagenet" else ""),
    }
    return Heads(attention=state, pca=pca, meta=meta)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", type=Path, default=Path(__file__).resolve().parents[3] /
                    "shared" / "data")
    ap.add_argument("--drive", action="append", default=[],
                    help="NAME=FOLDER: a fit-split item (loopclosure/splits.py) and its "
                         "consecutive frames (repeatable)")
    ap.add_argument("--drive-stride", type=int, default=2)
    ap.add_argument("--drive-frames", type=int, default=400,
                    help="frames of each drive used (its first lap: no place repeats)")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--backbone", default="efficientnet-lite0")
    ap.add_argument("--local-layer", default=None,
                    help="backbone tap of the local features (default: the backbone's)")
    ap.add_argument("--checkpoint", type=Path, default=None)
    ap.add_argument("--input-normalisation", choices=["imagenet", "tflite"], default="imagenet")
    ap.add_argument("--epochs", type=int, default=40,
                    help="training epochs: 40 was chosen on select against the paper's 20 "
                         "(loopclosure/splits.py, SELECTIONS)")
    ap.add_argument("--lr", type=float, default=0.01)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--chunk", type=int, default=5)
    ap.add_argument("--quantile", type=float, default=0.5)
    ap.add_argument("--whiten", action="store_true")
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(message)s")
    torch.set_num_threads(args.threads)
    cfg = FeatureConfig(backbone=args.backbone, checkpoint=args.checkpoint,
                        local_layer=args.local_layer,
                        input_normalisation=args.input_normalisation)
    drives = {}
    for spec in args.drive:
        name, eq, folder = spec.partition("=")
        if not eq:
            ap.error(f"--drive {spec}: expected NAME=FOLDER, e.g. synthetic/seed1=/tmp/w/image_0")
        drives[name] = Path(folder)
    heads = fit_heads(args.data, drives, cfg, args.epochs, args.lr, args.seed, args.chunk,
                      args.quantile, args.whiten, args.drive_stride, args.drive_frames)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    save_heads(args.out, heads)
    log.info("wrote %s (%.1f kB): threshold %.4g", args.out, args.out.stat().st_size / 1e3,
             heads.meta["score_threshold"])


if __name__ == "__main__":
    main()
