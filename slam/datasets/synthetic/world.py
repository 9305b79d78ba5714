"""The procedural town: a street grid round the route's circuit, blocks of buildings with
textured facades, parked cars, trees and poles, a painted ground and a sky.

Everything is an axis-aligned box (x0, y0, x1, y1, z0, z1) in the map frame (x east, y north,
z up, metres) over the ground plane z = 0: the renderer casts rays against these exactly.
Streets are `STREET_HALF` m either side of their centre lines plus `SIDEWALK` m of pavement.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import cv2
import numpy as np

from slam.datasets.synthetic import textures as tx
from slam.datasets.synthetic.trajectory import Rectangle

STREET_HALF = 7.0
SIDEWALK = 3.0
RING_BLOCK = (32.0, 50.0)  # depth range of the blocks outside the circuit
CLOSURE = 14.0  # depth of the building strip that closes the town's edge

KIND_BUILDING, KIND_CAR, KIND_TREE_TRUNK, KIND_CANOPY, KIND_POLE = range(5)


@dataclass
class World:
    """Boxes (B, 6), per-face texture ids and u offsets (B, 4: south, east, north, west),
    cap grey (B,), kind (B,), packed textures, ground texture id/origin, sky panorama."""

    boxes: np.ndarray
    face_tex: np.ndarray
    face_u0: np.ndarray
    cap_grey: np.ndarray
    kind: np.ndarray
    textures: tx.PackedTextures
    ground_tex: int
    ground_origin: tuple[float, float]
    sky: np.ndarray
    xs: np.ndarray
    ys: np.ndarray
    bounds: tuple[float, float, float, float]


def _split(rng, a: float, b: float, lo: float, hi: float) -> list[float]:
    """Cut [a, b] into pieces of random length in [lo, hi] (last piece absorbs the rest)."""
    cuts = [a]
    while b - cuts[-1] > hi:
        cuts.append(cuts[-1] + rng.uniform(lo, hi))
    if b - cuts[-1] < 0.5 * lo and len(cuts) > 1:
        cuts.pop()
    return cuts + [b]


def street_lines(rng, rect: Rectangle) -> tuple[np.ndarray, np.ndarray, tuple]:
    """Street centre lines: the circuit's sides, interior streets (~50 m blocks), one outer ring."""
    def axis(a, b):
        n = max(round((b - a) / 50.0), 1)
        inner = np.linspace(a, b, n + 1)
        jitter = rng.uniform(-4, 4, n + 1) * (np.arange(n + 1) % n != 0)
        lines = list(inner + jitter)
        return np.array([a - rng.uniform(*RING_BLOCK)] + lines + [b + rng.uniform(*RING_BLOCK)])
    xs, ys = axis(rect.x0, rect.x1), axis(rect.y0, rect.y1)
    bounds = (xs[0] - rng.uniform(*RING_BLOCK), ys[0] - rng.uniform(*RING_BLOCK),
              xs[-1] + rng.uniform(*RING_BLOCK), ys[-1] + rng.uniform(*RING_BLOCK))
    return xs, ys, bounds


def _blocks(xs, ys, bounds):
    """Block footprints between streets; the outermost reach the town bounds."""
    gx = [bounds[0]] + list(xs) + [bounds[2]]
    gy = [bounds[1]] + list(ys) + [bounds[3]]
    m = STREET_HALF + SIDEWALK
    out = []
    for i in range(len(gx) - 1):
        for j in range(len(gy) - 1):
            x0 = gx[i] + (m if i > 0 else 0.0)
            x1 = gx[i + 1] - (m if i < len(gx) - 2 else 0.0)
            y0 = gy[j] + (m if j > 0 else 0.0)
            y1 = gy[j + 1] - (m if j < len(gy) - 2 else 0.0)
            if x1 - x0 > 4 and y1 - y0 > 4:
                out.append((x0, y0, x1, y1))
    b = bounds
    c = CLOSURE
    out += [(b[0] - c, b[1] - c, b[2] + c, b[1]), (b[0] - c, b[3], b[2] + c, b[3] + c),
            (b[0] - c, b[1], b[0], b[3]), (b[2], b[1], b[2] + c, b[3])]
    return out


