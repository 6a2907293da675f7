"""Derivatives on the camera's pixel grid, the grid's footprint on the part, and bilinear
sampling between its nodes.

One implementation for geometry (heights from slopes, the decoded map at projected
points), features (curvature, scales in mm), inspection (defect areas in mm²), the FEM
solvers (slopes at mesh nodes) and the implicit surface (heights between grid lines).
"""

from __future__ import annotations

import numpy as np

__all__ = ["grid_gradient", "grid_jacobian", "px_per_mm", "pixel_area_mm2", "bilinear"]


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
    f = np.moveaxis(f, axis, -1)
    out = np.full(f.shape, np.nan)
    if f.shape[-1] >= 2:
        fwd = f[..., 1:] - f[..., :-1]
        c = 0.5 * (fwd[..., 1:] + fwd[..., :-1])
        out[..., 1:-1] = np.where(np.isnan(c), np.where(np.isnan(fwd[..., 1:]), fwd[..., :-1], fwd[..., 1:]), c)
        out[..., 0] = fwd[..., 0]
        out[..., -1] = fwd[..., -1]
    return np.moveaxis(out, -1, axis)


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
    xu, xv = grid_gradient(xy[..., 0])
    yu, yv = grid_gradient(xy[..., 1])
    det = xu * yv - xv * yu
    with np.errstate(invalid="ignore", divide="ignore"):
        # J^-1 = [[yv, -xv], [-yu, xu]] / det (row-major: inv[..., row, col]).
        inv = np.stack([np.stack([yv / det, -xv / det], -1), np.stack([-yu / det, xu / det], -1)], -2)
    return inv


def _abs_det(inv):
    return np.abs(inv[..., 0, 0] * inv[..., 1, 1] - inv[..., 0, 1] * inv[..., 1, 0])


def px_per_mm(inv) -> float:
    """Median linear pixel density of the field (px per mm); NaN where nothing is finite."""
    det = _abs_det(inv)
    return float(np.sqrt(np.nanmedian(det))) if np.isfinite(det).any() else float("nan")


def pixel_area_mm2(inv) -> np.ndarray:
    """Each pixel's footprint on the part, mm²."""
    with np.errstate(divide="ignore"):
        return 1.0 / _abs_det(inv)
