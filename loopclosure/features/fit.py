"""Fit the shipped heads: train the attention head and fit PCA on real images, calibrate the
score threshold, and save everything with metadata.

    python -m loopclosure.features.fit --data ../shared/data \
        --out loopclosure/weights/efficientnet_lite0_heads.pt

Training set (built in a temporary folder from the shared data, never copied into the repo):
one class per place = chunks of `--chunk` consecutive frames of KITTI snippets seq1/seq2 (left
images), and vpr_corridor places (reference + query images of `--chunk` consecutive
reference indices). PCA images: the same KITTI + vpr_corridor reference images. EuRoC pairs
are left out for evaluation.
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
from loopclosure.features.train import read_grey, train_attention

log = logging.getLogger(__name__)


def fit_pca(extractor: FeatureExtractor, images: list[np.ndarray], dim: int = 40,
            whiten: bool = False) -> PCA:
    """PCA of the L2-normalised local features (selected as the extractor selects them)."""
    rows = [extractor.local_raw(validate_image(img))[1] for img in images]
    data = np.concatenate([r for r in rows if len(r)], axis=0) if rows else np.zeros((0, 0))
    return fit_pca_array(data, dim=dim, whiten=whiten)


def build_place_folder(data: Path, out: Path, chunk: int) -> dict:
    """Symlink a class-per-place image folder under `out`; returns a description of it."""
    n = 0
    for seq in ("seq1", "seq2"):
        for side in ("image_l",):
            files = sorted((data / "kitti_stereo_snippets" / seq / side).glob("*.png"))
            for i, f in enumerate(files):
                d = out / f"kitti_{seq}_{i // chunk:03d}"
                d.mkdir(parents=True, exist_ok=True)
                (d / f"{side}_{f.name}").symlink_to(f.resolve())
                n += 1
    vpr = data / "vpr_corridor"
    gt = np.load(vpr / "ground_truth_new.npy", allow_pickle=True)
    refs = sorted((vpr / "ref").glob("*.jpg"))
    queries = sorted((vpr / "query").glob("*.jpg"))
    for i, f in enumerate(refs):
        d = out / f"vpr_{i // chunk:03d}"
        d.mkdir(parents=True, exist_ok=True)
        (d / f"ref_{f.name}").symlink_to(f.resolve())
        n += 1
    for qi, matches in gt:  # a query joins the place of its middle true reference
        ref = int(sorted(matches)[len(matches) // 2])
        (out / f"vpr_{ref // chunk:03d}" / f"query_{queries[int(qi)].name}").symlink_to(
            queries[int(qi)].resolve())
        n += 1
    classes = sorted(p.name for p in out.iterdir())
    return {"classes": len(classes), "images": n, "chunk": chunk,
            "sources": "kitti_stereo_snippets seq1+seq2 (left), vpr_corridor ref+query"}


def pca_images(data: Path) -> tuple[list[np.ndarray], str]:
    """Every 2nd KITTI snippet left image and all vpr_corridor reference images."""
    kitti = [read_grey(f) for s in ("seq1", "seq2")
             for f in sorted((data / "kitti_stereo_snippets" / s / "image_l").glob("*.png"))[::2]]
    vpr = [read_grey(f) for f in sorted((data / "vpr_corridor" / "ref").glob("*.jpg"))]
    desc = (f"kitti_stereo_snippets seq1+seq2 image_l every 2nd ({len(kitti)}), "
            f"vpr_corridor ref ({len(vpr)})")
    return kitti + vpr, desc


def calibrate_threshold(extractor: FeatureExtractor, images: list[np.ndarray],
                        quantile: float) -> float:
    """Score threshold = `quantile` of all attention scores on `images` (all cells), so the
    shipped head keeps the better-scored (1 - quantile) of the cells, then the top-N cap."""
    scores = []
    with torch.inference_mode():
        for img in images:
            fmap, _ = extractor._features(validate_image(img), extractor.cfg.local_scale,
                                          extractor.local_layer)
            scores.append(extractor.attention(fmap).flatten().numpy())
    return float(np.quantile(np.concatenate(scores), quantile))


def fit_heads(data: Path, cfg: FeatureConfig, epochs: int, lr: float, seed: int, chunk: int,
              quantile: float, whiten: bool) -> Heads:
    """Train attention, fit PCA on attention-selected features, calibrate the threshold."""
    ext = build_extractor(cfg.model_copy(update={"heads_path": None, "score_threshold": 0.0}))
    with tempfile.TemporaryDirectory(prefix="fildslam_places_") as tmp:
        places = build_place_folder(data, Path(tmp), chunk)
        state = train_attention(ext.backbone, tmp, epochs=epochs, lr=lr, seed=seed,
                                layer=ext.local_layer, scale=cfg.local_scale)
    from loopclosure.features.extractor import _load_attention

    ext.attention = _load_attention(state, ext.backbone.channels[ext.local_layer], "training")
    images, desc = pca_images(data)
    threshold = calibrate_threshold(ext, images[::3], quantile)
    ext.score_threshold = threshold
    pca = fit_pca(ext, images, dim=cfg.pca_dim, whiten=whiten)
    meta = {
        "backbone": cfg.backbone, "layer": ext.local_layer, "local_scale": cfg.local_scale,
        "score_threshold": threshold, "threshold_quantile": quantile,
        "attention_training": {**places, "epochs": epochs, "lr": lr, "seed": seed},
        "pca_images": desc, "pca_dim": cfg.pca_dim, "pca_whiten": whiten,
        "date": datetime.date.today().isoformat(),
        "command": "python -m loopclosure.features.fit",
    }
    return Heads(attention=state, pca=pca, meta=meta)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", type=Path, default=Path(__file__).resolve().parents[3] /
                    "shared" / "data")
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
    heads = fit_heads(args.data, cfg, args.epochs, args.lr, args.seed, args.chunk,
                      args.quantile, args.whiten)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    save_heads(args.out, heads)
    log.info("wrote %s (%.1f kB): threshold %.4g", args.out, args.out.stat().st_size / 1e3,
             heads.meta["score_threshold"])


if __name__ == "__main__":
    main()
