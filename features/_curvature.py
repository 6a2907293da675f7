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

from defectkit._validation import as_float_image, combine_mask

from ._utils import grid_gradient, grid_jacobian, masked_gaussian, px_per_mm

__all__ = ["Curvature", "curvature", "curvature_scales"]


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


def curvature(slopes, *, xy=None, spacing=None, mask=None, sigma_mm: float = 0.0, jacobian=None) -> Curvature:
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
        ``grid_jacobian(xy)`` computed once for several calls on one field.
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
        density = px_per_mm(inv)
        sig_px = float(sigma_mm * density) if np.isfinite(density) else 0.0
    p = masked_gaussian(p, m, sig_px)
    q = masked_gaussian(q, m, sig_px)
    pu, pv = grid_gradient(p)
    qu, qv = grid_gradient(q)
    # Chain rule: [f_x, f_y] = [f_u, f_v] @ inv.
    px = pu * inv[..., 0, 0] + pv * inv[..., 1, 0]
    py = pu * inv[..., 0, 1] + pv * inv[..., 1, 1]
    qx = qu * inv[..., 0, 0] + qv * inv[..., 1, 0]
    qy = qu * inv[..., 0, 1] + qv * inv[..., 1, 1]
    hxy = 0.5 * (py + qx)              # symmetrise: the slopes may carry a little curl
    w2 = 1.0 + p * p + q * q
    w = np.sqrt(w2)
    # S = -(I + g g^T)^{-1} Hess / w, with (I + g g^T)^{-1} = I - g g^T / w^2.
    a00, a01, a11 = 1 - p * p / w2, -p * q / w2, 1 - q * q / w2
    s00 = -(a00 * px + a01 * hxy) / w
    s01 = -(a00 * hxy + a01 * qy) / w
    s10 = -(a01 * px + a11 * hxy) / w
    s11 = -(a01 * hxy + a11 * qy) / w
    mean = 0.5 * (s00 + s11)
    gauss = s00 * s11 - s01 * s10
    disc = np.sqrt(np.maximum(mean * mean - gauss, 0.0))
    k1, k2 = mean + disc, mean - disc
    curved = np.sqrt(0.5 * (k1 * k1 + k2 * k2))
    bad = ~(m & np.isfinite(mean) & np.isfinite(gauss))
    for a in (mean, gauss, k1, k2, curved):
        a[bad] = np.nan
    return Curvature(mean=mean, gaussian=gauss, k1=k1, k2=k2, curvedness=curved)


def curvature_scales(slopes, scales_mm, **kwargs) -> dict:
    """:func:`curvature` at several smoothing scales: ``{sigma_mm: Curvature}``."""
    return {float(s): curvature(slopes, sigma_mm=float(s), **kwargs) for s in scales_mm}
