"""The compiled unwrapping kernels against the numpy formulation they replaced.

``tests/unwrap_numpy_reference.py`` is the vectorised numpy code of main 7298cd6; the
kernels of ``defectkit._decode_kernels`` must choose the same fringe orders, flag the same
pixels and fuse to the same coordinate on fields that exercise every branch: a biased
coarse period, low modulation (orders enumerated), uninformative periods, NaN pixels,
holes in the usable mask, ragged tiles.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest
from numpy.testing import assert_allclose

from defectkit import _decode_kernels as kern
from defectkit import _unwrap

_spec = importlib.util.spec_from_file_location("unwrap_numpy_reference",
                                               Path(__file__).with_name("unwrap_numpy_reference.py"))
ref = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(ref)


def _field(H, W, *, sigma_px, bias=0.0, seed=0, holes=True, uninformative=0.0):
    """Reference and wrapped levels of a smooth screen coordinate, with their variances."""
    rng = np.random.default_rng(seed)
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    x = 200.0 + 9.0 * u + 3.0 * v + 20.0 * np.sin(u / 17.0)
    periods = (2048.0, 256.0, 32.0)
    P = H * W
    s0 = sigma_px[0]
    c0 = (x + rng.normal(0, s0, x.shape)).reshape(-1)
    v0 = np.full(P, s0 * s0, np.float32)
    levels = []
    for k, (p, sk) in enumerate(zip(periods[1:], sigma_px[1:])):
        b = bias * p * (1.0 + 0.5 * np.sin(v / 9.0)) if k == 0 else 0.0     # a diffuse lobe's smooth offset
        c = np.mod(x + b + rng.normal(0, sk, x.shape), p).reshape(-1)
        var = np.full(P, sk * sk, np.float32)
        if uninformative:
            var[rng.random(P) < uninformative] = np.float32(1e30)
        levels.append((p, c, var))
    use = np.ones(P, bool)
    if holes:
        use[rng.random(P) < 0.03] = False
        use.reshape(H, W)[H // 3:H // 3 + 7, W // 2:W // 2 + 11] = False
        c0[rng.random(P) < 0.002] = np.nan
    _field.truth = x.reshape(-1)
    return c0, v0, levels, use


CASES = {
    "mirror": dict(sigma_px=(4.0, 0.5, 0.06)),
    "paint bias": dict(sigma_px=(4.0, 0.5, 0.06), bias=0.06),
    "low modulation": dict(sigma_px=(30.0, 6.0, 2.5)),
    "uninformative middle period": dict(sigma_px=(4.0, 0.6, 0.08), uninformative=0.2),
}


@pytest.mark.parametrize("shape", [(96, 128), (67, 93)])
@pytest.mark.parametrize("case", list(CASES))
@pytest.mark.parametrize("fuse", [True, False])
def test_kernels_match_the_numpy_formulation(case, shape, fuse):
    H, W = shape
    c0, v0, levels, use = _field(H, W, seed=list(CASES).index(case), **CASES[case])
    kw = dict(use=use, z_order=3.0, tile=16, fuse=fuse)
    with np.errstate(all="ignore"):     # the numpy formulation divides 0 / 0 at NaN pixels
        x_n, s_n, u_n, info_n = ref.unwrap_temporal(c0, v0, levels, (H, W), **kw)
        x_k, s_k, u_k, info_k = _unwrap.unwrap_temporal(c0, v0, levels, (H, W), **kw)
    # the same orders chosen and the same pixels flagged
    assert np.array_equal(u_n, u_k), np.count_nonzero(u_n != u_k)
    ok = use & ~u_n & np.isfinite(x_n)
    assert ok.mean() > 0.5
    # The numpy formulation kept the smallest variance in float32: where the finest period
    # carries no information, a coarser anchor's float64 variance then compared above it
    # and the pixel lost every weight (NaN). The kernels keep the anchor.
    regained = ~np.isfinite(x_n) & np.isfinite(x_k)
    assert np.all(levels[-1][2][regained] >= 1e29), np.count_nonzero(regained)
    assert np.array_equal(np.isfinite(x_n) | regained, np.isfinite(x_k))
    if fuse and CASES[case].get("uninformative"):
        # The float32 minimum moved anchors, and with them the neighbours' local offsets:
        # judge both against the truth instead (kernels no worse), most pixels identical.
        # Seeds 0-7 on both shapes: 83-99.8 % of the pixels identical, RMS ratio 0.997-1.000.
        truth = _field.truth
        same = np.abs(x_k - x_n) <= 1e-6
        assert same[ok].mean() > 0.8
        rms = lambda a: np.sqrt(np.mean((a[ok] - truth[ok]) ** 2))   # noqa: E731
        assert rms(x_k) <= 1.005 * rms(x_n), (rms(x_k), rms(x_n))
        return
    # fused coordinates: the local offsets are exact box sums now (float32 filters before)
    assert_allclose(x_k[ok], x_n[ok], rtol=0, atol=1e-6)
    assert_allclose(s_k[ok], s_n[ok], rtol=1e-5, atol=1e-9)
    for key, a in info_n.items():
        if isinstance(a, dict):
            for k2, val in a.items():
                if isinstance(val, float):
                    assert_allclose(info_k[key][k2], val, rtol=1e-3, atol=2e-4, err_msg=f"{key}/{k2}")
        else:
            assert info_k[key] == a, key


def test_low_modulation_case_enumerates_alternatives():
    """The comparison above exercises the alternatives' branch: margins do not prove most choices."""
    H, W = 64, 80
    c0, v0, levels, use = _field(H, W, seed=3, **CASES["low modulation"])
    # float64 variances: the numpy formulation's first step ran in float32 on float32 input
    v0 = v0.astype(np.float64)
    levels = [(p, c, v.astype(np.float64)) for p, c, v in levels]
    per = np.array([p for p, _, _ in levels])
    C = np.stack([c for _, c, _ in levels])
    V = np.stack([v for _, _, v in levels])
    z = np.zeros((2, H * W))
    _, _, _, dchi2, _ = kern.ml_orders(c0, v0, C, V, per, z, z, 9.0)
    assert np.mean(dchi2 < 1e3) > 0.5
    with np.errstate(all="ignore"):
        best_n, x_n, V_n, d_n, dx_n = ref.ml_orders(c0, v0, levels, 9.0)
    abs_k, x_k, V_k, d_k, dx_k = kern.ml_orders(c0, v0, C, V, per, z, z, 9.0)
    fin = np.isfinite(x_n)
    assert_allclose(x_k[fin], x_n[fin], rtol=1e-12, atol=1e-9)
    assert_allclose(d_k[fin], d_n[fin], rtol=1e-9, atol=1e-9)
    for k in range(3):
        assert_allclose(abs_k[k][fin], best_n[k][fin], rtol=1e-12, atol=1e-9)


