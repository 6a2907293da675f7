"""A whitened matched filter on curvature: the physically grounded detector beside the models.

A dent, bump or crater of size ``s`` adds to the mean-curvature map a bowl of known shape
(for a Gaussian dent of sigma ``s``, the Laplacian of that Gaussian); the good surface
adds orange peel and waviness, a coloured noise whose power spectrum is measured on the
part itself. The optimum linear detector of a known signal in stationary coloured noise
is the template divided by the noise spectrum (the whitened matched filter, Kay,
*Fundamentals of Statistical Signal Processing II*, §4.5); its output, scaled by its own
robust spread, is a z-score per pixel and its maximum over the part an image score. It is
the textbook baseline issue 15 asks every learned score to stand beside.

It runs on the canonical feature grid (``FeatureMaps.raw['curv_s0']``), so its templates
are in mm whatever the camera.
"""

from __future__ import annotations

import numpy as np

from ._utils import median_mad

__all__ = ["matched_filter_z", "DEFAULT_SIGMAS_MM"]

#: Template sizes (mm): the default distribution's dents, bumps and craters (0.6-2 mm).
DEFAULT_SIGMAS_MM = (0.6, 1.0, 1.6)

#: The whitening spectrum's floor, a share of its mean power (see ``_smoothed_psd``).
REG = 1e-2


def _log_template_ft(shape, grid_mm, sigma_mm):
    """Fourier transform of the mean curvature of a Gaussian dent of sigma ``sigma_mm``:
    ``-(k^2) exp(-k^2 s^2 / 2)`` up to scale (the Laplacian of the Gaussian), on the FFT grid."""
    ky = 2 * np.pi * np.fft.fftfreq(shape[0], d=grid_mm)
    kx = 2 * np.pi * np.fft.rfftfreq(shape[1], d=grid_mm)
    k2 = ky[:, None] ** 2 + kx[None, :] ** 2
    return -k2 * np.exp(-0.5 * k2 * sigma_mm ** 2)


def _smoothed_psd(F, width_bins: float = 2.0):
    """The periodogram ``|F|^2`` smoothed over neighbouring frequencies (Gaussian of
    ``width_bins``; a Daniell estimate): the noise spectrum the filter whitens by."""
    import cv2

    P = np.abs(F) ** 2
    k = 2 * int(3 * width_bins) + 1
    # Periodic along the full FFT axis (rows), mirrored along the half-spectrum axis.
    Pw = np.concatenate([P[-k:], P, P[:k]], axis=0)
    S = cv2.GaussianBlur(Pw, (k, k), width_bins, borderType=cv2.BORDER_REFLECT)[k:-k]
    # Regularised (Wiener-like): a texture without a noise floor (a smooth synthetic field)
    # has a spectrum falling faster than any template; dividing by it would amplify the
    # rounding noise of the highest frequencies without bound. A floor of REG times the
    # mean power bounds the gain where the data carry no power.
    return S + REG * float(S.mean()) + 1e-300


def matched_filter_z(curvature, mask, *, grid_mm: float, sigmas_mm=DEFAULT_SIGMAS_MM) -> np.ndarray:
    """Whitened matched-filter z-score of bowl-shaped defects in a mean-curvature map.

    The spectrum is the part's own (holes inpainted, the border mirrored), smoothed and
    floored; a defect much larger than the texture's correlation barely moves it.

    Parameters
    ----------
    curvature : (H, W) float array
        Mean curvature (1/mm) on a regular grid of ``grid_mm`` per pixel, NaN outside.
    mask : (H, W) bool
        The valid pixels.
    grid_mm : float
        The grid's pixel size, mm.
    sigmas_mm : sequence of float
        Template sizes (Gaussian sigma of the dent, mm).

    Returns
    -------
    (H, W) float array
        Per pixel the largest ``|output - median| / (1.4826 MAD)`` over the templates, NaN
        outside ``mask`` and within three template sigmas of the border or a hole
        (where the output reads the fill).
    """
    from scipy.ndimage import binary_erosion

    c = np.asarray(curvature, np.float64)
    m = np.asarray(mask, bool) & np.isfinite(c)
    out = np.full(c.shape, np.nan)
    if m.sum() < 64:
        return out
    import cv2

    med, _ = median_mad(c[m])
    # Holes inpainted and the border mirrored by three of the widest template's sigmas: a
    # step at the mask's edge has power at every frequency, which the whitening would
    # amplify where the texture has none, and the FFT's circular convolution must not
    # wrap one border onto the other.
    x = np.where(m, c - med, 0.0)
    if not m.all():
        scale = float(np.max(np.abs(x))) or 1.0
        x = cv2.inpaint((x / scale).astype(np.float32), (~m).astype(np.uint8), 3, cv2.INPAINT_TELEA)
        x = x.astype(np.float64) * scale
        x[m] = c[m] - med
    pad = int(np.ceil(3 * max(sigmas_mm) / grid_mm))
    H, W = c.shape
    x = np.pad(x, pad, mode="reflect" if min(H, W) > pad else "symmetric")
    F = np.fft.rfft2(x)
    S = _smoothed_psd(F)
    best = np.zeros(c.shape)
    for s in sigmas_mm:
        T = _log_template_ft(x.shape, grid_mm, s)
        y = np.fft.irfft2(F * T / S, s=x.shape)[pad:pad + H, pad:pad + W]
        r = max(1, int(round(3.0 * s / grid_mm)))
        core = binary_erosion(m, iterations=r, border_value=0)
        if core.sum() < 16:
            continue
        ym, ys = median_mad(y[core])
        if not ys > 0:
            continue
        z = np.abs(y - ym) / ys
        best = np.where(core, np.maximum(best, z), best)
        out = np.where(core, best, out)
    return out
