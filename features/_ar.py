"""Two-dimensional auto-regressive (AR) models of a feature field (seed §4.2).

A pixel is predicted as a linear combination of its neighbours; the coefficients are the
least-squares optimum on a learning region (a defect-free sample, or robustly the field
itself). The prediction error rises where the texture is inhomogeneous. Causal (non-
symmetric half-plane) and non-causal neighbourhoods; the order is chosen by BIC or AIC;
the normal equations are regularised so a constant region gives a defined (zero) error.
An AR model predicts the inside of a smooth defect well: pair its residual with contrast
features (``local_contrast``).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from defectkit._validation import field_and_mask

from ._utils import _median_of_copy, masked_gaussian, masked_gaussians

__all__ = ["ARModel", "neighbourhood", "fit_ar", "ar_residual", "local_energy", "local_contrast"]


def neighbourhood(order: int, kind: str = "causal") -> np.ndarray:
    """Offsets (dv, du) of an AR neighbourhood of the given order (Chebyshev radius).

    ``causal``: the non-symmetric half plane (rows above, and the left part of the row);
    ``noncausal``: the full square without its centre.
    """
    if order < 1:
        raise ValueError("order must be >= 1")
    offs = []
    for dv in range(-order, order + 1):
        for du in range(-order, order + 1):
            if dv == 0 and du == 0:
                continue
            if kind == "causal" and not (dv < 0 or (dv == 0 and du < 0)):
                continue
            offs.append((dv, du))
    if kind not in ("causal", "noncausal"):
        raise ValueError(f"unknown neighbourhood {kind!r}")
    return np.array(offs, dtype=np.int64)


def _design(field, valid, offs):
    """Neighbour values (n, p) and centres (n,) of pixels whose neighbourhood is valid."""
    vv, uu = _design_pixels(valid, offs)
    return _gather(field, vv, uu, offs), field[vv, uu], (vv, uu)


def _gather(field, vv, uu, offs):
    if not len(offs):
        return np.zeros((vv.size, 0))
    # Flat indices: one index array per offset instead of two (the same elements).
    flat = np.ascontiguousarray(field).ravel()
    W = field.shape[1]
    at = vv * W + uu
    return np.stack([flat[at + (dv * W + du)] for dv, du in offs], axis=1)


def _design_pixels(valid, offs):
    """Rows and columns of the pixels whose whole neighbourhood is valid (``_design``'s rows)."""
    H, W = valid.shape
    r = int(np.max(np.abs(offs))) if len(offs) else 0
    core = np.zeros_like(valid)
    core[r:H - r, r:W - r] = True
    ok = valid & core
    for dv, du in offs:
        # shifted[v, u] = valid[v + dv, u + du] (False outside the image)
        shifted = np.zeros_like(valid)
        shifted[max(0, -dv):H + min(0, -dv), max(0, -du):W + min(0, -du)] = \
            valid[max(0, dv):H + min(0, dv), max(0, du):W + min(0, du)]
        ok &= shifted
    return np.nonzero(ok)


@dataclasses.dataclass(frozen=True)
class ARModel:
    """A fitted AR model: offsets, coefficients, mean, driving-noise variance, criterion."""

    offsets: np.ndarray
    coef: np.ndarray
    mean: float
    noise_var: float
    order: int
    kind: str
    criterion: dict


def _solve(X, y, w, ridge):
    Xw = X * w[:, None]
    A = X.T @ Xw
    b = Xw.T @ y
    lam = ridge * (np.trace(A) / max(A.shape[0], 1) + 1e-300)
    return np.linalg.solve(A + lam * np.eye(A.shape[0]), b) if A.size else np.zeros(0)


def fit_ar(field, mask=None, *, learn=None, max_order: int = 2, kind: str = "causal", criterion: str = "bic",
           robust: bool = True, ridge: float = 1e-6, max_samples: int = 200_000, rng=0) -> ARModel:
    """Fit an AR model on a learning region.

    Parameters
    ----------
    field : (H, W) array
        A feature image (curvature, inclination deviation, reflectance), NaN where invalid.
    mask : (H, W) bool array, optional
        Valid pixels.
    learn : (H, W) bool array, optional
        Learning region (a defect-free sample). Default: the whole valid field, fitted
        robustly (Huber weights), so a few defects do not bend the model.
    max_order : int
        Orders 1..max_order are compared by ``criterion`` ('bic' or 'aic').
    """
    f, m = field_and_mask(field, mask, name="field")
    lr = m if learn is None else (m & np.asarray(learn, dtype=bool))
    mu = float(np.mean(f[lr])) if lr.any() else 0.0
    g = np.where(m, f - mu, 0.0)
    rng = np.random.default_rng(rng)
    best = None
    crit = {}
    for order in range(1, max_order + 1):
        offs = neighbourhood(order, kind)
        # The design rows of the subsample only: the same rows as subsampling ``_design``.
        vv, uu = _design_pixels(lr, offs)
        n = vv.size
        if n <= len(offs) + 1:
            continue
        if n > max_samples:
            sel = rng.choice(n, max_samples, replace=False)
            vv, uu = vv[sel], uu[sel]
            n = max_samples
        X, y = _gather(g, vv, uu, offs), g[vv, uu]
        w = np.ones(n)
        for _ in range(4 if robust else 1):
            a = _solve(X, y, w, ridge)
            e = y - X @ a
            if not robust:
                break
            s = 1.4826 * _median_of_copy(np.abs(e)) + 1e-300
            k = 1.345 * s
            w = np.where(np.abs(e) <= k, 1.0, k / np.maximum(np.abs(e), 1e-300))
        # Huber weights bias a weighted mean square low; the MAD is consistent for
        # Gaussian driving noise and ignores the defects the weights were for.
        var = float((1.4826 * _median_of_copy(np.abs(e))) ** 2) if robust else float(np.mean(e * e))
        p = len(offs)
        score = n * np.log(max(var, 1e-300)) + (p * np.log(n) if criterion == "bic" else 2 * p)
        crit[order] = float(score)
        if best is None or score < best[0]:
            best = (score, order, offs, a, var)
    if best is None:
        offs = neighbourhood(1, kind)
        return ARModel(offs, np.zeros(len(offs)), mu, 0.0, 1, kind, crit)
    _, order, offs, a, var = best
    return ARModel(offs, a, mu, var, order, kind, crit)


def ar_residual(field, model: ARModel, mask=None) -> np.ndarray:
    """Prediction-error map ``e = f - sum a_k f(x + o_k)`` (NaN where not predictable)."""
    f, m = field_and_mask(field, mask, name="field")
    g = np.where(m, f - model.mean, 0.0)
    H, W = g.shape
    pred = np.zeros((H, W))
    ok = m.copy()
    for (dv, du), a in zip(model.offsets, model.coef):
        src = (slice(max(0, dv), H + min(0, dv)), slice(max(0, du), W + min(0, du)))
        dst = (slice(max(0, -dv), H + min(0, -dv)), slice(max(0, -du), W + min(0, -du)))
        # In place on the overlap: outside it the neighbour is off the image, the pixel is
        # not predictable (ok False) and its prediction is never read.
        pred[dst] += a * g[src]
        ok[dst] &= m[src]
        _clear_outside(ok, dst)
    return np.where(ok, g - pred, np.nan)


def _clear_outside(a, box):
    """Set ``a`` False outside the (row slice, column slice) ``box``."""
    rs, cs = box
    a[:rs.start] = False
    a[rs.stop:] = False
    a[:, :cs.start] = False
    a[:, cs.stop:] = False


def local_energy(residual, sigma_px: float = 2.0) -> np.ndarray:
    """Local mean of the squared prediction error (Gaussian window)."""
    e = np.asarray(residual, dtype=np.float64)
    m = np.isfinite(e)
    return masked_gaussian(np.where(m, e * e, 0.0), m, sigma_px)


def local_contrast(field, mask=None, sigma_px: float = 2.0) -> np.ndarray:
    """Local standard deviation (Gaussian window): the contrast an AR model can miss."""
    f, m = field_and_mask(field, mask, name="field")
    mean, sq = masked_gaussians((f, np.where(m, f * f, 0.0)), m, sigma_px)   # one weight image for both
    return np.sqrt(np.maximum(sq - mean * mean, 0.0))
