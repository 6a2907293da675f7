"""Gray-code bits: margins, code index, and the coarsest phase period made absolute."""

from __future__ import annotations

import math

import numpy as np

from ._unwrap import split_pixels
from .patterns import gray_to_binary

_TWO_PI = 2.0 * np.pi


def _gray_margins(gray, flat, uniform, sigma):
    """Per bit: signed margin (bit 1 positive) in units of its noise, (n_bits, P)."""
    bits = sorted(gray["bits"])
    white = [i for i, lv in uniform if lv == 1.0]
    black = [i for i, lv in uniform if lv == 0.0]
    thr = None
    if white and black:
        thr = 0.5 * (flat[white].astype(np.float64).mean(0) + flat[black].astype(np.float64).mean(0))
    margins = []
    for b in bits:
        i0, i1 = gray["bits"][b]
        x0 = flat[i0].astype(np.float64)
        if i1 is not None:
            margins.append((x0 - flat[i1]) / (np.sqrt(2.0) * sigma))
        else:
            margins.append((x0 - thr) / sigma)
    return bits, np.array(margins)


def _gray_code_index(bits, margins, stripe):
    """Code index and effective stripe from the (contiguous) bits present."""
    b_lo = bits[0]
    if bits != list(range(b_lo, b_lo + len(bits))):
        raise ValueError(f"gray bits {bits} are not contiguous")
    g = np.zeros(margins.shape[1], dtype=np.int64)
    for k, b in enumerate(bits):
        g |= (margins[k] > 0).astype(np.int64) << (b - b_lo)
    return gray_to_binary(g), stripe * 2 ** b_lo


def _gray_span(gray) -> float:
    """Screen extent the Gray code numbers uniquely, px."""
    bits = sorted(gray["bits"])
    return gray["stripe"] * 2 ** bits[0] * 2 ** len(bits)


def _gray_decode(gray, flat, uniform, sigma, threads=1):
    """Bits present, their margins, the code index and the effective stripe.

    In one compiled pass per pixel (:func:`defectkit._decode_kernels.gray_code_into`); the
    numpy formulation (:func:`_gray_margins`, :func:`_gray_code_index`) is the reference.
    """
    from . import _decode_kernels as kern

    bits = sorted(gray["bits"])
    b_lo = bits[0]
    if bits != list(range(b_lo, b_lo + len(bits))):
        raise ValueError(f"gray bits {bits} are not contiguous")
    i0 = np.array([gray["bits"][b][0] for b in bits], dtype=np.int64)
    i1 = np.array([-1 if gray["bits"][b][1] is None else gray["bits"][b][1] for b in bits], dtype=np.int64)
    thr = np.empty(0)
    if (i1 < 0).any():
        white = [i for i, lv in uniform if lv == 1.0]
        black = [i for i, lv in uniform if lv == 0.0]
        thr = 0.5 * (flat[white].astype(np.float64).mean(0) + flat[black].astype(np.float64).mean(0))
    P = flat.shape[1]
    margins = np.empty((len(bits), P))
    k = np.empty(P, dtype=np.int64)
    sigma = np.ascontiguousarray(sigma, dtype=np.float64)
    split_pixels(lambda lo, hi: kern.gray_code_into(flat, i0, i1, thr, sigma, lo, hi, margins, k), P, threads)
    return bits, margins, k, gray["stripe"] * 2 ** b_lo


def gray_to_phase(code, cw, v0, p0, z_order, threads=1):
    """:func:`_gray_to_phase` from the coarsest period's variance ``v0`` (float32): the
    coordinate and the pixels flagged. Stripes of at most half the period in one compiled
    pass (:func:`defectkit._decode_kernels.gray_to_phase_into`), others by numpy."""
    from . import _decode_kernels as kern

    _, _, k, s_eff = code
    if s_eff <= p0 / 2.0 * (1 + 1e-9) and np.asarray(v0).dtype == np.float32 and np.asarray(cw).dtype == np.float64:
        c = np.empty(k.size)
        bad = np.empty(k.size, dtype=bool)
        split_pixels(lambda lo, hi: kern.gray_to_phase_into(k, float(s_eff), cw, v0, float(p0), float(z_order), lo, hi,
                                                            c, bad), k.size, threads)
        return c, bad
    c, _, bad = _gray_to_phase(code, cw, np.sqrt(v0), p0, z_order)
    return c, bad


def _gray_reference(code):
    """Stripe centres and their uniform-distribution standard deviation, screen px."""
    _, _, k, s_eff = code
    c = (k + 0.5) * s_eff
    return c, np.full(c.shape, s_eff / math.sqrt(12.0))


