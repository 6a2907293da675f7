"""Reference-pattern matching (seed §4.3): is this spot a known good pattern?

A crease, an emblem or a bead is not a defect. The spot's relative inclination and
curvature are compared with a predefined sample through a rotation-invariant descriptor:
statistics of both fields on concentric rings around the spot's centre (the radial
profile of a spin image, which depends only on the distance from the centre). The match
is the RMS difference of the descriptors in units of the sample's own ring scatter.
"""

from __future__ import annotations

import dataclasses

import numpy as np

__all__ = ["RingDescriptor", "ring_descriptor", "ReferencePattern"]


@dataclasses.dataclass(frozen=True)
class RingDescriptor:
    """Ring means and spreads of curvature and relative inclination, ``(n_rings, 4)``."""

    values: np.ndarray
    radius_mm: float


def ring_descriptor(curv, incl, centre_xy, xy, *, radius_mm: float, n_rings: int = 8) -> RingDescriptor:
    """Descriptor of the disc of ``radius_mm`` around ``centre_xy`` (part mm).

    ``curv`` and ``incl`` are (H, W) maps (mean curvature 1/mm, inclination deviation rad),
    ``xy`` the part-frame position of every pixel (H, W, 2).
    """
    d = np.hypot(xy[..., 0] - centre_xy[0], xy[..., 1] - centre_xy[1])
    ok = np.isfinite(curv) & np.isfinite(incl) & (d <= radius_mm)
    ring = np.minimum((d[ok] / radius_mm * n_rings).astype(int), n_rings - 1)
    out = np.zeros((n_rings, 4))
    for k in range(n_rings):
        sel = ring == k
        if np.count_nonzero(sel):
            c, i = curv[ok][sel], incl[ok][sel]
            out[k] = (c.mean(), c.std(), i.mean(), i.std())
    return RingDescriptor(values=out, radius_mm=radius_mm)


@dataclasses.dataclass(frozen=True)
class ReferencePattern:
    """A predefined good pattern and the tolerance of matches to it.

    ``distance(desc)`` is the RMS descriptor difference in units of the sample's scale per
    column; ``matches(desc)`` is ``distance <= tolerance``.
    """

    descriptor: RingDescriptor
    tolerance: float = 0.35

    def _scale(self):
        v = self.descriptor.values
        return np.maximum(np.abs(v).max(axis=0), 1e-300)

    def distance(self, desc: RingDescriptor) -> float:
        diff = (desc.values - self.descriptor.values) / self._scale()
        return float(np.sqrt(np.mean(diff ** 2)))

    def matches(self, desc: RingDescriptor) -> bool:
        return self.distance(desc) <= self.tolerance
