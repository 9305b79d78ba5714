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


def save_fields(vo, arrays: tuple[str, ...], scalars: tuple[str, ...]) -> State:
    """The named attributes of `vo` (arrays, then scalars) plus its `_shape`."""
    d: State = {}
    for name in arrays + scalars:
        put(d, name, getattr(vo, name))
    put(d, "_shape", vo._shape)
    return d


def load_fields(vo, d: State, arrays: dict[str, type | None], scalars: dict[str, type],
                what: str) -> None:
    """Set the named attributes of `vo` from `d`: arrays with their dtype (None: as stored),
    scalars converted by their type (bool / int / float), and `_shape` as a tuple."""
    require(d, tuple(arrays) + tuple(scalars), what)
    for name, dtype in arrays.items():
        setattr(vo, name, get(d, name, dtype))
    for name, kind in scalars.items():
        setattr(vo, name, kind(get(d, name, scalar=True)))
    shape = get(d, "_shape")
    vo._shape = None if shape is None else tuple(int(s) for s in shape)


# ----- stereo VO (odometry.stereo.StereoOdometry) --------------------------------------------
_STEREO_ARRAYS: dict[str, type | None] = {
    "_pts": np.float32, "_ids": np.int64, "_X": np.float64, "_disp": np.float64,
    "_disp_c": np.float64, "_velocity": np.float64, "_T_w_ref": np.float64,
    "_T_w_out": np.float64, "_D": np.float64, "_kf_ids": np.int64,
    "_cov_since_kf": np.float64}
_STEREO_OPTIONAL: dict[str, type | None] = {  # may be absent (None)
    "_pyr": None, "_right": None, "_kf_T_w": np.float64}
_STEREO_SCALARS = {"_started": bool, "_next_id": int, "_gap": int, "_since_kf": int}
_SPARE = ("spare.left", "spare.right", "spare.index", "spare.T_w")


def stereo_state(vo) -> State:
    """Tracking state, keyframe window and motion prior of a StereoOdometry."""
    d = save_fields(vo, tuple(_STEREO_ARRAYS) + tuple(_STEREO_OPTIONAL),
                    tuple(_STEREO_SCALARS))
    put(d, "out_is_ref", vo._T_w_out is vo._T_w_ref)
    if vo._spare is not None:  # the last frame that failed PnP on valid images
        for name, value in zip(_SPARE, vo._spare, strict=True):
            put(d, name, value)
    for k, v in window_state(vo.window).items():
        d["window." + k] = v
    return d


def load_stereo_state(vo, d: State) -> None:
    """Put a StereoOdometry into the state `stereo_state` returned."""
    require(d, ("out_is_ref",), "stereo VO")
    load_fields(vo, d, _STEREO_ARRAYS, _STEREO_SCALARS, "stereo VO")
    for name, dtype in _STEREO_OPTIONAL.items():
        setattr(vo, name, get(d, name, dtype))
    if bool(get(d, "out_is_ref", scalar=True)):
        vo._T_w_out = vo._T_w_ref
    vo._spare = None  # absent in checkpoints written before the re-initialisation on it
    if _SPARE[0] in d:
        require(d, _SPARE, "stereo VO")
        vo._spare = (get(d, _SPARE[0], np.uint8), get(d, _SPARE[1], np.uint8),
                     int(get(d, _SPARE[2], scalar=True)), get(d, _SPARE[3], np.float64))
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
        "probe_sum": np.array(window.probe_sum, np.float64),
        "probe_sum_roll": np.array(window.probe_sum_roll, np.float64),
        "probe_windows": np.array(window.probe_windows, np.int64),
        "offset_decision": np.array(window.offset_decision, np.int64),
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
    c = np.array(d["c"], np.float64).reshape(-1)
    if len(c) not in (2, 3) or (len(c) == 3 and not window.config.estimate_rig_roll):
        raise ValueError(f"keyframe window: the checkpoint's rig offset has {len(c)} terms; this "
                         f"VO takes 2{' or 3' if window.config.estimate_rig_roll else ''} "
                         f"(local_ba.estimate_rig_roll)")
    window.c = c
    window.n_offset_windows = int(d["n_offset_windows"])
    if "offset_decision" in d:  # absent in checkpoints written before the auto offset
        window.probe_sum = np.array(d["probe_sum"], np.float64)
        window.probe_windows = int(d["probe_windows"])
        window.offset_decision = int(d["offset_decision"])
    if "probe_sum_roll" in d:  # absent in checkpoints written before the roll term
        window.probe_sum_roll = np.array(d["probe_sum_roll"], np.float64)


# ----- mono VO (odometry.mono.MonoOdometry) --------------------------------------------------
_MONO_ARRAYS: dict[str, type | None] = {
    "_pts": np.float32, "_depth": np.float64, "_velocity": np.float64,
    "_T_ref_last": np.float64}
_MONO_SCALARS = {"_scale": float, "_gap_scale": float, "_gap": int, "_started": bool,
                 "_scaled": bool, "_warned_unit": bool}


def mono_state(vo) -> State:
    """Tracking state and motion prior of a MonoOdometry."""
    d = save_fields(vo, tuple(_MONO_ARRAYS), tuple(_MONO_SCALARS))
    put(d, "_prev", vo._prev)
    if vo._spare is not None:  # the previous frame, which failed tracking
        put(d, "spare.image", vo._spare[0])
        put(d, "spare.index", vo._spare[1])
    return d


def load_mono_state(vo, d: State) -> None:
    """Put a MonoOdometry into the state `mono_state` returned."""
    load_fields(vo, d, _MONO_ARRAYS, _MONO_SCALARS, "mono VO")
    vo._prev = get(d, "_prev")
    vo._spare = None  # absent in checkpoints written before the re-initialisation on it
    if "spare.image" in d:
        require(d, ("spare.index",), "mono VO")
        vo._spare = (get(d, "spare.image", np.uint8), int(get(d, "spare.index", scalar=True)))