def _lots(rng, blk, closure: bool):
    """Building footprints along a block's perimeter (setbacks and alleys at random)."""
    x0, y0, x1, y1 = blk
    depth = min(rng.uniform(10, 18), 0.5 * (x1 - x0), 0.5 * (y1 - y0))
    strips = [((x0, y0, x1, y0 + depth), 0), ((x0, y1 - depth, x1, y1), 0),
              ((x0, y0 + depth, x0 + depth, y1 - depth), 1),
              ((x1 - depth, y0 + depth, x1, y1 - depth), 1)]
    lots = []
    for (a0, b0, a1, b1), axis in strips:
        lo, hi = (a0, a1) if axis == 0 else (b0, b1)
        if hi - lo < 3:
            continue
        cuts = _split(rng, lo, hi, 7.0, 20.0)
        for c0, c1 in itertools.pairwise(cuts):
            gap = rng.uniform(1.5, 3.0) if (not closure and rng.random() < 0.15) else 0.0
            lot = [c0, b0, c1 - gap, b1] if axis == 0 else [a0, c0, a1, c1 - gap]
            if not closure and rng.random() < 0.25:  # setback from the pavement
                s = rng.uniform(0.5, 2.0)
                lot = [lot[0] + s * (lot[0] == x0), lot[1] + s * (lot[1] == y0),
                       lot[2] - s * (lot[2] == x1), lot[3] - s * (lot[3] == y1)]
            if lot[2] - lot[0] > 2 and lot[3] - lot[1] > 2:
                lots.append(lot)
    return lots


def _furniture(rng, xs, ys, bounds):
    """Parked cars at the kerb, trees and poles on the pavement, away from junctions."""
    items = []  # (box, kind)
    for horizontal, lines, cross, (lo, hi) in (
        (True, ys, xs, (bounds[0], bounds[2])), (False, xs, ys, (bounds[1], bounds[3]))):
        for c in lines:
            for side in (-1.0, 1.0):
                pos = lo + rng.uniform(2, 8)
                while pos < hi - 5:
                    if np.min(np.abs(cross - pos)) < STREET_HALF + 6:
                        pos += 3.0
                        continue
                    r = rng.random()
                    if r < 0.45:
                        length, width, o = rng.uniform(3.8, 4.8), 1.8, STREET_HALF - 1.1
                        z = (0.25, rng.uniform(1.4, 1.7))
                        items.append((_along(horizontal, c + side * o, pos, length, width, z),
                                      KIND_CAR))
                        pos += length + rng.uniform(0.8, 6)
                    elif r < 0.7:
                        o = STREET_HALF + 1.5
                        trunk = _along(horizontal, c + side * o, pos, 0.4, 0.4, (0.0, 2.8))
                        can = rng.uniform(2.0, 2.6)
                        crown = _along(horizontal, c + side * o, pos, can, can,
                                       (2.8, rng.uniform(5.0, 7.0)))
                        items += [(trunk, KIND_TREE_TRUNK), (crown, KIND_CANOPY)]
                        pos += rng.uniform(6, 14)
                    elif r < 0.82:
                        o = STREET_HALF + 0.4
                        items.append((_along(horizontal, c + side * o, pos, 0.25, 0.25,
                                             (0.0, rng.uniform(3.5, 7.0))), KIND_POLE))
                        pos += rng.uniform(4, 10)
                    else:
                        pos += rng.uniform(4, 12)
    return items


def _along(horizontal: bool, across: float, along: float, length: float, width: float, z):
    if horizontal:
        return (along - length / 2, across - width / 2, along + length / 2, across + width / 2,
                *z)
    return (across - width / 2, along - length / 2, across + width / 2, along + length / 2, *z)


