"""Inclination: part-frame slopes, their magnitude, and their deviation from a local
reference (a high-pass at a scale in mm), so waviness is separated from local defects."""

from __future__ import annotations

import dataclasses

import numpy as np

from defectkit._validation import as_float_image, combine_mask

from ._utils import grid_jacobian, masked_gaussians, px_per_mm

__all__ = ["Inclination", "inclination"]


@dataclasses.dataclass(frozen=True)
class Inclination:
    """Inclination maps, NaN outside the valid mask.

    Attributes
    ----------
    slope : (H, W, 2) array
        ``dh/dx, dh/dy`` in the part frame.
    magnitude : (H, W) array
        Inclination angle ``arctan |grad h|``, rad.
    deviation : (H, W, 2) array
        Slopes minus their local reference (Gaussian of ``highpass_mm``).
    deviation_magnitude : (H, W) array
        ``|deviation|``, rad (small-angle): the relative inclination of seed §4.3.
    """

    slope: np.ndarray
    magnitude: np.ndarray
    deviation: np.ndarray
    deviation_magnitude: np.ndarray


def inclination(slopes, *, xy=None, mask=None, highpass_mm: float = 2.0, jacobian=None, density=None,
                deviation_only: bool = False) -> Inclination:
    """Slopes, inclination and the local deviation (a band separated at ``highpass_mm``).

    Parameters
    ----------
    slopes : (H, W, 2) array
        Part-frame slopes (``NormalField.slopes``).
    xy : (H, W, 2) array, optional
        Part-frame pixel positions, mm (for the mm scale); pixel units without it.
    highpass_mm : float
        Sigma of the local reference, mm. Waviness longer than this stays in the reference.
    jacobian : (H, W, 2, 2) array, optional
        ``grid_jacobian(xy)``, when already computed for the field.
    density : float, optional
        ``px_per_mm(jacobian)``, when already known.
    deviation_only : bool
        Only ``deviation_magnitude`` (the others None): the same values, without the
        slope, magnitude and deviation stacks.
    """
    s = as_float_image(slopes, name="slopes", ndim=3)
    m = combine_mask(s, mask, data_name="slopes")
    p, q = s[..., 0], s[..., 1]
    scale = 1.0
    if xy is not None:
        if density is None:
            inv = jacobian
            if inv is None:
                inv = grid_jacobian(np.where(m[..., None], np.asarray(xy, dtype=np.float64), np.nan))
            density = px_per_mm(inv)
        scale = density if np.isfinite(density) else 1.0
    sig = highpass_mm * scale
    ref_p, ref_q = masked_gaussians((p, q), m, sig)      # one weight image for both
    dp = p - ref_p
    dq = q - ref_q
    if deviation_only:
        return Inclination(slope=None, magnitude=None, deviation=None,
                           deviation_magnitude=np.where(m, np.hypot(dp, dq), np.nan))
    mag = np.arctan(np.hypot(p, q))
    dev = np.stack([dp, dq], -1)
    f = lambda a: np.where(m if a.ndim == 2 else m[..., None], a, np.nan)  # noqa: E731
    return Inclination(slope=f(np.stack([p, q], -1)), magnitude=f(mag), deviation=f(dev),
                       deviation_magnitude=f(np.hypot(dp, dq)))

