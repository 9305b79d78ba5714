"""The matcher's float32 product (loopclosure/match_product.py) against numpy's, and the row
independence that row screening and the int8 kernel's re-checks rely on."""

from __future__ import annotations

import numpy as np
import pytest

import loopclosure.match_product as mp
from loopclosure.match_product import similarities


def _unit(n: int, d: int, seed: int) -> np.ndarray:
    x = np.random.default_rng(seed).normal(size=(n, d))
    return (x / np.linalg.norm(x, axis=1, keepdims=True)).astype(np.float32)


def test_the_product_equals_numpys_to_float32_rounding():
    q, m = _unit(1000, 40, 1), _unit(800, 40, 2)
    s = similarities(q, m)
    assert s.shape == (1000, 800) and s.dtype == np.float32
    reference = q.astype(np.float64) @ m.astype(np.float64).T
    assert np.abs(s - reference).max() < 40 * 2.0**-24 * 4  # a 40-term float32 dot product
    assert similarities(q[:0], m).shape == (0, 800)
    assert similarities(q, m[:0]).shape == (1000, 0)


def test_rows_are_independent_bit_for_bit():
    """A subset of rows gives exactly the full product's rows, one row included (MLAS's
    vector path for one row rounds differently, so one row is computed as two)."""
    rng = np.random.default_rng(0)
    q, m = _unit(1000, 40, 3), _unit(1000, 40, 4)
    full = similarities(q, m).copy()
    for n in [*range(1, 41), 100, 255, 256, 257, 700, 999]:
        rows = np.sort(rng.choice(1000, n, replace=False))
        assert np.array_equal(similarities(q[rows], m), full[rows]), n
    for k in (1, 2, 3, 17, 999):
        full_k = similarities(q, m[:k]).copy()
        for n in (1, 2, 5):
            assert np.array_equal(similarities(q[:n], m[:k]), full_k[:n]), (k, n)


def test_without_onnx_runtime_numpy_computes_it(monkeypatch):
    monkeypatch.setattr(mp, "_product", lambda: None)
    q, m = _unit(30, 40, 5), _unit(20, 40, 6)
    assert np.array_equal(similarities(q, m), q @ m.T)


@pytest.mark.parametrize("n", [1, 300])
def test_each_call_gives_its_own_result(n):
    """The buffer is reused per thread: a result is valid until the next call, which must
    not carry the previous one's values."""
    q, m1, m2 = _unit(n, 40, 7), _unit(500, 40, 8), _unit(400, 40, 9)
    first = similarities(q, m1).copy()
    second = similarities(q, m2)
    assert second.shape == (n, 400)
    assert np.abs(second - q @ m2.T).max() < 1e-5
    assert np.abs(first - q @ m1.T).max() < 1e-5
