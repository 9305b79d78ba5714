"""The revisiting route of the synthetic town and the vehicle's 10 Hz drive along it.

Route policy, a function of (seed, n_frames, revisit_after_s):
1. Circuit: a rectangle of streets, driven counter-clockwise from the middle of its bottom
   street, sized (aspect ratio drawn from the seed) so that one lap takes at least
   `revisit_after_s` seconds. Its frames are the first visits.
2. Same-direction revisit: the vehicle drives on around the rectangle for `same_fraction` of
   the frames left after the circuit: every frame here closes a loop with a frame one lap
   (> revisit_after_s) earlier.
3. U-turn and opposite direction: it turns round (180 deg, radius = lane offset) and drives the
   revisited streets back in the opposite lane for the rest of the frames (`same_fraction` is
   taken of the frames left after the circuit less ~4 s for the U-turn; 1.0: no U-turn): same places, opposite
   viewing direction, no ground-truth loop (a false-positive test).
A sequence shorter than one lap has no revisit. The lane path is the street centre line offset
to the right lane, corners rounded with circular arcs (curvature-limited), speed limited by a
lateral-acceleration bound and smoothed with acceleration/deceleration limits, so the camera
sees car-like motion: ~9 m/s on straights, slower in turns; the camera yaw follows the path.

`shift_revisit` moves the same-direction revisit sideways (a lane change after the lap, and
back before the U-turn), so that the revisits are seen from another lane, as real ones are.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

PHASE_CIRCUIT, PHASE_SAME, PHASE_UTURN, PHASE_OPPOSITE = 0, 1, 2, 3
_DS = 0.1  # dense sampling step along the path (m)
_UTURN_S = 4.0  # about the time a U-turn takes (braking, half circle, speeding up)


@dataclass(frozen=True)
class DriveParams:
    """Vehicle motion limits and lane geometry."""

    speed_mps: float = 9.0
    lateral_accel: float = 2.5
    accel: float = 1.5
    decel: float = 2.5
    turn_radius_m: float = 8.0
    lane_offset_m: float = 2.5
    fps: float = 10.0


@dataclass(frozen=True)
class Rectangle:
    """The circuit: street centre lines x0 < x1, y0 < y1."""

    x0: float
    y0: float
    x1: float
    y1: float

    @property
    def perimeter(self) -> float:
        return 2.0 * ((self.x1 - self.x0) + (self.y1 - self.y0))


@dataclass
class Drive:
    """Per-frame planar vehicle (left camera) states: xy (N,2), yaw (N,) rad, speed (N,) m/s,
    phase (N,) one of PHASE_*, and the frame count of the first lap (`circuit_frames`)."""

    xy: np.ndarray
    yaw: np.ndarray
    speed: np.ndarray
    phase: np.ndarray
    circuit_frames: int
    rectangle: Rectangle


def _loop_centreline(rect: Rectangle, laps: int) -> np.ndarray:
    """Counter-clockwise centre-line polyline starting mid-bottom, `laps` times round."""
    xm = 0.5 * (rect.x0 + rect.x1)
    corners = [(rect.x1, rect.y0), (rect.x1, rect.y1), (rect.x0, rect.y1), (rect.x0, rect.y0)]
    pts = [(xm, rect.y0)]
    for _ in range(laps):
        pts += corners + [(xm, rect.y0)]
    return np.array(pts, dtype=np.float64)


def _cut_polyline(pts: np.ndarray, s_cut: float) -> np.ndarray:
    """The polyline up to arc length s_cut (an end point is interpolated)."""
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    k = int(np.searchsorted(cum, s_cut, side="right"))
    if k >= len(pts):
        return pts.copy()
    a = (s_cut - cum[k - 1]) / seg[k - 1]
    end = pts[k - 1] + a * (pts[k] - pts[k - 1])
    return np.vstack([pts[:k], end])


def _dedupe(pts: np.ndarray) -> np.ndarray:
    """Drop repeated and collinear interior points (same direction)."""
    keep = [pts[0]]
    for p in pts[1:]:
        if np.linalg.norm(p - keep[-1]) > 1e-9:
            keep.append(p)
    out = [keep[0]]
    for i in range(1, len(keep) - 1):
        d0, d1 = keep[i] - out[-1], keep[i + 1] - keep[i]
        cross = d0[0] * d1[1] - d0[1] * d1[0]
        if abs(cross) > 1e-9 * np.linalg.norm(d0) * np.linalg.norm(d1) or np.dot(d0, d1) < 0:
            out.append(keep[i])
    out.append(keep[-1])
    return np.array(out)


def offset_right(pts: np.ndarray, offset: float) -> np.ndarray:
    """Offset a polyline to its right; a reversal (U-turn) gets a lateral connector."""
    pts = _dedupe(pts)
    d = np.diff(pts, axis=0)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    n = np.stack([d[:, 1], -d[:, 0]], axis=1)
    out = [pts[0] + offset * n[0]]
    for i in range(1, len(pts) - 1):
        a0, a1 = pts[i] + offset * n[i - 1], pts[i] + offset * n[i]
        cross = d[i - 1, 0] * d[i, 1] - d[i - 1, 1] * d[i, 0]
        if abs(cross) < 1e-9:  # reversal
            out += [a0, a1]
            continue
        # intersection of lines a0 + t d[i-1] and a1 + u d[i]
        A = np.array([d[i - 1], -d[i]]).T
        t = np.linalg.solve(A, a1 - a0)[0]
        out.append(a0 + t * d[i - 1])
    out.append(pts[-1] + offset * n[-1])
    return np.array(out)


def round_corners(pts: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Densely sample a polyline with corners replaced by tangent circular arcs.

    Returns xy (M,2), heading (M,) unwrapped, curvature (M,) (1/r on arcs, 0 on lines)."""
    seg = np.diff(pts, axis=0)
    length = np.linalg.norm(seg, axis=1)
    head = np.arctan2(seg[:, 1], seg[:, 0])
    turns = np.angle(np.exp(1j * (head[1:] - head[:-1])))  # signed turn at interior vertices
    tang = np.zeros(len(pts))
    radii = np.zeros(len(pts))
    for i, phi in enumerate(turns, start=1):
        t = np.tan(abs(phi) / 2.0)
        r = min(radius, 0.5 * min(length[i - 1], length[i]) / max(t, 1e-12))
        radii[i], tang[i] = r, r * t
    xy, hd, kappa = [], [], []
    for i in range(len(seg)):
        start = pts[i] + tang[i] * seg[i] / length[i]
        stop = pts[i + 1] - tang[i + 1] * seg[i] / length[i]
        m = max(int(np.ceil(np.linalg.norm(stop - start) / _DS)), 1)
        f = np.arange(m)[:, None] / m
        xy.append(start + f * (stop - start))
        hd.append(np.full(m, head[i]))
        kappa.append(np.zeros(m))
        if i + 1 < len(pts) - 1:  # arc at vertex i+1
            phi, r = turns[i], radii[i + 1]
            side = np.sign(phi)
            centre = stop + side * r * np.array([-np.sin(head[i]), np.cos(head[i])])
            m = max(int(np.ceil(abs(phi) * r / _DS)), 1)
            a = head[i] + phi * np.arange(m) / m
            xy.append(centre + side * r * np.stack([np.sin(a), -np.cos(a)], axis=1))
            hd.append(a)
            kappa.append(np.full(m, 1.0 / r))
    xy.append(pts[-1][None])
    hd.append(np.array([head[-1]]))
    kappa.append(np.zeros(1))
    return np.vstack(xy), np.unwrap(np.concatenate(hd)), np.concatenate(kappa)


