"""Compiled single passes of the decode and geometry checks (numba).

The checks after decoding read a handful of statistics over the part's pixels: counts of
reason codes, medians of the fringe modulation, the median angle of the normals to the
prior's. As numpy expressions each was a boolean-indexed float64 copy of the part
(8-16 MB at 1 MP) and a full sort-partition of it. Here:

- :func:`masked_median`: the exact median (``np.median`` of the finite values, the mean of
  the two middle ones for an even count) of one channel of an ``(H, W, C)`` field over a
  mask, by a histogram of the values, then a sort of the one or two bins holding the
  middle ranks (three reads of the field, no copy of it);
- :func:`reason_counts`: the part's pixel count, its decoded count and its reason codes'
  counts in one pass;
- :func:`count_below`: how many masked values of one channel are below a limit, and how
  many are not NaN, so a median-against-threshold decision needs no median (only a tie at
  the two middle ranks needs the exact one).

Compiled on first use and cached on disk.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

_BINS = 1 << 16


@njit(cache=True, error_model="numpy", nogil=True)
def masked_median(a, c, mask, finite_only):
    """Median of ``a[..., c][mask]`` over its finite values (``finite_only``) or its
    non-NaN ones; NaN when none. Equal to ``np.median`` of those values."""
    H, W = mask.shape
    n = 0
    lo, hi = math.inf, -math.inf
    for i in range(H):
        for j in range(W):
            if mask[i, j]:
                x = a[i, j, c]
                if (math.isfinite(x) if finite_only else not math.isnan(x)):
                    n += 1
                    if x < lo:
                        lo = x
                    if x > hi:
                        hi = x
    if n == 0:
        return math.nan
    k1 = (n - 1) // 2
    k2 = n // 2
    if lo == hi:
        return lo
    hist = np.zeros(_BINS, dtype=np.int64)
    finite_range = math.isfinite(lo) and math.isfinite(hi)
    scale = (_BINS - 1) / (hi - lo) if finite_range else 0.0
    for i in range(H):
        for j in range(W):
            if mask[i, j]:
                x = a[i, j, c]
                if (math.isfinite(x) if finite_only else not math.isnan(x)):
                    hist[_bin(x, lo, hi, scale, finite_range)] += 1
    # The bins of ranks k1 and k2 and the count below the first.
    acc = 0
    b1 = -1
    b2 = -1
    below = 0
    for b in range(_BINS):
        nxt = acc + hist[b]
        if b1 < 0 and nxt > k1:
            b1 = b
            below = acc
        if nxt > k2:
            b2 = b
            break
        acc = nxt
    m = 0
    for b in range(b1, b2 + 1):
        m += hist[b]
    buf = np.empty(m)
    t = 0
    for i in range(H):
        for j in range(W):
            if mask[i, j]:
                x = a[i, j, c]
                if (math.isfinite(x) if finite_only else not math.isnan(x)):
                    b = _bin(x, lo, hi, scale, finite_range)
                    if b1 <= b <= b2:
                        buf[t] = x
                        t += 1
    buf.sort()
    x1 = buf[k1 - below]
    if k1 == k2:
        return x1
    x2 = buf[k2 - below]
    return (x1 + x2) / 2.0


@njit(cache=True, error_model="numpy", nogil=True, inline="always")
def _bin(x, lo, hi, scale, finite_range):
    if not finite_range:
        # Infinite values (non-NaN medians only): -inf first bin, +inf last, the rest between.
        if x == -math.inf:
            return 0
        if x == math.inf:
            return _BINS - 1
        return _BINS // 2
    b = int((x - lo) * scale)
    return min(max(b, 0), _BINS - 1)


@njit(cache=True, error_model="numpy", nogil=True)
def reason_counts(reason, valid, part):
    """``(part pixels, decoded part pixels, counts of each reason code 0..255 over the
    part)``."""
    H, W = part.shape
    counts = np.zeros(256, dtype=np.int64)
    n = 0
    nv = 0
    for i in range(H):
        for j in range(W):
            if part[i, j]:
                n += 1
                nv += valid[i, j]
                counts[reason[i, j]] += 1
    return n, nv, counts


@njit(cache=True, error_model="numpy", nogil=True)
def count_below(a, mask, limit):
    """Over ``mask`` and every channel of ``a`` (H, W, C): (values below ``limit``,
    values that are not NaN)."""
    H, W, C = a.shape
    below = 0
    n = 0
    for i in range(H):
        for j in range(W):
            if mask[i, j]:
                for c in range(C):
                    x = a[i, j, c]
                    if not math.isnan(x):
                        n += 1
                        below += x < limit
    return below, n


@njit(cache=True, error_model="numpy", nogil=True)
def cos_to_axis(normal, valid, axis, limit):
    """Over the ``valid`` normals: (count, count of ``clip(n . axis, -1, 1) < limit``,
    whether any is NaN)."""
    H, W = valid.shape
    n = 0
    below = 0
    nan = False
    for i in range(H):
        for j in range(W):
            if valid[i, j]:
                c = normal[i, j, 0] * axis[0] + normal[i, j, 1] * axis[1] + normal[i, j, 2] * axis[2]
                if math.isnan(c):
                    nan = True
                c = min(max(c, -1.0), 1.0)
                n += 1
                below += c < limit
    return n, below, nan


@njit(cache=True, error_model="numpy", nogil=True, fastmath={"reassoc"})
def _row_gradients(means, i, W, gx, gy):
    """Central differences of the first mean image's row ``i`` (``np.gradient``'s interior,
    ``(f[k+1] - f[k-1]) / 2``) at columns ``2 .. W-3``, into ``gx``, ``gy``."""
    r, up, dn = means[0, i], means[0, i - 1], means[0, i + 1]
    for j in range(2, W - 2):
        gx[j] = (float(r[j + 1]) - float(r[j - 1])) / 2.0
        gy[j] = (float(dn[j]) - float(up[j])) / 2.0


# ``reassoc`` lets LLVM vectorize the sums (they are added in another order, which moves
# them by rounding only: the tests hold the shift to 1e-9 of numpy's); the rows are read as
# 1-D views, whose unit strides LLVM sees.
@njit(cache=True, error_model="numpy", nogil=True, fastmath={"reassoc"})
def shift_normal_sums(means, r0, r1):
    """Rows ``r0:r1`` (of the 2-pixel core) of the Lucas-Kanade sums of
    ``checks.motion_px``: ``(Sxx, Sxy, Syy)`` of the first mean image's central-difference
    gradients and, per further image ``g``, ``(Sx·d, Sy·d)`` of its difference ``d`` from
    the first; float64 values of the float32 images, each row summed then the rows added.

    Returns ``M`` (3,) and ``B`` (G - 1, 2).
    """
    G, H, W = means.shape
    M = np.zeros(3)
    B = np.zeros((G - 1, 2))
    gx, gy = np.zeros(W), np.zeros(W)
    for i in range(max(r0, 2), min(r1, H - 2)):
        _row_gradients(means, i, W, gx, gy)
        sxx = sxy = syy = 0.0
        for j in range(2, W - 2):
            sxx += gx[j] * gx[j]
            sxy += gx[j] * gy[j]
            syy += gy[j] * gy[j]
        M[0] += sxx
        M[1] += sxy
        M[2] += syy
        r = means[0, i]
        for g in range(G - 1):
            m = means[g + 1, i]
            bx = by = 0.0
            for j in range(2, W - 2):
                d = float(m[j]) - float(r[j])
                bx += gx[j] * d
                by += gy[j] * d
            B[g, 0] += bx
            B[g, 1] += by
    return M, B


@njit(cache=True, error_model="numpy", nogil=True, fastmath={"reassoc"})
def shift_residual_sums(means, d, r0, r1):
    """Rows ``r0:r1`` (of the 2-pixel core) of the sum of squared residuals
    ``(m_g - m_0) - gx d_g0 - gy d_g1`` for each further image ``g`` (``d`` (G - 1, 2),
    the fitted shifts), as :func:`shift_normal_sums` forms the gradients."""
    G, H, W = means.shape
    S = np.zeros(G - 1)
    gx, gy = np.zeros(W), np.zeros(W)
    for i in range(max(r0, 2), min(r1, H - 2)):
        _row_gradients(means, i, W, gx, gy)
        r = means[0, i]
        for g in range(G - 1):
            m = means[g + 1, i]
            d0, d1 = d[g, 0], d[g, 1]
            acc = 0.0
            for j in range(2, W - 2):
                e = float(m[j]) - float(r[j]) - gx[j] * d0 - gy[j] * d1
                acc += e * e
            S[g] += acc
    return S


@njit(cache=True, error_model="numpy", nogil=True)
def stack_peak_and_means(frames, members, counts, saturation, r0, r1, peak, means):
    """Rows ``r0:r1`` of the stack's clip mask and its groups' mean images, in one read.

    ``peak`` (H, W) bool: some frame reaches ``saturation`` (``frames.max(axis=0) >=
    saturation``); ``means`` (G, H, W) float32: group ``g``'s frames ``members[g,
    :counts[g]]`` added in order in float32 and divided by their count in float32, as
    ``frames[idx].mean(axis=0, dtype=np.float32)`` does (integer sums below 2**24 are
    exact in float32, so the values are numpy's bit for bit). Rows are read as 1-D
    views: unit strides, which LLVM vectorizes.
    """
    N, H, W = frames.shape
    G = members.shape[0]
    acc = np.empty(W, np.float32)
    top = np.empty(W, frames.dtype)
    for i in range(r0, r1):
        top[:] = frames[0, i]
        for f in range(1, N):
            row = frames[f, i]
            for j in range(W):
                top[j] = max(top[j], row[j])
        pr = peak[i]
        for j in range(W):
            pr[j] = top[j] >= saturation
        for g in range(G):
            acc[:] = 0.0
            for k in range(counts[g]):
                row = frames[members[g, k], i]
                for j in range(W):
                    acc[j] += np.float32(row[j])
            nn = np.float32(counts[g])
            mr = means[g, i]
            for j in range(W):
                mr[j] = acc[j] / nn


@njit(cache=True, error_model="numpy", nogil=True)
def every_nth_true(mask, step, xy, v_out, u_out, xy_out):
    """Row, column and ``xy`` (H, W, 2) values of every ``step``-th True pixel of ``mask``
    in row-major order (the first, the ``step + 1``-th, ...): ``np.nonzero(mask)``'s index
    arrays sliced ``[::step]`` and ``xy`` read at them, without the full index arrays.
    ``v_out``, ``u_out`` (n,) and ``xy_out`` (n, 2) hold ``ceil(count / step)`` entries;
    returns how many were written."""
    H, W = mask.shape
    c = 0
    k = 0
    for i in range(H):
        for j in range(W):
            if mask[i, j]:
                if c == 0:
                    v_out[k] = i
                    u_out[k] = j
                    xy_out[k, 0] = xy[i, j, 0]
                    xy_out[k, 1] = xy[i, j, 1]
                    k += 1
                c += 1
                if c == step:
                    c = 0
    return k
