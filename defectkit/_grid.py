"""Derivatives on the camera's pixel grid, and the grid's footprint on the part.

One implementation for geometry (heights from slopes), features (curvature, scales in mm)
and inspection (defect areas in mm²).
"""

from __future__ import annotations

import numpy as np

__all__ = ["grid_gradient", "grid_jacobian", "px_per_mm", "pixel_area_mm2"]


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
