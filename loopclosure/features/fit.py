"""Fit the shipped heads: train the attention head and fit PCA, calibrate the score
threshold, and save everything with metadata. Only items of the `fit` split
(loopclosure/splits.py) may be used. The fit-only heads measured in
benchmarks/results/detector_splits*.json came from

    fildslam synth --frames 600 --seed 1 --no-lidar /tmp/fit_world
    python -m loopclosure.features.fit --data ../shared/data \
        --drive synthetic/seed1=/tmp/fit_world/sequences/00/image_0 --out heads_fit.pt

(the shipped file predates the split: loopclosure/weights/README.md).

Training set (a temporary folder of links, nothing copied into the repo): one class per place =
chunks of `--chunk` consecutive frames of the fit split's KITTI snippets (left images, real)
and of each `--drive NAME=FOLDER` (every `--drive-stride`-th frame of the first lap of a
traverse, frames before `--drive-frames`, so no place repeats), and, for the fit places of
vpr_corridor, one class per `VPR_CHUNK` places holding both traverses' images (the real
appearance change of a revisit). PCA: every 2nd KITTI frame, every 2nd training frame of each
drive and every vpr_corridor fit image. `--exclude NAME` leaves a real fit item out (to compare
heads on select). The item names go into the heads' metadata (`fit_items`), which
tests/test_splits.py checks against the split.
"""

from __future__ import annotations

import argparse
import datetime
import logging
import tempfile
from pathlib import Path

import numpy as np
import torch

from loopclosure.features.config import FeatureConfig
from loopclosure.features.extractor import FeatureExtractor, build_extractor, validate_image
from loopclosure.features.heads import PCA, Heads, fit_pca_array, save_heads
from loopclosure.features.train import IMAGE_SUFFIXES, read_grey, train_attention
from loopclosure.splits import items, split_of, vpr_places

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


VPR_ITEM = "vpr_corridor/fit"
VPR_CHUNK = 3


def vpr_fit_files(data: Path) -> list[list[Path]]:
    """Per class: the reference and query images of `VPR_CHUNK` consecutive fit places."""
    root = data / "vpr_corridor"
    places = vpr_places("fit")
    classes = []
    for start in range(0, len(places), VPR_CHUNK):
        chunk = places[start:start + VPR_CHUNK]
        files = [root / side / f"{p:07d}.jpg" for p in chunk for side in ("ref", "query")]
        missing = [f for f in files if not f.is_file()]
        if missing:
            raise FileNotFoundError(f"vpr_corridor fit images missing: {missing[:3]}")
        classes.append(files)
    return classes


def real_fit_items(exclude: tuple[str, ...] = ()) -> list[str]:
    """The fit split's items read from the shared data (not --drive), less `exclude`."""
    names = [KITTI_PREFIX + s for s in kitti_fit_snippets()] + [VPR_ITEM]
    unknown = set(exclude) - set(names)
    if unknown:
        raise ValueError(f"--exclude {sorted(unknown)}: not a real fit item ({names})")
    return [n for n in names if n not in exclude]


def check_fit_items(names: list[str]) -> None:
    """ValueError naming any item that is not in the fit split."""
    bad = [n for n in names if split_of(n) != "fit"]
    if bad:
        raise ValueError(f"heads may be fitted on fit-split items only; {bad} are not "
                         "(loopclosure/splits.py)")


