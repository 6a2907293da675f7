"""Analytic surfaces in the part frame: height ``h(x, y)`` (mm) and its exact gradient.

Nominal shapes (plane, sphere, cylinder, paraboloid, saddle) and local deviations (a
Gaussian dent or bump) compose by addition, so a defect sits on any nominal shape and its
truth height and slope are known analytically.
"""

from __future__ import annotations

import dataclasses

import numpy as np

__all__ = ["Surface", "Plane", "Sphere", "Cylinder", "Paraboloid", "Saddle", "GaussianDent", "Sum"]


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
