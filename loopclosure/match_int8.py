"""The ratio test's two nearest neighbours from an int8 product, exactly as the float32 one.

Most of a match's time is the 1000 x 1000 x 40 similarity product. ONNX Runtime's
`MatMulInteger` (uint8 x int8 -> int32, exact) computes it several times faster than the
float32 product (`match_product.py`) on CPUs with AVX-512 VNNI
(benchmarks/match_kernels.py). Rounding the descriptors to int8 moves every similarity by at
most a bound known per row, so a row's ratio test is decided from the int8 product wherever
no similarity within that bound could change it; the few rows left undecided are matched
again in float32. The pairs therefore equal `verification.ratio_match`'s (same rows, same
columns, same order); tests/test_match_int8.py asserts it on real and adversarial data.

The bound, for query row q (scaled by 127 / max|q| and rounded: q8 / a) and stored row m
(scaled by 127 and rounded: m8 / 127), with s = q.m and p = (q8 / a).(m8 / 127):

    |s - p| <= |q - q8 / a| max_j |m_j| + |q8 / a| max_j |m_j - m8_j / 127| (+ float slack)

The query's per-row scale keeps each row's order of similarities, so the two passes (argmax,
max) run on the int32 product itself.
"""

from __future__ import annotations

import functools
import threading

import numpy as np

from loopclosure.match_product import similarities, two_input_product

_FLOAT_EPS = 2.0**-24


@functools.cache
def int8_product():
    """The product as a callable (uint8 (n, d) with zero point 128, int8 (d, k)) -> int32
    (n, k), one thread, or None without ONNX Runtime; built once per process. The result is
    a view of a per-thread buffer, valid until the thread's next call."""
    return two_input_product("MatMulInteger", "UINT8", "INT8", np.int32,
                             lambda qa, mb: (qa.shape[0], mb.shape[1]), zero_point_a=128)


def int8_available() -> bool:
    """Whether the int8 kernel can run (ONNX Runtime and onnx are installed)."""
    return int8_product() is not None


def resolve_kernel(kernel: str) -> str:
    """The kernel name, checked: "float32" or "int8" (which needs ONNX Runtime)."""
    if kernel not in ("int8", "float32"):
        raise ValueError(f"unknown match kernel {kernel!r}; known: float32, int8")
    if kernel == "int8" and not int8_available():
        raise RuntimeError("match kernel 'int8' needs onnxruntime and onnx (pip install "
                           "onnxruntime onnx), or set matching.kernel: float32")
    return kernel


def _passes(s1: np.ndarray, s2: np.ndarray, ratio: float) -> np.ndarray:
    """The ratio test d1 < ratio d2, d = sqrt(2 - 2 s), in float64 (monotone: a larger s1 or
    a smaller s2 can only make a row pass)."""
    d1 = np.sqrt(np.maximum(2.0 - 2.0 * s1, 0.0))
    d2 = np.sqrt(np.maximum(2.0 - 2.0 * s2, 0.0))
    return d1 < ratio * d2


class _QuantisationCache:
    """The last few arrays' quantisations: a query is matched against 5 candidates and each
    candidate twice (row sample, then the rest). A hit needs the same array object with the
    same contents (a copy is kept and compared, so an array changed in place is quantised
    again)."""

    def __init__(self, size: int = 8):
        self._entries: list[tuple[np.ndarray, np.ndarray, tuple]] = []
        self._size = size
        self._lock = threading.Lock()

    def get(self, array: np.ndarray, make) -> tuple:
        with self._lock:
            for held, copy, value in self._entries:
                if held is array and np.array_equal(copy, array):
                    return value
        value = make(array)
        with self._lock:
            self._entries = [(array, array.copy(), value), *self._entries[: self._size - 1]]
        return value


