"""Defects and good-surface textures as analytic height fields (part frame, mm).

Every profile has an exact gradient, so the mirror tracer and the mesh normals are exact
and truth slopes match the analytic profile. Heights are given in µm at the API, as
inspection specifications state them, and returned in mm.

``mask(x, y)`` marks where the defect's height exceeds 10 % of its peak (a scratch: within
its width), as the capture format's ``defect_mask`` requires.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from .surfaces import Surface

__all__ = ["Dent", "Bump", "Crater", "Scratch", "Pore", "Inclusion", "Sag", "Waviness", "OrangePeel"]


class _Defect(Surface):
    """A defect profile: ``peak_mm`` is its largest |height|; ``mask`` where |h| > 10 % of it."""

    def peak_mm(self) -> float:
        raise NotImplementedError

    def mask(self, x, y):
        return np.abs(self.height(x, y)) > 0.1 * self.peak_mm()


@dataclasses.dataclass(frozen=True)
class _Radial(_Defect):
    center: tuple
    radius_mm: float
    depth_um: float

    def _d(self, x, y):
        return np.asarray(x, float) - self.center[0], np.asarray(y, float) - self.center[1]

    def peak_mm(self) -> float:
        return abs(self.depth_um) * 1e-3


@dataclasses.dataclass(frozen=True)
class Dent(_Radial):
    """Gaussian dent: ``h = -d exp(-r^2 / 2 sigma^2)``, ``radius_mm`` = sigma."""

    def height(self, x, y):
        dx, dy = self._d(x, y)
        return -self.depth_um * 1e-3 * np.exp(-(dx * dx + dy * dy) / (2 * self.radius_mm ** 2))

    def gradient(self, x, y):
        dx, dy = self._d(x, y)
        k = self.depth_um * 1e-3 * np.exp(-(dx * dx + dy * dy) / (2 * self.radius_mm ** 2)) / self.radius_mm ** 2
        return k * dx, k * dy


@dataclasses.dataclass(frozen=True)
class Bump(Dent):
    """Gaussian bump (a dent of negative depth); ``depth_um`` is its height."""

    def height(self, x, y):
        return -super().height(x, y)

    def gradient(self, x, y):
        gx, gy = super().gradient(x, y)
        return -gx, -gy


@dataclasses.dataclass(frozen=True)
class Crater(_Radial):
    """A pit with a raised rim (Ricker profile): ``h = -d (1 - r^2/a^2) exp(-r^2/a^2)``.

    ``radius_mm`` is the rim radius (the height maximum, at ``r = a sqrt 2``).
    """

    @property
    def a(self):
        return self.radius_mm / np.sqrt(2.0)

    def height(self, x, y):
        dx, dy = self._d(x, y)
        s = (dx * dx + dy * dy) / self.a ** 2
        return -self.depth_um * 1e-3 * (1 - s) * np.exp(-s)

    def gradient(self, x, y):
        dx, dy = self._d(x, y)
        s = (dx * dx + dy * dy) / self.a ** 2
        # dh/ds = -d (s - 2) exp(-s); ds/dx = 2 dx / a^2
        dh = -self.depth_um * 1e-3 * (s - 2) * np.exp(-s)
        return dh * 2 * dx / self.a ** 2, dh * 2 * dy / self.a ** 2


@dataclasses.dataclass(frozen=True)
class Pore(_Radial):
    """A pinhole or pore: a steep-walled pit ``h = -d exp(-(r / rho)^4)``."""

    def height(self, x, y):
        dx, dy = self._d(x, y)
        u = ((dx * dx + dy * dy) / self.radius_mm ** 2) ** 2
        return -self.depth_um * 1e-3 * np.exp(-u)

    def gradient(self, x, y):
        dx, dy = self._d(x, y)
        r2 = (dx * dx + dy * dy) / self.radius_mm ** 2
        k = self.depth_um * 1e-3 * np.exp(-r2 * r2) * 4 * r2 / self.radius_mm ** 2
        return k * dx, k * dy


@dataclasses.dataclass(frozen=True)
class Inclusion(_Radial):
    """Dust under paint: a broad bump with a sharp core (two Gaussians, sigma and sigma/3)."""

    def _parts(self):
        d = self.depth_um
        return (Bump(self.center, self.radius_mm, 0.5 * d), Bump(self.center, self.radius_mm / 3.0, 0.5 * d))

    def height(self, x, y):
        a, b = self._parts()
        return a.height(x, y) + b.height(x, y)

    def gradient(self, x, y):
        a, b = self._parts()
        ga, gb = a.gradient(x, y), b.gradient(x, y)
        return ga[0] + gb[0], ga[1] + gb[1]


@dataclasses.dataclass(frozen=True)
class Scratch(_Defect):
    """A groove along a segment: ``h = -d exp(-dist^2 / 2 s^2)``, ``s = width / 2.355``.

    ``width_mm`` is the full width at half depth; ``dist`` the distance to the segment.
    """

    start_mm: tuple
    end_mm: tuple
    width_mm: float
    depth_um: float

    def _proj(self, x, y):
        x = np.asarray(x, float)
        y = np.asarray(y, float)
        a = np.array(self.start_mm, float)
        b = np.array(self.end_mm, float)
        ab = b - a
        L2 = float(ab @ ab)
        t = np.clip(((x - a[0]) * ab[0] + (y - a[1]) * ab[1]) / L2, 0.0, 1.0) if L2 > 0 else np.zeros_like(x)
        return x - (a[0] + t * ab[0]), y - (a[1] + t * ab[1])

    @property
    def s(self):
        return self.width_mm / 2.3548

    def height(self, x, y):
        dx, dy = self._proj(x, y)
        return -self.depth_um * 1e-3 * np.exp(-(dx * dx + dy * dy) / (2 * self.s ** 2))

    def gradient(self, x, y):
        dx, dy = self._proj(x, y)
        k = self.depth_um * 1e-3 * np.exp(-(dx * dx + dy * dy) / (2 * self.s ** 2)) / self.s ** 2
        return k * dx, k * dy

    def peak_mm(self) -> float:
        return abs(self.depth_um) * 1e-3

    def mask(self, x, y):
        dx, dy = self._proj(x, y)
        return np.hypot(dx, dy) <= self.width_mm / 2.0


@dataclasses.dataclass(frozen=True)
class Sag(_Defect):
    """A run or sag: a drip elongated along ``direction`` (unit, part frame; default part -y,
    downward as seen), with a long tail behind and a steep front.

    ``length_mm`` the tail's sigma, ``width_mm`` the across sigma, ``height_um`` its height.
    """

    center: tuple
    length_mm: float
    width_mm: float
    height_um: float
    direction: tuple = (0.0, -1.0)

    def _uv(self, x, y):
        d = np.array(self.direction, float)
        d /= np.linalg.norm(d)
        dx = np.asarray(x, float) - self.center[0]
        dy = np.asarray(y, float) - self.center[1]
        return dx * d[0] + dy * d[1], -dx * d[1] + dy * d[0], d

    def _profile(self, u, v):
        lu = np.where(u < 0, self.length_mm, self.length_mm / 4.0)   # tail behind, front ahead
        e = np.exp(-u * u / (2 * lu * lu) - v * v / (2 * self.width_mm ** 2))
        return e, lu

    def height(self, x, y):
        u, v, _ = self._uv(x, y)
        return self.height_um * 1e-3 * self._profile(u, v)[0]

    def gradient(self, x, y):
        u, v, d = self._uv(x, y)
        e, lu = self._profile(u, v)
        hu = -self.height_um * 1e-3 * e * u / (lu * lu)
        hv = -self.height_um * 1e-3 * e * v / self.width_mm ** 2
        # (u, v) = (d . p, d_perp . p) with d_perp = (-d_y, d_x)
        return hu * d[0] - hv * d[1], hu * d[1] + hv * d[0]

    def peak_mm(self) -> float:
        return abs(self.height_um) * 1e-3


@dataclasses.dataclass(frozen=True)
class _Cosines(Surface):
    """Sum of plane waves ``sum a_k cos(k_k . x + phi_k)`` (heights in mm)."""

    amplitudes: np.ndarray
    wavevectors: np.ndarray
    phases: np.ndarray

    def height(self, x, y):
        x = np.asarray(x, float)
        y = np.asarray(y, float)
        h = np.zeros(np.broadcast(x, y).shape)
        for a, (kx, ky), p in zip(self.amplitudes, self.wavevectors, self.phases):
            h = h + a * np.cos(kx * x + ky * y + p)
        return h

    def gradient(self, x, y):
        x = np.asarray(x, float)
        y = np.asarray(y, float)
        gx = np.zeros(np.broadcast(x, y).shape)
        gy = np.zeros_like(gx)
        for a, (kx, ky), p in zip(self.amplitudes, self.wavevectors, self.phases):
            s = -a * np.sin(kx * x + ky * y + p)
            gx = gx + s * kx
            gy = gy + s * ky
        return gx, gy


def Waviness(amplitude_um: float, wavelength_mm: float, *, rng=None, n: int = 3) -> _Cosines:
    """Long-wave undulation: ``n`` waves of the given wavelength (±20 %) in random directions,
    total RMS ``amplitude_um / sqrt 2`` (amplitude of one wave of equal energy)."""
    rng = np.random.default_rng(rng)
    ang = rng.uniform(0, np.pi, n)
    lam = wavelength_mm * rng.uniform(0.8, 1.2, n)
    k = 2 * np.pi / lam
    amp = np.full(n, amplitude_um * 1e-3 / np.sqrt(n))
    return _Cosines(amp, np.stack([k * np.cos(ang), k * np.sin(ang)], 1), rng.uniform(0, 2 * np.pi, n))


def OrangePeel(rms_um: float, correlation_mm: float, *, rng=None, n: int = 96) -> _Cosines:
    """Orange peel: an isotropic random texture of ``n`` plane waves with wavelengths spread
    around ``2 pi correlation_mm`` (Rayleigh-distributed wavenumbers), RMS ``rms_um``."""
    rng = np.random.default_rng(rng)
    k0 = 1.0 / correlation_mm
    k = rng.rayleigh(k0, n) + 1e-6
    ang = rng.uniform(0, 2 * np.pi, n)
    amp = np.full(n, rms_um * 1e-3 * np.sqrt(2.0 / n))
    return _Cosines(amp, np.stack([k * np.cos(ang), k * np.sin(ang)], 1), rng.uniform(0, 2 * np.pi, n))
