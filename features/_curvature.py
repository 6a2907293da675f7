"""Curvature of the surface from its normal field (seed §4.3: inclination and curvature).

For a surface given by its part-frame slopes ``p = dh/dx``, ``q = dh/dy`` the shape operator
is ``S = -(I + g g^T)^(-1) Hess(h) / w`` with ``g = (p, q)`` and ``w = sqrt(1 + |g|^2)``;
its eigenvalues are the principal curvatures, the mean curvature is half its trace,
``H = -div(g / w) / 2`` — half the divergence of the projected normal field — and the
Gaussian curvature ``K = det S``. Signs: positive where the surface is convex toward the
camera (a bump), negative in a dent. The Hessian comes from the slopes directly (no
integration) with the chain rule through each pixel's true footprint, so spacings are mm
and curvatures 1/mm.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy import ndimage

from defectkit._validation import as_float_image, combine_mask

from defectkit._grid import _diff2 as _diff

from ._utils import grid_jacobian, masked_gaussians, px_per_mm

__all__ = ["Curvature", "curvature", "curvature_scales", "whole_support", "MIN_HOLE_SUPPORT"]


@dataclasses.dataclass(frozen=True)
class Curvature:
    """Curvature maps, 1/mm, NaN outside the valid mask.

    Attributes
    ----------
    mean, gaussian : (H, W) arrays
        Mean curvature H (1/mm) and Gaussian curvature K (1/mm^2).
    k1, k2 : (H, W) arrays
        Principal curvatures, ``k1 >= k2`` (1/mm).
    curvedness : (H, W) array
        ``sqrt((k1^2 + k2^2) / 2)`` (1/mm), the magnitude regardless of shape.
    """

    mean: np.ndarray
    gaussian: np.ndarray
    k1: np.ndarray
    k2: np.ndarray
    curvedness: np.ndarray


def curvature(slopes, *, xy=None, spacing=None, mask=None, sigma_mm: float = 0.0, jacobian=None,
              density=None, maps=None) -> Curvature:
    """Curvatures from part-frame slopes.

    Parameters
    ----------
    slopes : (H, W, 2) array
        ``dh/dx, dh/dy`` in the part frame (``NormalField.slopes``).
    xy : (H, W, 2) array, optional
        Part-frame x, y of every pixel, mm (``frame.to_part(position)[..., :2]``): the true,
        non-uniform footprint. Either this or ``spacing``.
    spacing : (dx, dy), optional
        A uniform grid instead, mm (dx along columns, dy along rows; part y along rows).
    mask : (H, W) bool array, optional
    sigma_mm : float
        Gaussian smoothing of the slopes before differentiation, mm (the scale).
    jacobian : (H, W, 2, 2) array, optional
        ``grid_jacobian(xy)`` computed once for several calls on one field; with
        ``density`` given, also its four planes ``(inv00, inv01, inv10, inv11)`` as a tuple.
    density : float, optional
        ``px_per_mm(jacobian)``, when already known.
    maps : tuple of str, optional
        Only these of ``mean, gaussian, k1, k2, curvedness`` (the others are None):
        the same values, without forming what the caller does not read.
    """
    s = as_float_image(slopes, name="slopes", ndim=3)
    m = combine_mask(s, mask, data_name="slopes")
    p, q = s[..., 0], s[..., 1]
    if xy is None:
        if spacing is None:
            raise ValueError("give xy (the true footprint) or a uniform spacing")
        dx, dy = spacing
        H, W = p.shape
        v, u = np.mgrid[0:H, 0:W].astype(np.float64)
        xy = np.stack([u * dx, v * dy], -1)
    xy = np.asarray(xy, dtype=np.float64)
    m &= np.isfinite(xy).all(axis=-1)
    # Pixels per mm, for turning the scale into a filter width.
    inv = grid_jacobian(np.where(m[..., None], xy, np.nan)) if jacobian is None else jacobian
    sig_px = 0.0
    if sigma_mm > 0:
        if density is None:
            density = px_per_mm(inv)
        sig_px = float(sigma_mm * density) if np.isfinite(density) else 0.0
    names = ("mean", "gaussian", "k1", "k2", "curvedness")
    out = _smoothed_shape_operator(p, q, m, _inv_components(inv), sig_px, want=names if maps is None else tuple(maps))
    return Curvature(**{k: out.get(k) for k in names})


def _smoothed_shape_operator(p, q, m, inv, sig_px, want):
    """:func:`curvature`'s work once its mask, Jacobian planes and filter width are known
    (``feature_maps`` finds those once for all its scales): the slopes smoothed under one
    shared weight image, then :func:`_shape_operator`."""
    p, q = masked_gaussians((p, q), m, sig_px)
    return _shape_operator(p, q, m, inv, want=want)


#: Least share of a pixel's smoothing weight that must fall on valid pixels, counted
#: against the field with its interior holes filled, for its smoothed curvature to stand.
MIN_HOLE_SUPPORT = 0.9


def whole_support(m, sig_px):
    """Where a smoothing of ``sig_px`` px rests on (nearly) its whole kernel: False within
    about a kernel's width of an interior hole of the mask ``m`` (an undecodable pocket),
    True elsewhere, the field's outline included.

    The normalised convolution beside a hole averages one side's texture only: its value
    changes over a pixel or two at the rim, and the derivative of that change is
    curvature the surface does not have (at 1.2 mm, 5 robust z at the rim of a 1.4 mm
    pocket, issue 17), where the whole kernel averages the texture away. The outline (the
    frame's edge, the part's rim) is left alone: models are fitted with it, and it bounds
    the part rather than lying inside it. :func:`curvature` itself is unchanged (its
    values are pinned by ``FEATURES_VERSION``); the inline inspection drops these pixels
    from the smoothed curvature maps before taking tile statistics.

    Parameters
    ----------
    m : (H, W) bool array
        The valid mask the slopes were smoothed under.
    sig_px : float
        The smoothing's width, px of that field.

    Returns
    -------
    (H, W) bool array
    """
    m = np.asarray(m, bool)
    if sig_px <= 0:
        return np.ones(m.shape, bool)
    filled = ndimage.binary_fill_holes(m)
    if not (filled & ~m).any():
        return np.ones(m.shape, bool)
    w_m, w_f = masked_gaussians((m.astype(np.float64), filled.astype(np.float64)), filled, sig_px)
    with np.errstate(invalid="ignore"):
        return ~filled | (w_m >= MIN_HOLE_SUPPORT * w_f)


def _inv_components(inv):
    """The four ``inv[..., r, c]`` planes as C-contiguous arrays (00, 01, 10, 11)."""
    if isinstance(inv, tuple):
        return inv
    return tuple(np.ascontiguousarray(inv[..., r, c]) for r in (0, 1) for c in (0, 1))


#: Elements per chunk of the pointwise shape-operator algebra: its dozen temporaries
#: then stay in cache instead of streaming a field-sized array each.
_CHUNK = 1 << 14


def _shape_operator(p, q, m, inv, want=("mean", "curvedness")):
    """The shape-operator maps named in ``want`` from smoothed slopes ``p, q`` (NaN
    outside), the valid mask and the inverse Jacobian planes; NaN where not defined.

    Same formulas, in the same order, as the version-2 code: elementwise, so evaluating
    them row block by row block changes no value.
    """
    i00, i01, i10, i11 = inv
    H, W = p.shape
    res = {k: np.empty((H, W)) for k in want}
    rows = max(1, _CHUNK // max(W, 1))
    for r0 in range(0, H, rows):
        sl = slice(r0, min(H, r0 + rows))
        P, Q = p[sl], q[sl]
        # The derivatives of this block only, the row derivative from the block and one
        # row of halo either side: the central differences and their one-sided fallbacks
        # read the same neighbours as on the whole field (the field's first and last rows
        # are the halo's too), so the values are the same, computed in cache.
        Pu, Qu = _diff(P, 1), _diff(Q, 1)
        h0, h1 = max(0, r0 - 1), min(H, sl.stop + 1)
        Pv = _diff(p[h0:h1], 0)[r0 - h0:r0 - h0 + (sl.stop - r0)]
        Qv = _diff(q[h0:h1], 0)[r0 - h0:r0 - h0 + (sl.stop - r0)]
        I00, I01, I10, I11 = i00[sl], i01[sl], i10[sl], i11[sl]
        # Chain rule: [f_x, f_y] = [f_u, f_v] @ inv.
        px = Pu * I00 + Pv * I10
        py = Pu * I01 + Pv * I11
        qx = Qu * I00 + Qv * I10
        qy = Qu * I01 + Qv * I11
        hxy = 0.5 * (py + qx)              # symmetrise: the slopes may carry a little curl
        w2 = 1.0 + P * P + Q * Q
        w = np.sqrt(w2)
        # S = -(I + g g^T)^{-1} Hess / w, with (I + g g^T)^{-1} = I - g g^T / w^2.
        a00, a01, a11 = 1 - P * P / w2, -P * Q / w2, 1 - Q * Q / w2
        s00 = -(a00 * px + a01 * hxy) / w
        s01 = -(a00 * hxy + a01 * qy) / w
        s10 = -(a01 * px + a11 * hxy) / w
        s11 = -(a01 * hxy + a11 * qy) / w
        mean = 0.5 * (s00 + s11)
        gauss = s00 * s11 - s01 * s10
        disc = np.sqrt(np.maximum(mean * mean - gauss, 0.0))
        k1, k2 = mean + disc, mean - disc
        bad = ~(m[sl] & np.isfinite(mean) & np.isfinite(gauss))
        vals = {"mean": mean, "gaussian": gauss, "k1": k1, "k2": k2}
        if "curvedness" in want:
            vals["curvedness"] = np.sqrt(0.5 * (k1 * k1 + k2 * k2))
        for k in want:
            a = vals[k]
            a[bad] = np.nan
            res[k][sl] = a
    return res


def curvature_scales(slopes, scales_mm, **kwargs) -> dict:
    """:func:`curvature` at several smoothing scales: ``{sigma_mm: Curvature}``."""
    return {float(s): curvature(slopes, sigma_mm=float(s), **kwargs) for s in scales_mm}

