"""Analytic surfaces in the part frame: height ``h(x, y)`` (mm) and its exact gradient.

Nominal shapes (plane, sphere, cylinder, paraboloid, saddle) and local deviations (a
Gaussian dent or bump) compose by addition, so a defect sits on any nominal shape and its
truth height and slope are known analytically.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy.interpolate import RectBivariateSpline

__all__ = ["Surface", "Plane", "Sphere", "Cylinder", "Paraboloid", "Saddle", "GaussianDent", "Sum", "HeightMap"]


class Surface:
    """Base: ``height(x, y)`` and ``gradient(x, y) -> (h_x, h_y)``, part frame, mm."""

    def height(self, x, y):
        raise NotImplementedError

    def gradient(self, x, y):
        raise NotImplementedError

    def __add__(self, other: "Surface") -> "Surface":
        return Sum((self, other))


@dataclasses.dataclass(frozen=True)
class Sum(Surface):
    parts: tuple

    def height(self, x, y):
        return sum(p.height(x, y) for p in self.parts)

    def gradient(self, x, y):
        gs = [p.gradient(x, y) for p in self.parts]
        return sum(g[0] for g in gs), sum(g[1] for g in gs)

    def __add__(self, other):
        return Sum(self.parts + (other,))


@dataclasses.dataclass(frozen=True)
class Plane(Surface):
    """``h = a x + b y`` (a tilt; zero by default)."""

    a: float = 0.0
    b: float = 0.0

    def height(self, x, y):
        return self.a * np.asarray(x, dtype=float) + self.b * np.asarray(y, dtype=float)

    def gradient(self, x, y):
        x = np.asarray(x, dtype=float)
        return np.full_like(x, self.a), np.full_like(x, self.b)


@dataclasses.dataclass(frozen=True)
class Sphere(Surface):
    """Sphere of radius R through the origin, convex toward the camera unless ``concave``."""

    radius: float
    concave: bool = False

    def height(self, x, y):
        r2 = np.asarray(x, float) ** 2 + np.asarray(y, float) ** 2
        h = np.sqrt(self.radius ** 2 - r2) - self.radius
        return -h if self.concave else h

    def gradient(self, x, y):
        x = np.asarray(x, float)
        y = np.asarray(y, float)
        s = np.sqrt(self.radius ** 2 - x * x - y * y)
        gx, gy = -x / s, -y / s
        return (-gx, -gy) if self.concave else (gx, gy)


@dataclasses.dataclass(frozen=True)
class Cylinder(Surface):
    """Cylinder of radius R with its axis along part x or y, convex unless ``concave``."""

    radius: float
    axis: str = "y"
    concave: bool = False

    def height(self, x, y):
        c = np.asarray(x if self.axis == "y" else y, float)
        h = np.sqrt(self.radius ** 2 - c * c) - self.radius
        return -h if self.concave else h

    def gradient(self, x, y):
        x = np.asarray(x, float)
        y = np.asarray(y, float)
        c = x if self.axis == "y" else y
        g = -c / np.sqrt(self.radius ** 2 - c * c)
        g = -g if self.concave else g
        z = np.zeros_like(g)
        return (g, z) if self.axis == "y" else (z, g)


@dataclasses.dataclass(frozen=True)
class Paraboloid(Surface):
    """``h = -(x^2 / 2 Rx + y^2 / 2 Ry)`` (curvatures 1/Rx, 1/Ry at the apex)."""

    rx: float
    ry: float

    def height(self, x, y):
        return -(np.asarray(x, float) ** 2 / (2 * self.rx) + np.asarray(y, float) ** 2 / (2 * self.ry))

    def gradient(self, x, y):
        return -np.asarray(x, float) / self.rx, -np.asarray(y, float) / self.ry


@dataclasses.dataclass(frozen=True)
class Saddle(Surface):
    """``h = (x^2 - y^2) / 2R``: Gaussian curvature -1/R^2 at the origin."""

    radius: float

    def height(self, x, y):
        return (np.asarray(x, float) ** 2 - np.asarray(y, float) ** 2) / (2 * self.radius)

    def gradient(self, x, y):
        return np.asarray(x, float) / self.radius, -np.asarray(y, float) / self.radius


@dataclasses.dataclass(frozen=True)
class GaussianDent(Surface):
    """``h = -depth exp(-r^2 / 2 sigma^2)``: a dent (depth > 0) or bump (depth < 0).

    ``depth_um`` in µm, ``sigma_mm`` the Gaussian sigma (the format's ``radius_mm``).
    """

    center: tuple
    sigma_mm: float
    depth_um: float

    def _e(self, x, y):
        dx = np.asarray(x, float) - self.center[0]
        dy = np.asarray(y, float) - self.center[1]
        return dx, dy, np.exp(-(dx * dx + dy * dy) / (2 * self.sigma_mm ** 2))

    def height(self, x, y):
        return -self.depth_um * 1e-3 * self._e(x, y)[2]

    def gradient(self, x, y):
        dx, dy, e = self._e(x, y)
        k = self.depth_um * 1e-3 * e / self.sigma_mm ** 2
        return k * dx, k * dy


class HeightMap(Surface):
    """A free-form part: heights on a regular grid (mm), bicubic-spline interpolated.

    The gradient is the spline's own derivative, so tracing and mesh normals agree with the
    heights exactly. Outside the grid the surface continues with its edge values.

    Parameters
    ----------
    heights : (ny, nx) array
        Heights, mm, at part-frame points ``x = x0 + j dx``, ``y = y0 + i dy``.
    spacing_mm : (dx, dy)
    origin_mm : (x0, y0), optional
        Default: the grid centred on the part frame's origin.
    """

    def __init__(self, heights, spacing_mm, origin_mm=None):
        h = np.asarray(heights, dtype=np.float64)
        if h.ndim != 2 or min(h.shape) < 4 or not np.isfinite(h).all():
            raise ValueError("heights must be a finite 2-D grid of at least 4 x 4")
        ny, nx = h.shape
        dx, dy = spacing_mm
        x0, y0 = origin_mm if origin_mm is not None else (-(nx - 1) * dx / 2, -(ny - 1) * dy / 2)
        self.x = x0 + dx * np.arange(nx)
        self.y = y0 + dy * np.arange(ny)
        self._spl = RectBivariateSpline(self.y, self.x, h, kx=3, ky=3)

    def _clip(self, x, y):
        x = np.clip(np.asarray(x, float), self.x[0], self.x[-1])
        y = np.clip(np.asarray(y, float), self.y[0], self.y[-1])
        return x, y

    def height(self, x, y):
        x, y = self._clip(x, y)
        return self._spl.ev(y, x)

    def gradient(self, x, y):
        xc, yc = self._clip(x, y)
        inside_x = (np.asarray(x, float) >= self.x[0]) & (np.asarray(x, float) <= self.x[-1])
        inside_y = (np.asarray(y, float) >= self.y[0]) & (np.asarray(y, float) <= self.y[-1])
        gx = np.where(inside_x, self._spl.ev(yc, xc, dy=1), 0.0)
        gy = np.where(inside_y, self._spl.ev(yc, xc, dx=1), 0.0)
        return gx, gy
