"""Exact ray tracing of a perfect mirror seen through a pinhole camera (vectorised numpy).

Each sight ray is intersected with the analytic surface by Newton's method along the ray
(started on the prior plane), reflected about the analytic normal and intersected with the
screen plane. This is the exact forward model of deflectometry for a mirror in sharp
focus: no Monte Carlo, and truth (screen point, normal, position) to float64 precision.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from ..capture import Camera, Screen
from ..geometry import PartFrame, camera_to_screen, sight_rays

__all__ = ["Trace", "trace_mirror", "footprint_offsets"]


@dataclasses.dataclass(frozen=True)
class Trace:
    """Exact truth per ray: ``screen_xy`` (..., 2) screen px, ``normal`` (..., 3) unit,
    ``position`` (..., 3) mm, camera frame; NaN where the ray misses part or screen."""

    screen_xy: np.ndarray
    normal: np.ndarray
    position: np.ndarray


def footprint_offsets(n: int) -> np.ndarray:
    """``n x n`` sub-pixel offsets (px) covering a pixel's footprint evenly."""
    if n <= 1:
        return np.zeros((1, 2))
    o = (np.arange(n) + 0.5) / n - 0.5
    u, v = np.meshgrid(o, o)
    return np.stack([u.ravel(), v.ravel()], axis=1)


def trace_mirror(camera: Camera, screen: Screen, frame: PartFrame, surface, *, pixels=None,
                 extent_mm=None, iterations: int = 60) -> Trace:
    """Trace sight rays to a mirror surface and on to the screen.

    Parameters
    ----------
    camera, screen : Camera, Screen
        Pinhole camera (with distortion) and planar screen of the capture.
    frame : PartFrame
        Where the part sits: its surface is ``z_part = surface.height(x_part, y_part)``.
    surface : defectkit.synth.surfaces.Surface
        Analytic height and gradient, part frame, mm.
    pixels : (..., 2) array, optional
        Image points to trace (default: every pixel centre).
    extent_mm : (float, float), optional
        Half sizes of the part in part x and y; rays hitting outside see nothing.
    """
    d = sight_rays(camera, pixels)
    R, o = frame.R, frame.origin
    a = d @ R                          # ray direction in the part frame
    b = o @ R                          # camera centre at -b in the part frame
    with np.errstate(divide="ignore", invalid="ignore"):
        lam = b[2] / a[..., 2]         # start on the part's plane
        for _ in range(iterations):
            px = lam * a[..., 0] - b[0]
            py = lam * a[..., 1] - b[1]
            pz = lam * a[..., 2] - b[2]
            hx, hy = surface.gradient(px, py)
            f = pz - surface.height(px, py)
            fp = a[..., 2] - (hx * a[..., 0] + hy * a[..., 1])
            step = f / fp
            lam = lam - step
            if np.nanmax(np.abs(step) / np.abs(lam), initial=0.0) < 1e-15:
                break
        px = lam * a[..., 0] - b[0]
        py = lam * a[..., 1] - b[1]
        hx, hy = surface.gradient(px, py)
        n_part = np.stack([-hx, -hy, np.ones_like(hx)], axis=-1)
        n_part /= np.linalg.norm(n_part, axis=-1, keepdims=True)
        normal = n_part @ R.T
        x = d * lam[..., None]
        s = d / np.linalg.norm(d, axis=-1, keepdims=True)
        r = s - 2.0 * np.sum(s * normal, axis=-1, keepdims=True) * normal
        ns = screen.R_array[:, 2]
        mu = np.sum((screen.t_array - x) * ns, axis=-1) / (r @ ns)
        hit = x + mu[..., None] * r
        sxy = camera_to_screen(screen, hit)
    miss = ~(np.isfinite(lam) & (lam > 0) & np.isfinite(mu) & (mu > 0))
    if extent_mm is not None:
        miss |= (np.abs(px) > extent_mm[0]) | (np.abs(py) > extent_mm[1])
    W, H = screen.size_px
    miss |= ~((sxy[..., 0] >= -0.5) & (sxy[..., 0] <= W - 0.5) & (sxy[..., 1] >= -0.5) & (sxy[..., 1] <= H - 0.5))
    sxy[miss] = np.nan
    normal[miss] = np.nan
    x[miss] = np.nan
    return Trace(screen_xy=sxy, normal=normal, position=x)
