"""Intensity noise: from the stated radiometry, from fit residuals, or spatially."""

from __future__ import annotations

import math

import numpy as np

from ._phase import fit_phase


def _chi2_median_ratio(dof: np.ndarray) -> np.ndarray:
    """median(chi2_k) / k, for turning a median of residual variances into sigma**2.

    median(chi2_k) = 2 P^-1(k/2, 1/2) (the regularised incomplete gamma's inverse):
    scipy.special, not scipy.stats, whose import alone costs an inline process ~0.5 s.
    """
    from scipy.special import gammaincinv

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


def _radiometry_check(flat, plans, fit_kwargs, rad, black, q2, runs: int = 8, run: int = 512) -> float:
    """Ratio (>= 1) by which the fit residuals exceed the radiometric noise model.

    Fitted on ``runs`` contiguous runs of ``run`` pixels spread over the field (contiguous
    runs are cheap to gather from a large stack); only pixels with fringes count, and only
    a clear excess (above 1.3 in standard deviation) changes anything.
    """
    P = flat.shape[1]
    if not any(len(idx) > 3 for plan in plans.values() for _, idx, _ in plan.phases):
        return 1.0
    starts = np.linspace(0, max(P - run, 0), runs).astype(np.int64)
    cols = np.unique(np.concatenate([np.arange(s0, min(P, s0 + run)) for s0 in starts]))
    kw = dict(fit_kwargs, need_rss=True)
    ratios = []
    for plan in plans.values():
        for _, idx, shifts in plan.phases:
            if len(idx) <= 3:
                continue
            f = fit_phase(flat[np.ix_(idx, cols)], shifts, **kw)
            level = np.maximum(f.offset - black, 0.0)
            pred = rad.read_noise_dn ** 2 + (level / rad.e_per_dn if rad.e_per_dn else 0.0 * level) + q2
            lit = np.isfinite(f.rss) & (f.dof_px > 0) & (f.amplitude > 3.0 * np.sqrt(pred)) & ~f.saturated
            if np.count_nonzero(lit) >= 32:
                r = f.rss[lit] / f.dof_px[lit] / pred[lit] / _chi2_median_ratio(f.dof_px[lit])
                ratios.append(float(np.median(r)))
    if not ratios:
        return 1.0
    k = float(np.sqrt(np.median(ratios)))
    return k if k > 1.3 else 1.0


def _level(fits, black, size):
    """Mean black-corrected fringe offset over all periods, DN: the level noise depends on."""
    level = np.zeros(size)
    for f in fits.values():
        level += np.nan_to_num(f.offset - black)
    return level / max(len(fits), 1)