def _sky(rng) -> np.ndarray:
    """Panorama 2048 (azimuth 0..2pi) x 128 (elevation 0..32 deg) with smooth, seamless clouds."""
    h, w, seam = 128, 2048, 64
    grad = np.linspace(215, 175, h, dtype=np.float32)[:, None]
    clouds = tx.fbm(rng, h, w + seam, cells=(16.0, 48.0, 128.0), amps=(0.2, 0.4, 0.5))
    out = clouds[:, :w].copy()
    blend = np.linspace(0, 1, seam, dtype=np.float32)[None, :]
    out[:, :seam] = clouds[:, :seam] * blend + clouds[:, w:] * (1 - blend)
    return np.clip(grad + 25 * out, 0, 255).astype(np.float32)


def _ground(rng, xs, ys, bounds) -> tuple[np.ndarray, tuple[float, float]]:
    """Ground texture (rows = y, cols = x): pavement slabs, asphalt with patches, kerbs,
    dashed centre lines, zebra crossings and manhole covers."""
    d = tx.GROUND_DENS
    gx0, gy0 = bounds[0] - CLOSURE, bounds[1] - CLOSURE
    w = int((bounds[2] + CLOSURE - gx0) * d) + 1
    h = int((bounds[3] + CLOSURE - gy0) * d) + 1
    def px(v, o):
        return round((v - o) * d)
    img = np.full((h, w), 150.0, np.float32)
    rows, cols = np.arange(h)[:, None], np.arange(w)[None, :]
    slab = 1.2 * d
    img[((rows % slab) < 1) | ((cols % slab) < 1)] -= 30  # pavement joints
    asphalt = np.zeros((h, w), bool)
    for c in xs:
        asphalt[:, max(px(c - STREET_HALF, gx0), 0):px(c + STREET_HALF, gx0)] = True
    for c in ys:
        asphalt[max(px(c - STREET_HALF, gy0), 0):px(c + STREET_HALF, gy0), :] = True
    kerb = cv2.morphologyEx(asphalt.astype(np.uint8), cv2.MORPH_GRADIENT,
                            np.ones((5, 5), np.uint8)) > 0
    img[asphalt] = 95.0
    img += np.where(asphalt, 18.0, 10.0) * tx.fbm(rng, h, w, cells=(1.5, 6.0, 40.0))
    patches = tx.noise(rng, h, w, 60.0) > 0.55
    img[patches & asphalt] -= 18
    img[kerb] = 185
    for lines, cross, horizontal in ((xs, ys, False), (ys, xs, True)):
        for c in lines:
            lo, hi = (bounds[0], bounds[2]) if horizontal else (bounds[1], bounds[3])
            t = lo
            while t < hi:  # dashed centre line, not inside junctions
                if np.min(np.abs(cross - (t + 1.5))) > STREET_HALF + 4.5:
                    a, b = (px(t, gx0), px(t + 3.0, gx0)) if horizontal else \
                        (px(t, gy0), px(t + 3.0, gy0))
                    cc = px(c, gy0) if horizontal else px(c, gx0)
                    if horizontal:
                        img[cc - 1:cc + 2, a:b] = 225
                    else:
                        img[a:b, cc - 1:cc + 2] = 225
                t += 9.0
            for k in cross:  # zebra crossing on each side of every junction
                for sgn in (-1, 1):
                    near = k + sgn * (STREET_HALF + 1.0)
                    far = k + sgn * (STREET_HALF + 4.0)
                    a0, a1 = sorted((near, far))
                    for s in np.arange(c - STREET_HALF + 0.6, c + STREET_HALF - 0.6, 1.0):
                        if horizontal:
                            img[px(s, gy0):px(s + 0.5, gy0), px(a0, gx0):px(a1, gx0)] = 230
                        else:
                            img[px(a0, gy0):px(a1, gy0), px(s, gx0):px(s + 0.5, gx0)] = 230
    for _ in range(int(0.002 * (w * h) / d**2) + 4):  # manhole covers on the streets
        y, x = int(rng.integers(h)), int(rng.integers(w))
        if asphalt[y, x]:
            cv2.circle(img, (x, y), int(0.35 * d), 60.0, -1)
            cv2.circle(img, (x, y), int(0.35 * d), 130.0, 1)
    return np.clip(img, 0, 255).astype(np.uint8), (gx0, gy0)


