"""What the screen shows: displayed values of each sequence entry and the screen response.

The capture format defines a displayed value ``v`` in [0, 1] per screen coordinate; the
screen emits relative radiance ``r(v)`` (``v ** gamma`` or the ``response`` table). The
decoder inverts this model, the synthesiser and the tests evaluate it.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from .capture import GrayPattern, PhasePattern, Screen, UniformPattern

__all__ = ["ScreenResponse", "displayed_value", "screen_radiance", "gray_code", "gray_to_binary",
           "phase_sequence", "pixel_aperture"]


@dataclasses.dataclass(frozen=True)
class ScreenResponse:
    """Displayed value ``v`` -> relative emitted radiance ``r(v)``.

    Either a power law (``gamma``) or a monotone table interpolated linearly (it overrides
    ``gamma``, as in the capture format).
    """

    gamma: float = 1.0
    table_v: np.ndarray | None = None
    table_r: np.ndarray | None = None

    @classmethod
    def from_screen(cls, screen: Screen) -> "ScreenResponse":
        if screen.response is not None:
            t = np.asarray(screen.response, dtype=np.float64)
            return cls(gamma=screen.gamma, table_v=t[:, 0].copy(), table_r=t[:, 1].copy())
        return cls(gamma=float(screen.gamma))

    @property
    def is_linear(self) -> bool:
        """True when ``r`` is affine in ``v``, so a sinusoid stays a sinusoid."""
        if self.table_v is None:
            return self.gamma == 1.0
        v, r = self.table_v, self.table_r
        slope = (r[-1] - r[0]) / (v[-1] - v[0])
        return bool(np.allclose(r, r[0] + slope * (v - v[0]), rtol=0, atol=1e-6 * abs(r[-1] - r[0])))

    def __call__(self, v):
        v = np.clip(np.asarray(v, dtype=np.float64), 0.0, 1.0)
        if self.table_v is None:
            return v ** self.gamma
        return np.interp(v, self.table_v, self.table_r)

    def derivative(self, v):
        """``dr/dv``; one-sided slopes of the table's segments."""
        v = np.clip(np.asarray(v, dtype=np.float64), 0.0, 1.0)
        if self.table_v is None:
            if self.gamma == 1.0:
                return np.ones_like(v)
            return self.gamma * np.power(np.maximum(v, 1e-12), self.gamma - 1.0)
        slopes = np.diff(self.table_r) / np.diff(self.table_v)
        idx = np.clip(np.searchsorted(self.table_v, v, side="right") - 1, 0, len(slopes) - 1)
        return slopes[idx]

    def phase_profile(self, n: int = 8192) -> np.ndarray:
        """``g(phi) = r(0.5 + 0.5 cos phi)`` at ``phi = 2 pi k / n``, k = 0..n (periodic: g[n] = g[0]).

        Linear interpolation in this table replaces evaluating the response per sample in
        the Gauss-Newton fit; at n = 8192 it departs from a smooth ``g`` by at most
        ``(2 pi / n)^2 / 8 max|g''|``, about 1e-7 of the fringe amplitude, and near a
        response table's knot (a kink of ``g``) by ``(2 pi / n) / 4`` times the slope's
        jump, about 1e-5 for a 17-entry table: far below 8- to 16-bit quantisation.
        """
        if n < 2 or n & (n - 1):
            raise ValueError("phase_profile: n must be a power of two")
        phi = np.arange(n + 1) * (2 * np.pi / n)
        g = self(0.5 + 0.5 * np.cos(phi))
        g[-1] = g[0]
        return g

    def fringe_profile(self, n: int = 512) -> tuple[float, float]:
        """Mean and first-harmonic amplitude of ``r(0.5 + 0.5 cos phi)`` over one period."""
        phi = np.arange(n) * (2 * np.pi / n)
        g = self(0.5 + 0.5 * np.cos(phi))
        return float(g.mean()), float(2.0 * np.mean(g * np.cos(phi)))


def gray_code(code):
    """Binary-reflected Gray code of non-negative integers."""
    code = np.asarray(code, dtype=np.int64)
    return code ^ (code >> 1)


def gray_to_binary(g):
    """Inverse of :func:`gray_code`."""
    b = np.asarray(g, dtype=np.int64).copy()
    shift = b >> 1
    while np.any(shift):
        b ^= shift
        shift >>= 1
    return b


