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


#: The border extension's taper: a share of the padding over which the extended field
#: falls to the part's median (see ``_smooth_extension``).
TAPER = 0.35


def _smooth_extension(x, pad: int, taper: float = TAPER):
    """``x`` extended by ``pad`` pixels on every side, continuous in value and slope.

    Each row, then each column (so the corners are the product of both), continues along
    its edge's own slope and falls to 0 (the part's median) under a raised-cosine taper
    over ``taper * (pad + 1)`` pixels. A mirrored border (numpy's ``reflect``) keeps the
    value but flips the slope: a kink with power at every frequency, which the whitening
    amplifies where a smooth texture has none (on rendered parts the outermost ring the
    filter reads rose to z 8.5-11.6 on good surfaces).
    """
    k = np.arange(1, pad + 1, dtype=np.float64)
    span = max(2.0, taper * (pad + 1))
    tau = np.where(k < span, 0.5 + 0.5 * np.cos(np.pi * k / span), 0.0)

    def along_rows(a):
        lo = (a[:, :1] + (a[:, :1] - a[:, 1:2]) * k) * tau
        hi = (a[:, -1:] + (a[:, -1:] - a[:, -2:-1]) * k) * tau
        return np.concatenate([lo[:, ::-1], a, hi], axis=1)

    if min(x.shape) < 2 or pad < 1:
        return np.pad(x, max(pad, 0))
    return along_rows(along_rows(x).T).T


def _fill_holes(x, valid, reach: int):
    """``x`` with its invalid pixels within ``reach`` of a valid one filled by the
    biharmonic interpolant (``skimage.restoration.inpaint_biharmonic``), those farther
    set to 0 (the part's median).

    The biharmonic fill meets the data in value and slope: a first-order fill (OpenCV's
    Telea inpainting, used before) leaves kinks at a hole's rim that the whitening
    amplified into z 7-10 on good texture around twelve 5 x 5 px holes
    (``tests/test_matched_filter.py``). Beyond ``reach`` nothing the filter keeps reads
    the fill, so the far background of a part is not solved for.
    """
    import cv2
    from skimage.restoration import inpaint_biharmonic

    far = cv2.distanceTransform((~valid).astype(np.uint8), cv2.DIST_L2, 5) > reach
    x = np.where(far, 0.0, x)
    fill = ~valid & ~far
    if fill.any():
        x = inpaint_biharmonic(x, fill, split_into_regions=True)
    return x


def matched_filter_z(curvature, mask, *, grid_mm: float, sigmas_mm=DEFAULT_SIGMAS_MM) -> np.ndarray:
    """Whitened matched-filter z-score of bowl-shaped defects in a mean-curvature map.

    The spectrum is the part's own (holes filled by biharmonic interpolation, the border
    extended smoothly), smoothed and floored; a defect much larger than the texture's
    correlation barely moves it.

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

    med, _ = median_mad(c[m])
    # Holes filled and the border extended by three of the widest template's sigmas, both
    # smoothly: a step or a kink at the mask's edge has power at every frequency, which
    # the whitening would amplify where the texture has none, and the FFT's circular
    # convolution must not wrap one border onto the other.
    pad = int(np.ceil(3 * max(sigmas_mm) / grid_mm))
    x = np.where(m, c - med, 0.0)
    if not m.all():
        x = _fill_holes(x, m, pad)
        x[m] = c[m] - med
    H, W = c.shape
    x = _smooth_extension(x, pad)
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
