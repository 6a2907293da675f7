"""Shared helpers of the feature extractors: masked smoothing, tiling; grid derivatives
come from ``defectkit._grid``, input validation from ``defectkit._validation``."""

from __future__ import annotations

import cv2
import numpy as np

from defectkit._grid import grid_gradient, grid_jacobian, px_per_mm

__all__ = ["masked_gaussian", "masked_gaussians", "grid_gradient", "grid_jacobian", "px_per_mm", "tile_index", "median_mad"]

#: 1.4826 MAD estimates the standard deviation of normal data.
MAD_TO_SIGMA = 1.4826


def median_mad(a, axis=None):
    """Median and ``1.4826 MAD`` (the normal-consistent robust scale) of ``a`` along ``axis``.

    The one robust-scale kernel: ``robust_z`` (dense maps) and ``RobustZScaler`` (tile
    features, a pipeline step) both call it and differ only in what a zero scale becomes.
    """
    if axis is None:
        return _median_mad_flat(a)
    med = np.median(a, axis=axis)
    dev = np.abs(a - (med if axis is None else np.expand_dims(med, axis)))
    return med, MAD_TO_SIGMA * np.median(dev, axis=axis)


def _median_inplace(x):
    """``np.median`` of a finite 1-D float array, partitioning ``x`` itself (or a part)."""
    n = x.size
    k = n // 2
    if n % 2:
        return _order_stats(x, (k,))[0]
    a, b = _order_stats(x, (k - 1, k))
    return (a + b) / 2.0          # np.median's mean of the two middle values


def _median_of_copy(x):
    """``np.median(x)`` of a 1-D float64 array the caller no longer needs (partitioned)."""
    if x.size and np.isfinite(x).all():
        return _median_inplace(x)
    return np.median(x)


#: Least size from which :func:`_order_stats` narrows by a sample before selecting.
_NARROW_MIN = 1 << 15


