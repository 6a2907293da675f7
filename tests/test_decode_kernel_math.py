"""The decoder kernels' own arithmetic against numpy: the compiled ``arctan2``
(:func:`defectkit._decode_kernels.fast_atan2`) against numpy's in float64 (its error bound,
signed zeros, axes and quadrants), the tile statistics' in-place median and the field's
median and MAD."""

from __future__ import annotations

import numpy as np
import pytest
from numba import njit
from numpy.testing import assert_allclose, assert_array_equal

from defectkit import _decode_kernels as kern


@njit(cache=False)
def _atan2_all(y, x):
    out = np.empty(y.shape[0])
    for i in range(y.shape[0]):
        out[i] = kern.fast_atan2(np.float64(y[i]), np.float64(x[i]))
    return out


def _reference(y, x):
    return np.arctan2(np.asarray(y, np.float64), np.asarray(x, np.float64))


def test_error_bound_on_a_dense_circle_of_float32_projections():
    """Max error 5.8e-9 rad (documented bound 6e-9): 1e-6 px at a 32 px period is 2e-7 rad."""
    rng = np.random.default_rng(3)
    t = np.linspace(-np.pi, np.pi, 1_000_001)
    r = rng.uniform(1e-3, 500.0, t.size)
    y = (r * np.sin(t)).astype(np.float32)
    x = (r * np.cos(t)).astype(np.float32)
    got = _atan2_all(y, x)
    err = np.abs(got - _reference(y, x))
    assert err.max() <= 6e-9
    assert err.max() * 32.0 / (2 * np.pi) < 1e-6 / 30
    # near the octant boundary |y| = |x| and the axes, where the reduction switches branch
    a = np.float32(1.0) + np.arange(-50, 51, dtype=np.float32) * np.finfo(np.float32).eps
    for sy in (1, -1):
        for sx in (1, -1):
            assert_allclose(_atan2_all(sy * a, sx * np.ones_like(a)), _reference(sy * a, sx * np.ones_like(a)),
                            rtol=0, atol=6e-9)
    tiny = np.float32(1e-30) * np.arange(1, 20, dtype=np.float32)
    for y, x in ((tiny, np.ones_like(tiny)), (np.ones_like(tiny), tiny), (-tiny, -np.ones_like(tiny))):
        assert_allclose(_atan2_all(y, x), _reference(y, x), rtol=0, atol=6e-9)


def test_zeros_axes_and_quadrants_follow_numpy_exactly():
    """Signed zeros give signed results and ``x = -0`` counts as negative, as ``np.arctan2``;
    on the axes the result is exact; NaN propagates."""
    v = np.array([0.0, -0.0, 1.0, -1.0, 2.5, -2.5], np.float32)
    Y, X = np.meshgrid(v, v)
    y, x = Y.ravel(), X.ravel()
    got = _atan2_all(y, x)
    want = _reference(y, x)
    assert_array_equal(np.signbit(got), np.signbit(want))
    axis = (y == 0) | (x == 0)
    assert_array_equal(got[axis], want[axis])            # 0, +-pi/2, +-pi exactly
    assert_allclose(got, want, rtol=0, atol=6e-9)
    # each quadrant's interior maps into its own quarter
    q = ~axis
    assert_array_equal(np.sign(got[q]), np.sign(y[q]))
    assert_array_equal(np.abs(got[q]) > np.pi / 2, x[q] < 0)
    nan = np.float32(np.nan)
    got = _atan2_all(np.array([nan, 1.0, nan, 0.0], np.float32), np.array([1.0, nan, nan, nan], np.float32))
    assert np.isnan(got).all()


def test_in_place_median_equals_numpy_exactly():
    """The tile statistics' quickselect median against np.median: odd and even counts, ties."""
    rng = np.random.default_rng(5)
    for n in list(range(1, 70)) + [128, 257]:
        for data in (rng.normal(0, 1, n), np.round(rng.normal(0, 2, n)), np.full(n, 3.5)):
            buf = np.concatenate([data, rng.normal(0, 1, 7)])      # values beyond n are ignored
            got = kern._median_inplace(buf, n)
            assert got == np.median(data), (n, got, np.median(data))
            assert_array_equal(np.sort(buf[:n]), np.sort(data))     # a permutation of a[:n]
    assert np.isnan(kern._median_inplace(np.empty(3), 0))


@pytest.mark.parametrize("P", [5000, 450_001])
def test_field_median_sigma_equals_the_numpy_formulation(P):
    """Median and MAD of the finite selected values, every (n // 100000)-th beyond 200k: the
    numpy formulation it replaced, exactly."""
    rng = np.random.default_rng(P)
    d = rng.standard_t(3, P)
    d[rng.random(P) < 0.01] = np.nan
    d[rng.random(P) < 0.001] = np.inf
    sel = rng.random(P) < 0.9
    v = d[sel & np.isfinite(d)]
    n = v.size
    if n > 200000:
        v = v[:: n // 100000]
    med = float(np.median(v))
    sig = float(1.4826 * np.median(np.abs(v - med)))
    assert kern.field_median_sigma(d, sel, 200000, 100000) == (med, sig, n)
    assert np.isnan(kern.field_median_sigma(d, np.zeros(P, bool), 200000, 100000)[0])