def _face_len(box, face):
    return box[2] - box[0] if face in (0, 2) else box[3] - box[1]


def build_world(rng: np.random.Generator, rect: Rectangle, photos: list[np.ndarray]) -> World:
    """The whole town for one seed: streets round `rect`, buildings, furniture, textures."""
    xs, ys, bounds = street_lines(rng, rect)
    pool = tx.TexturePool()
    walls = [pool.add(np.flipud(tx.plain_wall(rng, b))) for b in rng.uniform(80, 190, 8)]
    leaves = [pool.add(np.flipud(tx.foliage(rng))) for _ in range(3)]
    bark = pool.add(np.flipud(tx.plain_wall(rng, 60.0, 3.2, 8.0)))
    boxes, face_tex, face_u0, caps, kinds = [], [], [], [], []
    blocks = _blocks(xs, ys, bounds)
    for bi, blk in enumerate(blocks):
        closure = bi >= len(blocks) - 4
        for lot in _lots(rng, blk, closure):
            style = tx.draw_style(rng)
            height = rng.uniform(6.0, 24.0) if not closure else rng.uniform(14.0, 30.0)
            box = (*lot, 0.0, height)
            faces = []
            for f, (coord, edge) in enumerate(((box[1], blk[1]), (box[2], blk[2]),
                                               (box[3], blk[3]), (box[0], blk[0]))):
                front = abs(coord - edge) < 2.5
                if closure:  # closure strips face the town
                    front = _closure_front(bi - len(blocks) + 4) == f
                if front:
                    img = tx.facade(rng, style, _face_len(box, f), height, photos)
                    faces.append(pool.add(np.flipud(img)))
                else:
                    faces.append(walls[int(rng.integers(len(walls)))])
            boxes.append(box)
            face_tex.append(faces)
            face_u0.append([0.0] * 4)
            caps.append(style.base)
            kinds.append(KIND_BUILDING)
    for box, kind in _furniture(rng, xs, ys, bounds):
        boxes.append(box)
        if kind == KIND_CAR:
            body = rng.uniform(30, 230)
            ln, wd, hh = box[2] - box[0], box[3] - box[1], box[5] - box[4]
            side_len, end_len = max(ln, wd), min(ln, wd)
            side = pool.add(np.flipud(tx.car_side(rng, side_len, hh, body, False)))
            end = pool.add(np.flipud(tx.car_side(rng, end_len, hh, body, True)))
            along_x = ln >= wd
            face_tex.append([side, end, side, end] if along_x else [end, side, end, side])
            face_u0.append([0.0] * 4)
            caps.append(body * 0.8)
        else:
            tex = {KIND_TREE_TRUNK: bark, KIND_POLE: bark}.get(kind)
            tex = leaves[int(rng.integers(3))] if kind == KIND_CANOPY else tex
            face_tex.append([tex] * 4)
            face_u0.append(list(rng.uniform(0, 12.8, 4)))
            caps.append(55.0 if kind == KIND_CANOPY else 70.0)
        kinds.append(kind)
    ground, origin = _ground(rng, xs, ys, bounds)
    ground_tex = pool.add(ground, dens=tx.GROUND_DENS, wrap_u=False)
    return World(boxes=np.array(boxes, np.float64), face_tex=np.array(face_tex, np.int64),
                 face_u0=np.array(face_u0, np.float64), cap_grey=np.array(caps, np.float32),
                 kind=np.array(kinds, np.int8), textures=pool.pack(), ground_tex=ground_tex,
                 ground_origin=origin, sky=_sky(rng), xs=xs, ys=ys, bounds=bounds)


def _closure_front(strip: int) -> int:
    """Face of a closure strip that looks into the town: south strip -> north face, etc."""
    return (2, 0, 1, 3)[strip]