def _order_stats(x, ks):
    """The ``ks``-th smallest values of a finite 1-D float array (``np.partition(x, ks)[ks]``).

    Large arrays are narrowed first: a sorted sample of a few thousand elements brackets
    the wanted ranks, one pass counts the elements below the bracket and extracts those
    inside (a few per cent), and only those are partitioned. The values are exact whatever
    the sample: when the bracket misses a rank (an unrepresentative sample, many ties at
    its ends), the whole array is partitioned instead. Two passes of comparisons cost a
    fraction of introselect on a megapixel.
    """
    n = x.size
    if n >= _NARROW_MIN:
        step = n // 4096
        sample = np.sort(x[::step])
        m = sample.size
        # The ranks' positions in the sample, with a margin of ~6 standard deviations of a
        # sample quantile (sqrt(m) / 2 positions) on either side.
        margin = 3 * int(np.sqrt(m)) + 8
        i0 = max(0, int(min(ks) * m // n) - margin)
        i1 = min(m - 1, int(max(ks) * m // n) + margin)
        lo, hi = sample[i0], sample[i1]
        below = x < lo
        n_below = int(np.count_nonzero(below))
        inside = x[~below & (x <= hi)]
        if n_below <= min(ks) and max(ks) < n_below + inside.size:
            kk = tuple(k - n_below for k in ks)
            inside.partition(kk)
            return [inside[k] for k in kk]
    x.partition(tuple(ks))
    return [x[k] for k in ks]


def _median_mad_flat(a, *, overwrite: bool = False):
    """Median and 1.4826 MAD of every element of ``a``; ``overwrite`` lets a float64
    array the caller no longer needs (a boolean-index copy) be partitioned itself."""
    if overwrite and isinstance(a, np.ndarray) and a.dtype == np.float64 and a.ndim == 1:
        x = a
    else:
        x = np.array(a, dtype=np.float64).ravel()       # one working copy, partitioned in place
    if x.size == 0 or not np.isfinite(x).all():
        med = np.median(a)
        return med, MAD_TO_SIGMA * np.median(np.abs(a - med))
    med = _median_inplace(x)
    np.subtract(x, med, out=x)
    np.abs(x, out=x)
    return med, MAD_TO_SIGMA * _median_inplace(x)


def _gaussian(a, sigma):
    k = 2 * int(4.0 * sigma + 0.5) + 1
    return cv2.GaussianBlur(a, (k, k), sigma, borderType=cv2.BORDER_CONSTANT)


def masked_gaussian(image, mask, sigma_px: float):
    """Normalised convolution: a Gaussian average over valid pixels only (NaN elsewhere).

    ``sigma_px`` <= 0 returns the field unchanged (masked). Invalid pixels never leak
    into valid ones, and no NaN appears inside the mask. Wide kernels (sigma >= 6 px) run
    on an area-averaged grid decimated by ``sigma / 3`` and are interpolated back: the
    result is smooth at that scale, so this costs nothing visible and saves most of the
    time of a 1 MP field.
    """
    return masked_gaussians((image,), mask, sigma_px)[0]


def masked_gaussians(images, mask, sigma_px: float) -> list:
    """:func:`masked_gaussian` of several fields under one mask, value for value.

    The weight image's blur, its decimation and the interpolation maps depend on the
    mask and the width only: fields smoothed together (the two slope components, a
    field and its square) share them instead of computing each twice.
    """
    mask = np.asarray(mask)
    imgs = [np.where(mask, image, 0.0) for image in images]
    if sigma_px <= 0:
        return [np.where(mask, img, np.nan) for img in imgs]
    w = mask.astype(np.float64)
    H, W = mask.shape
    f = int(sigma_px // 3) if sigma_px >= 6 else 1
    if f > 1 and min(H, W) // f >= 4:
        hs, ws = H // f, W // f
        # Box means of f x f blocks (the decimation's own blur, variance (f^2 - 1) / 12 px^2).
        box = lambda a: a[:hs * f, :ws * f].reshape(hs, f, ws, f).mean(axis=(1, 3))  # noqa: E731
        sig_c = np.sqrt(max(sigma_px ** 2 - (f * f - 1) / 12.0, 0.25)) / f
        # Coarse sample (i, j) sits at fine pixel f*i + (f-1)/2: map it back exactly.
        xs = ((np.arange(W) - (f - 1) / 2.0) / f).astype(np.float32)
        ys = ((np.arange(H) - (f - 1) / 2.0) / f).astype(np.float32)
        mx, my = np.meshgrid(xs, ys)
        # One fixed-point map for every remap: what cv2.remap derives from float maps
        # on each call (the same table, so the same values).
        m1, m2 = cv2.convertMaps(mx, my, cv2.CV_16SC2)
        up = lambda a: cv2.remap(_gaussian(box(a), sig_c), m1, m2, cv2.INTER_LINEAR,  # noqa: E731
                                 borderMode=cv2.BORDER_REPLICATE)
    else:
        up = lambda a: _gaussian(a, sigma_px)  # noqa: E731
    ww = up(w)
    keep = mask & (ww > 1e-12)
    out = []
    with np.errstate(invalid="ignore", divide="ignore"):
        for img in imgs:
            s = up(img)
            np.divide(s, ww, out=s)
            out.append(np.where(keep, s, np.nan))
    return out


def tile_index(shape, tile: int):
    """Tile number of every pixel, the tile grid shape and each tile's box ``(u0, v0, u1, v1)``.

    Tiles are ``tile`` px squares in row-major order; the ragged remainder at the right
    and bottom borders (fewer than ``tile`` px) joins the last column and row of tiles, so
    every pixel lies in exactly one tile and the whole field is judged. Border tiles are
    then up to ``2 tile - 1`` px wide.
    """
    H, W = shape
    ny, nx = max(H // tile, 1), max(W // tile, 1)
    ti = np.minimum(np.arange(H) // tile, ny - 1)
    tj = np.minimum(np.arange(W) // tile, nx - 1)
    idx = ti[:, None] * nx + tj[None, :]
    v0 = np.arange(ny) * tile
    u0 = np.arange(nx) * tile
    v1 = np.append(v0[1:], H)
    u1 = np.append(u0[1:], W)
    jj, ii = np.meshgrid(np.arange(nx), np.arange(ny))
    boxes = np.stack([u0[jj.ravel()], v0[ii.ravel()], u1[jj.ravel()], v1[ii.ravel()]], 1)
    return idx, (ny, nx), boxes
