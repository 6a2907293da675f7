"""The whitened matched filter (features._matched): z-scores on noise, a dent found in coloured
texture where it is faint, and whitening worth its cost against the plain filter."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.ndimage import gaussian_filter

from defectkit.features._matched import _log_template_ft, matched_filter_z

GRID = 0.3


def _dent_curvature(shape, centre, sigma_mm, depth_mm):
    """Mean curvature (1/mm) of a Gaussian dent: half the Laplacian of its height."""
    v, u = np.mgrid[0:shape[0], 0:shape[1]].astype(np.float64)
    x, y = (u - centre[0]) * GRID, (v - centre[1]) * GRID
    r2 = (x * x + y * y) / sigma_mm ** 2
    h = -depth_mm * np.exp(-0.5 * r2)
    return 0.5 * h * (r2 - 2.0) / sigma_mm ** 2


def _peel(shape, rng, corr_px=3.0, rms=1e-4):
    """Coloured texture: white noise low-passed to ``corr_px`` (orange peel's curvature),
    plus the measurement's white floor at a fifth of its RMS."""
    n = gaussian_filter(rng.standard_normal(shape), corr_px)
    return rms * n / n.std() + 0.2 * rms * rng.standard_normal(shape)


def test_z_is_a_robust_z_on_white_noise():
    rng = np.random.default_rng(0)
    c = rng.standard_normal((200, 240))
    z = matched_filter_z(c, np.ones(c.shape, bool), grid_mm=GRID, sigmas_mm=(1.0,))
    ok = np.isfinite(z)
    assert ok.mean() > 0.8 and not ok[:3].any()          # the template's half width off the border
    # |z| of a normal variable: median 0.674 (the MAD's definition), 99.9th percentile 3.29.
    assert np.median(z[ok]) == pytest.approx(0.674, rel=0.05, abs=0.02)
    assert np.percentile(z[ok], 99.9) == pytest.approx(3.29, rel=0.15)


def test_the_template_is_the_dents_own_curvature_spectrum():
    """The template's transform matches the FFT of an analytic dent's curvature (up to scale)."""
    n, sigma = 128, 1.2
    v, u = np.mgrid[0:n, 0:n]
    # The dent centred on the FFT origin of the periodic grid: a real, even transform.
    du, dv = np.minimum(u, n - u) * GRID, np.minimum(v, n - v) * GRID
    r2 = (du ** 2 + dv ** 2) / sigma ** 2
    c = 0.5 * (-1e-3 * np.exp(-0.5 * r2)) * (r2 - 2.0) / sigma ** 2
    F = np.fft.rfft2(c).real
    T = _log_template_ft((n, n), GRID, sigma)
    k = np.abs(T) > 1e-3 * np.abs(T).max()
    ratio = F[k] / T[k]
    np.testing.assert_allclose(ratio, np.median(ratio), rtol=0.02, atol=0)


def test_a_faint_dent_in_orange_peel_is_found_and_scores_above_good_parts():
    rng = np.random.default_rng(1)
    shape = (160, 200)
    mask = np.ones(shape, bool)
    mask[40:60, 20:50] = False                          # a hole the filter must not read
    good_max = []
    for k in range(8):
        c = _peel(shape, np.random.default_rng(100 + k))
        good_max.append(np.nanmax(matched_filter_z(np.where(mask, c, np.nan), mask, grid_mm=GRID)))
    # 0.3 µm deep, sigma 1 mm: peak curvature 3e-4 / mm, 3 x the peel's RMS curvature.
    c = _peel(shape, rng) + _dent_curvature(shape, (140, 90), 1.0, 3e-4)
    z = matched_filter_z(np.where(mask, c, np.nan), mask, grid_mm=GRID)
    v, u = np.unravel_index(np.nanargmax(z), shape)
    assert abs(u - 140) <= 2 and abs(v - 90) <= 2
    assert np.nanmax(z) > 1.3 * max(good_max), (np.nanmax(z), good_max)
    assert np.isnan(z[40:60, 20:50]).all()


def test_whitening_beats_the_plain_template_on_coloured_texture():
    """Against waviness whose band overlaps the dent's own (3 mm correlation, the dent's
    sigma 1.6 mm), dividing by the measured spectrum lifts the dent clear of the texture
    where the plain (unwhitened) matched filter leaves it among the texture's peaks."""
    yy, xx = np.mgrid[0:160, 0:200]
    away = np.hypot(yy - 80, xx - 100) > 15
    for seed in (0, 1, 2):
        rng = np.random.default_rng(seed)
        c = _peel((160, 200), rng, corr_px=10.0, rms=3.5e-4) + _dent_curvature((160, 200), (100, 80), 1.6, 6e-4)
        m = np.ones(c.shape, bool)
        zw = matched_filter_z(c, m, grid_mm=GRID, sigmas_mm=(1.6,))
        T = _log_template_ft(c.shape, GRID, 1.6)
        y = np.fft.irfft2(np.fft.rfft2(c - np.median(c)) * T, s=c.shape)
        core = np.isfinite(zw)
        med = np.median(y[core])
        zp = np.abs(y - med) / (1.4826 * np.median(np.abs(y[core] - med)))
        assert zw[80, 100] > 1.5 * np.nanmax(np.where(away, zw, np.nan)), seed
        assert zw[80, 100] > 2.0 * zp[80, 100], (seed, zw[80, 100], zp[80, 100])


def test_holes_do_not_lift_the_good_textures_largest_z():
    """Twelve 5 x 5 px holes in a texture without a white measurement floor (rendered
    parts' curvature on the feature grid has none): with the first-order (Telea) fill of
    features version 3 the largest z rose from 4.1-4.7 to 6.5-10.3, the whitening
    amplifying the kinks at the holes' rims; the biharmonic fill meets the data in value
    and slope."""
    rng = np.random.default_rng(0)
    lifted = []
    for _ in range(3):
        c = 1e-4 * gaussian_filter(rng.standard_normal((202, 202)), 3.0)     # _peel without its floor
        m = np.ones(c.shape, bool)
        holed = m.copy()
        for _ in range(12):
            v, u = rng.integers(10, 187, 2)
            holed[v:v + 5, u:u + 5] = False
        z0 = matched_filter_z(c, m, grid_mm=GRID)
        zh = matched_filter_z(c, holed, grid_mm=GRID)
        lifted.append(np.nanmax(zh) / np.nanmax(z0))
    # The fill may move the largest z by sampling, not by a factor.
    np.testing.assert_allclose(lifted, 1.0, rtol=0.15, atol=0)


def test_the_border_reads_like_the_interior_on_a_rendered_part():
    """Item 30 of the shipped model's training set (``defectkit synth --n 240 --seed 1``):
    a good mirror plane whose outermost ring the filter reads rose to z 8.55 with the
    mirrored border of features version 3 (the interior's largest: 4.6), which set the
    matched filter's 1 % threshold over all 94 good parts. With the smooth extension the
    ring reads like the interior."""
    from scipy.ndimage import distance_transform_edt

    from defectkit.classifiers.training import capture_maps
    from defectkit.features import FeatureSpec
    from defectkit.synth import render
    from defectkit.synth.dataset import default_distribution, sample_scene

    cap = render(sample_scene(default_distribution(), 1, 30)).capture
    fm, _, _ = capture_maps(cap, FeatureSpec())
    z = fm.raw["matched"]
    d = distance_transform_edt(np.pad(fm.mask, 1))[1:-1, 1:-1]
    ok = np.isfinite(z)
    ring, inner = np.max(z[ok & (d < 10)]), np.max(z[ok & (d >= 10)])
    assert 3.0 < inner < 6.0                     # a good part: no defect to find
    assert ring < 1.25 * inner, (ring, inner)


def test_the_hole_fill_is_biharmonic_and_leaves_the_data():
    """The fill meets the data (valid pixels unchanged to the bit) and interpolates a
    smooth field across a hole far better than a constant would."""
    from defectkit.features._matched import _fill_holes

    v, u = np.mgrid[0:60, 0:80].astype(np.float64)
    x = np.sin(u / 9.0) * np.cos(v / 11.0)
    valid = np.ones(x.shape, bool)
    valid[25:32, 30:38] = False
    filled = _fill_holes(np.where(valid, x, 0.0), valid, reach=16)
    np.testing.assert_array_equal(filled[valid], x[valid])
    err = np.abs(filled - x)[~valid]
    np.testing.assert_allclose(err, 0.0, rtol=0, atol=0.01 * np.ptp(x))
