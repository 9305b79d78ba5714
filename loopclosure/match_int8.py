"""The ratio test's two nearest neighbours from an int8 product, exactly as the float32 one.

Most of a match's time is the 1000 x 1000 x 40 similarity product. ONNX Runtime's
`MatMulInteger` (uint8 x int8 -> int32, exact) computes it several times faster than the
float32 BLAS product on CPUs with AVX-512 VNNI and about twice as fast on AVX2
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

import threading

import numpy as np

_LOCK = threading.Lock()
_SESSION: list = []  # [callable] once built, [None] when ONNX Runtime is not installed
_FLOAT_EPS = 2.0**-24


def _build_product():
    """(uint8 query with zero point 128, int8 stored^T) -> int32 product, one thread."""
    try:
        import onnxruntime as ort
        from onnx import TensorProto, helper
    except ImportError:
        return None
    a = helper.make_tensor_value_info("a", TensorProto.UINT8, [None, None])
    b = helper.make_tensor_value_info("b", TensorProto.INT8, [None, None])
    y = helper.make_tensor_value_info("y", TensorProto.INT32, [None, None])
    zero = helper.make_tensor("za", TensorProto.UINT8, [], [128])
    graph = helper.make_graph([helper.make_node("MatMulInteger", ["a", "b", "za"], ["y"])],
                              "int8_similarity", [a, b], [y], initializer=[zero])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)])
    model.ir_version = min(model.ir_version, 9)
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = opts.inter_op_num_threads = 1
    opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
    sess = ort.InferenceSession(model.SerializeToString(), opts,
                                providers=["CPUExecutionProvider"])
    return lambda qa, mb: sess.run(None, {"a": qa, "b": mb})[0]


def int8_product():
    """The product as a callable (uint8 (n, d) with zero point 128, int8 (d, k)) -> int32
    (n, k), or None without ONNX Runtime; built once per process."""
    with _LOCK:
        if not _SESSION:
            _SESSION.append(_build_product())
    return _SESSION[0]


def int8_available() -> bool:
    """Whether the int8 kernel can run (ONNX Runtime and onnx are installed)."""
    return int8_product() is not None


def resolve_kernel(kernel: str) -> str:
    """"auto" -> "int8" where it can run, else "float32"; other names are checked."""
    if kernel == "auto":
        return "int8" if int8_available() else "float32"
    if kernel not in ("int8", "float32"):
        raise ValueError(f"unknown match kernel {kernel!r}; known: auto, int8, float32")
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
    |q|]): each row scaled to a = 127 / max|q| before rounding."""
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
    """(int8 codes^T (x127), max_j |m_j - m8_j / 127|, max_j |m_j|)."""
    m8 = np.rint(m * np.float32(127.0))
    np.clip(m8, -127, 127, out=m8)
    err = m - m8 / np.float32(127.0)
    m_err = float(np.sqrt(np.einsum("ij,ij->i", err, err).max()))
    m_max = float(np.sqrt(np.einsum("ij,ij->i", m, m).max()))
    return m8.T.astype(np.int8, order="C"), m_err, m_max


_QUERIES = _QuantisationCache()
_STORED = _QuantisationCache()


def remember_stored(descriptors: np.ndarray, codes: np.ndarray, norms: np.ndarray) -> None:
    """Record that `descriptors` were decoded as codes / norms from int8 codes (x127; the
    local store's), so that matching against them uses the codes themselves: for
    m = codes / |codes| in float32, |m - codes / 127| <= |1 - |codes| / 127| up to float32
    rounding, which the margins below cover."""
    if len(norms) == 0:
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
    product = int8_product()
    rows = np.arange(desc_q.shape[0]) if rows is None else np.asarray(rows)
    if product is None or len(rows) == 0 or desc_m.shape[0] < 2:
        r, b = float_top2(desc_q[rows] @ desc_m.T, ratio)
        return rows[r], b
    q_codes, info = _QUERIES.get(desc_q, _quantise_query)
    q_codes, info = q_codes[rows], info[rows]
    inv_scale, q_err, q_hat_norm, q_norm = info.T
    m_codes_t, m_err, m_max = _STORED.get(desc_m, _quantise_stored)
    # the float32 path's own rounding (a d-term dot product), the divisions, float32 norms
    slack = 4.0 * desc_q.shape[1] * _FLOAT_EPS * q_norm * m_max + 1e-6
    bound = (q_err * m_max + q_hat_norm * m_err) * (1.0 + 1e-4) + slack
    prod = product(q_codes, m_codes_t)
    local = np.arange(len(rows))
    best = prod.argmax(axis=1)
    p1 = prod[local, best] * inv_scale
    prod[local, best] = np.iinfo(np.int32).min
    p2 = prod.max(axis=1) * inv_scale
    gap = np.nonzero(p1 - p2 > 2.0 * bound)[0]  # the nearest column is sure
    s1 = np.einsum("ij,ij->i", desc_q[rows[gap]], desc_m[best[gap]])  # float32, as the path
    sure_pass = np.zeros(len(rows), bool)
    sure_pass[gap] = _passes(s1 - slack[gap], p2[gap] + bound[gap], ratio)
    sure_fail = ~_passes(p1 + bound, p2 - bound, ratio)
    undecided = np.nonzero(~sure_pass & ~sure_fail)[0]
    r_und, b_und = float_top2(desc_q[rows[undecided]] @ desc_m.T, ratio)
    out_rows = np.concatenate([rows[sure_pass], rows[undecided[r_und]]])
    out_best = np.concatenate([best[sure_pass], b_und])
    order = np.argsort(out_rows, kind="stable")
    return out_rows[order], out_best[order]
