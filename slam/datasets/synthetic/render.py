"""Exact ray casting of the box town for a level camera and a 64-beam LiDAR.

A level sensor's rays of one image column (or one LiDAR azimuth) share a horizontal direction
`d`; a ray is `origin + t * d` horizontally and `h - s * t` in height (s: the row's slope).
So one 2-D slab test per (column, box) gives the entry/exit parameters, and each pixel then
picks the nearest of: a box's side wall (height at entry within [z0, z1]), its top or bottom
cap, the ground plane (t = h / s) or the sky. Textures are sampled bilinearly between two mip
levels chosen from the pixel's footprint on the surface (no aliasing, sub-pixel consistent
between the stereo images).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from slam.datasets.synthetic.textures import PackedTextures
from slam.datasets.synthetic.world import World

SKY, GROUND, WALL, CAP = 0, 1, 2, 3
_MAX_HITS = 40


@dataclass
class Cast:
    """Per ray (rows m x columns n): parameter t (inf = sky), surface class, box id (-1),
    world point (x, y, z) and the surface grey value."""

    t: np.ndarray
    surface: np.ndarray
    box: np.ndarray
    xyz: np.ndarray
    value: np.ndarray


def sample(tex: PackedTextures, tid: np.ndarray, u: np.ndarray, v: np.ndarray,
           lod: np.ndarray) -> np.ndarray:
    """Trilinear texture lookup; u, v in level-0 texels (u wraps where the texture wraps)."""
    levels = tex.off.shape[1]
    lod = np.clip(lod, 0.0, levels - 1.0)
    l0 = np.floor(lod).astype(np.int64)
    l1 = np.minimum(l0 + 1, levels - 1)
    a = (lod - l0).astype(np.float32)
    return (1 - a) * _bilinear(tex, tid, u, v, l0) + a * _bilinear(tex, tid, u, v, l1)


def _bilinear(tex, tid, u, v, lv):
    w, h = tex.width[tid, lv], tex.height[tid, lv]
    x = u * (w / tex.width[tid, 0]) - 0.5
    y = v * (h / tex.height[tid, 0]) - 0.5
    x0, y0 = np.floor(x), np.floor(y)
    fx, fy = (x - x0).astype(np.float32), (y - y0).astype(np.float32)
    x0 = x0.astype(np.int64)
    y0 = y0.astype(np.int64)
    wrap = tex.wrap_u[tid]
    xa = np.where(wrap, np.mod(x0, w), np.clip(x0, 0, w - 1))
    xb = np.where(wrap, np.mod(x0 + 1, w), np.clip(x0 + 1, 0, w - 1))
    ya, yb = np.clip(y0, 0, h - 1), np.clip(y0 + 1, 0, h - 1)
    base = tex.off[tid, lv]
    f = tex.flat
    top = (1 - fx) * f[base + ya * w + xa] + fx * f[base + ya * w + xb]
    bot = (1 - fx) * f[base + yb * w + xa] + fx * f[base + yb * w + xb]
    return (1 - fy) * top + fy * bot


def _slabs(world: World, origin: np.ndarray, dirs: np.ndarray, max_t: float):
    """Entry/exit parameters of every column ray with the boxes in reach, K nearest."""
    b = world.boxes
    reach = max_t * float(np.max(np.linalg.norm(dirs, axis=1)))
    gap = np.maximum(np.maximum(b[:, 0] - origin[0], origin[0] - b[:, 2]), 0) ** 2 + \
        np.maximum(np.maximum(b[:, 1] - origin[1], origin[1] - b[:, 3]), 0) ** 2
    ids = np.nonzero(gap < reach**2)[0]
    b = b[ids]
    with np.errstate(divide="ignore", invalid="ignore"):
        dx = np.where(np.abs(dirs[:, :1]) < 1e-12, 1e-12, dirs[:, :1])
        dy = np.where(np.abs(dirs[:, 1:]) < 1e-12, 1e-12, dirs[:, 1:])
        ax, bx = (b[:, 0] - origin[0]) / dx, (b[:, 2] - origin[0]) / dx
        ay, by = (b[:, 1] - origin[1]) / dy, (b[:, 3] - origin[1]) / dy
    txn, tyn = np.minimum(ax, bx), np.minimum(ay, by)
    t_in = np.maximum(txn, tyn)
    t_out = np.minimum(np.maximum(ax, bx), np.maximum(ay, by))
    valid = (t_out > t_in) & (t_in > 1e-9) & (t_in < max_t)
    if np.any((t_in <= 1e-9) & (t_out > 0) & (t_out > t_in)):
        raise ValueError(f"sensor at {origin} is inside a box of the synthetic world")
    key = np.where(valid, t_in, np.inf)
    k = int(min(max(int(valid.sum(axis=1).max()), 1), _MAX_HITS, key.shape[1]))
    order = np.argpartition(key, k - 1, axis=1)[:, :k] if k < key.shape[1] else \
        np.tile(np.arange(key.shape[1]), (len(dirs), 1))
    rows = np.arange(len(dirs))[:, None]
    x_axis = txn[rows, order] > tyn[rows, order]
    return (key[rows, order], t_out[rows, order], ids[order], x_axis)


def cast(world: World, origin: np.ndarray, height: float, dirs: np.ndarray,
         slopes: np.ndarray, max_t: float, fx: float, fy: float) -> Cast:
    """Cast rays (rows: slopes (m,), columns: horizontal dirs (n, 2)) from a level sensor.

    fx, fy: rays per unit of tangent (1 / angular spacing) horizontally / vertically, for the
    texture footprint."""
    t_in, t_out, box, x_axis = _slabs(world, origin, dirs, max_t)
    z0 = world.boxes[box, 4].astype(np.float32)
    z1 = world.boxes[box, 5].astype(np.float32)
    s = slopes.astype(np.float32)[:, None, None]
    tin32, tout32 = t_in.astype(np.float32)[None], t_out.astype(np.float32)[None]
    zin = height - s * tin32
    wall = (zin >= z0) & (zin <= z1)
    with np.errstate(divide="ignore", invalid="ignore"):
        t_top = np.where((zin > z1) & (s > 0), (height - z1) / s, np.inf)
        t_bot = np.where((zin < z0) & (s < 0), (height - z0) / s, np.inf)
    t_cap = np.minimum(t_top, t_bot)
    t_cap = np.where(t_cap <= tout32, t_cap, np.inf)
    t_hit = np.where(wall, tin32, t_cap)
    k = np.argmin(t_hit, axis=2)
    m, n = len(slopes), len(dirs)
    cols = np.broadcast_to(np.arange(n)[None, :], (m, n))
    rows_s = np.broadcast_to(slopes[:, None], (m, n)).astype(np.float64)
    hit_wall = wall[np.arange(m)[:, None], cols, k]
    found = np.isfinite(t_hit[np.arange(m)[:, None], cols, k])
    bid = box[cols, k]
    zcap = np.where(rows_s > 0, world.boxes[bid, 5], world.boxes[bid, 4])
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(hit_wall, t_in[cols, k], (height - zcap) / rows_s)
        t = np.where(found, t, np.inf)
        t_ground = np.where(rows_s > 0, height / rows_s, np.inf)
    ground = t_ground < t
    t = np.where(ground, t_ground, t)
    surface = np.where(ground, GROUND, np.where(found, np.where(hit_wall, WALL, CAP), SKY))
    tt = np.where(np.isfinite(t), t, 0.0)
    xyz = np.stack([origin[0] + tt * dirs[None, :, 0], origin[1] + tt * dirs[None, :, 1],
                    height - rows_s * tt], axis=-1)
    bid = np.where(surface >= WALL, bid, -1)
    value = _shade(world, surface, bid, x_axis[cols, k], xyz, tt, dirs, rows_s, height, fx, fy)
    return Cast(t=np.where(surface == SKY, np.inf, t), surface=surface.astype(np.int8),
                box=bid, xyz=xyz, value=value)


def _shade(world, surface, bid, x_axis, xyz, t, dirs, slopes, height, fx, fy):
    m, n = surface.shape
    value = np.zeros((m, n), np.float32)
    dn = np.linalg.norm(dirs, axis=1)[None, :].repeat(m, 0)
    dx, dy = dirs[None, :, 0].repeat(m, 0), dirs[None, :, 1].repeat(m, 0)
    tex = world.textures
    w = surface == WALL
    if w.any():
        b, xa, p = bid[w], x_axis[w], xyz[w]
        bx = world.boxes[b]
        face = np.where(xa, np.where(dx[w] > 0, 3, 1), np.where(dy[w] > 0, 0, 2))
        u = np.choose(face, [p[:, 0] - bx[:, 0], p[:, 1] - bx[:, 1], bx[:, 2] - p[:, 0],
                             bx[:, 3] - p[:, 1]]) + world.face_u0[b, face]
        tid = world.face_tex[b, face]
        dens = tex.dens[tid]
        cos = np.where(xa, np.abs(dx[w]), np.abs(dy[w])) / dn[w]
        fv = t[w] / fy
        fh = t[w] * dn[w] / fx / np.maximum(cos, 0.125)
        lod = np.log2(np.maximum(np.sqrt(fv * fh) * dens, 1.0))
        value[w] = sample(tex, tid, u * dens, (p[:, 2] - bx[:, 4]) * dens, lod)
    g = surface == GROUND
    if g.any():
        gd = tex.dens[world.ground_tex]
        r = t[g] * dn[g]
        foot = np.sqrt((r / fx) * (r * r / (height * dn[g] * fy)))
        tid = np.full(int(g.sum()), world.ground_tex)
        value[g] = sample(tex, tid, (xyz[g][:, 0] - world.ground_origin[0]) * gd,
                          (xyz[g][:, 1] - world.ground_origin[1]) * gd,
                          np.log2(np.maximum(foot * gd, 1.0)))
    c = surface == CAP
    value[c] = world.cap_grey[bid[c]]
    s = surface == SKY
    if s.any():
        az = np.mod(np.arctan2(dy[s], dx[s]), 2 * np.pi) / (2 * np.pi) * world.sky.shape[1]
        el = np.arctan2(-slopes[s], dn[s]) / np.radians(32.0) * world.sky.shape[0]
        value[s] = _panorama(world.sky, az, el)
    return value


def _panorama(sky: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    h, w = sky.shape
    y = np.clip(y, 0, h - 1.001)
    x0, y0 = np.floor(x).astype(np.int64), np.floor(y).astype(np.int64)
    fx, fy = (x - x0).astype(np.float32), (y - y0).astype(np.float32)
    xa, xb = np.mod(x0, w), np.mod(x0 + 1, w)
    top = (1 - fx) * sky[y0, xa] + fx * sky[y0, xb]
    bot = (1 - fx) * sky[y0 + 1, xa] + fx * sky[y0 + 1, xb]
    return (1 - fy) * top + fy * bot


def render_camera(world: World, xy: np.ndarray, yaw: float, height: float, K: np.ndarray,
                  size: tuple[int, int], max_depth: float = 400.0) -> tuple[np.ndarray, np.ndarray]:
    """Grey float image (H, W) and depth Z (inf for sky) of a level pinhole camera at map
    position xy, heading yaw (rad, from the x axis), `height` above ground."""
    w, h = size
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    fwd = np.array([np.cos(yaw), np.sin(yaw)])
    right = np.array([np.sin(yaw), -np.cos(yaw)])
    xn = (np.arange(w) - cx) / fx
    dirs = fwd[None, :] + xn[:, None] * right[None, :]
    slopes = (np.arange(h) - cy) / fy
    c = cast(world, np.asarray(xy, np.float64), height, dirs, slopes, max_depth, fx, fy)
    return c.value, c.t


def render_lidar(world: World, xy: np.ndarray, yaw: float, height: float,
                 elevations_deg: np.ndarray, n_azimuth: int, max_range: float) -> np.ndarray:
    """One 360 deg scan: (N, 4) float32 x, y, z, intensity in the LiDAR frame (x forward,
    y left, z up), returns within max_range (3-D) only; intensity = surface grey / 255."""
    az = 2 * np.pi * np.arange(n_azimuth) / n_azimuth
    dirs = np.stack([np.cos(yaw + az), np.sin(yaw + az)], axis=1)
    slopes = -np.tan(np.radians(np.asarray(elevations_deg, np.float64)))
    step = 2 * np.pi / n_azimuth
    c = cast(world, np.asarray(xy, np.float64), height, dirs, slopes, max_range, 1.0 / step,
             1.0 / np.radians(0.42))
    r = c.t
    rng3 = r * np.sqrt(1.0 + slopes[:, None] ** 2)
    ok = np.isfinite(r) & (rng3 <= max_range)
    pts = np.stack([r * np.cos(az)[None, :], r * np.sin(az)[None, :], -slopes[:, None] * r,
                    c.value / 255.0], axis=-1)
    return pts[ok].astype(np.float32)