def test_tile_statistics_and_upsampling_match():
    H, W = 70, 90
    rng = np.random.default_rng(5)
    d = rng.standard_t(3, H * W)
    sel = rng.random(H * W) > 0.2
    d[rng.random(H * W) < 0.01] = np.nan
    tiles = ref.Tiles((H, W), 16)
    med_n, sig_n, (g_med, g_sig, n) = tiles.tile_stats(d, sel)
    t, stride, min_count = _unwrap._tile_geometry((H, W), 16)
    g = _unwrap._field_median_sigma(d, sel)
    assert_allclose(g[:2], (g_med, g_sig), rtol=1e-12)
    med_k, sig_k = kern.tile_median_sigma(d, sel, H, W, t, stride, min_count, *g[:2])
    assert_allclose(med_k, med_n, rtol=1e-12, atol=1e-12)
    assert_allclose(sig_k, sig_n, rtol=1e-12, atol=1e-12)
    a = rng.random(H * W).astype(np.float32)
    b = rng.random(H * W).astype(np.float32)
    mean_n, gm_n = tiles.tile_mean(a + b, sel)
    mean_k, gm_k = kern.tile_mean(a, b, sel, H, W, t, min_count)
    assert_allclose(mean_k, mean_n, rtol=1e-12)
    assert_allclose(gm_k, gm_n, rtol=1e-6)       # numpy's mean of float32 sums in float32
    assert_allclose(kern.upsample(med_k, H, W, t), tiles.upsample(med_n).reshape(-1), rtol=1e-12, atol=1e-12)


