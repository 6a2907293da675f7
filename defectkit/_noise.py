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


def _noise_from_residuals(level, rss, dof, usable):
    """sigma_I(level) from pooled residuals: medians in level bins, interpolated (DN)."""
    sel = usable & (dof > 0) & np.isfinite(rss) & np.isfinite(level)
    if np.count_nonzero(sel) < 16:
        return None
    s2 = rss[sel] / dof[sel] / _chi2_median_ratio(dof[sel])
    lv = level[sel]
    nb = int(min(16, max(1, np.count_nonzero(sel) // 2000)))
    edges = np.unique(np.quantile(lv, np.linspace(0, 1, nb + 1)))
    if len(edges) < 2:
        med = float(np.median(s2))
        return lambda x: np.full(np.shape(x), med)
    idx = np.clip(np.searchsorted(edges, lv, side="right") - 1, 0, len(edges) - 2)
    centres, meds = [], []
    for i in range(len(edges) - 1):
        m = idx == i
        if np.count_nonzero(m) >= 8:
            centres.append(float(np.median(lv[m])))
            meds.append(float(np.median(s2[m])))
    if not centres:
        med = float(np.median(s2))
        return lambda x: np.full(np.shape(x), med)
    # Shot noise makes variance grow with level; keep the fit monotone so a noisy bin
    # cannot make bright pixels look quieter than dark ones.
    meds = np.maximum.accumulate(np.array(meds))
    centres = np.array(centres)
    return lambda x: np.interp(x, centres, meds)


def _noise_spatial(frames) -> float:
    """sigma_I from one frame's high-pass (MAD of pixel minus its 4-neighbour mean), DN."""
    f = frames[0].astype(np.float64)
    if f.shape[0] < 3 or f.shape[1] < 3:
        return 0.0
    lap = f[1:-1, 1:-1] - 0.25 * (f[:-2, 1:-1] + f[2:, 1:-1] + f[1:-1, :-2] + f[1:-1, 2:])
    mad = np.median(np.abs(lap - np.median(lap)))
    return float(1.4826 * mad / math.sqrt(1.25))
