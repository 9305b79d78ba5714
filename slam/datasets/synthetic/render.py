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
    if tex.wrap_u[tid[0]]:  # one call samples either wrapping (walls) or clamped (ground)
        xa, xb = np.mod(x0, w), np.mod(x0 + 1, w)
    else:
        xa, xb = np.clip(x0, 0, w - 1), np.clip(x0 + 1, 0, w - 1)
    ya, yb = np.clip(y0, 0, h - 1) * w, np.clip(y0 + 1, 0, h - 1) * w
    base = tex.off[tid, lv]
    ra, rb = base + ya, base + yb
    f = tex.flat
    top = f[ra + xa] * (1 - fx) + f[ra + xb] * fx
    bot = f[rb + xa] * (1 - fx) + f[rb + xb] * fx
    return top * (1 - fy) + bot * fy


def _in_view(b: np.ndarray, origin: np.ndarray, dirs: np.ndarray) -> np.ndarray:
    """Boxes that can meet a ray whose direction lies between dirs[0] and dirs[-1] (a camera's
    horizontal field of view, < 180 deg); a LiDAR (many directions all round) keeps all."""
    if len(dirs) < 2:
        return np.ones(len(b), bool)
    a0, a1 = np.arctan2(dirs[[0, -1], 1], dirs[[0, -1], 0])
    span = np.angle(np.exp(1j * (a1 - a0)))
    if abs(span) > np.radians(150):
        return np.ones(len(b), bool)
    mid = a0 + span / 2
    cx = b[:, [0, 2, 2, 0]] - origin[0]
    cy = b[:, [1, 1, 3, 3]] - origin[1]
    fwd = cx * np.cos(mid) + cy * np.sin(mid)
    side = -cx * np.sin(mid) + cy * np.cos(mid)
    ang = np.arctan2(side, fwd)
    half = abs(span) / 2 + 1e-3
    front = (fwd > 0).all(axis=1)
    outside = (ang.min(axis=1) > half) | (ang.max(axis=1) < -half)
    behind = (fwd <= 0).all(axis=1)
    return ~behind & ~(front & outside)


def _slabs(world: World, origin: np.ndarray, height: float, dirs: np.ndarray, max_t: float,
           view_cone: bool):
    """Entry/exit parameters of every column ray with the boxes in reach, nearest first,
    boxes hidden behind nearer ones dropped."""
    b = world.boxes
    reach = max_t * float(np.max(np.linalg.norm(dirs, axis=1)))
    gap = np.maximum(np.maximum(b[:, 0] - origin[0], origin[0] - b[:, 2]), 0) ** 2 + \
        np.maximum(np.maximum(b[:, 1] - origin[1], origin[1] - b[:, 3]), 0) ** 2
    near = gap < reach**2
    ids = np.nonzero(near & _in_view(b, origin, dirs) if view_cone else near)[0]
    b = (b[ids, :4] - np.array([origin[0], origin[1], origin[0], origin[1]])).astype(np.float32)
    d32 = dirs.astype(np.float32)
    with np.errstate(divide="ignore", invalid="ignore"):
        dx = np.where(np.abs(d32[:, :1]) < 1e-9, np.float32(1e-9), d32[:, :1])
        dy = np.where(np.abs(d32[:, 1:]) < 1e-9, np.float32(1e-9), d32[:, 1:])
        ax, bx = b[:, 0] / dx, b[:, 2] / dx
        ay, by = b[:, 1] / dy, b[:, 3] / dy
    txn, tyn = np.minimum(ax, bx), np.minimum(ay, by)
    t_in = np.maximum(txn, tyn)
    t_out = np.minimum(np.maximum(ax, bx), np.maximum(ay, by))
    valid = (t_out > t_in) & (t_in > 1e-6) & (t_in < max_t)
    if np.any((t_in <= 1e-6) & (t_out > 0) & (t_out > t_in)):
        raise ValueError(f"sensor at {origin} is inside a box of the synthetic world")
    key = np.where(valid, t_in, np.inf)
    k = int(min(max(int(valid.sum(axis=1).max()), 1), _MAX_HITS, key.shape[1]))
    order = np.argpartition(key, k - 1, axis=1)[:, :k] if k < key.shape[1] else \
        np.tile(np.arange(key.shape[1]), (len(dirs), 1))
    rows = np.arange(len(dirs))[:, None]
    order = np.take_along_axis(order, np.argsort(key[rows, order], axis=1), axis=1)
    t0, t1, bid = key[rows, order], t_out[rows, order], ids[order]
    x_axis = txn[rows, order] > tyn[rows, order]
    # occlusion culling: a box standing on the ground hides every ray of the column at or
    # below its top edge; a later box whose whole extent lies below that line is dropped
    z0, z1 = world.boxes[bid, 4], world.boxes[bid, 5]
    with np.errstate(divide="ignore", invalid="ignore"):
        occ = np.where((z0 <= 0.0) & np.isfinite(t0), (height - z1) / t0, np.inf)
        top = np.where(z1 >= height, (height - z1) / t0, (height - z1) / t1)
    cover = np.minimum.accumulate(occ, axis=1)
    cover = np.concatenate([np.full((len(dirs), 1), np.inf), cover[:, :-1]], axis=1)
    t0 = np.where(top >= cover, np.inf, t0)
    keep = np.argsort(~np.isfinite(t0), axis=1, kind="stable")
    k = max(int(np.isfinite(t0).sum(axis=1).max()), 1)
    keep = keep[:, :k]
    t0, t1, bid, x_axis = (np.take_along_axis(a, keep, axis=1) for a in (t0, t1, bid, x_axis))
    return _exact(world, origin, dirs, t0, bid, x_axis), t1.astype(np.float64), bid, x_axis


