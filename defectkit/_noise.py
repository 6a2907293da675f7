"""Intensity noise: from the stated radiometry, from fit residuals, or spatially."""

from __future__ import annotations

import math

import numpy as np
from scipy.special import gammaincinv


def _chi2_median_ratio(dof: np.ndarray) -> np.ndarray:
    """median(chi2_k) / k, for turning a median of residual variances into sigma**2.

    median(chi2_k) = 2 P^-1(k/2, 1/2) (the regularised incomplete gamma's inverse):
    scipy.special, not scipy.stats, whose import alone costs an inline process ~0.5 s.
    """
    dof = np.maximum(np.asarray(dof, dtype=np.float64), 1.0)
    # Degrees of freedom take a handful of values (shifts less three, per period summed):
    # evaluate the inverse once per distinct value, not once per pixel.
    vals, inv = np.unique(dof, return_inverse=True)
    return (2.0 * gammaincinv(vals / 2.0, 0.5) / vals)[inv].reshape(dof.shape)


class LevelModel:
    """sigma_I^2 (DN^2) as a function of the black-corrected level (DN): ``np.interp`` over
    the knots ``(centres, meds)``, a constant where there is one knot.

    Callable as the lambdas it replaced (``np.interp(x, centres, meds)``, or
    ``np.full(np.shape(x), med)``); the decoder's whole-field noise reads the knots in a
    compiled pass (:func:`defectkit._decode_kernels.sigma_from_level_into`) that forms the
    same values.
    """

    def __init__(self, centres, meds):
        self.centres = np.ascontiguousarray(centres, dtype=np.float64).reshape(-1)
        self.meds = np.ascontiguousarray(meds, dtype=np.float64).reshape(-1)
        if self.centres.size != self.meds.size or self.centres.size == 0:
            raise ValueError("a level model needs as many centres as values, at least one")
        self.constant = self.centres.size == 1

    @classmethod
    def constant_of(cls, value: float) -> "LevelModel":
        return cls([0.0], [float(value)])

    def __call__(self, x):
        if self.constant:
            return np.full(np.shape(x), self.meds[0])
        return np.interp(x, self.centres, self.meds)


def _noise_from_residuals(level, rss, dof, usable):
    """sigma_I(level) from pooled residuals: medians in level bins, interpolated (DN).

    Returns a :class:`LevelModel` (DN^2 by level), or None with too few usable pixels.
    """
    sel = usable & (dof > 0) & np.isfinite(rss) & np.isfinite(level)
    if np.count_nonzero(sel) < 16:
        return None
    s2 = rss[sel] / dof[sel] / _chi2_median_ratio(dof[sel])
    lv = level[sel]
    nb = int(min(16, max(1, np.count_nonzero(sel) // 2000)))
    edges = np.unique(np.quantile(lv, np.linspace(0, 1, nb + 1)))
    if len(edges) < 2:
        return LevelModel.constant_of(float(np.median(s2)))
    idx = np.clip(np.searchsorted(edges, lv, side="right") - 1, 0, len(edges) - 2)
    centres, meds = [], []
    for i in range(len(edges) - 1):
        m = idx == i
        if np.count_nonzero(m) >= 8:
            centres.append(float(np.median(lv[m])))
            meds.append(float(np.median(s2[m])))
    if not centres:
        return LevelModel.constant_of(float(np.median(s2)))
    # Shot noise makes variance grow with level; keep the fit monotone so a noisy bin
    # cannot make bright pixels look quieter than dark ones.
    meds = np.maximum.accumulate(np.array(meds))
    centres = np.array(centres)
    return LevelModel(centres, meds)


def _noise_spatial(frames) -> float:
    """sigma_I from one frame's high-pass (MAD of pixel minus its 4-neighbour mean), DN."""
    f = frames[0].astype(np.float64)
    if f.shape[0] < 3 or f.shape[1] < 3:
        return 0.0
    lap = f[1:-1, 1:-1] - 0.25 * (f[:-2, 1:-1] + f[2:, 1:-1] + f[1:-1, :-2] + f[1:-1, 2:])
    mad = np.median(np.abs(lap - np.median(lap)))
    return float(1.4826 * mad / math.sqrt(1.25))