def speed_profile(kappa: np.ndarray, ds: np.ndarray, p: DriveParams) -> np.ndarray:
    """Speed per dense sample: lateral-acceleration limit, then accel/decel limits."""
    v = np.minimum(p.speed_mps, np.sqrt(p.lateral_accel / np.maximum(kappa, 1e-9)))
    for i in range(len(v) - 2, -1, -1):  # braking ahead of turns
        v[i] = min(v[i], np.sqrt(v[i + 1] ** 2 + 2 * p.decel * ds[i]))
    for i in range(1, len(v)):
        v[i] = min(v[i], np.sqrt(v[i - 1] ** 2 + 2 * p.accel * ds[i - 1]))
    return v


def _sample(xy, head, kappa, p: DriveParams, n_frames: int):
    ds = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(ds)])
    v = speed_profile(kappa, ds, p)
    t = np.concatenate([[0.0], np.cumsum(2.0 * ds / (v[1:] + v[:-1]))])
    tf = np.arange(n_frames) / p.fps
    if tf[-1] > t[-1]:
        raise ValueError(f"route too short for {n_frames} frames ({t[-1]:.1f} s)")
    sf = np.interp(tf, t, s)
    fx, fy = np.interp(sf, s, xy[:, 0]), np.interp(sf, s, xy[:, 1])
    return np.stack([fx, fy], 1), np.interp(sf, s, head), np.interp(sf, s, v), sf, s, t