def displayed_value(entry, screen_xy, *, pixelated: bool = False) -> np.ndarray:
    """Displayed value ``v`` in [0, 1] of one sequence entry at screen coordinates.

    Parameters
    ----------
    entry : PhasePattern, GrayPattern or UniformPattern
        One entry of the capture's sequence.
    screen_xy : (..., 2) array
        Screen coordinates in screen px (pixel centres at integers); NaN gives NaN.
    pixelated : bool
        Hold each screen pixel's centre value over the whole pixel, as a real screen does.
    """
    xy = np.asarray(screen_xy, dtype=np.float64)
    if isinstance(entry, UniformPattern):
        return np.where(np.isnan(xy[..., 0]), np.nan, entry.level)
    c = xy[..., 0] if entry.axis == "x" else xy[..., 1]
    if pixelated:
        c = np.floor(c + 0.5)
    if isinstance(entry, PhasePattern):
        return 0.5 + 0.5 * np.cos(2 * np.pi * c / entry.period_px + entry.shift_rad)
    if isinstance(entry, GrayPattern):
        nan = np.isnan(c)
        code = np.floor(np.where(nan, 0, c) / entry.stripe_px).astype(np.int64)
        bit = ((gray_code(np.maximum(code, 0)) >> entry.bit) & 1).astype(np.float64)
        if entry.inverted:
            bit = 1.0 - bit
        return np.where(nan, np.nan, bit)
    raise TypeError(f"unknown pattern entry {entry!r}")


def pixel_aperture(screen_xy, fill_factor: float) -> np.ndarray:
    """1 where a screen point lies on a pixel's emitting area, 0 in the gaps between.

    A square aperture of area ``fill_factor`` (0 < f <= 1) centred on every pixel centre.
    """
    xy = np.asarray(screen_xy, dtype=np.float64)
    half = 0.5 * np.sqrt(fill_factor)
    fx = xy[..., 0] - np.floor(xy[..., 0] + 0.5)
    fy = xy[..., 1] - np.floor(xy[..., 1] + 0.5)
    return ((np.abs(fx) <= half) & (np.abs(fy) <= half)).astype(np.float64)


def screen_radiance(sequence, screen_xy, response: ScreenResponse, *, pixelated: bool = False,
                    fill_factor: float | None = None) -> np.ndarray:
    """Relative radiance ``r(v)`` emitted toward each camera pixel, ``(F, H, W)``.

    ``screen_xy`` is what each camera pixel sees by reflection, ``(H, W, 2)`` screen px.
    With ``fill_factor`` the screen holds each pixel's value over its emitting aperture
    and is dark between apertures (implies ``pixelated``).
    """
    if fill_factor is not None and fill_factor < 1.0:
        ap = pixel_aperture(screen_xy, fill_factor)
        return np.stack([response(displayed_value(e, screen_xy, pixelated=True)) * ap for e in sequence])
    return np.stack([response(displayed_value(e, screen_xy, pixelated=pixelated)) for e in sequence])


def phase_sequence(periods, *, steps: int = 4, axes=("x", "y"), shifts=None, gray_stripe=None,
                   gray_bits: int = 0, gray_inverted: bool = True, uniform: bool = True) -> list:
    """A pattern sequence as the capture format lists it.

    Parameters
    ----------
    periods : sequence of float
        Fringe periods, screen px, coarsest first by convention (order does not matter).
    steps : int
        Equally spaced phase shifts per period (``2 pi k / steps``), unless ``shifts``.
    axes : tuple of {'x', 'y'}
        Axes coded, each with every period.
    shifts : sequence of float, optional
        Explicit shifts, rad (non-equidistant sets allowed).
    gray_stripe, gray_bits : float, int
        Add ``gray_bits`` Gray-code bits of stripe width ``gray_stripe`` px per axis.
    gray_inverted : bool
        Add each Gray frame's inverse (robust thresholds).
    uniform : bool
        End with a black and a white frame.
    """
    from .capture import GrayPattern, PhasePattern, UniformPattern

    sh = np.arange(steps) * (2 * np.pi / steps) if shifts is None else np.asarray(shifts, dtype=float)
    seq = []
    for axis in axes:
        if gray_stripe is not None:
            for b in range(gray_bits):
                seq.append(GrayPattern(type="gray", axis=axis, stripe_px=gray_stripe, bit=b))
                if gray_inverted:
                    seq.append(GrayPattern(type="gray", axis=axis, stripe_px=gray_stripe, bit=b, inverted=True))
        for p in periods:
            seq.extend(PhasePattern(type="phase", axis=axis, period_px=float(p), shift_rad=float(s)) for s in sh)
    if uniform:
        seq += [UniformPattern(type="uniform", level=0.0), UniformPattern(type="uniform", level=1.0)]
    return seq