def _exact(world, origin, dirs, t0, bid, x_axis):
    """Entry parameters recomputed in float64 from the entry face (exact hit points)."""
    bx = world.boxes[bid]
    with np.errstate(divide="ignore", invalid="ignore"):
        tx = np.where(dirs[:, :1] > 0, bx[..., 0] - origin[0], bx[..., 2] - origin[0]) / dirs[:, :1]
        ty = np.where(dirs[:, 1:] > 0, bx[..., 1] - origin[1], bx[..., 3] - origin[1]) / dirs[:, 1:]
    return np.where(np.isfinite(t0), np.where(x_axis, tx, ty), np.inf)


def cast(world: World, origin: np.ndarray, height: float, dirs: np.ndarray,
         slopes: np.ndarray, max_t: float, fx: float, fy: float,
         single_level: bool = False, view_cone: bool = False) -> Cast:
    """Cast rays (rows: slopes (m,), columns: horizontal dirs (n, 2)) from a level sensor.

    fx, fy: rays per unit of tangent (1 / angular spacing) horizontally / vertically, for the
    texture footprint; single_level: one mip level (cheap, for LiDAR intensity); view_cone:
    the directions span a camera's field of view (< 150 deg), boxes outside it are skipped."""
    with np.errstate(divide="ignore", invalid="ignore"):
        return _cast(world, origin, height, dirs, slopes, max_t, fx, fy, single_level, view_cone)


def _cast(world, origin, height, dirs, slopes, max_t, fx, fy, single_level, view_cone) -> Cast:
    t_in, t_out, box, x_axis = _slabs(world, origin, height, dirs, max_t, view_cone)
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
    value = _shade(world, surface, bid, x_axis[cols, k], xyz, tt, dirs, rows_s, height, fx, fy,
                   single_level)
    return Cast(t=np.where(surface == SKY, np.inf, t), surface=surface.astype(np.int8),
                box=bid, xyz=xyz, value=value)


def _shade(world, surface, bid, x_axis, xyz, t, dirs, slopes, height, fx, fy, single_level):
    """Grey value of every ray's surface point (texture, cap grey or sky panorama)."""
    value = np.zeros(surface.shape, np.float32)
    flat_s = surface.ravel()
    col = np.broadcast_to(np.arange(surface.shape[1])[None, :], surface.shape).ravel()
    dn_all = np.linalg.norm(dirs, axis=1)
    tex = world.textures
    lookup = _bilinear_at(1) if single_level else sample
    out = value.ravel()
    i = np.flatnonzero(flat_s == WALL)
    if i.size:
        b, xa, p, c = bid.ravel()[i], x_axis.ravel()[i], xyz.reshape(-1, 3)[i], col[i]
        dx, dy, dn = dirs[c, 0], dirs[c, 1], dn_all[c]
        bx = world.boxes[b]
        face = np.where(xa, np.where(dx > 0, 3, 1), np.where(dy > 0, 0, 2))
        u = np.choose(face, [p[:, 0] - bx[:, 0], p[:, 1] - bx[:, 1], bx[:, 2] - p[:, 0],
                             bx[:, 3] - p[:, 1]]) + world.face_u0[b, face]
        tid = world.face_tex[b, face]
        dens = tex.dens[tid]
        cos = np.where(xa, np.abs(dx), np.abs(dy)) / dn
        tw = t.ravel()[i]
        fh = tw * dn / fx / np.maximum(cos, 0.125)
        lod = np.log2(np.maximum(np.sqrt(tw / fy * fh) * dens, 1.0))
        out[i] = lookup(tex, tid, u * dens, (p[:, 2] - bx[:, 4]) * dens, lod)
    i = np.flatnonzero(flat_s == GROUND)
    if i.size:
        gd = tex.dens[world.ground_tex]
        p, dn = xyz.reshape(-1, 3)[i], dn_all[col[i]]
        r = t.ravel()[i] * dn
        foot = np.sqrt((r / fx) * (r * r / (height * dn * fy)))
        tid = np.full(i.size, world.ground_tex)
        out[i] = lookup(tex, tid, (p[:, 0] - world.ground_origin[0]) * gd,
                        (p[:, 1] - world.ground_origin[1]) * gd,
                        np.log2(np.maximum(foot * gd, 1.0)))
    i = np.flatnonzero(flat_s == CAP)
    out[i] = world.cap_grey[bid.ravel()[i]]
    i = np.flatnonzero(flat_s == SKY)
    if i.size:
        c = col[i]
        sl = np.broadcast_to(slopes, surface.shape).ravel()[i]
        az = np.mod(np.arctan2(dirs[c, 1], dirs[c, 0]), 2 * np.pi) / (2 * np.pi)
        el = np.arctan2(-sl, dn_all[c]) / np.radians(32.0) * world.sky.shape[0]
        out[i] = _panorama(world.sky, az * world.sky.shape[1], el)
    return value


def _bilinear_at(level: int):
    """A cheap lookup at one fixed mip level (LiDAR intensities)."""
    def lookup(tex, tid, u, v, lod):
        return _bilinear(tex, tid, u, v, np.full(tid.shape, level, np.int64))
    return lookup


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
    c = cast(world, np.asarray(xy, np.float64), height, dirs, slopes, max_depth, fx, fy,
             view_cone=True)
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
             1.0 / np.radians(0.42), single_level=True)
    ok = np.isfinite(c.t)
    r = np.where(ok, c.t, 0.0)
    ok &= r * np.sqrt(1.0 + slopes[:, None] ** 2) <= max_range
    pts = np.stack([r * np.cos(az)[None, :], r * np.sin(az)[None, :], -slopes[:, None] * r,
                    c.value / 255.0], axis=-1)
    return pts[ok].astype(np.float32)
