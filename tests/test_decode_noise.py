"""The decoder's whole-field noise in compiled passes against the numpy formulation it
replaced: the mean black-corrected level over the periods, the residual noise model's
interpolation (``np.interp``) and the radiometric noise, each floored at the
quantisation noise, bit for bit."""

from __future__ import annotations

import math

import numpy as np
import pytest
from numpy.testing import assert_array_equal

from defectkit import _decode_kernels as kern
from defectkit._noise import LevelModel, _noise_from_residuals

Q2 = 1.0 / 12.0


def _level_numpy(offsets, black):
    level = np.zeros(offsets[0].shape[0])
    with np.errstate(over="ignore", invalid="ignore"):      # as decode runs it
        for off in offsets:
            level += np.nan_to_num(off - black)
    return level / max(len(offsets), 1)


def _sigma_residual_numpy(level, model):
    sigma = np.sqrt(np.maximum(model(level), 0.0) + Q2)
    return np.broadcast_to(np.maximum(sigma, math.sqrt(Q2)), level.shape).astype(np.float64)


def _sigma_radiometry_numpy(level, read, e_per_dn, factor):
    shot = np.maximum(level, 0.0) / e_per_dn if e_per_dn else 0.0
    sigma = np.sqrt(read ** 2 + shot + Q2) * factor
    return np.broadcast_to(np.maximum(sigma, math.sqrt(Q2)), level.shape).astype(np.float64)


def _offsets(rng, n_periods, P, dtype):
    out = []
    for _ in range(n_periods):
        o = rng.normal(60.0, 40.0, P).astype(dtype)
        m = rng.random(P)
        o[m < 0.02] = np.nan
        o[(m >= 0.02) & (m < 0.025)] = np.inf
        o[(m >= 0.025) & (m < 0.03)] = -np.inf
        out.append(o)
    return tuple(out)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("n_periods", [1, 3, 6])
def test_mean_level_equals_the_numpy_formulation(dtype, n_periods):
    rng = np.random.default_rng(n_periods)
    offs = _offsets(rng, n_periods, 5000, dtype)
    for black in (0.0, 4.7):
        got = np.empty(5000)
        kern.mean_offset_level_into(offs, black, got)
        assert_array_equal(got, _level_numpy(offs, black))


def test_interp_equals_numpy_at_and_between_knots():
    rng = np.random.default_rng(4)
    for n in (1, 2, 3, 5, 16):
        xp = np.sort(rng.normal(50.0, 30.0, n))
        if n >= 5:
            xp[2] = xp[1]                                   # a tie between knots
        fp = np.maximum.accumulate(rng.random(n) * 9.0)
        x = np.concatenate([rng.normal(50.0, 60.0, 20000), xp, xp + 1e-9, xp - 1e-9,
                            [np.nan, np.inf, -np.inf, -1e300, 1e300]])
        assert_array_equal(kern.interp(x, xp, fp), np.interp(x, xp, fp))
    # an infinite knot: the slope is NaN one way, numpy's fallbacks take over
    xp, fp = np.array([0.0, 1.0, np.inf]), np.array([1.0, 2.0, 2.0])
    x = np.array([0.5, 1.0, 3.0, 1e308, np.inf, np.nan])
    assert_array_equal(kern.interp(x, xp, fp), np.interp(x, xp, fp))
    xp, fp = np.array([-np.inf, 0.0, 1.0]), np.array([3.0, 3.0, 5.0])
    x = np.array([-1e308, -1.0, 0.0, 0.25, -np.inf])
    assert_array_equal(kern.interp(x, xp, fp), np.interp(x, xp, fp))


def test_residual_noise_equals_the_numpy_formulation():
    rng = np.random.default_rng(7)
    P = 40000
    level = rng.normal(80.0, 50.0, P)
    level[:5] = [np.nan, 0.0, -0.0, 1e9, -1e9]
    rss = rng.chisquare(5, P) * (1.0 + 0.02 * np.maximum(level, 0))
    dof = np.full(P, 5.0)
    models = [_noise_from_residuals(level, rss, dof, level > 0), LevelModel.constant_of(2.5),
              LevelModel([10.0], [0.7]), LevelModel([0.0, 50.0, 100.0], [-0.5, 0.2, 3.0])]
    for model in models:
        assert isinstance(model, LevelModel)
        got = np.empty(P)
        kern.sigma_from_level_into(level, model.centres, model.meds, model.constant, Q2, math.sqrt(Q2), got)
        assert_array_equal(got, _sigma_residual_numpy(level, model))


def test_level_model_is_the_callable_it_replaced():
    """Interpolation between the bins' knots, a constant with one knot (np.full)."""
    x = np.linspace(-10.0, 300.0, 1001)
    m = LevelModel([5.0, 60.0, 200.0], [1.0, 2.0, 4.5])
    assert_array_equal(m(x), np.interp(x, [5.0, 60.0, 200.0], [1.0, 2.0, 4.5]))
    c = LevelModel.constant_of(3.25)
    assert_array_equal(c(x), np.full(x.shape, 3.25))
    assert c(np.float64(2.0)).shape == ()


@pytest.mark.parametrize("read, e_per_dn, factor", [(1.0, 20.0, 1.0), (0.0, 0.0, 1.0), (2.5, 0.0, 1.7),
                                                    (0.3, 4.0, 1.31)])
def test_radiometric_noise_equals_the_numpy_formulation(read, e_per_dn, factor):
    rng = np.random.default_rng(11)
    level = rng.normal(80.0, 70.0, 30000)
    level[:4] = [np.nan, 0.0, -0.0, 1e12]
    got = np.empty(level.size)
    kern.sigma_radiometry_into(level, float(read ** 2), float(e_per_dn), Q2, float(factor), math.sqrt(Q2), got)
    assert_array_equal(got, _sigma_radiometry_numpy(level, read, e_per_dn, factor))