def circuit_rectangle(rng: np.random.Generator, revisit_after_s: float, p: DriveParams,
                      min_side_m: float = 32.0) -> Rectangle:
    """The smallest rectangle (random aspect) whose lap takes >= revisit_after_s seconds."""
    aspect = rng.uniform(1.2, 1.8)
    perim = p.speed_mps * revisit_after_s
    best = None
    for _ in range(8):
        h = max(perim / (2 * (1 + aspect)), min_side_m)
        rect = Rectangle(0.0, 0.0, aspect * h, h)
        xy, _, ka = round_corners(offset_right(_loop_centreline(rect, 1), p.lane_offset_m),
                                   p.turn_radius_m)
        ds = np.linalg.norm(np.diff(xy, axis=0), axis=1)
        v = speed_profile(ka, ds, p)
        lap = float(np.sum(2.0 * ds / (v[1:] + v[:-1])))
        if lap >= revisit_after_s:
            best = rect
            if lap < 1.03 * revisit_after_s or h == min_side_m:
                break
        perim *= 1.01 * revisit_after_s / lap
    return best if best is not None else rect


def plan_drive(rng: np.random.Generator, n_frames: int, revisit_after_s: float,
               same_fraction: float = 0.6, p: DriveParams | None = None) -> Drive:
    """Plan the route and sample the vehicle state at every frame (see module policy)."""
    p = p or DriveParams()
    rect = circuit_rectangle(rng, revisit_after_s, p)
    laps = int(np.ceil(n_frames / p.fps * p.speed_mps / rect.perimeter)) + 2
    centre = _loop_centreline(rect, laps)
    xy, hd, ka = round_corners(offset_right(centre, p.lane_offset_m), p.turn_radius_m)
    lap_len = _lap_length(xy, rect, p)
    _, _, _, sf, s, t = _sample(xy, hd, ka, p, n_frames)
    circuit = int(np.searchsorted(sf, lap_len))
    phase = np.where(np.arange(n_frames) < circuit, PHASE_CIRCUIT, PHASE_SAME)
    n_same = round(same_fraction * max(n_frames - circuit - _UTURN_S * p.fps, 0))
    if circuit < n_frames and circuit + n_same < n_frames and same_fraction < 1.0:
        s_turn = _clear_of_corners(centre, float(np.interp((circuit + n_same) / p.fps, t, s)),
                                   p.turn_radius_m + 2 * p.lane_offset_m + 2.0, lap_len + 5.0)
        fwd = _cut_polyline(centre, s_turn + p.lane_offset_m)  # lane ~ centre arc length
        path = np.vstack([fwd, fwd[::-1][1:]])
        xy, hd, ka = round_corners(offset_right(path, p.lane_offset_m), p.turn_radius_m)
        xyf, yaw, speed, sf, s, _ = _sample(xy, hd, ka, p, n_frames)
        mid = int(np.argmin(np.linalg.norm(xy - fwd[-1], axis=1)))  # U-turn apex
        straight = np.nonzero(ka == 0.0)[0]
        s_a = s[straight[straight < mid][-1]]
        s_b = s[straight[straight > mid][0]]
        phase[sf > s_a] = PHASE_UTURN
        phase[sf >= s_b] = PHASE_OPPOSITE
    else:
        xyf, yaw, speed, *_ = _sample(xy, hd, ka, p, n_frames)
    return Drive(xy=xyf, yaw=yaw, speed=speed, phase=phase.astype(np.int8),
                 circuit_frames=min(circuit, n_frames), rectangle=rect)