def _gray_to_phase(code, cw, s0, p0, z_order):
    """Unwrap the coarsest phase period from the Gray code.

    Stripes of at most half the period: rounding from the stripe centre (the error bound
    s/2 plus the blur at a boundary stays below p/2). Stripes equal to the period (code
    boundaries at the phase wraps, the common design): the phase gives the position within
    the period; near a wrap the boundary whose flipping bit is weaker is the one the pixel
    is at, and the phase picks the side.
    """
    bits, margins, k, s_eff = code
    c_ref = (k + 0.5) * s_eff
    bad = np.zeros(k.size, dtype=bool)
    if s_eff <= p0 / 2.0 * (1 + 1e-9):
        m = np.rint((c_ref - cw) / p0)
        c = cw + m * p0
        with np.errstate(invalid="ignore"):
            bad |= ~(np.abs(c - c_ref) <= s_eff / 2.0 + z_order * s0 + 0.25 * (p0 - s_eff))
        return c, s0, bad
    if abs(s_eff - p0) <= 1e-9 * p0:
        absm = np.abs(margins)

        def boundary_bit_margin(code):
            # Bit that flips between code-1 and code: its lowest set bit (Gray property).
            code = np.maximum(code, 1)
            low = (code & -code).astype(np.int64)
            bit = np.log2(low).astype(np.int64)
            bit = np.clip(bit, 0, len(bits) - 1)
            return absm[bit, np.arange(code.size)]

        mL = boundary_bit_margin(k)           # left boundary of stripe k
        mR = boundary_bit_margin(k + 1)       # right boundary of stripe k
        strongest = absm.max(axis=0)
        f = cw / p0                            # in [0, 1)
        m = k.astype(np.float64).copy()
        near_left = f < 0.25
        near_right = f > 0.75
        weakR = (mR < mL) & (mR < 0.5 * strongest)
        weakL = (mL < mR) & (mL < 0.5 * strongest)
        m = np.where(near_left & weakR, k + 1, m)
        m = np.where(near_right & weakL, k - 1, m)
        # Sharp edges (no boundary bit weak) within noise of a wrap: the code cannot tell the
        # left end of stripe k from the right end of stripe k - 1 (or k from k + 1): flagged.
        with np.errstate(invalid="ignore"):
            at_wrap = np.minimum(cw, p0 - cw) < z_order * s0
        bad |= at_wrap & ~(weakL | weakR)
        return cw + m * p0, s0, bad
    bad[:] = True
    return np.full(k.size, np.nan), s0, bad


def weak_bits(code, x, z, *, phase_resolves: bool, shape=None, threads=1):
    """Pixels whose Gray code cannot be trusted: :func:`_weak_bits_reference`, with the
    phase and the field's shape in one compiled pass
    (:func:`defectkit._decode_kernels.weak_bits_into`)."""
    if not (phase_resolves and shape is not None):
        return _weak_bits_reference(code, x, z, phase_resolves=phase_resolves, shape=shape)
    from . import _decode_kernels as kern

    _, margins, k, s_eff = code
    H, W = shape
    bad = np.empty(k.size, dtype=bool)
    x = np.ascontiguousarray(x, dtype=np.float64)
    split_pixels(lambda lo, hi: kern.weak_bits_into(margins, k, float(s_eff), x, H, W, float(z), lo, hi, bad),
                 k.size, threads)
    return bad


def _weak_bits_reference(code, x, z, *, phase_resolves: bool, shape=None):
    """Pixels whose Gray code cannot be trusted: a bit margin below ``z`` noise sigma.

    A single weak bit is harmless only where it is the bit that flips between the two
    neighbouring stripes the pixel lies between (a blurred edge) and the phase places the
    pixel close enough to that boundary for the blur to explain the weakness: a linear edge
    over the pixel's footprint (half the local screen step per camera pixel, from the
    decoded coordinates) lowers the margin in proportion to the distance, so the distance
    may be at most ``footprint * (|margin| + z) / full margin + 0.5 px`` (the full margin:
    the median of the pixel's other bits). Either value of the bit then gives a neighbouring stripe,
    and the phase decides. Any other weak bit (a blanked or unreadable frame) could move
    the pixel by many stripes: flagged.
    """
    bits, margins, k, s_eff = code
    weak = ~(np.abs(margins) >= z)          # NaN margins are weak too
    n_weak = weak.sum(axis=0)
    bad = n_weak > 1
    one = n_weak == 1
    if not phase_resolves:
        return bad | one
    if one.any():
        b_idx = np.argmax(weak, axis=0)
        g = k ^ (k >> 1)
        g_alt = g ^ (np.int64(1) << b_idx.astype(np.int64))
        k_alt = gray_to_binary(g_alt)
        adjacent = np.abs(k_alt - k) == 1
        boundary = np.maximum(k, k_alt) * s_eff
        am = np.abs(margins)
        m_w = np.take_along_axis(am, b_idx[None, :], 0)[0]
        if am.shape[0] > 1:
            # median of the strong bits (the weak one set to the largest, then the upper median)
            srt = np.sort(np.where(weak, -np.inf, am), axis=0)[1:]
            m_full = srt[(srt.shape[0] - 1) // 2]
        else:
            m_full = np.full(k.shape, np.inf)
        foot = _footprint(x, shape) if shape is not None else np.full(k.shape, 0.25 * s_eff)
        with np.errstate(invalid="ignore", divide="ignore"):
            # + 0.5 px: a footprint of a few samples or a pixelated screen steps, not ramps.
            reach = np.minimum(foot * (np.nan_to_num(m_w) + z) / m_full + 0.5, 0.25 * s_eff)
            near = np.abs(x - boundary) <= np.nan_to_num(reach, nan=0.0)
        bad |= one & ~(adjacent & near)
    return bad


def _footprint(x, shape):
    """Half the screen step per camera pixel (px), from the decoded coordinate's neighbours, + 0.5 px."""
    H, W = shape
    a = x.reshape(H, W)
    gu = np.full((H, W), np.nan)
    gv = np.full((H, W), np.nan)
    if W > 2:
        gu[:, 1:-1] = np.abs(a[:, 2:] - a[:, :-2]) / 2
    if H > 2:
        gv[1:-1, :] = np.abs(a[2:, :] - a[:-2, :]) / 2
    step = np.fmax(gu, gv)
    # A stripe-sized step is an order jump, not a footprint: cap what the neighbours can claim.
    out = 0.5 * np.nan_to_num(step, nan=0.0) + 0.5
    return out.reshape(-1)
