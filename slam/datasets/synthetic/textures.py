"""Procedural grey textures with real structure (for corner and CNN features) and their pool.

Facades: masonry courses / plaster / panels / siding, weathering noise at several scales,
window grids (per-building spacing, size, curtains), storefronts with lettered signs, doors,
posters (or crops of user photos) and graffiti-like blobs, so that places differ. Texture
pixels are `DENS` texels per metre; every texture is stored with a mip pyramid in one flat
array (`TexturePool`) so the renderer can sample any mix of textures in one vectorised gather.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from slam.datasets.base import DatasetError

DENS = 20.0  # facade / object texels per metre
GROUND_DENS = 16.0  # ground texels per metre
_LEVELS = 7
_LETTERS = np.array(list("ABCDEFGHIJKLMNOPRSTUVWXYZ0123456789"))


_BANK = 1024
_BANK_CELLS = 1.5 * 1.6 ** np.arange(12)
_banks: dict[int, np.ndarray] = {}


def _bank(k: int) -> np.ndarray:
    """Tileable value-noise table (fixed seed, like Perlin's permutation table) for cell k."""
    if k not in _banks:
        cell = _BANK_CELLS[k]
        n = max(round(_BANK / cell), 2)
        coarse = np.random.default_rng(1000 + k).uniform(-1, 1, (n, n)).astype(np.float32)
        pad = np.pad(coarse, 3, mode="wrap")
        size = round((n + 6) * _BANK / n)
        big = cv2.resize(pad, (size, size), interpolation=cv2.INTER_CUBIC)
        o = round(3 * _BANK / n)
        _banks[k] = np.ascontiguousarray(big[o:o + _BANK, o:o + _BANK])
    return _banks[k]


def noise(rng: np.random.Generator, h: int, w: int, cell: float) -> np.ndarray:
    """Smooth value noise in [-1, 1] with feature size ~`cell` texels: a random (seeded) window
    of a tileable noise table, optionally transposed/flipped."""
    k = int(np.argmin(np.abs(np.log(_BANK_CELLS / cell))))
    bank = _bank(k)
    if rng.random() < 0.5:
        bank = bank.T
    oy = int(rng.integers(0, max(_BANK - h, 0) + 1))
    ox = int(rng.integers(0, max(_BANK - w, 0) + 1))
    sign = 1.0 if rng.random() < 0.5 else -1.0
    if h > _BANK or w > _BANK:  # larger than the table: tile it (it is seamless)
        bank = np.tile(bank, (h // _BANK + 1, w // _BANK + 1))
    return sign * bank[oy:oy + h, ox:ox + w]


def fbm(rng: np.random.Generator, h: int, w: int, cells=(2.0, 8.0, 32.0),
        amps=(0.25, 0.35, 0.4)) -> np.ndarray:
    """Sum of value-noise octaves (noise at several scales)."""
    return sum(a * noise(rng, h, w, c) for c, a in zip(cells, amps, strict=True))


@dataclass(frozen=True)
class FacadeStyle:
    """Per-building look: base tone, wall material and window/shop layout."""

    base: float
    material: str
    course_m: float
    floor_m: float
    ground_m: float
    win_spacing_m: float
    win_w_m: float
    win_h_m: float
    glass: float
    mullion: bool
    shops: bool
    frame: float


def draw_style(rng: np.random.Generator) -> FacadeStyle:
    spacing = rng.uniform(1.8, 4.0)
    return FacadeStyle(
        base=rng.uniform(70, 200),
        material=str(rng.choice(["masonry", "plaster", "panel", "siding"])),
        course_m=rng.uniform(0.18, 0.4),
        floor_m=rng.uniform(2.8, 3.6),
        ground_m=rng.uniform(3.6, 4.6),
        win_spacing_m=spacing,
        win_w_m=rng.uniform(0.7, min(1.9, spacing - 0.5)),
        win_h_m=rng.uniform(1.1, 1.8),
        glass=rng.uniform(15, 80),
        mullion=bool(rng.random() < 0.5),
        shops=bool(rng.random() < 0.65),
        frame=rng.choice([-1.0, 1.0]) * rng.uniform(30, 70),
    )


def _material(rng, style: FacadeStyle, h: int, w: int) -> np.ndarray:
    img = np.full((h, w), style.base, np.float32)
    ch = max(style.course_m * DENS, 3.0)
    rows = np.arange(h)[:, None]
    cols = np.arange(w)[None, :]
    if style.material == "masonry":
        course = (rows // ch).astype(np.int64)
        bw = 2.2 * ch
        shift = (course % 2) * 0.5 * bw
        brick = ((cols + shift) // bw).astype(np.int64)
        jitter = rng.uniform(-18, 18, 4096).astype(np.float32)
        img += jitter[(course * 131 + brick * 7) % 4096]
        joint = ((rows % ch) < 1.0) | (((cols + shift) % bw) < 1.0)
        img[joint] -= 35.0
    elif style.material == "panel":
        pw, ph = rng.uniform(1.2, 2.2) * DENS, rng.uniform(1.5, 3.0) * DENS
        jitter = rng.uniform(-15, 15, 4096).astype(np.float32)
        img += jitter[((rows // ph) * 53 + (cols // pw)).astype(np.int64) % 4096]
        img[((rows % ph) < 1.2) | ((cols % pw) < 1.2)] -= 45.0
    elif style.material == "siding":
        img += np.where((rows % ch) < 1.0, -30.0, 8.0 * np.sin(rows % ch / ch * np.pi))
    img += 22.0 * fbm(rng, h, w, cells=(1.5, 6.0, 40.0), amps=(0.25, 0.35, 0.6))
    img += 10.0 * noise(rng, h, w, 200.0)  # large-scale weathering
    return img


def _rect(img, x0, y0, x1, y1, value, thick=-1):
    cv2.rectangle(img, (int(x0), int(y0)), (int(x1), int(y1)), float(value), thick)


def _windows(rng, img, style: FacadeStyle, w_m: float, h_m: float):
    h = img.shape[0]
    n_cols = max(int((w_m - 0.8) // style.win_spacing_m), 0)
    margin = 0.5 * (w_m - n_cols * style.win_spacing_m)
    n_floors = max(int((h_m - style.ground_m - 0.8) // style.floor_m), 0)
    wh = min(style.win_h_m, style.floor_m - 0.9)
    for f in range(n_floors):
        z0 = style.ground_m + f * style.floor_m + 0.9
        y1, y0 = h - z0 * DENS, h - (z0 + wh) * DENS
        for c in range(n_cols):
            xc = (margin + (c + 0.5) * style.win_spacing_m) * DENS
            x0, x1 = xc - 0.5 * style.win_w_m * DENS, xc + 0.5 * style.win_w_m * DENS
            glass = style.glass + (rng.uniform(60, 120) if rng.random() < 0.25 else 0.0)
            _rect(img, x0 - 2, y0 - 2, x1 + 2, y1 + 2, style.base + style.frame)
            _rect(img, x0, y0, x1, y1, glass)
            grad = np.linspace(25, 0, max(int(y1) - int(y0), 1))[:, None]
            img[max(int(y0), 0):max(int(y0), 0) + len(grad), int(x0):int(x1)] += grad[
                : img[max(int(y0), 0):int(y1), int(x0):int(x1)].shape[0]]
            if style.mullion:
                cv2.line(img, (int(xc), int(y0)), (int(xc), int(y1)), style.base + style.frame, 1)
            _rect(img, x0 - 3, y1 + 1, x1 + 3, y1 + 3, min(style.base + 45, 250))  # sill


def _sign(rng, img, x0, y0, x1, y1):
    bg = rng.uniform(20, 235)
    fg = 255.0 - bg if abs(bg - 128) > 40 else (0.0 if bg > 128 else 255.0)
    _rect(img, x0, y0, x1, y1, bg)
    n = int(rng.integers(3, 9))
    text = "".join(rng.choice(_LETTERS, n))
    scale = (y1 - y0) * 0.7 / 22.0
    size, _ = cv2.getTextSize(text, cv2.FONT_HERSHEY_DUPLEX, scale, 1)
    if size[0] > (x1 - x0) * 0.95:
        scale *= (x1 - x0) * 0.95 / size[0]
        size, _ = cv2.getTextSize(text, cv2.FONT_HERSHEY_DUPLEX, scale, 1)
    org = (int(x0 + 0.5 * (x1 - x0 - size[0])), int(y1 - 0.5 * (y1 - y0 - size[1])))
    _text(img, text, org, cv2.FONT_HERSHEY_DUPLEX, scale, fg, max(1, int(scale * 1.5)))


def _text(img, text, org, font, scale, value, thick):
    """putText on a float image (OpenCV draws text on 8-bit images only): anti-aliased mask."""
    mask = np.zeros(img.shape, np.uint8)
    cv2.putText(mask, text, org, font, scale, 255, thick, cv2.LINE_AA)
    a = mask.astype(np.float32) / 255.0
    img *= 1 - a
    img += a * value


def _poster(rng, img, x0, y0, x1, y1, photos: list[np.ndarray]):
    """A poster or billboard inside [x0, x1] x [y0, y1] (clipped to the texture)."""
    x0, y0 = max(int(x0), 0), max(int(y0), 0)
    x1, y1 = min(int(x1), img.shape[1]), min(int(y1), img.shape[0])
    pw, ph = x1 - x0, y1 - y0
    if pw < 4 or ph < 4:
        return
    if photos and rng.random() < 0.7:
        photo = photos[int(rng.integers(len(photos)))]
        hh, ww = photo.shape
        cw, chh = int(ww * rng.uniform(0.5, 1.0)), int(hh * rng.uniform(0.5, 1.0))
        ox, oy = int(rng.integers(0, ww - cw + 1)), int(rng.integers(0, hh - chh + 1))
        img[y0:y1, x0:x1] = cv2.resize(photo[oy:oy + chh, ox:ox + cw].astype(np.float32),
                                       (pw, ph), interpolation=cv2.INTER_AREA)
        return
    patch = np.full((ph, pw), rng.uniform(170, 250), np.float32)
    for _ in range(int(rng.integers(2, 6))):
        cx, cy = rng.uniform(0, pw), rng.uniform(0, ph)
        r = rng.uniform(0.1, 0.3) * min(pw, ph)
        if rng.random() < 0.5:
            cv2.circle(patch, (int(cx), int(cy)), int(r), rng.uniform(0, 120), -1)
        else:
            _rect(patch, cx - r, cy - r / 2, cx + r, cy + r / 2, rng.uniform(0, 120))
    _sign(rng, patch, 1, 1, pw - 2, max(0.25 * ph, 4))
    img[y0:y1, x0:x1] = patch


def _graffiti(rng, img, x0: int, x1: int):
    h = img.shape[0]
    top, bot = max(h - int(2.4 * DENS), 0), h - int(0.2 * DENS)
    if x1 - x0 < 8 or bot - top < 8:
        return
    blob = noise(rng, bot - top, x1 - x0, rng.uniform(4, 12)) > rng.uniform(0.1, 0.4)
    mask = blob.astype(np.uint8)
    edge = cv2.morphologyEx(mask, cv2.MORPH_GRADIENT, np.ones((3, 3), np.uint8)) > 0
    region = img[top:bot, x0:x1]
    region[blob] = rng.uniform(0, 255)
    region[edge] = rng.choice([10.0, 245.0])


def _ground_floor(rng, img, style: FacadeStyle, w_m: float, photos):
    h = img.shape[0]
    gz = style.ground_m
    x = 0.0
    while x < w_m - 1.0:
        unit = min(rng.uniform(3.5, 8.0), w_m - x)
        ux0, ux1 = (x + 0.3) * DENS, (x + unit - 0.3) * DENS
        kind = rng.random()
        if style.shops and kind < 0.6:
            _rect(img, ux0 - 2, h - (gz - 0.6) * DENS - 2, ux1 + 2, h - 0.3 * DENS, style.base + style.frame)
            _rect(img, ux0, h - (gz - 0.6) * DENS, ux1, h - 0.5 * DENS, rng.uniform(20, 70))
            door = rng.uniform(ux0, max(ux1 - 1.0 * DENS, ux0 + 1))
            _rect(img, door, h - 2.3 * DENS, door + 1.0 * DENS, h - 1, rng.uniform(10, 50))
            _sign(rng, img, ux0, h - (gz - 0.1) * DENS, ux1, h - (gz - 0.55) * DENS)
        elif kind < 0.8:
            door = 0.5 * (ux0 + ux1)
            _rect(img, door - 0.6 * DENS - 2, h - 2.5 * DENS, door + 0.6 * DENS + 2, h - 1,
                  style.base + style.frame)
            _rect(img, door - 0.6 * DENS, h - 2.4 * DENS, door + 0.6 * DENS, h - 1,
                  rng.uniform(10, 90))
        elif unit > 1.5:
            pw = min(rng.uniform(0.8, 1.6), unit - 0.6) * DENS
            px = rng.uniform(ux0, max(ux1 - pw, ux0 + 1))
            _poster(rng, img, px, h - 2.4 * DENS, px + pw, h - 0.8 * DENS, photos)
        if rng.random() < 0.25:
            _graffiti(rng, img, int(ux0), int(ux1))
        x += unit


def facade(rng: np.random.Generator, style: FacadeStyle, w_m: float, h_m: float,
           photos: list[np.ndarray]) -> np.ndarray:
    """A street facade of w_m x h_m metres: uint8, row 0 at the top."""
    h, w = max(int(np.ceil(h_m * DENS)), 2), max(int(np.ceil(w_m * DENS)), 2)
    img = _material(rng, style, h, w)
    _windows(rng, img, style, w_m, h_m)
    _ground_floor(rng, img, style, w_m, photos)
    if h_m > 8 and rng.random() < 0.3:  # a big sign / billboard high on the wall
        bw = min(rng.uniform(3, 7), w_m - 1)
        bx = rng.uniform(0.5, max(w_m - bw - 0.5, 0.6)) * DENS
        by = h - rng.uniform(style.ground_m + 0.2, h_m - 2.0) * DENS
        _poster(rng, img, bx, by - 1.5 * DENS, bx + bw * DENS, by, photos)
    _rect(img, 0, 0, w - 1, int(0.25 * DENS), min(style.base + 30, 240))  # cornice
    return np.clip(img, 0, 255).astype(np.uint8)


def plain_wall(rng: np.random.Generator, base: float, w_m: float = 12.8, h_m: float = 32.0,
               ) -> np.ndarray:
    """Tileable-in-u side wall (party walls, backs): plaster with stains."""
    h, w = int(h_m * DENS), int(w_m * DENS)
    img = base + 25.0 * fbm(rng, h, w, cells=(2.0, 10.0, 50.0), amps=(0.2, 0.4, 0.6))
    return np.clip(img, 0, 255).astype(np.uint8)


def foliage(rng: np.random.Generator, w_m: float = 12.8, h_m: float = 6.0) -> np.ndarray:
    h, w = int(h_m * DENS), int(w_m * DENS)
    img = 75 + 60 * fbm(rng, h, w, cells=(1.5, 4.0, 16.0), amps=(0.45, 0.4, 0.3))
    return np.clip(img, 0, 255).astype(np.uint8)


def car_side(rng: np.random.Generator, length_m: float, height_m: float, body: float,
             front: bool) -> np.ndarray:
    """Side (front=False) or front/back view of a parked car box."""
    h, w = int(np.ceil(height_m * DENS)), int(np.ceil(length_m * DENS))
    img = np.full((h, w), body, np.float32) + 6 * noise(rng, h, w, 3.0)
    win_top, win_bot = int(0.05 * h), int(0.42 * h)
    if front:
        _rect(img, 0.12 * w, win_top, 0.88 * w, win_bot, 35)
        for x in (0.08 * w, 0.72 * w):
            _rect(img, x, 0.55 * h, x + 0.2 * w, 0.7 * h, rng.uniform(190, 250))
        _rect(img, 0.36 * w, 0.72 * h, 0.64 * w, 0.88 * h, 235)
        _text(img, "".join(rng.choice(_LETTERS, 5)), (int(0.37 * w), int(0.86 * h)),
              cv2.FONT_HERSHEY_PLAIN, 0.25 * w / 40, 20, 1)
    else:
        _rect(img, 0.2 * w, win_top, 0.8 * w, win_bot, 35)
        cv2.line(img, (int(0.5 * w), win_top), (int(0.5 * w), h - 3), body - 40, 1)
        for x in (0.18 * w, 0.82 * w):
            cv2.circle(img, (int(x), h), int(0.3 * h), 15, -1)
            cv2.circle(img, (int(x), h), int(0.14 * h), 120, -1)
    return np.clip(img, 0, 255).astype(np.uint8)


@dataclass
class PackedTextures:
    """All textures and their mip levels in one flat uint8 array.

    off/width/height: (T, L) per texture and level; wrap_u: (T,) bool (else clamp);
    dens: (T,) texels per metre at level 0."""

    flat: np.ndarray
    off: np.ndarray
    width: np.ndarray
    height: np.ndarray
    wrap_u: np.ndarray
    dens: np.ndarray


class TexturePool:
    """Collects textures (row 0 = texture v = 0) and packs them with mip pyramids."""

    def __init__(self) -> None:
        self._images: list[np.ndarray] = []
        self._wrap: list[bool] = []
        self._dens: list[float] = []

    def add(self, img: np.ndarray, dens: float = DENS, wrap_u: bool = True) -> int:
        self._images.append(np.ascontiguousarray(img, dtype=np.uint8))
        self._wrap.append(wrap_u)
        self._dens.append(dens)
        return len(self._images) - 1

    def pack(self) -> PackedTextures:
        n = len(self._images)
        off = np.zeros((n, _LEVELS), np.int64)
        width = np.zeros((n, _LEVELS), np.int64)
        height = np.zeros((n, _LEVELS), np.int64)
        chunks, pos = [], 0
        for t, img in enumerate(self._images):
            level = img
            for lv in range(_LEVELS):
                if lv:
                    h, w = level.shape
                    if min(h, w) > 1:
                        level = cv2.resize(level, ((w + 1) // 2, (h + 1) // 2),
                                           interpolation=cv2.INTER_AREA)
                off[t, lv], (height[t, lv], width[t, lv]) = pos, level.shape
                chunks.append(level.ravel())
                pos += level.size
        return PackedTextures(np.concatenate(chunks), off, width, height,
                              np.array(self._wrap), np.array(self._dens, np.float64))


def load_photos(photo_dir: str | Path | None, max_photos: int = 64) -> list[np.ndarray]:
    """Grey images (sorted by name) from a user folder, for posters; clear error if unusable."""
    if photo_dir is None:
        return []
    folder = Path(photo_dir)
    if not folder.is_dir():
        raise DatasetError(folder, "photo_dir is not a folder")
    exts = {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff"}
    files = sorted(p for p in folder.iterdir() if p.suffix.lower() in exts)[:max_photos]
    photos = []
    for p in files:
        img = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
        if img is None:
            raise DatasetError(p, "unreadable image in photo_dir")
        photos.append(img)
    if not photos:
        raise DatasetError(folder, f"photo_dir has no images ({', '.join(sorted(exts))})")
    return photos
