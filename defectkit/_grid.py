"""Derivatives on the camera's pixel grid, the grid's footprint on the part, and bilinear
sampling between its nodes.

One implementation for geometry (heights from slopes, the decoded map at projected
points), features (curvature, scales in mm), inspection (defect areas in mm²), the FEM
solvers (slopes at mesh nodes) and the implicit surface (heights between grid lines).
"""

from __future__ import annotations

import numpy as np

__all__ = ["grid_gradient", "grid_jacobian", "jacobian_planes", "px_per_mm", "pixel_area_mm2", "bilinear"]


def bilinear(field, u, v, *, outside: str = "nan") -> np.ndarray:
    """Sample a grid field at fractional node positions, bilinearly.

    Parameters
    ----------
    field : (H, W, ...) array
        Values at the nodes; trailing axes are components, sampled alike.
    u, v : arrays of one shape S
        Column and row positions in node units (node ``(i, j)`` sits at ``u = j, v = i``).
    outside : {'nan', 'clamp'}
        Positions off ``[0, W-1] x [0, H-1]`` (or not finite) give NaN, or are clamped to
        the border (``scipy.ndimage.map_coordinates(order=1, mode='nearest')``).

    Returns
    -------
    (*S, ...) float64 array
        A NaN node contaminates the samples of its four cells.
    """
    f = np.asarray(field, dtype=np.float64)
    H, W = f.shape[:2]
    u = np.asarray(u, dtype=np.float64)
    v = np.asarray(v, dtype=np.float64)
    if outside == "clamp":
        inside = None
        u, v = np.clip(u, 0, W - 1), np.clip(v, 0, H - 1)
    elif outside == "nan":
        inside = np.isfinite(u) & np.isfinite(v) & (u >= 0) & (v >= 0) & (u <= W - 1) & (v <= H - 1)
        u, v = np.where(inside, u, 0.0), np.where(inside, v, 0.0)
    else:
        raise ValueError(f"outside must be 'nan' or 'clamp', got {outside!r}")
    u0 = np.clip(np.floor(u), 0, max(W - 2, 0)).astype(np.intp)
    v0 = np.clip(np.floor(v), 0, max(H - 2, 0)).astype(np.intp)
    u1 = np.minimum(u0 + 1, W - 1)
    v1 = np.minimum(v0 + 1, H - 1)
    comp = (1,) * (f.ndim - 2)
    du = (u - u0).reshape(u.shape + comp)
    dv = (v - v0).reshape(v.shape + comp)
    out = (f[v0, u0] * (1 - du) * (1 - dv) + f[v0, u1] * du * (1 - dv)
           + f[v1, u0] * (1 - du) * dv + f[v1, u1] * du * dv)
    return out if inside is None else np.where(inside.reshape(inside.shape + comp), out, np.nan)


def _diff(f, axis):
    """Central differences, one-sided at edges and next to NaN."""
    f = np.asarray(f)
    if f.ndim == 2 and f.dtype == np.float64:
        return _diff2(f, axis)
    f = np.moveaxis(f, axis, -1)
    out = np.full(f.shape, np.nan)
    if f.shape[-1] >= 2:
        fwd = f[..., 1:] - f[..., :-1]
        c = 0.5 * (fwd[..., 1:] + fwd[..., :-1])
        out[..., 1:-1] = np.where(np.isnan(c), np.where(np.isnan(fwd[..., 1:]), fwd[..., :-1], fwd[..., 1:]), c)
        out[..., 0] = fwd[..., 0]
        out[..., -1] = fwd[..., -1]
    return np.moveaxis(out, -1, axis)


def _diff2(f, axis):
    """:func:`_diff` of a 2-D field, value for value, without its axis moves and nested
    ``where``: the one-sided fallbacks are patched only where the central difference is
    NaN (a few pixels next to holes), which is what makes a 1 MP field several times
    cheaper."""
    H, W = f.shape
    out = np.empty((H, W))
    if (W if axis == 1 else H) < 2:
        out.fill(np.nan)
        return out
    if axis == 1:
        fwd = f[:, 1:] - f[:, :-1]
        inner, a, b = out[:, 1:-1], fwd[:, 1:], fwd[:, :-1]
    else:
        fwd = f[1:] - f[:-1]
        inner, a, b = out[1:-1], fwd[1:], fwd[:-1]
    np.add(a, b, out=inner)
    inner *= 0.5                          # 0.5 * (a + b), as _diff: the same rounding
    bad = np.nonzero(np.isnan(inner))
    av, bv = a[bad], b[bad]
    inner[bad] = np.where(np.isnan(av), bv, av)
    if axis == 1:
        out[:, 0], out[:, -1] = fwd[:, 0], fwd[:, -1]
    else:
        out[0], out[-1] = fwd[0], fwd[-1]
    return out


def grid_gradient(f):
    """``(df/du, df/dv)``: derivatives along columns and rows, per pixel."""
    return _diff(f, 1), _diff(f, 0)


def grid_jacobian(xy):
    """Inverse Jacobian of the pixel grid -> part-frame map, for the chain rule.

    ``xy`` (H, W, 2) part coordinates of every pixel (mm). With ``J = d(x, y)/d(u, v)``
    (rows x, y; columns u, v) the chain rule reads ``[f_u, f_v] = [f_x, f_y] @ J``; this
    returns ``inv = J^-1`` (H, W, 2, 2), so ``[f_x, f_y] = [f_u, f_v] @ inv`` and
    derivatives respect each pixel's true footprint, sheared and rotated ones included.
    """
    planes = jacobian_planes(xy)
    inv = np.empty(planes[0].shape + (2, 2))
    for k, a in enumerate(planes):
        inv[..., k // 2, k % 2] = a
    return inv


def jacobian_planes(xy, mask=None):
    """:func:`grid_jacobian`'s four planes ``(inv00, inv01, inv10, inv11)``, each a
    C-contiguous (H, W) array, the same values.

    ``mask`` (H, W) bool, optional: positions outside it are NaN first (what callers of
    ``grid_jacobian(np.where(mask[..., None], xy, np.nan))`` do), without the (H, W, 2)
    temporary. The planes are what the chain rule reads; the stacked (H, W, 2, 2) array
    costs a copy per plane on the way in and on the way out.
    """
    xy = np.asarray(xy)
    x, y = xy[..., 0], xy[..., 1]
    if mask is not None:
        x, y = np.where(mask, x, np.nan), np.where(mask, y, np.nan)
    xu, xv = grid_gradient(x)
    yu, yv = grid_gradient(y)
    det = xu * yv - xv * yu
    with np.errstate(invalid="ignore", divide="ignore"):
        # J^-1 = [[yv, -xv], [-yu, xu]] / det (row-major: inv[..., row, col]).
        np.negative(xv, out=xv)
        np.negative(yu, out=yu)
        return yv / det, xv / det, yu / det, xu / det


def _abs_det(inv):
    """``|det inv|`` of an (H, W, 2, 2) array or of its four :func:`jacobian_planes`."""
    i00, i01, i10, i11 = inv if isinstance(inv, tuple) else (inv[..., r, c] for r in (0, 1) for c in (0, 1))
    return np.abs(i00 * i11 - i01 * i10)


def px_per_mm(inv) -> float:
    """Median linear pixel density of the field (px per mm); NaN where nothing is finite."""
    det = _abs_det(inv)
    return float(np.sqrt(np.nanmedian(det))) if np.isfinite(det).any() else float("nan")


def pixel_area_mm2(inv) -> np.ndarray:
    """Each pixel's footprint on the part, mm²."""
    with np.errstate(divide="ignore"):
        return 1.0 / _abs_det(inv)
