"""Array-only state of the visual odometries, for checkpoints: `state_dict()` returns a flat
{name: np.ndarray} (what `np.savez` writes and `np.load(allow_pickle=False)` reads back) and
`load_state_dict(d)` puts an object back in exactly that state, so a resumed VO continues
bit for bit as the uninterrupted one would.

None is stored as an absent key; object identity that the VO relies on (the stereo VO's
"reported pose is the reference pose" test `_T_w_out is _T_w_ref`) is stored as a flag.
Configs, intrinsics and OpenCV detectors are not state: they come from the constructor.
"""

from __future__ import annotations

import numpy as np

State = dict[str, np.ndarray]


def put(d: State, name: str, value) -> None:
    """Store `value` (array, scalar, bool, tuple of ints) under `name`; None is left out."""
    if value is not None:
        d[name] = np.array(value, copy=True)


def get(d: State, name: str, dtype=None, scalar: bool = False):
    """The array stored under `name` (None when absent); a Python scalar when `scalar`."""
    if name not in d:
        return None
    a = np.array(d[name], dtype=dtype, copy=True)
    return a.item() if scalar else a


def require(d: State, names: tuple[str, ...], what: str) -> None:
    """ValueError naming the first missing entry (a foreign or older state)."""
    for name in names:
        if name not in d:
            raise ValueError(f"{what} state: entry {name!r} is missing")


# ----- stereo VO (odometry.stereo.StereoOdometry) --------------------------------------------
_STEREO_ARRAYS = ("_pts", "_ids", "_X", "_disp", "_disp_c", "_velocity", "_T_w_ref",
                  "_T_w_out", "_D", "_kf_ids", "_cov_since_kf")
_STEREO_SCALARS = ("_started", "_next_id", "_gap", "_since_kf")


def stereo_state(vo) -> State:
    """Tracking state, keyframe window and motion prior of a StereoOdometry."""
    d: State = {}
    for name in _STEREO_ARRAYS + _STEREO_SCALARS:
        put(d, name, getattr(vo, name))
    put(d, "_shape", vo._shape)
    put(d, "_pyr", vo._pyr)
    put(d, "_right", vo._right)
    put(d, "_kf_T_w", vo._kf_T_w)
    put(d, "out_is_ref", vo._T_w_out is vo._T_w_ref)
    for k, v in window_state(vo.window).items():
        d["window." + k] = v
    return d


def load_stereo_state(vo, d: State) -> None:
    """Put a StereoOdometry into the state `stereo_state` returned."""
    require(d, _STEREO_ARRAYS + _STEREO_SCALARS + ("out_is_ref",), "stereo VO")
    dtypes = {"_pts": np.float32, "_ids": np.int64, "_kf_ids": np.int64}
    for name in _STEREO_ARRAYS:
        setattr(vo, name, get(d, name, dtypes.get(name, np.float64)))
    vo._started = bool(get(d, "_started", scalar=True))
    for name in ("_next_id", "_gap", "_since_kf"):
        setattr(vo, name, int(get(d, name, scalar=True)))
    shape = get(d, "_shape")
    vo._shape = None if shape is None else tuple(int(s) for s in shape)
    vo._pyr, vo._right = get(d, "_pyr"), get(d, "_right")
    vo._kf_T_w = get(d, "_kf_T_w", np.float64)
    if bool(get(d, "out_is_ref", scalar=True)):
        vo._T_w_out = vo._T_w_ref
    load_window_state(vo.window, {k[7:]: v for k, v in d.items() if k.startswith("window.")})


# ----- keyframe window (odometry.keyframes.KeyframeWindow) -----------------------------------
def window_state(window) -> State:
    """Keyframes (index, pose, ids, observations), stored points and the rig offset."""
    kfs = window.keyframes
    return {
        "kf_index": np.array([kf.index for kf in kfs], np.int64),
        "kf_T_w_c": np.array([kf.T_w_c for kf in kfs], np.float64).reshape(-1, 4, 4),
        "kf_sizes": np.array([len(kf.ids) for kf in kfs], np.int64),
        "kf_ids": (np.concatenate([kf.ids for kf in kfs]).astype(np.int64) if kfs
                   else np.zeros(0, np.int64)),
        "kf_obs": (np.concatenate([kf.obs for kf in kfs]).astype(np.float64) if kfs
                   else np.zeros((0, 3))),
        "pid": np.array(window._pid, np.int64), "pX": np.array(window._pX, np.float64),
        "c": np.array(window.c, np.float64),
        "n_offset_windows": np.array(window.n_offset_windows, np.int64),
    }


def load_window_state(window, d: State) -> None:
    """Put a KeyframeWindow into the state `window_state` returned."""
    from odometry.keyframes import Keyframe

    require(d, ("kf_index", "kf_T_w_c", "kf_sizes", "kf_ids", "kf_obs", "pid", "pX", "c",
                "n_offset_windows"), "keyframe window")
    ends = np.cumsum(d["kf_sizes"])
    ids, obs = np.asarray(d["kf_ids"], np.int64), np.asarray(d["kf_obs"], np.float64)
    window.keyframes = [
        Keyframe(int(i), np.array(T, np.float64), ids[e - n:e].copy(), obs[e - n:e].copy())
        for i, T, e, n in zip(d["kf_index"], d["kf_T_w_c"], ends, d["kf_sizes"], strict=True)]
    window._pid = np.array(d["pid"], np.int64)
    window._pX = np.array(d["pX"], np.float64).reshape(-1, 3)
    window.c = np.array(d["c"], np.float64)
    window.n_offset_windows = int(d["n_offset_windows"])


# ----- mono VO (odometry.mono.MonoOdometry) --------------------------------------------------
_MONO_ARRAYS = ("_pts", "_depth", "_velocity", "_T_ref_last")
_MONO_SCALARS = ("_scale", "_gap_scale", "_gap", "_started", "_scaled", "_warned_unit")


def mono_state(vo) -> State:
    """Tracking state and motion prior of a MonoOdometry."""
    d: State = {}
    for name in _MONO_ARRAYS + _MONO_SCALARS:
        put(d, name, getattr(vo, name))
    put(d, "_shape", vo._shape)
    put(d, "_prev", vo._prev)
    return d


def load_mono_state(vo, d: State) -> None:
    """Put a MonoOdometry into the state `mono_state` returned."""
    require(d, _MONO_ARRAYS + _MONO_SCALARS, "mono VO")
    vo._pts = get(d, "_pts", np.float32)
    vo._depth = get(d, "_depth", np.float64)
    vo._velocity = get(d, "_velocity", np.float64)
    vo._T_ref_last = get(d, "_T_ref_last", np.float64)
    vo._scale = float(get(d, "_scale", scalar=True))
    vo._gap_scale = float(get(d, "_gap_scale", scalar=True))
    vo._gap = int(get(d, "_gap", scalar=True))
    vo._started = bool(get(d, "_started", scalar=True))
    vo._scaled = bool(get(d, "_scaled", scalar=True))
    vo._warned_unit = bool(get(d, "_warned_unit", scalar=True))
    shape = get(d, "_shape")
    vo._shape = None if shape is None else tuple(int(s) for s in shape)
    vo._prev = get(d, "_prev")
