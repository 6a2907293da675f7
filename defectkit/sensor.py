"""The camera sensor after EMVA 1288: photons to digital numbers with shot, read and
quantisation noise and clipping.

Used to turn clean (rendered or analytic) irradiance into frames with the noise a real
station has, so that decoders are judged against the physical noise floor.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from ._validation import default_rng

__all__ = ["Sensor"]


@dataclasses.dataclass(frozen=True)
class Sensor:
    """Linear camera sensor (EMVA 1288).

    Attributes
    ----------
    bit_depth : int
        8 to 16; values are stored unshifted (12-bit data is 0..4095).
    full_well_dn : float
        Signal in DN (above black) that a relative irradiance of 1 produces.
    black_dn : float
        Dark offset, DN.
    e_per_dn : float or None
        Electrons per DN (the inverse system gain); sets the shot noise. None: no shot noise.
    read_noise_dn : float
        Dark (read) noise, DN rms.
    saturation_dn : float or None
        Clipping level; the full scale ``2**bit_depth - 1`` when None.
    """

    bit_depth: int = 8
    full_well_dn: float = 200.0
    black_dn: float = 4.0
    e_per_dn: float | None = 40.0
    read_noise_dn: float = 0.5
    saturation_dn: float | None = None

    @property
    def full_scale(self) -> float:
        return float(2 ** self.bit_depth - 1)

    def expose(self, irradiance, *, rng=None, noise: bool = True) -> np.ndarray:
        """Digital numbers for relative irradiance (any shape); uint8 or uint16 out."""
        rng = default_rng(rng)
        signal = np.maximum(np.asarray(irradiance, dtype=np.float64), 0.0) * self.full_well_dn
        if noise:
            if self.e_per_dn:
                electrons = rng.poisson(signal * self.e_per_dn)
                signal = electrons / self.e_per_dn
            signal = signal + rng.normal(0.0, self.read_noise_dn, size=signal.shape) if self.read_noise_dn else signal
        dn = np.rint(signal + self.black_dn)
        top = self.full_scale if self.saturation_dn is None else min(self.saturation_dn, self.full_scale)
        dn = np.clip(dn, 0, top)
        return dn.astype(np.uint8 if self.bit_depth <= 8 else np.uint16)

    def radiometry(self) -> dict:
        """The capture.json ``camera.radiometry`` block for this sensor."""
        out = {"black_dn": self.black_dn, "read_noise_dn": self.read_noise_dn,
               "saturation_dn": self.full_scale if self.saturation_dn is None else self.saturation_dn}
        if self.e_per_dn:
            out["e_per_dn"] = self.e_per_dn
        return out