def test_local_offset_power_equals_a_direct_window_mean():
    """Every window's mean offset by brute force, on a masked field."""
    H, W = 23, 31
    rng = np.random.default_rng(2)
    a = rng.normal(0, 1, H * W)
    xa = rng.normal(0, 0.1, H * W)
    vp = rng.random(H * W) * 0.1
    vmin = rng.random(H * W) * 0.01
    okf = rng.random(H * W) > 0.3
    got = kern.local_offset_power(a, xa, vp, vmin, okf, H, W, False)
    d = np.where(okf, a - xa, 0.0).reshape(H, W)
    m = okf.reshape(H, W).astype(float)
    want = np.zeros((H, W))
    for r in range(H):
        for c in range(W):
            best = 0.0
            for hy, hx in ((2, 2), (0, 7), (7, 0)):
                sl = (slice(max(r - hy, 0), r + hy + 1), slice(max(c - hx, 0), c + hx + 1))
                n = m[sl].sum()
                if n >= 3:
                    loc = d[sl].sum() / n
                    best = max(best, loc * loc - 4.0 * (vp[r * W + c] + vmin[r * W + c]) / n)
            want[r, c] = best
    assert_allclose(got.reshape(H, W), want, rtol=1e-10, atol=1e-12)
    full = kern.local_offset_power(a, xa, vp, vmin, np.ones(H * W, bool), H, W, True)
    assert_allclose(full, kern.local_offset_power(a, xa, vp, vmin, np.ones(H * W, bool), H, W, False),
                    rtol=1e-12, atol=1e-14)


# The per-pixel forms of tile_mean and upsample_into before their row-wise passes (tile
# index by a division per pixel; four gathers per pixel): the kernels must equal them to
# the bit.
from numba import njit  # noqa: E402


@njit(cache=False)
def _tile_mean_per_pixel(a, b, ok, H, W, t, min_count):
    nty = -(-H // t)
    ntx = -(-W // t)
    sa = np.zeros((nty, ntx))
    sn = np.zeros((nty, ntx))
    for ty in range(nty):
        for r in range(ty * t, min(H, (ty + 1) * t)):
            base = r * W
            for c in range(W):
                i = base + c
                if ok[i]:
                    v = np.float64(a[i] + b[i])
                    if abs(v) < 1e29:
                        tx = c // t
                        sa[ty, tx] += v
                        sn[ty, tx] += 1.0
    cnt = sn.sum()
    out = np.empty((nty, ntx))
    if cnt == 0:
        out[:] = np.nan
        return out, np.nan
    g = sa.sum() / cnt
    for ty in range(nty):
        for tx in range(ntx):
            out[ty, tx] = sa[ty, tx] / sn[ty, tx] if sn[ty, tx] >= min_count else g
    return out, g


@njit(cache=False)
def _upsample_per_pixel(m, H, W, t):
    out = np.empty(H * W)
    nty, ntx = m.shape
    c0 = np.empty(W, np.int64)
    c1 = np.empty(W, np.int64)
    fc = np.empty(W)
    for c in range(W):
        cc = (c + 0.5) / t - 0.5
        i0 = min(max(int(np.floor(cc)), 0), ntx - 1)
        i1 = min(i0 + 1, ntx - 1)
        f = min(max(cc - i0, 0.0), 1.0)
        c0[c], c1[c], fc[c] = i0, i1, (0.0 if i1 == i0 else f)
    for r in range(H):
        rr = (r + 0.5) / t - 0.5
        r0 = min(max(int(np.floor(rr)), 0), nty - 1)
        r1 = min(r0 + 1, nty - 1)
        fr = min(max(rr - r0, 0.0), 1.0)
        if r1 == r0:
            fr = 0.0
        base = r * W
        for c in range(W):
            a = m[r0, c0[c]] * (1 - fr) + m[r1, c0[c]] * fr
            b = m[r0, c1[c]] * (1 - fr) + m[r1, c1[c]] * fr
            out[base + c] = a * (1 - fc[c]) + b * fc[c]
    return out


@pytest.mark.parametrize("H, W, t", [(1, 1, 2), (5, 7, 2), (70, 90, 16), (64, 48, 16), (33, 129, 8), (100, 37, 13)])
def test_tile_mean_and_upsample_equal_their_per_pixel_forms_bit_for_bit(H, W, t):
    rng = np.random.default_rng(H * 131 + W)
    a = rng.normal(0, 3, H * W).astype(np.float32)
    b = rng.random(H * W).astype(np.float32)
    a[rng.random(H * W) < 0.02] = np.nan
    a[rng.random(H * W) < 0.01] = np.float32(1e30)
    ok = rng.random(H * W) > 0.2
    for min_count in (1, 12):
        m_k, g_k = kern.tile_mean(a, b, ok, H, W, t, min_count)
        m_r, g_r = _tile_mean_per_pixel(a, b, ok, H, W, t, min_count)
        np.testing.assert_array_equal(m_k, m_r)
        np.testing.assert_array_equal(g_k, g_r)
    m = rng.normal(0, 1, (-(-H // t), -(-W // t)))
    m[rng.random(m.shape) < 0.1] = np.nan
    np.testing.assert_array_equal(kern.upsample(m, H, W, t), _upsample_per_pixel(m, H, W, t))