def _quantise_query(q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(uint8 codes with zero point 128, per row [1 / (scale 127), |q - q8 / a|, |q8 / a|,
    |q|]): each row scaled to a = 127 / max|q| before rounding; (None, None) when q holds a
    NaN or an infinity (the float32 path then decides, as it would)."""
    if not np.isfinite(q).all():
        return None, None
    amax = np.abs(q).max(axis=1)
    scale = np.float32(127.0) / np.where(amax > 0, amax, np.float32(1.0))
    q8 = np.rint(q * scale[:, None])
    q_hat = q8 / scale[:, None]
    err = q - q_hat
    info = np.stack([127.0 * scale, np.einsum("ij,ij->i", err, err),
                     np.einsum("ij,ij->i", q_hat, q_hat), np.einsum("ij,ij->i", q, q)],
                    axis=1).astype(np.float64)
    info[:, 0] = 1.0 / info[:, 0]
    info[:, 1:] = np.sqrt(info[:, 1:])
    return (q8 + 128.0).astype(np.uint8), info


def _quantise_stored(m: np.ndarray) -> tuple[np.ndarray, float, float]:
    """(int8 codes^T (x127), max_j |m_j - m8_j / 127|, max_j |m_j|); (None, nan, nan) when m
    holds a NaN or an infinity."""
    if not np.isfinite(m).all():
        return None, float("nan"), float("nan")
    m8 = np.rint(m * np.float32(127.0))
    np.clip(m8, -127, 127, out=m8)
    err = m - m8 / np.float32(127.0)
    m_err = float(np.sqrt(np.einsum("ij,ij->i", err, err).max()))
    m_max = float(np.sqrt(np.einsum("ij,ij->i", m, m).max()))
    return m8.T.astype(np.int8, order="C"), m_err, m_max


_QUERIES = _QuantisationCache()
_STORED = _QuantisationCache()
_USED: list[bool] = []  # set once the int8 kernel has run in this process


def remember_stored(descriptors: np.ndarray, codes: np.ndarray, norms: np.ndarray) -> None:
    """Record that `descriptors` were decoded as codes / norms from int8 codes (x127; the
    local store's), so that matching against them uses the codes themselves: for
    m = codes / |codes| in float32, |m - codes / 127| <= |1 - |codes| / 127| up to float32
    rounding, which the margins below cover."""
    if len(norms) == 0 or not _USED:  # nothing to prepare until the int8 kernel runs
        return
    m_err = float(np.abs(1.0 - norms.astype(np.float64) / 127.0).max()) * (1.0 + 1e-5) + 1e-5
    value = (np.ascontiguousarray(codes.T), m_err, 1.0 + 1e-5)
    _STORED.get(descriptors, lambda _: value)


def top2_pairs_int8(desc_q: np.ndarray, desc_m: np.ndarray, ratio: float, float_top2,
                    rows: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(rows, nearest columns) of the query rows `rows` (None: all) of desc_q (n, d) that
    pass the ratio test against desc_m (k >= 2, d), float32 rows, equal to
    `float_top2(desc_q[rows] @ desc_m.T, ratio)` (verification._top2_pairs), which also
    re-checks the rows the bound leaves undecided. Row indices are into desc_q."""
    return top2_pairs_int8_many(desc_q, [desc_m], ratio, float_top2, rows)[0]


def top2_pairs_int8_many(desc_q: np.ndarray, stored: list[np.ndarray], ratio: float,
                         float_top2, rows: np.ndarray | None = None
                         ) -> list[tuple[np.ndarray, np.ndarray]]:
    """`top2_pairs_int8` against each of several stored arrays, with one product for all
    (a query's candidates: one call, one pass over the stacked similarities)."""
    product = int8_product()
    if not _USED:
        _USED.append(True)
    rows = np.arange(desc_q.shape[0]) if rows is None else np.asarray(rows)
    small = [m.shape[0] < 2 for m in stored]
    if product is None or len(rows) == 0 or all(small):
        return [_float_rows(desc_q, m, rows, ratio, float_top2) for m in stored]
    big = [m for m, sm in zip(stored, small, strict=True) if not sm]
    q_codes, info = _QUERIES.get(desc_q, _quantise_query)
    quants = [_STORED.get(m, _quantise_stored) for m in big]
    if q_codes is None or any(qt[0] is None for qt in quants):  # not finite: float32 decides
        return [_float_rows(desc_q, m, rows, ratio, float_top2) for m in stored]
    q_codes, info = q_codes[rows], info[rows]
    inv_scale, q_err, q_hat_norm, q_norm = (c[:, None] for c in info.T)
    m_err = np.array([qt[1] for qt in quants])[None, :]
    m_max = np.array([qt[2] for qt in quants])[None, :]
    # the float32 path's own rounding (a d-term dot product), the divisions, float32 norms
    slack = 4.0 * desc_q.shape[1] * _FLOAT_EPS * q_norm * m_max + 1e-6  # (rows, candidates)
    bound = (q_err * m_max + q_hat_norm * m_err) * (1.0 + 1e-4) + slack
    width = max(m.shape[0] for m in big)
    if len(big) == 1:
        codes_t = quants[0][0]
    else:  # stacked, each padded to `width` columns
        codes_t = np.zeros((desc_q.shape[1], len(big) * width), np.int8)
        for c, qt in enumerate(quants):
            codes_t[:, c * width:c * width + qt[0].shape[1]] = qt[0]
    prod = product(q_codes, codes_t).reshape(len(rows), len(big), width)
    for c, m in enumerate(big):
        prod[:, c, m.shape[0]:] = np.iinfo(np.int32).min  # padding never wins
    best = prod.argmax(axis=2)  # (rows, candidates)
    top = np.take_along_axis(prod, best[:, :, None], axis=2)
    p1 = top[:, :, 0] * inv_scale
    np.put_along_axis(prod, best[:, :, None], np.iinfo(np.int32).min, axis=2)
    p2 = prod.max(axis=2) * inv_scale
    sure_fail = ~_passes(p1 + bound, p2 - bound, ratio)
    gap = p1 - p2 > 2.0 * bound  # the nearest column is sure
    out = []
    for c, m in enumerate(big):
        g = np.nonzero(gap[:, c])[0]
        s1 = np.einsum("ij,ij->i", desc_q[rows[g]], m[best[g, c]])  # float32, as the path
        sure_pass = np.zeros(len(rows), bool)
        sure_pass[g] = _passes(s1 - slack[g, c], p2[g, c] + bound[g, c], ratio)
        undecided = np.nonzero(~sure_pass & ~sure_fail[:, c])[0]
        r_und, b_und = float_top2(similarities(desc_q[rows[undecided]], m), ratio)
        out_rows = np.concatenate([rows[sure_pass], rows[undecided[r_und]]])
        out_best = np.concatenate([best[sure_pass, c], b_und])
        order = np.argsort(out_rows, kind="stable")
        out.append((out_rows[order], out_best[order]))
    results = iter(out)
    return [_float_rows(desc_q, m, rows, ratio, float_top2) if sm else next(results)
            for m, sm in zip(stored, small, strict=True)]


def _float_rows(desc_q, desc_m, rows, ratio, float_top2) -> tuple[np.ndarray, np.ndarray]:
    r, b = float_top2(similarities(desc_q[rows], desc_m), ratio)
    return rows[r], b