def _clear_of_corners(centre: np.ndarray, s_turn: float, clearance: float,
                      s_min: float) -> float:
    """Move a U-turn point to the nearest place (after s_min) that is `clearance` m away from
    every corner of the centre line (a U-turn inside a corner would need a tiny radius)."""
    seg = np.diff(centre, axis=0)
    cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(seg, axis=1))])
    cross = seg[:-1, 0] * seg[1:, 1] - seg[:-1, 1] * seg[1:, 0]
    corners = cum[1:-1][np.abs(cross) > 1e-9]
    cand = np.concatenate([[s_turn], corners - clearance, corners + clearance])
    ok = (cand > s_min) & (np.abs(cand[:, None] - corners[None]).min(axis=1) >= clearance - 1e-6)
    cand = cand[ok]
    return float(cand[np.argmin(np.abs(cand - s_turn))]) if cand.size else s_turn


def _lap_length(xy: np.ndarray, rect: Rectangle, p: DriveParams) -> float:
    """Arc length at which the lane path first returns to its start (one lap)."""
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
    d = np.linalg.norm(xy - xy[0], axis=1)
    later = (s > 0.5 * rect.perimeter) & (s < 1.5 * rect.perimeter + 20.0)
    return float(s[later][np.argmin(d[later])])


def shift_revisit(drive: Drive, shift_m: float, fps: float, ramp_frames: int = 40) -> Drive:
    """The drive with its same-direction revisit (PHASE_SAME) moved `shift_m` to the left
    (negative: right). The shift ramps in over the phase's first `ramp_frames` frames and out
    over its last ones before a U-turn (smoothstep: a lane change of ramp_frames / fps s);
    the heading turns with the lateral velocity, so the camera still looks along the path."""
    same = np.nonzero(drive.phase == PHASE_SAME)[0]
    if shift_m == 0.0 or same.size == 0:
        return drive
    n = len(drive.phase)
    i = np.arange(n, dtype=np.float64)
    ramp = min(ramp_frames, max(same.size // 2, 1))
    up = np.clip((i - same[0]) / ramp, 0.0, 1.0)
    back = same[-1] + 1 < n  # a U-turn follows: change back first
    down = np.clip((same[-1] + 1 - i) / ramp, 0.0, 1.0) if back else np.ones(n)
    u = np.minimum(up, down)
    lateral = shift_m * u * u * (3.0 - 2.0 * u)
    outside = (i < same[0]) | (i > same[-1])
    lateral[outside] = 0.0
    rate = np.gradient(lateral) * fps  # m/s sideways
    rate[outside] = 0.0
    left = np.stack([-np.sin(drive.yaw), np.cos(drive.yaw)], axis=1)
    yaw = drive.yaw + np.arctan2(rate, np.maximum(drive.speed, 0.1))
    return replace(drive, xy=drive.xy + lateral[:, None] * left, yaw=yaw)