def _drive_frames(drive: Path, stride: int, max_frames: int | None = None) -> list[Path]:
    files = sorted(p for p in drive.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    files = files[:max_frames][::stride]
    if len(files) < 2:
        raise ValueError(f"{drive}: need a folder of at least 2 consecutive frames")
    return files


def _snippets(real: list[str]) -> list[str]:
    return [n[len(KITTI_PREFIX):] for n in real if n.startswith(KITTI_PREFIX)]


def build_place_folder(data: Path, drives: list[Path], out: Path, chunk: int,
                       drive_stride: int, drive_frames: int | None = None,
                       real: list[str] | None = None) -> dict:
    """Link a class-per-place image folder under `out`; returns a description of it.
    `real`: the shared-data fit items to use (default all of them)."""
    real = real_fit_items() if real is None else real
    n = 0
    snippets = _snippets(real)
    for seq in snippets:
        files = sorted((data / "kitti_stereo_snippets" / seq / "image_l").glob("*.png"))
        n += _link_chunks(files, out, f"kitti_{seq}", chunk)
    for k, drive in enumerate(drives):
        n += _link_chunks(_drive_frames(drive, drive_stride, drive_frames), out, f"drive{k}",
                          chunk)
    vpr = vpr_fit_files(data) if VPR_ITEM in real else []
    for c, files in enumerate(vpr):
        d = out / f"vpr_{c:03d}"
        d.mkdir(parents=True)
        for f in files:
            (d / f"{f.parent.name}_{f.name}").symlink_to(f.resolve())
        n += len(files)
    classes = sorted(p.name for p in out.iterdir())
    return {"classes": len(classes), "images": n, "chunk": chunk,
            "sources": f"kitti_stereo_snippets {'+'.join(snippets)} (left)"
                       + "".join(f", {d} every {drive_stride}" for d in drives)
                       + (f", vpr_corridor fit places ({len(vpr)} classes of "
                          f"{VPR_CHUNK} places, ref + query)" if vpr else "")}


def pca_images(data: Path, drives: list[Path], drive_stride: int,
               drive_frames: int | None = None, real: list[str] | None = None
               ) -> tuple[list[np.ndarray], str]:
    """Every 2nd fit-split KITTI snippet left image, every 2nd training frame of each drive,
    every vpr_corridor fit image."""
    real = real_fit_items() if real is None else real
    snippets = _snippets(real)
    kitti = [read_grey(f) for s in snippets
             for f in sorted((data / "kitti_stereo_snippets" / s / "image_l").glob("*.png"))[::2]]
    synth = [read_grey(f) for d in drives
             for f in _drive_frames(d, drive_stride, drive_frames)[::2]]
    vpr = ([read_grey(f) for files in vpr_fit_files(data) for f in files]
           if VPR_ITEM in real else [])
    desc = (f"kitti_stereo_snippets {'+'.join(snippets)} image_l every 2nd ({len(kitti)}), "
            f"drive frames every {2 * drive_stride} ({len(synth)}), "
            f"vpr_corridor fit images ({len(vpr)})")
    return kitti + synth + vpr, desc


def calibrate_threshold(extractor: FeatureExtractor, images: list[np.ndarray],
                        quantile: float) -> float:
    """Score threshold = `quantile` of all attention scores on `images` (all cells), so the
    shipped head keeps the better-scored (1 - quantile) of the cells, then the top-N cap."""
    scores = [extractor.local_maps(validate_image(img))[1].ravel() for img in images]
    return float(np.quantile(np.concatenate(scores), quantile))


def fit_heads(data: Path, drives: dict[str, Path], cfg: FeatureConfig, epochs: int, lr: float,
              seed: int, chunk: int, quantile: float, whiten: bool,
              drive_stride: int = 2, drive_frames: int | None = None,
              exclude: tuple[str, ...] = ()) -> Heads:
    """Train attention, fit PCA on attention-selected features, calibrate the threshold.
    `drives`: fit-split item name -> folder of its frames; `exclude`: real fit items left out."""
    real = real_fit_items(exclude)
    fit_items = real + list(drives)
    check_fit_items(fit_items)
    drives_named = drives
    drives = list(drives.values())
    # torch eager: the attention head changes below, nothing is worth exporting.
    ext = build_extractor(cfg.model_copy(update={"heads_path": None, "score_threshold": 0.0,
                                                 "runtime": "torch"}))
    with tempfile.TemporaryDirectory(prefix="fildslam_places_") as tmp:
        places = build_place_folder(data, drives, Path(tmp), chunk, drive_stride, drive_frames,
                                    real)
        state = train_attention(ext.backbone, tmp, epochs=epochs, lr=lr, seed=seed,
                                layer=ext.local_layer, scale=cfg.local_scale)
    from loopclosure.features.extractor import _load_attention

    ext.attention = _load_attention(state, ext.backbone.channels[ext.local_layer], "training")
    images, desc = pca_images(data, drives, drive_stride, drive_frames, real)
    threshold = calibrate_threshold(ext, images[::3], quantile)
    ext.score_threshold = threshold
    pca = fit_pca(ext, images, dim=cfg.pca_dim, whiten=whiten)
    meta = {
        "backbone": cfg.backbone, "layer": ext.local_layer, "local_scale": cfg.local_scale,
        "score_threshold": threshold, "threshold_quantile": quantile,
        "attention_training": {**places, "epochs": epochs, "lr": lr, "seed": seed},
        "pca_images": desc, "pca_dim": cfg.pca_dim, "pca_whiten": whiten,
        "fit_items": fit_items, "drive_frames": drive_frames,
        "date": datetime.date.today().isoformat(),
        "command": "python -m loopclosure.features.fit"
                   + "".join(f" --drive {k}={d}" for k, d in drives_named.items())
                   + "".join(f" --exclude {e}" for e in exclude),
    }
    return Heads(attention=state, pca=pca, meta=meta)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", type=Path, default=Path(__file__).resolve().parents[3] /
                    "shared" / "data")
    ap.add_argument("--drive", action="append", default=[],
                    help="NAME=FOLDER: a fit-split item (loopclosure/splits.py) and its "
                         "consecutive frames (repeatable)")
    ap.add_argument("--exclude", action="append", default=[],
                    help="leave this real fit item out (repeatable), e.g. vpr_corridor/fit")
    ap.add_argument("--drive-stride", type=int, default=2)
    ap.add_argument("--drive-frames", type=int, default=400,
                    help="frames of each drive used (its first lap: no place repeats)")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--backbone", default="efficientnet-lite0")
    ap.add_argument("--checkpoint", type=Path, default=None)
    ap.add_argument("--epochs", type=int, default=20)
    ap.add_argument("--lr", type=float, default=0.01)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--chunk", type=int, default=5)
    ap.add_argument("--quantile", type=float, default=0.5)
    ap.add_argument("--whiten", action="store_true")
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(message)s")
    torch.set_num_threads(args.threads)
    cfg = FeatureConfig(backbone=args.backbone, checkpoint=args.checkpoint)
    drives = {}
    for spec in args.drive:
        name, eq, folder = spec.partition("=")
        if not eq:
            ap.error(f"--drive {spec}: expected NAME=FOLDER, e.g. synthetic/seed1=/tmp/w/image_0")
        drives[name] = Path(folder)
    heads = fit_heads(args.data, drives, cfg, args.epochs, args.lr, args.seed, args.chunk,
                      args.quantile, args.whiten, args.drive_stride, args.drive_frames,
                      tuple(args.exclude))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    save_heads(args.out, heads)
    log.info("wrote %s (%.1f kB): threshold %.4g", args.out, args.out.stat().st_size / 1e3,
             heads.meta["score_threshold"])


if __name__ == "__main__":
    main()
