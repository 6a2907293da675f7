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


# ----------------------------------------------------------------------------- Gray code

def _gray_case(rng, H=40, W=50, n_bits=6, inverted=True):
    """Frames of a Gray code with noise, weak (mid-grey) and NaN-free blanked bits."""
    from defectkit.patterns import gray_code

    P = H * W
    k_true = rng.integers(0, 2 ** n_bits, P)
    g = gray_code(k_true)
    F = 2 * n_bits + 2
    flat = np.empty((F, P), np.uint8)
    bits = {}
    for b in range(n_bits):
        on = (g >> b) & 1
        x = np.where(on, 180.0, 20.0) + rng.normal(0, 3, P)
        # some weak pixels: a blurred edge or a blanked frame
        weak = rng.random(P) < 0.08
        x = np.where(weak, 100.0 + rng.normal(0, 3, P), x)
        flat[2 * b] = np.clip(np.rint(x), 0, 255)
        flat[2 * b + 1] = np.clip(np.rint(200.0 - x), 0, 255)
        bits[b] = (2 * b, 2 * b + 1 if inverted or b % 2 else None)
    flat[-2] = 200
    flat[-1] = 0
    uniform = [(F - 2, 1.0), (F - 1, 0.0)]
    sigma = rng.uniform(2.0, 4.0, P)
    return {"stripe": 8.0, "bits": bits}, flat, uniform, sigma


@pytest.mark.parametrize("inverted", [True, False])
def test_gray_code_kernel_matches_the_numpy_formulation(inverted):
    from defectkit import _graycode

    rng = np.random.default_rng(11)
    gray, flat, uniform, sigma = _gray_case(rng, inverted=inverted)
    bits, margins, k, s_eff = _graycode._gray_decode(gray, flat, uniform, sigma)
    bits_r, margins_r = _graycode._gray_margins(gray, flat, uniform, sigma)
    k_r, s_r = _graycode._gray_code_index(bits_r, margins_r, gray["stripe"])
    assert bits == bits_r and s_eff == s_r
    assert_array_equal(margins, margins_r)
    assert_array_equal(k, k_r)


@pytest.mark.parametrize("n_bits", [1, 2, 6])
def test_weak_bits_kernel_matches_the_numpy_formulation(n_bits):
    from defectkit import _graycode

    rng = np.random.default_rng(5 + n_bits)
    H, W = 40, 50
    gray, flat, uniform, sigma = _gray_case(rng, H, W, n_bits)
    code = _graycode._gray_decode(gray, flat, uniform, sigma)
    _, margins, k, s_eff = code
    # coordinates near the stripe boundaries, some NaN, a NaN margin
    x = (k + rng.uniform(-0.2, 1.2, k.size)) * s_eff
    x[rng.random(k.size) < 0.05] = np.nan
    margins[0, 7] = np.nan
    got = _graycode.weak_bits(code, x, 4.0, phase_resolves=True, shape=(H, W))
    ref = _graycode._weak_bits_reference(code, x, 4.0, phase_resolves=True, shape=(H, W))
    assert ref.any() and not ref.all()
    assert_array_equal(got, ref)


def test_gray_to_phase_kernel_matches_the_numpy_formulation():
    from defectkit import _graycode

    rng = np.random.default_rng(2)
    gray, flat, uniform, sigma = _gray_case(rng)
    code = _graycode._gray_decode(gray, flat, uniform, sigma)
    k, s_eff = code[2], code[3]
    p0 = 32.0
    x = (k + rng.uniform(0, 1, k.size)) * s_eff + rng.normal(0, 2.0, k.size)
    cw = np.mod(x, p0)
    cw[3] = np.nan
    v0 = rng.uniform(0.01, 4.0, k.size).astype(np.float32)
    c, bad = _graycode.gray_to_phase(code, cw, v0, p0, 4.0)
    c_r, _, bad_r = _graycode._gray_to_phase(code, cw, np.sqrt(v0), p0, 4.0)
    assert bad_r.any() and not bad_r.all()
    assert_array_equal(c, c_r)
    assert_array_equal(bad, bad_r)


def test_every_nth_true_is_flatnonzero_strided():
    rng = np.random.default_rng(4)
    for n in (0, 1, 17, 5000):
        m = rng.random(n) < 0.3
        for step in (1, 3, 16):
            assert_array_equal(kern.every_nth_true(m, step), np.flatnonzero(m)[::step])


def _local_power_numpy(B2u, shape):
    """The formulation ``decoding._local_power`` had before its compiled pass (the reference)."""
    from scipy.ndimage import uniform_filter

    H, W = shape
    ok = np.isfinite(B2u)
    a = np.where(ok, B2u, 0.0).astype(np.float32).reshape(H, W)
    n = uniform_filter(ok.reshape(H, W).astype(np.float32), 3, mode="constant")
    loc = (uniform_filter(a, 3, mode="constant") / np.maximum(n, 1e-6)).reshape(-1).astype(np.float64)
    return np.where(~ok, np.nan, np.where(B2u < 0.1 * loc, B2u, loc)).astype(np.float32)


@pytest.mark.parametrize("shape", [(1, 1), (1, 7), (7, 1), (2, 2), (3, 5), (17, 31), (64, 48), (257, 130)])
def test_local_power_kernel_equals_the_scipy_formulation_bit_for_bit(shape):
    """The 3 x 3 local power: scipy's running sums (axis 0, float32, then axis 1) reproduced
    to the bit, with NaN, infinities, zeros and negative powers (noise-corrected B^2) in."""
    from defectkit.decoding import _local_power

    H, W = shape
    rng = np.random.default_rng(H * 1000 + W)
    for _ in range(6):
        B = (rng.lognormal(3.0, 2.5, H * W) * rng.choice([1.0, -1.0], H * W, p=[0.9, 0.1])).astype(np.float32)
        m = rng.random(H * W)
        B[m < 0.05] = np.nan
        B[(m >= 0.05) & (m < 0.06)] = np.inf
        B[(m >= 0.06) & (m < 0.065)] = -np.inf
        B[(m >= 0.1) & (m < 0.2)] = 0.0
        want = _local_power_numpy(B, shape)
        got = _local_power(B, shape)
        assert got.dtype == np.float32
        assert_array_equal(got.view(np.uint32), want.view(np.uint32))
